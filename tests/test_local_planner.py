"""The local planner (``connav.planning.local_planner``) on hand-made traversable masks.

The grid is 40 × 40 cells of 0.1 m from (0, 0), so cell (r, c) is centred at
(0.1 c + 0.05, 0.1 r + 0.05). Poses sit at x.x2 m so that a 0.25 m step lands 0.07 m inside a
cell (x.x7), never on a cell boundary. In an open room the 4-connected distance is the
Manhattan distance in cells.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from connav.geometry import SE2, GridSpec
from connav.planning.local_planner import LocalPlanner, Step

GRID = GridSpec(0.0, 0.0, 0.1, 40, 40)
OPEN = np.ones(GRID.shape, dtype=bool)
STEP, TURN = 0.25, math.pi / 4
fast = settings(max_examples=150, deadline=None)


def planner(trav: np.ndarray, goal: tuple[int, int], turn: float = TURN) -> LocalPlanner:
    return LocalPlanner(GRID, trav, goal, step_m=STEP, turn_rad=turn)


def cell(x: float, y: float) -> tuple[int, int]:
    rc = GRID.world_to_cell(np.array([x, y]))
    return int(rc[0]), int(rc[1])


def bfs(trav: np.ndarray, source: tuple[int, int]) -> np.ndarray:
    """4-connected moves from ``source`` over ``trav`` (inf where unreachable)."""
    dist = np.full(trav.shape, np.inf)
    dist[source] = 0
    queue = deque([source])
    while queue:
        r, c = queue.popleft()
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = (r + dr, c + dc)
            if 0 <= n[0] < trav.shape[0] and 0 <= n[1] < trav.shape[1]:
                if trav[n] and dist[n] == np.inf:
                    dist[n] = dist[r, c] + 1
                    queue.append(n)
    return dist


def landing(pose: SE2, step: Step, turn: float = TURN) -> SE2:
    """Where the actions of ``step`` take the robot: turns in place, then one step forward."""
    assert step.actions[-1] == "forward" and "forward" not in step.actions[:-1]
    turns = step.actions.count("turn_left") - step.actions.count("turn_right")
    assert len(step.actions) - 1 == abs(turns)  # turns all one way
    yaw = pose.yaw_rad + turns * turn
    return SE2(pose.x_m + STEP * math.cos(yaw), pose.y_m + STEP * math.sin(yaw), yaw)


# ---------------------------------------------------------------------- open room
def test_subgoal_straight_ahead_goes_forward() -> None:
    lp = planner(OPEN, (20, 30))  # (3.05, 2.05): 2.03 m ahead of the robot
    assert lp.next_step(SE2(1.02, 2.02, 0.0), OPEN) == Step(("forward",), None)


def test_subgoal_to_the_right_turns_right_twice() -> None:
    """Facing +y (yaw π/2), the robot's right (its −y) is world +x."""
    lp = planner(OPEN, (20, 30))
    step = lp.next_step(SE2(1.02, 2.02, math.pi / 2), OPEN)
    assert step == Step(("turn_right", "turn_right", "forward"), None)
    assert cell(*landing(SE2(1.02, 2.02, math.pi / 2), step).xy) == (20, 12)


def test_subgoal_to_the_left_turns_left_twice() -> None:
    lp = planner(OPEN, (20, 30))
    step = lp.next_step(SE2(1.02, 2.02, -math.pi / 2), OPEN)
    assert step == Step(("turn_left", "turn_left", "forward"), None)


def test_subgoal_behind_turns_around() -> None:
    lp = planner(OPEN, (20, 10))  # (1.05, 2.05), 2 m behind a robot at x = 3.02 facing +x
    step = lp.next_step(SE2(3.02, 2.02, 0.0), OPEN)
    assert step == Step(("turn_right",) * 4 + ("forward",), None)


def test_turn_size_sets_the_number_of_turns() -> None:
    lp = planner(OPEN, (20, 30), turn=math.pi / 2)
    step = lp.next_step(SE2(1.02, 2.02, math.pi / 2), OPEN)
    assert step == Step(("turn_right", "forward"), None)


@pytest.mark.parametrize(("dx", "dy"), [(0.0, 0.0), (0.2, 0.1), (0.0, -0.29), (-0.21, 0.21)])
def test_within_reach_is_reached(dx: float, dy: float) -> None:
    lp = planner(OPEN, (20, 20))  # centre (2.05, 2.05)
    step = lp.next_step(SE2(2.05 + dx, 2.05 + dy, 1.0), OPEN)
    assert step == Step((), "reached")


def test_just_beyond_reach_moves() -> None:
    lp = planner(OPEN, (20, 20))
    step = lp.next_step(SE2(2.05 + 0.32, 2.05, 0.0), OPEN)  # 0.32 m > 0.3 m, goal behind
    assert step.done is None and step.actions == ("turn_right",) * 4 + ("forward",)


@fast
@given(
    st.floats(0.6, 3.4),
    st.floats(0.6, 3.4),
    st.integers(-1, 2),
    st.integers(0, 39),
    st.integers(0, 39),
)
def test_open_room_step_is_a_best_four_connected_move(
    x: float, y: float, quarter: int, gr: int, gc: int
) -> None:
    """The move taken gives the smallest Manhattan distance of the four landing cells, and it
    is smaller than the current one; nothing stops the robot farther than 0.3 m away."""
    # Keep every landing point off the cell boundaries.
    for v in (x, y):
        for off in (-STEP, 0.0, STEP):
            frac = ((v + off) / 0.1) % 1.0
            assume(0.01 < frac < 0.99)
    pose = SE2(x, y, quarter * math.pi / 2)
    goal = (gr, gc)
    goal_xy = GRID.cell_to_world(np.array(goal))
    assume(np.hypot(*(goal_xy - pose.xy)) > 0.3)
    step = planner(OPEN, goal).next_step(pose, OPEN)
    assert step.done is None

    def manhattan(p: np.ndarray) -> int:
        r, c = cell(*p)
        return abs(r - gr) + abs(c - gc)

    here = manhattan(pose.xy)
    options = [
        manhattan(pose.xy + STEP * np.array([math.cos(a), math.sin(a)]))
        for a in pose.yaw_rad + np.arange(4) * math.pi / 2
    ]
    took = manhattan(landing(pose, step).xy)
    assert took == min(options) < here


# ---------------------------------------------------------------------- obstacles
def wall_with_gap() -> np.ndarray:
    trav = OPEN.copy()
    trav[0:30, 20] = False  # a wall at x ∈ [2.0, 2.1] with a gap at y ≥ 3.0
    return trav


def test_wall_with_gap_goes_along_a_shortest_path() -> None:
    trav = wall_with_gap()
    goal = (10, 30)  # (3.05, 1.05), straight ahead behind the wall
    pose = SE2(1.02, 1.02, 0.0)  # cell (10, 10)
    dist = bfs(trav, goal)
    # Hand-computed: up 20 rows to the gap, 20 columns across, 20 rows back down; forward
    # (2 columns east) and left (2 rows north) both save 2 moves, right and backward cost 3.
    assert dist[10, 10] == 60 and dist[10, 12] == 58 and dist[12, 10] == 58
    assert dist[7, 10] == 63 and dist[10, 7] == 63
    step = planner(trav, goal).next_step(pose, trav)
    to = cell(*landing(pose, step).xy)
    assert to in {(10, 12), (12, 10)} and dist[to] == dist[10, 10] - 2


@pytest.mark.parametrize(
    ("yaw", "actions"),
    [(0.0, ("turn_left", "turn_left", "forward")), (math.pi / 2, ("forward",))],
)
def test_against_the_wall_turns_towards_the_gap(yaw: float, actions: tuple[str, ...]) -> None:
    trav = wall_with_gap()
    goal = (10, 30)
    pose = SE2(1.82, 1.02, yaw)  # cell (10, 18): a step east would land in the wall
    dist = bfs(trav, goal)
    assert dist[10, 18] == 52 and dist[10, 20] == np.inf and dist[12, 18] == 50
    step = planner(trav, goal).next_step(pose, trav)
    assert step == Step(actions, None)
    assert cell(*landing(pose, step).xy) == (12, 18)


@given(st.integers(1, 28), st.integers(1, 18), st.integers(0, 3))
@settings(max_examples=60, deadline=None)
def test_wall_with_gap_every_move_reduces_the_distance(row: int, col: int, quarter: int) -> None:
    trav = wall_with_gap()
    goal = (10, 30)
    dist = bfs(trav, goal)
    pose = SE2(0.1 * col + 0.02, 0.1 * row + 0.02, quarter * math.pi / 2)
    step = planner(trav, goal).next_step(pose, trav)
    assert step.done is None
    to = cell(*landing(pose, step).xy)
    assert trav[to] and dist[to] < dist[cell(*pose.xy)]


def test_one_cell_corridor_dead_end_is_blocked() -> None:
    """A corridor along row 20 that turns north at column 11: every step of 0.25 m from the
    corner cell (20, 10) lands off the corridor or farther from the sub-goal."""
    trav = np.zeros(GRID.shape, dtype=bool)
    trav[20, 0:12] = True
    trav[20:40, 11] = True
    goal = (35, 11)
    assert np.isfinite(bfs(trav, goal)[20, 10])
    step = planner(trav, goal).next_step(SE2(1.02, 2.02, 0.0), trav)
    assert step == Step((), "blocked")


def test_unreachable_everywhere_is_blocked() -> None:
    trav = np.zeros(GRID.shape, dtype=bool)
    trav[20, 10] = True  # only the robot's cell
    step = planner(trav, (20, 30)).next_step(SE2(1.02, 2.02, 0.0), trav)
    assert step == Step((), "blocked")


def test_obstacle_unknown_at_plan_time_is_a_frontier() -> None:
    """Planned on an open map; the current map has lost the cells ahead."""
    now = OPEN.copy()
    now[:, 11:14] = False
    step = planner(OPEN, (20, 30)).next_step(SE2(1.02, 2.02, 0.0), now)
    assert step == Step((), "frontier")


def test_unclear_progress_gives_way_to_a_clear_one() -> None:
    """Sub-goal up and to the right: forward is now blocked, left still makes progress."""
    now = OPEN.copy()
    now[:, 11:14] = False
    step = planner(OPEN, (30, 30)).next_step(SE2(1.02, 2.02, 0.0), now)
    assert step == Step(("turn_left", "turn_left", "forward"), None)


def test_robot_on_an_inflated_cell_may_leave_it() -> None:
    """The robot's own cell is not traversable on the current map (a new obstacle close by):
    a segment is checked only once it has left that cell."""
    now = OPEN.copy()
    now[20, 10] = False
    step = planner(OPEN, (20, 30)).next_step(SE2(1.02, 2.02, 0.0), now)
    assert step == Step(("forward",), None)


def test_segment_through_a_thin_obstacle_is_not_clear() -> None:
    """The landing cell is free but the segment to it crosses a lost cell in between: the
    straight move is refused and the move lattice steps aside (left or right: equally few
    moves) to pass the lost cell."""
    now = OPEN.copy()
    now[20, 11] = False  # x ∈ [1.1, 1.2]: crossed on the way from 1.02 to 1.27
    pose = SE2(1.02, 2.02, 0.0)
    step = planner(OPEN, (20, 30)).next_step(pose, now)
    assert step.done is None
    assert step.actions in {("turn_left",) * 2 + ("forward",), ("turn_right",) * 2 + ("forward",)}
    assert cell(*landing(pose, step).xy) in {(22, 10), (17, 10)}


def test_no_progress_move_detours_on_the_move_lattice() -> None:
    """Planned on an open map, the sub-goal due east; the current map has a wall at x ∈ [1.1,
    1.4] with a gap only at y < 0.4. Every move that shortens the planned path is blocked, and
    the way round starts by moving away from the goal: seven moves south (y = 0.27, row 2, in
    the gap), east through it, back north. The first move is "right" (south, heading east)."""
    now = OPEN.copy()
    now[4:, 11:14] = False
    step = planner(OPEN, (20, 30)).next_step(SE2(1.02, 2.02, 0.0), now)
    assert step == Step(("turn_right", "turn_right", "forward"), None)
    # With the gap closed too, no sequence of moves gets there: control goes back.
    now[:, 11:14] = False
    assert planner(OPEN, (20, 30)).next_step(SE2(1.02, 2.02, 0.0), now).done == "frontier"
