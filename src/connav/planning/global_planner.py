"""Global action planning: choose the next sub-goal among the frontier candidates.

The paper's planner (section "Global Action Planning"), as :class:`InfoGainPlanner`:

1. the viewpoint path to each candidate sub-goal is the 4-connected Dijkstra shortest path on
   the obstacle map (:class:`~connav.planning.paths.GridPaths`);
2. waypoints are placed at regular travel intervals along the path (``waypoint_interval_m``,
   counted from the robot, which is not itself a waypoint: the robot has already looked from
   where it stands) and always at the sub-goal itself;
3. the cells observable from every waypoint (a ``fov_radius_m`` arc of ``fov_deg`` total, heading
   along the path) are united over the path;
4. the candidate's value is the max of the ``primary`` object-map score over that union;
5. the highest value wins; among candidates whose value equals the best (within 1e-9) the max of
   the ``secondary`` score over the union decides, then the shorter path, then the lower
   ``(row, col)``. The secondary channel only ever breaks ties.

The simulated observation ignores occlusion by walls: it is cheap, and the paper does not say
that its simulation models occlusion.

:class:`RandomFrontierPlanner` is the paper's ``frontier`` baseline: a uniformly random candidate
under the same candidate rules.

Candidates (see :mod:`connav.planning.frontiers`) are representatives of frontier clusters that
are reachable on ``traversable``; a frontier cell that ``traversable`` excludes (for example
because the caller inflates unknown space by the robot radius) can never be a candidate, so the
caller's ``traversable`` must not inflate unknown cells away from the free cells they border.

All grids are row-major ``(row = y, col = x)`` in the robot's map frame; headings are yaw
[rad] counter-clockwise from +x (+col) towards +y (+row).
"""

from __future__ import annotations

import abc
import functools
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from connav.geometry import GridSpec, fov_stencil
from connav.planning.frontiers import candidate_subgoals, frontier_clusters, frontier_mask
from connav.planning.paths import GridPaths
from connav.registry import Registry

IntArray = NDArray[np.int64]

_TIE_EPS = 1e-9


@dataclass(frozen=True, eq=False)
class PlannerInput:
    """What a global planner sees, all on ``grid`` (row-major, map frame).

    ``traversable``: where the robot may drive; ``free`` / ``unknown``: the explored map (for
    frontiers); ``robot_rc``: the robot's cell; ``visited_xy``: ``(N, 2)`` positions it has
    been at [m]; ``primary`` / ``secondary``: the object map's two score channels (a single-robot
    map may pass zeros as ``secondary``).
    """

    grid: GridSpec
    traversable: np.ndarray
    free: np.ndarray
    unknown: np.ndarray
    robot_rc: tuple[int, int]
    visited_xy: np.ndarray
    primary: np.ndarray
    secondary: np.ndarray

    def __post_init__(self) -> None:
        shape = self.grid.shape
        for name in ("traversable", "free", "unknown", "primary", "secondary"):
            a = np.asarray(getattr(self, name))
            if a.shape != shape:
                raise ValueError(f"PlannerInput.{name} has shape {a.shape}, the grid {shape}")
        for name in ("primary", "secondary"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"PlannerInput.{name} must be finite")
        rc = (int(self.robot_rc[0]), int(self.robot_rc[1]))
        if not (0 <= rc[0] < shape[0] and 0 <= rc[1] < shape[1]):
            raise ValueError(f"PlannerInput.robot_rc {rc} is outside the grid {shape}")
        object.__setattr__(self, "robot_rc", rc)
        visited = np.asarray(self.visited_xy, dtype=np.float64).reshape(-1, 2)
        object.__setattr__(self, "visited_xy", visited)


@dataclass(frozen=True, eq=False)
class Subgoal:
    """A chosen (or scored) sub-goal: its cell, the path there from the robot's cell ``(K, 2)``
    (both ends included), its length [m], the max ``primary`` (``value``) and ``secondary``
    (``tie_break``) scores over the simulated observation, and that observation's cell count."""

    cell: tuple[int, int]
    path: np.ndarray
    length_m: float
    value: float
    tie_break: float
    observed: int


class GlobalPlanner(abc.ABC):
    """Chooses the next sub-goal; ``None`` when no candidate is left (exploration is over)."""

    name: ClassVar[str]

    @abc.abstractmethod
    def choose(self, inp: PlannerInput, rng: np.random.Generator) -> Subgoal | None:
        """The next sub-goal for ``inp``; ``rng`` is used by randomised planners only."""


# The registry: planner name -> class (``register_planner`` fills it).
_REGISTRY: Registry[GlobalPlanner] = Registry(GlobalPlanner, "global planner")
PLANNERS = _REGISTRY.classes
register_planner = _REGISTRY.register


def make_planner(name: str, **kwargs: Any) -> GlobalPlanner:
    """A new planner of the registered ``name``, constructed with ``kwargs``."""
    return _REGISTRY.make(name, **kwargs)


@functools.lru_cache(maxsize=16)
def _stencil_table(
    radius_m: float, half_angle_rad: float, resolution_m: float, n_headings: int
) -> tuple[IntArray, IntArray]:
    """FOV stencils for headings ``2 pi k / n_headings``, padded: offsets
    ``(n_headings, K_max, 2)`` and lengths ``(n_headings,)``. Shared by all planners (read-only)."""
    stencils = [
        fov_stencil(radius_m, half_angle_rad, resolution_m, 2.0 * math.pi * k / n_headings)
        for k in range(n_headings)
    ]
    lengths = np.array([len(s) for s in stencils], dtype=np.int64)
    table = np.zeros((n_headings, int(lengths.max()), 2), dtype=np.int64)
    for k, s in enumerate(stencils):
        table[k, : len(s)] = s
    table.flags.writeable = False
    lengths.flags.writeable = False
    return table, lengths


class _FrontierPlanner(GlobalPlanner):
    """Shared machinery: frontier candidates, paths, and the simulated observation along a path.

    Args:
        fov_radius_m: view range [m] (the paper: 3.2 m).
        fov_deg: full view angle [deg] (the paper: 40°, i.e. ±20°).
        waypoint_interval_m: travel distance between simulated views along a path [m].
        heading_step_deg: view headings are quantised to this step, one precomputed stencil each.
        min_cluster_cells: frontier clusters smaller than this propose no candidate.
        visited_radius_m: candidates within this distance of a visited position are dropped.
    """

    def __init__(
        self,
        fov_radius_m: float = 3.2,
        fov_deg: float = 40.0,
        waypoint_interval_m: float = 0.5,
        heading_step_deg: float = 5.0,
        min_cluster_cells: int = 3,
        visited_radius_m: float = 1.0,
    ) -> None:
        if not fov_radius_m > 0:
            raise ValueError(f"fov_radius_m must be > 0, got {fov_radius_m!r}")
        if not 0 < fov_deg <= 360:
            raise ValueError(f"fov_deg must be in (0, 360], got {fov_deg!r}")
        if not waypoint_interval_m > 0:
            raise ValueError(f"waypoint_interval_m must be > 0, got {waypoint_interval_m!r}")
        if not 0 < heading_step_deg <= 90:
            raise ValueError(f"heading_step_deg must be in (0, 90], got {heading_step_deg!r}")
        if min_cluster_cells < 1:
            raise ValueError(f"min_cluster_cells must be >= 1, got {min_cluster_cells!r}")
        if visited_radius_m < 0:
            raise ValueError(f"visited_radius_m must be >= 0, got {visited_radius_m!r}")
        self.fov_radius_m = float(fov_radius_m)
        self.fov_deg = float(fov_deg)
        self.waypoint_interval_m = float(waypoint_interval_m)
        self.n_headings = max(4, round(360.0 / heading_step_deg))
        self.min_cluster_cells = int(min_cluster_cells)
        self.visited_radius_m = float(visited_radius_m)

    # ------------------------------------------------------------------ candidates
    def candidates(self, inp: PlannerInput) -> tuple[GridPaths, IntArray]:
        """The search from the robot's cell and the candidate cells ``(M, 2)``."""
        paths = GridPaths(inp.traversable, inp.robot_rc)
        clusters = frontier_clusters(frontier_mask(inp.free, inp.unknown), self.min_cluster_cells)
        reach = np.isfinite(paths.distance_cells)
        cells = candidate_subgoals(clusters, reach, inp.grid, inp.visited_xy, self.visited_radius_m)
        return paths, cells

    # ------------------------------------------------------------------ observation
    def _stencil_table(self, resolution_m: float) -> tuple[IntArray, IntArray]:
        return _stencil_table(
            self.fov_radius_m,
            math.radians(self.fov_deg) / 2.0,
            float(resolution_m),
            self.n_headings,
        )

    def waypoints(self, path: IntArray, resolution_m: float) -> tuple[IntArray, np.ndarray]:
        """Waypoint indices into ``path`` and their view headings [rad].

        Waypoints sit every ``waypoint_interval_m`` of travel from the robot (excluded) and at
        the path's end. Each looks towards the path point about one interval ahead, the last
        one along the path's final interval (from the point one interval before it). A
        one-cell path looks along +x (the planner does not know the robot's heading).
        """
        k = len(path)
        step = max(1, round(self.waypoint_interval_m / resolution_m))
        idx = np.arange(step, k, step, dtype=np.int64)
        if len(idx) == 0 or idx[-1] != k - 1:
            idx = np.append(idx, k - 1)
        ahead = np.minimum(idx + step, k - 1)
        at_end = ahead == idx
        base = np.where(at_end, np.maximum(idx - step, 0), idx)
        tip = np.where(at_end, idx, ahead)
        d = path[tip] - path[base]  # (d_row, d_col) = (dy, dx)
        yaw = np.arctan2(d[:, 0], d[:, 1]).astype(np.float64)  # (0, 0) gives 0
        return idx, yaw

    def observation(self, path: IntArray, grid: GridSpec) -> IntArray:
        """Linear indices (``row * cols + col``, unique, sorted) of the cells seen from the
        path's waypoints; occlusion is ignored."""
        table, lengths = self._stencil_table(grid.resolution_m)
        idx, yaw = self.waypoints(path, grid.resolution_m)
        b = np.round(yaw / (2.0 * math.pi / self.n_headings)).astype(np.int64) % self.n_headings
        cells = path[idx][:, None, :] + table[b]  # (W, K_max, 2)
        valid = np.arange(table.shape[1])[None, :] < lengths[b][:, None]
        r, c = cells[..., 0], cells[..., 1]
        valid &= (r >= 0) & (r < grid.rows) & (c >= 0) & (c < grid.cols)
        # The union via a scratch mask: a linear pass, cheaper than sorting (np.unique).
        seen = np.zeros(grid.rows * grid.cols, dtype=bool)
        seen[r[valid] * grid.cols + c[valid]] = True
        return np.flatnonzero(seen)

    def score(self, inp: PlannerInput, path: IntArray) -> Subgoal:
        """The :class:`Subgoal` for ``path`` (from the robot to the candidate, non-empty)."""
        seen = self.observation(path, inp.grid)
        cell = (int(path[-1, 0]), int(path[-1, 1]))
        return Subgoal(
            cell=cell,
            path=path,
            length_m=(len(path) - 1) * inp.grid.resolution_m,
            value=float(np.asarray(inp.primary).ravel()[seen].max()),
            tie_break=float(np.asarray(inp.secondary).ravel()[seen].max()),
            observed=len(seen),
        )


@register_planner("info_gain")
class InfoGainPlanner(_FrontierPlanner):
    """The paper's planner: max-pooled primary score over the simulated observation along the
    path to each candidate; ties broken by the secondary score, then path length, then cell."""

    def score_all(self, inp: PlannerInput) -> list[Subgoal]:
        """Every candidate, scored, in candidate order."""
        paths, cells = self.candidates(inp)
        return [self.score(inp, paths.path_to(cell)) for cell in cells]

    def choose(self, inp: PlannerInput, rng: np.random.Generator) -> Subgoal | None:
        scored = self.score_all(inp)
        return best_subgoal(scored)


def best_subgoal(scored: list[Subgoal]) -> Subgoal | None:
    """The highest ``value``; ties (within 1e-9) by the highest ``tie_break`` (within 1e-9),
    then the shorter path, then the lower ``(row, col)``."""
    if not scored:
        return None
    value = np.array([s.value for s in scored])
    tie = np.array([s.tie_break for s in scored])
    keep = value >= value.max() - _TIE_EPS
    keep &= tie >= tie[keep].max() - _TIE_EPS
    idx = np.flatnonzero(keep)
    length = np.array([len(scored[i].path) for i in idx])
    rows = np.array([scored[i].cell[0] for i in idx])
    cols = np.array([scored[i].cell[1] for i in idx])
    return scored[int(idx[np.lexsort((cols, rows, length))[0]])]


@register_planner("random_frontier")
class RandomFrontierPlanner(_FrontierPlanner):
    """The paper's ``frontier`` baseline: a uniformly random candidate, drawn with ``rng``.

    The chosen sub-goal is scored like :class:`InfoGainPlanner`'s (for logs); the scores do not
    influence the choice.
    """

    def choose(self, inp: PlannerInput, rng: np.random.Generator) -> Subgoal | None:
        paths, cells = self.candidates(inp)
        if len(cells) == 0:
            return None
        cell = cells[int(rng.integers(len(cells)))]
        return self.score(inp, paths.path_to(cell))
