"""What the detector-aware viewpoint planner works on (see :mod:`connav.planning.viewpoints`
for the rules): its config (:class:`SearchConfig`), its input, the student's three layers
(:class:`SearchInput`), a chosen :class:`Viewpoint`, the simulated detector cone
(:func:`cone_table`, :class:`ConeSweep`), the value of every cell (:func:`search_values`) and
the robot's move lattice with its routes (:func:`lattice_of`, :func:`route_to`)."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from connav.errors import ConnavError
from connav.geometry import GridSpec
from connav.planning.paths import map_lattice
from connav.world.navgrid import MoveLattice

IntArray = NDArray[np.int64]

FACE_MOVES = ("useful", "always", "never")
ANCHORS = ("start", "teacher")
ANCHOR_DISTANCES = ("straight", "route")


@dataclass(frozen=True)
class SearchConfig:
    """Settings of the detector-aware search (the defaults are what the docs measure)."""

    prior: float = 0.5  # a cell's value where the object map has no evidence
    headings: int = 8  # view headings per node (360° / the robot's 45° turn)
    rays: int = 11  # rays of the simulated detector cone
    min_new_cells: int = 8  # a viewpoint must sweep at least this many cells of value > 0
    max_failures: int = 2  # a cell claimed this often without being swept is excluded
    # Ties of value go to the cheapest viewpoint: its moves, turns, and this times the
    # straight-line distance from the start [moves] of the nearest cell it would sweep (0:
    # only the robot's position counts).
    anchor_weight: float = 1.0
    # Where views of the prior alone measure that distance from: "teacher", the aligned
    # teacher maps' best unswept cell above ``prior`` while there is one (evidence that no
    # reachable view checks, behind a wall say: explore towards it), else the start; or
    # "start" always. Chosen on the validation houses, docs/navigation.md.
    anchor: str = "teacher"
    # How far a cell is from the teacher's anchor: "route", the shortest way round the walls
    # of the current map (unknown space passable), or "straight", a line through them. The
    # start's distance stays the straight line (the way round was measured for the teacher's
    # cell only).
    anchor_distance: str = "route"
    # Turn to face a move (so the detector looks where the robot goes): "useful" when the
    # cone ahead would check something, "always", or "never" (translate sideways/back).
    face_moves: str = "always"
    cnn_batch: int = 4  # the student's object map takes its views this many at a time
    region_m: float = 2.0  # the frontier baseline's random regions: lattice tiles this wide
    region_stay: bool = True  # the frontier baseline searches its region out before the next

    def __post_init__(self) -> None:
        if not 0.0 < self.prior < 1.0:
            raise ConnavError(f"SearchConfig.prior must be in (0, 1), got {self.prior!r}")
        if self.face_moves not in FACE_MOVES:
            raise ConnavError(
                f"unknown face_moves {self.face_moves!r} (known: {', '.join(FACE_MOVES)})"
            )
        if self.anchor_distance not in ANCHOR_DISTANCES:
            raise ConnavError(
                f"unknown anchor_distance {self.anchor_distance!r} "
                f"(known: {', '.join(ANCHOR_DISTANCES)})"
            )
        if self.anchor not in ANCHORS:
            raise ConnavError(f"unknown anchor {self.anchor!r} (known: {', '.join(ANCHORS)})")
        if not self.anchor_weight >= 0:
            raise ConnavError(f"SearchConfig.anchor_weight must be >= 0, got {self.anchor_weight}")
        if self.headings < 1 or self.rays < 1 or self.min_new_cells < 1 or self.max_failures < 1:
            raise ConnavError(
                "SearchConfig needs headings, rays, min_new_cells and max_failures >= 1"
            )


@dataclass(frozen=True, eq=False)
class SearchInput:
    """What the search planner sees, all on ``grid`` (row-major, map frame).

    ``traversable``: where the robot may stand; ``occupied`` / ``free``: the obstacle map;
    ``swept``: the detector's coverage; ``primary`` / ``secondary``: the object map's channels;
    ``excluded``: cells that will not be claimed again; ``robot_xy`` [m]: the robot's position,
    a node of its move lattice; ``anchor_xy`` [m]: where the search looks first among views of
    equal value (None: the map origin, the robot's start).
    """

    grid: GridSpec
    traversable: np.ndarray
    occupied: np.ndarray
    free: np.ndarray
    swept: np.ndarray
    primary: np.ndarray
    secondary: np.ndarray
    excluded: np.ndarray
    robot_xy: np.ndarray
    robot_yaw_rad: float
    step_m: float
    # Moves the robot has seen refused, as lattice node pairs ((i, j), (i', j')) in units of
    # ``step_m`` from the map origin, both directions.
    blocked_moves: frozenset[tuple[int, int, int, int]] = frozenset()
    anchor_xy: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        shape = self.grid.shape
        for name in ("traversable", "occupied", "free", "swept", "primary", "secondary"):
            a = np.asarray(getattr(self, name))
            if a.shape != shape:
                raise ValueError(f"SearchInput.{name} has shape {a.shape}, the grid {shape}")
        if np.asarray(self.excluded).shape != shape:
            raise ValueError("SearchInput.excluded must have the grid's shape")
        for name in ("primary", "secondary"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"SearchInput.{name} must be finite")
        if self.anchor_xy is not None and (
            len(self.anchor_xy) != 2 or not np.all(np.isfinite(self.anchor_xy))
        ):
            raise ValueError(
                f"SearchInput.anchor_xy must be two finite numbers, got {self.anchor_xy}"
            )


@dataclass(frozen=True, eq=False)
class Viewpoint:
    """A chosen viewpoint: where to stand [m], which way to look [rad], the lattice route there
    from the robot (``(K, 2)`` positions, both ends included; ``K - 1`` moves), its value, tie
    break, how many cells of positive value it would sweep, those cells (linear indices
    ``row * cols + col``) and the cell of its value."""

    xy: np.ndarray
    heading_rad: float
    route: np.ndarray
    value: float
    tie_break: float
    new_cells: int
    claimed: IntArray
    best_cell: tuple[int, int]

    @property
    def moves(self) -> int:
        return len(self.route) - 1


@dataclass(frozen=True, eq=False)
class ConeSweep:
    """The simulated cone from ``M`` viewpoints along ``H`` headings: per (viewpoint,
    heading) the max value, max secondary, count of distinct positive cells and the linear
    cell of the max value; per sample ``S = rays · K`` whether it sees a cell of positive
    value (``pos``) and its linear cell (``flat``)."""

    vmax: np.ndarray  # (M, H) float32
    smax: np.ndarray  # (M, H) float32
    count: np.ndarray  # (M, H) float64
    best_flat: IntArray  # (M, H)
    pos: np.ndarray  # (M, H, S) bool
    flat: IntArray  # (M, H, S)

    def nearest(self, cell_values: np.ndarray, mi: IntArray, hi: IntArray) -> np.ndarray:
        """For the pairs ``(mi, hi)``: the least of ``cell_values`` (a ``grid.shape`` map)
        over the positive cells each would sweep, inf if none."""
        d = np.where(self.pos[mi, hi], cell_values.reshape(-1)[self.flat[mi, hi]], np.inf)
        return d.min(axis=-1)


def search_values(inp: SearchInput, prior: float) -> np.ndarray:
    """The value of every cell (see :mod:`connav.planning.viewpoints`), float32 ``grid.shape``."""
    p = np.asarray(inp.primary, dtype=np.float32)
    surface = np.maximum(p, np.float32(prior))
    floor = np.where(p > prior, p, np.float32(0.0))
    value = np.where(np.asarray(inp.free, dtype=bool), floor, surface)
    value[np.asarray(inp.swept, dtype=bool) | np.asarray(inp.excluded, dtype=bool)] = 0.0
    return value.astype(np.float32)


@functools.lru_cache(maxsize=8)
def cone_table(
    range_m: float, fov_deg: float, resolution_m: float, headings: int, rays: int
) -> tuple[IntArray, np.ndarray]:
    """The simulated detector cone: cell offsets ``(headings, rays, K, 2)`` ``(d_row, d_col)``
    (heading ``h`` looks along ``2 pi h / headings``; each ray is sampled every cell from the
    viewpoint's own cell, ``k = 0``, to ``range_m``) and each sample's weight ``1 / m``, where
    ``m`` is how many samples of its heading fall in its cell, so that summing the weights of
    a heading's samples counts its distinct cells. Read-only, shared."""
    k = np.arange(int(math.floor(range_m / resolution_m + 1e-9)) + 1) * resolution_m
    half = math.radians(fov_deg) / 2.0
    spread = np.linspace(-half, half, rays) if rays > 1 else np.zeros(1)
    yaw = 2.0 * math.pi * np.arange(headings) / headings
    angle = yaw[:, None] + spread[None, :]  # (H, R)
    dx = np.cos(angle)[..., None] * k  # (H, R, K)
    dy = np.sin(angle)[..., None] * k
    table = np.stack([np.round(dy / resolution_m), np.round(dx / resolution_m)], axis=-1)
    out = table.astype(np.int64)
    # A sample that rounds to a cell beyond the range repeats the ray's last cell within it
    # (weight 0 below), so the cone never claims what the detector cannot reach.
    beyond = np.hypot(out[..., 0], out[..., 1]) * resolution_m > range_m + 1e-9
    for i in range(1, out.shape[2]):
        out[:, :, i][beyond[:, :, i]] = out[:, :, i - 1][beyond[:, :, i]]
    weight = np.empty(out.shape[:-1])
    n = out.shape[1] * out.shape[2]
    for h in range(headings):
        offs = out[h].reshape(n, 2)
        _, inverse, counts = np.unique(offs, axis=0, return_inverse=True, return_counts=True)
        weight[h] = (1.0 / counts[inverse.ravel()]).reshape(out.shape[1:3])
    # Each cell once: a repeated (clamped) sample's share goes to the cell's other samples.
    weight[beyond] = 0.0
    for h in range(headings):
        offs = out[h].reshape(n, 2)
        _, inverse, counts = np.unique(offs, axis=0, return_inverse=True, return_counts=True)
        kept = np.bincount(inverse.ravel(), weights=(~beyond[h]).ravel().astype(float))
        w = np.where(beyond[h].ravel(), 0.0, 1.0 / np.maximum(kept[inverse.ravel()], 1.0))
        weight[h] = w.reshape(out.shape[1:3])
    out.flags.writeable = False
    weight.flags.writeable = False
    return out, weight


def lattice_of(inp: SearchInput) -> MoveLattice:
    """The robot's move lattice on the current map (its map's axes: yaw 0), without the moves
    it has seen refused."""
    refused = None
    if inp.blocked_moves:
        known = np.array(sorted(inp.blocked_moves), dtype=np.int64)

        def refused(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            ia = np.rint(a / inp.step_m).astype(np.int64)
            ib = np.rint(b / inp.step_m).astype(np.int64)
            keys = np.concatenate([ia, ib], axis=-1).reshape(-1, 4)
            hit = (keys[:, None, :] == known[None, :, :]).all(axis=-1).any(axis=1)
            return hit.reshape(a.shape[:-1])

    trav = np.asarray(inp.traversable, dtype=bool)
    return map_lattice(inp.grid, trav, inp.robot_xy, 0.0, inp.step_m, blocked=refused)


def route_to(lattice: MoveLattice, node: int) -> np.ndarray:
    """Positions ``(K, 2)`` of the lattice path from the origin to ``node``, both included."""
    xy = lattice.xy.reshape(-1, 2)
    nodes = [node]
    while nodes[-1] != lattice.origin:
        nodes.append(int(lattice.pred[nodes[-1]]))
    return xy[np.array(nodes[::-1])]
