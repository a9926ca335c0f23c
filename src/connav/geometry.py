"""Planar geometry: SE(2) poses, angles, grids and field-of-view stencils.

Frames follow REP 103: x forward, y left, z up, yaw counter-clockwise [rad].
Grids are row-major ``[row = y index, col = x index]`` with cell ``(0, 0)`` at
``origin_xy`` (its lower-left corner), as in ``nav_msgs/OccupancyGrid``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


def wrap_angle(angle_rad: ArrayLike) -> NDArray[np.float64] | float:
    """Wrap angles to ``[-pi, pi)`` [rad]; scalars stay scalars."""
    a = np.asarray(angle_rad, dtype=np.float64)
    wrapped = np.mod(a + math.pi, 2.0 * math.pi) - math.pi
    # np.mod can round a tiny negative up to exactly 2*pi, which would give +pi.
    wrapped = np.where(wrapped >= math.pi, wrapped - 2.0 * math.pi, wrapped)
    if wrapped.ndim == 0:
        return float(wrapped)
    return wrapped


@dataclass(frozen=True, slots=True)
class SE2:
    """A rigid planar transform: rotation by ``yaw_rad`` then translation by ``(x_m, y_m)``.

    Read ``T_a_b`` as "pose of frame b in frame a": ``T_a_b.apply(p_b) == p_a`` and
    ``T_a_b @ T_b_c == T_a_c``.
    """

    x_m: float = 0.0
    y_m: float = 0.0
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        for name in ("x_m", "y_m", "yaw_rad"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ValueError(f"SE2.{name} must be finite, got {value!r}")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "yaw_rad", float(wrap_angle(self.yaw_rad)))

    @property
    def xy(self) -> FloatArray:
        return np.array([self.x_m, self.y_m])

    def compose(self, other: SE2) -> SE2:
        """``self ∘ other``: apply ``other`` first, then ``self``."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return SE2(
            self.x_m + c * other.x_m - s * other.y_m,
            self.y_m + s * other.x_m + c * other.y_m,
            self.yaw_rad + other.yaw_rad,
        )

    def __matmul__(self, other: SE2) -> SE2:
        return self.compose(other)

    def inverse(self) -> SE2:
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return SE2(-(c * self.x_m + s * self.y_m), s * self.x_m - c * self.y_m, -self.yaw_rad)

    def apply(self, points_xy: ArrayLike) -> FloatArray:
        """Transform an ``(N, 2)`` (or ``(2,)``) array of points [m]."""
        p = np.asarray(points_xy, dtype=np.float64)
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        rot = np.array([[c, -s], [s, c]])
        return p @ rot.T + np.array([self.x_m, self.y_m])

    def matrix(self) -> FloatArray:
        """The 3×3 homogeneous matrix."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return np.array([[c, -s, self.x_m], [s, c, self.y_m], [0.0, 0.0, 1.0]])

    @staticmethod
    def from_matrix(m: ArrayLike) -> SE2:
        a = np.asarray(m, dtype=np.float64)
        if a.shape != (3, 3):
            raise ValueError(f"SE2.from_matrix needs a 3x3 matrix, got shape {a.shape}")
        return SE2(a[0, 2], a[1, 2], math.atan2(a[1, 0], a[0, 0]))

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.x_m, self.y_m, self.yaw_rad)


@dataclass(frozen=True, slots=True)
class GridSpec:
    """A 2-D grid: ``shape = (rows, cols)`` cells of ``resolution_m`` from ``origin_xy`` [m]."""

    origin_x_m: float
    origin_y_m: float
    resolution_m: float
    rows: int
    cols: int

    def __post_init__(self) -> None:
        if not (math.isfinite(self.resolution_m) and self.resolution_m > 0):
            raise ValueError(f"GridSpec.resolution_m must be > 0, got {self.resolution_m!r}")
        if not (
            isinstance(self.rows, int | np.integer) and isinstance(self.cols, int | np.integer)
        ):
            raise ValueError(
                f"GridSpec rows and cols must be integers, got {(self.rows, self.cols)}"
            )
        if self.rows <= 0 or self.cols <= 0:
            raise ValueError(f"GridSpec shape must be positive, got {(self.rows, self.cols)}")
        if not (math.isfinite(self.origin_x_m) and math.isfinite(self.origin_y_m)):
            raise ValueError("GridSpec origin must be finite")

    @staticmethod
    def covering(
        min_xy: ArrayLike, max_xy: ArrayLike, resolution_m: float, margin_m: float = 0.0
    ) -> GridSpec:
        """The smallest grid aligned at ``min_xy - margin`` that covers the box."""
        if not (math.isfinite(resolution_m) and resolution_m > 0):
            raise ValueError(f"GridSpec.resolution_m must be > 0, got {resolution_m!r}")
        lo = np.asarray(min_xy, dtype=np.float64) - margin_m
        hi = np.asarray(max_xy, dtype=np.float64) + margin_m
        cols = max(1, math.ceil((hi[0] - lo[0]) / resolution_m - 1e-9))
        rows = max(1, math.ceil((hi[1] - lo[1]) / resolution_m - 1e-9))
        return GridSpec(float(lo[0]), float(lo[1]), float(resolution_m), rows, cols)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    @property
    def origin_xy(self) -> FloatArray:
        return np.array([self.origin_x_m, self.origin_y_m])

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` for ``matplotlib.imshow(origin='lower')``."""
        return (
            self.origin_x_m,
            self.origin_x_m + self.cols * self.resolution_m,
            self.origin_y_m,
            self.origin_y_m + self.rows * self.resolution_m,
        )

    def world_to_cell(self, points_xy: ArrayLike) -> IntArray:
        """``(N, 2)`` world points [m] → ``(N, 2)`` integer ``(row, col)`` (may be out of bounds)."""
        p = np.asarray(points_xy, dtype=np.float64)
        col = np.floor((p[..., 0] - self.origin_x_m) / self.resolution_m)
        row = np.floor((p[..., 1] - self.origin_y_m) / self.resolution_m)
        return np.stack([row, col], axis=-1).astype(np.int64)

    def cell_to_world(self, cells_rc: ArrayLike) -> FloatArray:
        """``(N, 2)`` ``(row, col)`` → cell centres ``(N, 2)`` ``(x, y)`` [m]."""
        c = np.asarray(cells_rc, dtype=np.float64)
        x = self.origin_x_m + (c[..., 1] + 0.5) * self.resolution_m
        y = self.origin_y_m + (c[..., 0] + 0.5) * self.resolution_m
        return np.stack([x, y], axis=-1)

    def in_bounds(self, cells_rc: ArrayLike) -> BoolArray:
        c = np.asarray(cells_rc)
        return (
            (c[..., 0] >= 0) & (c[..., 0] < self.rows) & (c[..., 1] >= 0) & (c[..., 1] < self.cols)
        )

    def cell_centres(self) -> tuple[FloatArray, FloatArray]:
        """Two ``(rows, cols)`` arrays with the x and y of every cell centre [m]."""
        xs = self.origin_x_m + (np.arange(self.cols) + 0.5) * self.resolution_m
        ys = self.origin_y_m + (np.arange(self.rows) + 0.5) * self.resolution_m
        gx, gy = np.meshgrid(xs, ys)
        return gx, gy

    def to_dict(self) -> dict[str, float | int]:
        return {
            "origin_x_m": self.origin_x_m,
            "origin_y_m": self.origin_y_m,
            "resolution_m": self.resolution_m,
            "rows": self.rows,
            "cols": self.cols,
        }


def disk_cells(radius_cells: float) -> BoolArray:
    """A ``(2n+1, 2n+1)`` boolean disk of cells whose centres lie within ``radius_cells`` of
    the centre cell (``n = ceil(radius_cells)``): the structuring element for inflation."""
    n = math.ceil(radius_cells)
    yy, xx = np.mgrid[-n : n + 1, -n : n + 1]
    return np.hypot(xx, yy) <= radius_cells + 1e-9


def fov_stencil(
    radius_m: float, half_angle_rad: float, resolution_m: float, yaw_rad: float = 0.0
) -> IntArray:
    """Cell offsets ``(K, 2)`` ``(d_row, d_col)`` whose centres lie within ``radius_m`` and
    ``±half_angle_rad`` of heading ``yaw_rad``, measured from the centre of the origin cell.

    The origin cell itself is included. Offsets are sorted by distance, then by angle, so a
    caller can rely on their order.
    """
    if radius_m <= 0 or resolution_m <= 0:
        raise ValueError("fov_stencil needs radius_m > 0 and resolution_m > 0")
    n = math.ceil(radius_m / resolution_m)
    d = np.arange(-n, n + 1)
    dr, dc = np.meshgrid(d, d, indexing="ij")
    dx, dy = dc * resolution_m, dr * resolution_m
    dist = np.hypot(dx, dy)
    bearing = np.arctan2(dy, dx)
    rel = np.abs(np.asarray(wrap_angle(bearing - yaw_rad)))
    keep = (dist <= radius_m + 1e-9) & ((rel <= half_angle_rad + 1e-9) | (dist == 0))
    offsets = np.stack([dr[keep], dc[keep]], axis=1).astype(np.int64)
    order = np.lexsort((rel[keep], dist[keep]))
    return offsets[order]


def fov_mask(grid: GridSpec, pose: SE2, radius_m: float, half_angle_rad: float) -> BoolArray:
    """Boolean ``grid.shape`` mask of the cells whose centres a view at ``pose`` covers
    (within ``radius_m`` and ``±half_angle_rad`` of its heading; no occlusion), plus the
    cell the pose stands in."""
    gx, gy = grid.cell_centres()
    dx, dy = gx - pose.x_m, gy - pose.y_m
    dist = np.hypot(dx, dy)
    rel = np.abs(np.asarray(wrap_angle(np.arctan2(dy, dx) - pose.yaw_rad)))
    mask = (dist <= radius_m + 1e-9) & (rel <= half_angle_rad + 1e-9)
    own = grid.world_to_cell(pose.xy[None])[0]
    if grid.in_bounds(own[None])[0]:
        mask[own[0], own[1]] = True
    return mask
