"""Local action planning: drive towards a sub-goal on the obstacle map with four moves.

The path is the 4-connected shortest path on the map (the distance field from the sub-goal,
:class:`~connav.planning.paths.GridPaths`); each step takes the move of the robot's four
(forward, backward, left, right, each ``step_m``) that lands on the cell nearest the sub-goal,
provided the straight segment to it stays on traversable cells of the current map. The robot
turns in place first so that it moves forward, looking where it goes.

When no single move makes clear progress on that field — the 0.1 m path squeezes through
where 0.25 m moves cannot follow it, or the robot must first step back — the planner searches
the robot's own move lattice (``pose + step_m · (i, j)`` along its heading's axes, an edge
where the straight move is clear on the current map) for the fewest moves to a node within
``reach_m`` of the sub-goal, and takes the first of them.

Control returns to the global planner when the sub-goal is reached, when no move makes progress
(an unexpected obstacle: replan), or when the next move would leave known free space (the edge
of unexplored space), as the paper says.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from connav.geometry import SE2, GridSpec, wrap_angle
from connav.planning.paths import GridPaths, map_lattice

# Move name → unit direction in the robot's frame (x forward, y left).
MOVES = {"forward": (1.0, 0.0), "left": (0.0, 1.0), "backward": (-1.0, 0.0), "right": (0.0, -1.0)}


def segment_clear(grid: GridSpec, a: np.ndarray, b: np.ndarray, traversable: np.ndarray) -> bool:
    """The straight move from ``a`` to ``b`` [m] stays on ``traversable`` cells of ``grid``
    (sampled every half cell) once it has left the robot's own cell (which the latest map may
    count as inflated)."""
    n = max(2, int(math.ceil(np.linalg.norm(b - a) / (grid.resolution_m / 2))) + 1)
    pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    own = grid.world_to_cell(a[None])[0]
    pts = pts[np.any(grid.world_to_cell(pts) != own, axis=1)]
    cells = grid.world_to_cell(pts)
    ok = grid.in_bounds(cells)
    return bool(np.all(ok) and np.all(traversable[cells[:, 0], cells[:, 1]]))


@dataclass(frozen=True)
class Step:
    """What the local planner wants next: a list of actions, or a reason to stop."""

    actions: tuple[str, ...]
    done: str | None = None  # "reached", "blocked", "frontier" when control goes back


class LocalPlanner:
    """Follows one sub-goal; built anew for each sub-goal."""

    def __init__(
        self,
        grid: GridSpec,
        traversable: np.ndarray,
        subgoal_rc: tuple[int, int],
        step_m: float,
        turn_rad: float,
        reach_m: float = 0.3,
    ) -> None:
        self.grid = grid
        self.subgoal_rc = subgoal_rc
        self.step_m = step_m
        self.turn_rad = turn_rad
        self.reach_m = reach_m
        self.field = GridPaths(traversable, subgoal_rc).distance_cells

    def _cell(self, xy: np.ndarray) -> tuple[int, int] | None:
        rc = self.grid.world_to_cell(xy[None])[0]
        if not self.grid.in_bounds(rc[None])[0]:
            return None
        return int(rc[0]), int(rc[1])

    def _value(self, xy: np.ndarray) -> float:
        rc = self._cell(xy)
        return math.inf if rc is None else float(self.field[rc])

    def next_step(self, pose: SE2, traversable: np.ndarray) -> Step:
        """The actions for the next move from ``pose`` on the current map's ``traversable``."""
        goal_xy = self.grid.cell_to_world(np.array([self.subgoal_rc]))[0]
        if np.hypot(*(goal_xy - pose.xy)) <= self.reach_m:
            return Step((), "reached")
        here = self._value(pose.xy)
        best: tuple[float, str] | None = None
        unclear_progress = False
        for name, (fx, fy) in MOVES.items():
            target = pose @ SE2(fx * self.step_m, fy * self.step_m, 0.0)
            value = self._value(target.xy)
            if not (math.isfinite(value) and value < here):
                continue
            if not segment_clear(self.grid, pose.xy, target.xy, traversable):
                unclear_progress = True  # progress there would cross unknown or new obstacles
                continue
            if best is None or value < best[0]:
                best = (value, name)
        if best is None:
            detour = self._lattice_move(pose, goal_xy, traversable)
            if detour is None:
                return Step((), "frontier" if unclear_progress else "blocked")
            best = (0.0, detour)
        name = best[1]
        # Turn in place to face the move, then go forward.
        want = {"forward": 0.0, "left": math.pi / 2, "backward": math.pi, "right": -math.pi / 2}[
            name
        ]
        turns = int(round(float(wrap_angle(want)) / self.turn_rad))
        action = "turn_left" if turns > 0 else "turn_right"
        return Step((*tuple([action] * abs(turns)), "forward"))

    def _lattice_move(self, pose: SE2, goal_xy: np.ndarray, traversable: np.ndarray) -> str | None:
        """The first of the fewest clear moves from ``pose`` to within ``reach_m`` of the
        goal on the move lattice, or None when no sequence of moves gets there."""
        if not traversable.any():
            return None
        # The lattice axes: the robot's heading and its left.
        lattice = map_lattice(self.grid, traversable, pose.xy, pose.yaw_rad, self.step_m)
        near = np.hypot(*(lattice.xy.reshape(-1, 2) - goal_xy).T) <= self.reach_m
        cand = np.flatnonzero(near & np.isfinite(lattice.hops))
        if len(cand) == 0:
            return None
        move = lattice.first_move(int(cand[np.argmin(lattice.hops[cand])]))
        return {(1, 0): "forward", (-1, 0): "backward", (0, 1): "left", (0, -1): "right"}[move]
