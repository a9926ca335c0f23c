"""A log-odds occupancy grid in the robot's own frame, updated from each depth image.

Frames follow REP 103 (x forward, y left, z up, metres); the grid is a
:class:`~connav.geometry.GridSpec` in the *map* frame (the robot's start pose), row-major
``[row = y, col = x]`` with cell ``(0, 0)`` at the origin, as in ``nav_msgs/OccupancyGrid``.

One update (:meth:`OccupancyMap.update`):

1. Every ``pixel_stride``-th row and column of the depth image (by default every 2nd of a 128 px
   camera, every 4th of a 224 px one: :func:`default_stride_px`) is back-projected through the
   pinhole model of :func:`connav.world.render.pinhole_directions` to a 3-D point in the map
   frame: the camera sits ``camera.height_m`` above the robot's position, pitched by
   ``camera.pitch_deg`` and yawed with the robot, exactly as the renderer casts its rays.
   A pixel is used when its z-depth is ``> 0`` and its 3-D range is ``<= max_range_m``.
   Non-finite depths (NaN, ±inf — REP 117's "no measurement", "too far", "too close") are
   treated like 0: no return. Negative depths are refused (a sign or unit bug upstream).
2. A point with ``obstacle_min_z_m < z <= obstacle_max_z_m`` (the robot's body band) is a
   *hit*; its cell gets ``hit_logodds`` once per update, however many points land in it.
3. Every cell crossed by the 2-D projection of the part of the camera-to-point ray that lies
   at or below ``obstacle_max_z_m`` gets ``miss_logodds`` once per update. For hits and floor
   points (``z <= obstacle_min_z_m``) with the camera inside the band that is the whole
   segment, the floor point's own cell included; a ray to a point above the band (a ceiling,
   a high shelf) is clipped where it rises through ``obstacle_max_z_m``. A cell that is both
   hit and crossed in one update counts as a hit only. Segments are sampled every
   ``<= ray_sample_cells`` (default one cell), so a cell that a ray merely clips at a corner
   may be left out.
4. Log-odds are clamped to ``±clamp_logodds`` so that the map can still change its mind.

Cells outside the grid are ignored. Pixels without a valid return mark nothing: the map never
guesses free space from a missing return.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.special import expit

from connav.config import CameraConfig
from connav.errors import is_number
from connav.fileio import atomic_write_many
from connav.geometry import SE2, GridSpec, disk_cells
from connav.mapping.memo import DepthMemo
from connav.mapping.ros_maps import map_server_fields, ros_map_files, top_row_first
from connav.world.render import pinhole_directions

# map_server's trinary PGM values (what map_saver writes) and the thresholds that read them
# back as the same three classes: p = (255 - v) / 255 gives 1.0, 0.0039 and 0.196 (> 0.196).
ROS_OCCUPIED, ROS_FREE, ROS_UNKNOWN = 0, 254, 205
ROS_OCCUPIED_THRESH, ROS_FREE_THRESH = 0.65, 0.196


@dataclass(frozen=True)
class OccupancyConfig:
    """Sensor model and thresholds of :class:`OccupancyMap` (log-odds are natural-log)."""

    hit_logodds: float = 0.85  # added to a cell with an obstacle return (p ≈ 0.70)
    miss_logodds: float = -0.4  # added to a cell a ray passes through (p ≈ 0.40)
    clamp_logodds: float = 5.0  # |log-odds| never exceeds this (p within 0.0067..0.9933)
    occupied_above: float = 0.6  # log-odds > this → occupied
    free_below: float = -0.4  # log-odds <= this → free (inclusive: one default miss is free)
    max_range_m: float = 4.0  # returns farther than this (3-D range) are ignored
    # Use every n-th row and column of the depth image; None: ``default_stride_px`` of the
    # camera (the same angular spacing whatever its side).
    pixel_stride: int | None = None
    obstacle_min_z_m: float = 0.05  # returns at or below this height are floor
    obstacle_max_z_m: float = 1.0  # returns above this height do not block the robot
    # Free-space samples along each ray, every this many cells: 1 cell leaves out ~0.5 % of
    # the free cells that 0.5 finds (clipped corners; a neighbouring ray usually has them)
    # for 2/3 of the time of an update (measured, docs/navigation.md).
    ray_sample_cells: float = 1.0

    def __post_init__(self) -> None:
        for name in (
            "hit_logodds",
            "miss_logodds",
            "clamp_logodds",
            "occupied_above",
            "free_below",
            "max_range_m",
            "obstacle_min_z_m",
            "obstacle_max_z_m",
            "ray_sample_cells",
        ):
            value = getattr(self, name)
            if not is_number(value):
                raise ValueError(f"OccupancyConfig.{name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"OccupancyConfig.{name} must be finite, got {value!r}")
        if self.hit_logodds <= 0 or self.miss_logodds >= 0:
            raise ValueError(
                "OccupancyConfig needs hit_logodds > 0 > miss_logodds, got "
                f"{self.hit_logodds} and {self.miss_logodds}"
            )
        # Unknown (0) must be neither occupied nor free, and both classes must be reachable.
        if not (
            -self.clamp_logodds <= self.free_below < 0 < self.occupied_above < self.clamp_logodds
        ):
            raise ValueError(
                "OccupancyConfig needs -clamp_logodds <= free_below < 0 < occupied_above "
                f"< clamp_logodds, got {self.free_below}, {self.occupied_above}, "
                f"{self.clamp_logodds}"
            )
        if not 0 < self.ray_sample_cells <= 1:
            raise ValueError(
                f"OccupancyConfig.ray_sample_cells must be in (0, 1], got {self.ray_sample_cells}"
            )
        if self.max_range_m <= 0:
            raise ValueError(f"OccupancyConfig.max_range_m must be > 0, got {self.max_range_m}")
        if self.pixel_stride is not None and (
            isinstance(self.pixel_stride, bool)
            or not isinstance(self.pixel_stride, int)
            or self.pixel_stride < 1
        ):
            raise ValueError(
                f"OccupancyConfig.pixel_stride must be an integer >= 1, got {self.pixel_stride!r}"
            )
        if not self.obstacle_min_z_m < self.obstacle_max_z_m:
            raise ValueError(
                "OccupancyConfig needs obstacle_min_z_m < obstacle_max_z_m, got "
                f"{self.obstacle_min_z_m} and {self.obstacle_max_z_m}"
            )


def default_stride_px(camera: CameraConfig) -> int:
    """Every how many pixels the map samples ``camera``'s depth: every 2nd of a 128 px camera,
    scaled with its side (4 for 224 px), so that a larger camera costs no more per update."""
    return max(1, round(2 * camera.width_px / 128))


class OccupancyMap:
    """A log-odds occupancy grid on ``grid`` (map frame), fed by one pinhole depth camera."""

    def __init__(
        self,
        grid: GridSpec,
        camera: CameraConfig,
        config: OccupancyConfig | None = None,
        memo: DepthMemo | None = None,
    ) -> None:
        """``memo``: updates of read-only depth images seen before at the same pose are
        applied from it instead of being computed again (exact, :mod:`connav.mapping.memo`)."""
        self.grid = grid
        self.camera = camera
        self.config = config or OccupancyConfig()
        self.memo = memo
        # What the memoised update depends on besides the image and the pose.
        self._memo_kind = ("occupancy", grid, camera, self.config)
        self.logodds = np.zeros(grid.shape, dtype=np.float32)
        s = self.stride_px = (
            default_stride_px(camera)
            if self.config.pixel_stride is None
            else self.config.pixel_stride
        )
        h, w = camera.height_px, camera.width_px
        image_rays = pinhole_directions(w, h, camera.hfov_deg).astype(np.float64)
        local = image_rays.reshape(h, w, 3)[::s, ::s].reshape(-1, 3)  # (P, 3) unit, camera frame
        # Pitch about the camera's y axis exactly as Renderer.look_rays does; yaw is per update.
        p = math.radians(camera.pitch_deg)
        cp, sp = math.cos(p), math.sin(p)
        rot_pitch = np.array([[cp, 0.0, -sp], [0.0, 1.0, 0.0], [sp, 0.0, cp]])
        # Dividing by the local x (the cosine to the optical axis) turns a z-depth into the
        # point: point = eye + rot_yaw @ (_per_depth * depth).
        self._per_depth = (local @ rot_pitch.T) / local[:, :1]  # (P, 3) [m per m of z-depth]
        self._range_per_depth = 1.0 / local[:, 0]  # 3-D range per metre of z-depth

    # ------------------------------------------------------------------ update
    def update(self, depth_m: np.ndarray, pose: SE2) -> None:
        """Fuse one depth image: ``depth_m`` ``(camera.height_px, camera.width_px)`` float
        z-depth [m] (0 or non-finite = no return), taken with the robot at ``pose`` (map frame).

        Raises ``ValueError`` for a wrong shape, a non-float dtype or a negative depth.
        """
        d = self._check_depth(depth_m)
        if self.memo is None:
            touched, hit = self._update_cells(d, pose)
        else:
            touched, hit = self.memo.get(
                self._memo_kind, d, pose, lambda: self._update_cells(d, pose)
            )
        if len(touched) == 0:
            return
        cfg = self.config
        flat = self.logodds.reshape(-1)  # a view: the grid is C-contiguous
        step = np.where(hit, np.float32(cfg.hit_logodds), np.float32(cfg.miss_logodds))
        flat[touched] = np.clip(flat[touched] + step, -cfg.clamp_logodds, cfg.clamp_logodds)

    def _update_cells(self, d: np.ndarray, pose: SE2) -> tuple[np.ndarray, np.ndarray]:
        """The flat indices of the cells one (checked) depth image touches, once each, and
        whether each is hit (else seen through); read-only arrays (they may be memoised)."""
        cfg, grid = self.config, self.grid
        s = self.stride_px
        depth = d[::s, ::s].reshape(-1).astype(np.float64)
        with np.errstate(invalid="ignore"):  # NaN compares False: no return
            valid = np.isfinite(depth) & (depth > 0)
            valid &= depth * self._range_per_depth <= cfg.max_range_m
        idx = np.flatnonzero(valid)
        if len(idx) == 0:
            return _frozen(np.zeros(0, dtype=np.int64)), _frozen(np.zeros(0, dtype=bool))
        local = self._per_depth[idx] * depth[idx, None]  # (P, 3) camera offset, robot yaw 0
        c, sn = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
        dx = c * local[:, 0] - sn * local[:, 1]
        dy = sn * local[:, 0] + c * local[:, 1]
        h0 = self.camera.height_m
        z = h0 + local[:, 2]
        zmin, zmax = cfg.obstacle_min_z_m, cfg.obstacle_max_z_m

        # Work in grid units [cells] from the grid origin: a cell is then floor(u), floor(v).
        res = grid.resolution_m
        u0, v0 = (pose.x_m - grid.origin_x_m) / res, (pose.y_m - grid.origin_y_m) / res
        du, dv = dx / res, dy / res

        hit = (z > zmin) & (z <= zmax)
        hit_mask = self._cell_mask(u0 + du[hit], v0 + dv[hit])

        # The part t ∈ [t_lo, t_hi] of each segment eye → point that lies at or below zmax.
        dz = z - h0
        with np.errstate(divide="ignore", invalid="ignore"):
            t_cross = np.where(dz != 0, (zmax - h0) / dz, np.nan)
        if h0 <= zmax:  # the eye is in (or below) the band: keep the start, maybe clip the end
            t_lo = np.zeros_like(z)
            t_hi = np.where(dz > 0, np.minimum(t_cross, 1.0), 1.0)
        else:  # the eye is above the band: only a falling ray enters it
            t_lo = np.where(dz < 0, np.maximum(t_cross, 0.0), np.inf)
            t_hi = np.where(dz < 0, 1.0, -np.inf)
        keep = t_hi >= t_lo
        t_lo, span, du, dv = t_lo[keep], (t_hi - t_lo)[keep], du[keep], dv[keep]
        if len(t_lo):
            # Each ray is sampled every <= ray_sample_cells, from its own length: rays to
            # the nearby floor need far fewer samples than the longest one (flattened, ragged).
            length = np.hypot(du, dv) * span / cfg.ray_sample_cells
            n = np.maximum(2, np.ceil(length).astype(np.int64) + 1)
            total = int(n.sum())
            k = np.arange(total) - np.repeat(np.cumsum(n) - n, n)
            # np.repeat copies each ray's values along its samples (cheaper than gathers).
            t = np.repeat(t_lo, n) + k / np.repeat(n - 1, n) * np.repeat(span, n)
            miss_mask = self._cell_mask(u0 + t * np.repeat(du, n), v0 + t * np.repeat(dv, n))
        else:
            miss_mask = np.zeros(grid.rows * grid.cols, dtype=bool)
        miss_mask &= ~hit_mask  # a cell both hit and seen through this update counts as a hit
        touched = np.flatnonzero(hit_mask | miss_mask)
        return _frozen(touched), _frozen(hit_mask[touched])

    def _check_depth(self, depth_m: np.ndarray) -> np.ndarray:
        d = np.asarray(depth_m)
        expect = (self.camera.height_px, self.camera.width_px)
        if d.ndim != 2 or d.shape != expect:
            raise ValueError(f"depth_m must be a 2-D {expect} image, got shape {d.shape}")
        if not np.issubdtype(d.dtype, np.floating):
            raise ValueError(
                f"depth_m must be float metres, got dtype {d.dtype} "
                "(convert integer millimetre images first: depth_mm / 1000)"
            )
        with np.errstate(invalid="ignore"):
            if np.any(d < 0):  # NaN compares False and -inf is "too close": both no return
                negative = d[np.isfinite(d) & (d < 0)]
                if len(negative):
                    raise ValueError(
                        f"depth_m must be >= 0 (0 = no return), got {len(negative)} negative "
                        f"values, e.g. {float(negative[0])}"
                    )
        return d

    def _cell_mask(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Flat ``rows * cols`` bool mask of the cells holding the points at grid coordinates
        ``u = (x - origin_x) / resolution``, ``v`` likewise [cells]; points off the grid are
        dropped. Each cell is set once however many points fall in it (the once-per-update
        rule); a boolean scatter does what ``np.unique`` would, without the sort."""
        g = self.grid
        n_cells = g.rows * g.cols
        ok = (u >= 0) & (u < g.cols) & (v >= 0) & (v < g.rows)
        # Truncation is floor here because off-grid (possibly negative) points are dropped.
        with np.errstate(invalid="ignore"):  # casting a far-off point may overflow; dropped
            lin = v.astype(np.int64)
            lin *= g.cols
            lin += u.astype(np.int64)
        lin[~ok] = n_cells  # a sentinel cell past the end, cheaper than boolean indexing
        mask = np.zeros(n_cells + 1, dtype=bool)
        mask[lin.ravel()] = True
        return mask[:n_cells]

    # ------------------------------------------------------------------ reading
    @property
    def occupied(self) -> np.ndarray:
        """``grid.shape`` bool: log-odds above ``occupied_above``."""
        return self.logodds > np.float32(self.config.occupied_above)

    @property
    def free(self) -> np.ndarray:
        """``grid.shape`` bool: log-odds at or below ``free_below``.

        Compared in float32, the dtype of the grid, so that one miss at the default
        ``miss_logodds == free_below`` makes a cell free whatever the rounding.
        """
        return self.logodds <= np.float32(self.config.free_below)

    @property
    def unknown(self) -> np.ndarray:
        """``grid.shape`` bool: neither occupied nor free."""
        return ~(self.occupied | self.free)

    @property
    def probability(self) -> np.ndarray:
        """``grid.shape`` float32 occupancy probability, the sigmoid of the log-odds."""
        return expit(self.logodds).astype(np.float32)

    def traversable(self, robot_radius_m: float) -> np.ndarray:
        """``grid.shape`` bool: free cells farther than ``robot_radius_m`` plus half a cell from
        every occupied cell — inflated as :class:`connav.world.navgrid.NavGrid` does, so that
        a robot anywhere in such a cell keeps its disc off every occupied cell.

        Unknown cells, and the space outside the grid, do not block here: whether to treat
        them as obstacles is the caller's decision.
        """
        if not (math.isfinite(robot_radius_m) and robot_radius_m >= 0):
            raise ValueError(f"robot_radius_m must be finite and >= 0, got {robot_radius_m!r}")
        disk = disk_cells(robot_radius_m / self.grid.resolution_m + 0.5)
        n = disk.shape[0] // 2
        free = self.free
        out = np.zeros(self.grid.shape, dtype=bool)
        # The bounding box of the free cells (reductions along each axis: no index arrays).
        rows, cols = np.flatnonzero(free.any(axis=1)), np.flatnonzero(free.any(axis=0))
        if len(rows) == 0:
            return out
        # Only the window around the free cells can be traversable: dilate just there.
        r0, r1 = max(0, rows[0] - n), min(self.grid.rows, rows[-1] + n + 1)
        c0, c1 = max(0, cols[0] - n), min(self.grid.cols, cols[-1] + n + 1)
        occ = self.occupied[r0:r1, c0:c1]
        # cv2's dilation is scipy's binary_dilation for a symmetric disk (tested), ~30× faster.
        kernel = disk.astype(np.uint8)
        grown = cv2.dilate(
            occ.view(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0
        )
        near: np.ndarray = np.asarray(grown, dtype=bool)
        out[r0:r1, c0:c1] = free[r0:r1, c0:c1] & ~near
        return out

    # ------------------------------------------------------------------ ROS export
    def to_ros(self, image: str = "map.pgm") -> tuple[dict[str, Any], np.ndarray]:
        """The map as ``map_server`` reads it: its YAML fields and a ``(rows, cols)`` uint8
        trinary image (0 occupied, 254 free, 205 unknown), row 0 at the top (highest y).

        ``image`` is the PGM's file name as the YAML refers to it (relative to the YAML).
        ``origin`` is the map-frame pose of the lower-left corner of cell ``(0, 0)`` [m].
        """
        g = self.grid
        img = np.full(g.shape, ROS_UNKNOWN, dtype=np.uint8)
        img[self.free] = ROS_FREE
        img[self.occupied] = ROS_OCCUPIED
        meta = map_server_fields(g, image, "trinary", ROS_OCCUPIED_THRESH, ROS_FREE_THRESH)
        return meta, top_row_first(img)

    def save_ros(self, path_yaml: Path) -> None:
        """Write ``path_yaml`` and the binary PGM (``P5``) beside it, same stem, both or
        neither (:func:`connav.fileio.atomic_write_many`); creates the folder."""
        p = Path(path_yaml)
        pgm = p.with_suffix(".pgm")
        if pgm == p:
            raise ValueError(f"save_ros needs a YAML path, not the PGM's own name: {p}")
        files = ros_map_files(p, *self.to_ros(image=pgm.name))
        p.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_many(files)


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a
