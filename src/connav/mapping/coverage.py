"""Detector coverage: the cells the ideal detector's cone has swept, in the robot's own frame.

The paper's detector fires when the target is in view, inside its 40° field of view and no
farther than 1.6 m. A depth camera maps much farther (3 m and more), so free space on the
obstacle map is not space the detector has *checked*. This layer records what it has checked:

* For one depth image taken at ``pose``, every measured pixel is back-projected (the camera's
  height and pitch, as the renderer casts its rays) to a horizontal distance and a bearing.
  Pixels whose point lies above ``floor_z_m`` are *surfaces*; pixels with no return (depth 0)
  saw nothing in range; unmeasured pixels (NaN, a depth stride) say nothing.
* The detector's ``±fov/2`` is split into bearing bins of ``bearing_step_deg``. In a bin with
  at least one measured pixel, the swept range is the nearest surface's horizontal distance,
  capped at ``range_m`` (a bin that sees only floor or nothing sees the whole range).
* The cells along each bin's centre bearing from the robot to that range, plus half a cell
  (the cell of the surface itself), are swept.

With an ideal detector a swept cell that gave no detection holds no target: the target would
have been the first surface in that bin (or in front of it), and in range. Cells closer than the
camera's lowest ray reaches the floor count as swept too: a target there would stand in the
robot's way, and the camera sees any part of it that rises into its view.

Grids are row-major ``(row = y, col = x)`` on a :class:`~connav.geometry.GridSpec` in the map
frame; poses are :class:`~connav.geometry.SE2` in that frame, yaw counter-clockwise.
"""

from __future__ import annotations

import math

import numpy as np

from connav.config import CameraConfig, DetectorConfig
from connav.geometry import SE2, GridSpec
from connav.mapping.memo import DepthMemo
from connav.world.render import pinhole_directions


class DetectorCoverage:
    """The swept cells of one robot's detector (``swept``: ``grid.shape`` bool)."""

    def __init__(
        self,
        grid: GridSpec,
        camera: CameraConfig,
        detector: DetectorConfig,
        floor_z_m: float = 0.05,
        bearing_step_deg: float = 2.0,
        memo: DepthMemo | None = None,
    ) -> None:
        """``memo``: the cells of read-only depth images seen before at the same pose come
        from it instead of being computed again (exact, :mod:`connav.mapping.memo`)."""
        if not bearing_step_deg > 0:
            raise ValueError(f"bearing_step_deg must be > 0, got {bearing_step_deg!r}")
        self.grid = grid
        self.camera = camera
        self.detector = detector
        self.floor_z_m = float(floor_z_m)
        self.memo = memo
        # What the memoised cells depend on besides the image and the pose.
        self._memo_kind = ("coverage", grid, camera, detector, self.floor_z_m, bearing_step_deg)
        self.swept = np.zeros(grid.shape, dtype=bool)
        dirs = pinhole_directions(camera.width_px, camera.height_px, camera.hfov_deg)
        dirs = dirs.astype(np.float64).reshape(camera.height_px, camera.width_px, 3)
        p = math.radians(camera.pitch_deg)
        # Per metre of z-depth (the optical axis): the pitched ray's forward, left and up parts.
        per_depth = dirs / dirs[:, :, :1]
        fwd = per_depth[..., 0] * math.cos(p) - per_depth[..., 2] * math.sin(p)
        up = per_depth[..., 0] * math.sin(p) + per_depth[..., 2] * math.cos(p)
        self._horizontal_per_depth = np.hypot(fwd, per_depth[..., 1])
        self._up_per_depth = up
        bearing = np.arctan2(per_depth[..., 1], fwd)
        half = math.radians(detector.fov_deg) / 2.0
        n_bins = max(1, int(math.ceil(2.0 * half / math.radians(bearing_step_deg))))
        edges = np.linspace(-half, half, n_bins + 1)
        self.bin_bearings_rad = 0.5 * (edges[:-1] + edges[1:])
        b = np.searchsorted(edges, bearing, side="right") - 1
        inside = (bearing >= -half) & (bearing <= half)
        self._bin = np.where(inside, np.clip(b, 0, n_bins - 1), -1)
        # Samples along each bin's ray: every half cell from the robot to the range + half a cell.
        step = grid.resolution_m / 2.0
        self._t = np.arange(0.0, detector.range_m + grid.resolution_m / 2.0 + 1e-9, step)

    def ranges(self, depth_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per bearing bin (``bin_bearings_rad``, robot frame): the swept range [m] and whether
        the bin had any measured pixel. ``depth_m`` is the camera's z-depth image [m]
        (0 = no return, NaN = not measured)."""
        cam = self.camera
        d = np.asarray(depth_m, dtype=np.float64)
        if d.shape != (cam.height_px, cam.width_px):
            raise ValueError(
                f"depth has shape {d.shape}, the camera {(cam.height_px, cam.width_px)}"
            )
        n_bins = len(self.bin_bearings_rad)
        measured = np.isfinite(d) & (d >= 0) & (self._bin >= 0)
        surface = measured & (d > 0) & (cam.height_m + d * self._up_per_depth > self.floor_z_m)
        horizontal = np.where(surface, d * self._horizontal_per_depth, np.inf)
        rng = np.full(n_bins, np.inf)
        np.minimum.at(rng, self._bin[surface], horizontal[surface])
        seen = np.bincount(self._bin[measured], minlength=n_bins) > 0
        return np.minimum(rng, self.detector.range_m), seen

    def cone_cells(self, depth_m: np.ndarray, pose: SE2) -> np.ndarray:
        """``(K, 2)`` in-bounds ``(row, col)`` cells one view sweeps (repeats possible)."""
        rng, seen = self.ranges(depth_m)
        bearing = pose.yaw_rad + self.bin_bearings_rad[seen]
        reach = rng[seen] + self.grid.resolution_m / 2.0
        t = self._t[None, :]
        keep = t <= reach[:, None]
        x = pose.x_m + t * np.cos(bearing)[:, None]
        y = pose.y_m + t * np.sin(bearing)[:, None]
        pts = np.stack([x[keep], y[keep]], axis=1)
        cells = self.grid.world_to_cell(pts)
        return cells[self.grid.in_bounds(cells)]

    def update(self, depth_m: np.ndarray, pose: SE2) -> int:
        """Sweep the cells of one view; returns how many cells were newly swept."""
        if self.memo is None:
            flat = self._flat_cells(depth_m, pose)
        else:
            flat = self.memo.get(
                self._memo_kind, depth_m, pose, lambda: self._flat_cells(depth_m, pose)
            )
        swept = self.swept.reshape(-1)  # a view: writes go to ``swept``
        new = int(np.count_nonzero(~swept[flat]))
        swept[flat] = True
        return new

    def _flat_cells(self, depth_m: np.ndarray, pose: SE2) -> np.ndarray:
        """The flat indices of the cells one view sweeps, once each (read-only)."""
        cells = self.cone_cells(depth_m, pose)
        flat = np.unique(cells[:, 0] * self.grid.cols + cells[:, 1])
        flat.flags.writeable = False
        return flat
