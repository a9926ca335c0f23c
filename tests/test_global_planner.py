"""Tests for connav.planning.global_planner on hand-built corridor maps.

The main map (0.1 m cells, 11 x 81): a corridor of free cells, rows 3..7 x cols 1..79, walled
(occupied) above and below, with unknown space in column 0 and column 80. The frontiers are
the two corridor ends (5 cells each), whose representatives are ``(5, 1)`` and ``(5, 79)``. The
robot stands at ``(5, 30)``: 29 moves from the left candidate, 49 from the right one; both
shortest paths run straight along row 5. Views look along the path (±20°, 3.2 m = 32 cells),
so the left path never sees a cell right of the robot and the right path never one left of it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from connav.errors import ConnavError
from connav.geometry import SE2, GridSpec, fov_mask
from connav.planning.global_planner import (
    PLANNERS,
    GlobalPlanner,
    InfoGainPlanner,
    PlannerInput,
    RandomFrontierPlanner,
    Subgoal,
    make_planner,
    register_planner,
)

RES = 0.1
ROWS, COLS = 11, 81
ROBOT = (5, 30)
LEFT, RIGHT = (5, 1), (5, 79)
GRID = GridSpec(0.0, 0.0, RES, ROWS, COLS)


def xy_of(cell: tuple[int, int]) -> np.ndarray:
    return GRID.cell_to_world(np.array([cell]))[0]


def corridor(
    primary: np.ndarray | None = None,
    secondary: np.ndarray | None = None,
    robot: tuple[int, int] = ROBOT,
    visited: np.ndarray | None = None,
    windows: bool = False,
) -> PlannerInput:
    free = np.zeros((ROWS, COLS), bool)
    free[3:8, 1:80] = True
    unknown = np.zeros((ROWS, COLS), bool)
    unknown[:, 0] = unknown[:, 80] = True
    if windows:  # two unknown patches over the top wall: frontiers in row 3
        unknown[2, 10:15] = unknown[2, 50:55] = True
    p = np.zeros((ROWS, COLS), np.float32) if primary is None else primary.astype(np.float32)
    s = np.zeros((ROWS, COLS), np.float32) if secondary is None else secondary.astype(np.float32)
    v = xy_of(robot)[None] if visited is None else visited
    return PlannerInput(GRID, free.copy(), free, unknown, robot, v, p, s)


def zeros() -> np.ndarray:
    return np.zeros((ROWS, COLS), np.float32)


RNG = np.random.default_rng(0)


# ---------------------------------------------------------------------- InfoGainPlanner
def test_candidates_of_the_corridor() -> None:
    planner = InfoGainPlanner()
    scored = planner.score_all(corridor())
    assert [s.cell for s in scored] == [LEFT, RIGHT]
    assert [len(s.path) for s in scored] == [30, 50]
    assert [s.length_m for s in scored] == pytest.approx([2.9, 4.9])
    for s in scored:
        assert tuple(s.path[0]) == ROBOT and tuple(s.path[-1]) == s.cell
        assert np.all(s.path[:, 0] == 5)  # straight along row 5


def test_a_path_passing_a_high_primary_cell_wins_though_farther() -> None:
    primary = zeros()
    primary[5, 50] = 1.0  # 20 cells right of the robot: seen only on the way right
    sub = InfoGainPlanner().choose(corridor(primary), RNG)
    assert sub is not None
    assert sub.cell == RIGHT
    assert sub.value == pytest.approx(1.0)
    assert sub.length_m == pytest.approx(4.9)
    assert len(sub.path) == 50
    left = InfoGainPlanner().score_all(corridor(primary))[0]
    assert left.cell == LEFT and left.value == 0.0


def test_equal_primary_the_secondary_decides() -> None:
    primary = np.full((ROWS, COLS), 0.5, np.float32)
    secondary = zeros()
    secondary[6, 60] = 0.8  # seen only on the way right
    sub = InfoGainPlanner().choose(corridor(primary, secondary), RNG)
    assert sub is not None and sub.cell == RIGHT
    assert sub.value == pytest.approx(0.5) and sub.tie_break == pytest.approx(0.8)
    # And mirrored: the secondary cell left of the robot sends it left.
    secondary = zeros()
    secondary[4, 10] = 0.8
    sub = InfoGainPlanner().choose(corridor(primary, secondary), RNG)
    assert sub is not None and sub.cell == LEFT


def test_equal_primary_and_secondary_the_shorter_path_wins() -> None:
    primary = np.full((ROWS, COLS), 0.25, np.float32)
    secondary = np.full((ROWS, COLS), 0.75, np.float32)
    sub = InfoGainPlanner().choose(corridor(primary, secondary), RNG)
    assert sub is not None and sub.cell == LEFT  # 29 moves against 49
    # Robot nearer the right end: the right end wins.
    sub = InfoGainPlanner().choose(corridor(primary, secondary, robot=(5, 60)), RNG)
    assert sub is not None and sub.cell == RIGHT


def test_full_tie_goes_to_the_lower_cell() -> None:
    sub = InfoGainPlanner().choose(corridor(robot=(5, 40)), RNG)  # 39 moves either way
    assert sub is not None and sub.cell == LEFT


def test_high_cell_behind_a_visited_candidate_is_never_chosen() -> None:
    primary = zeros()
    primary[5, 70] = 1.0  # seen only on the way to the right end
    visited = np.vstack([xy_of(ROBOT), xy_of(RIGHT) - [0.5, 0.0]])  # 0.5 m from (5, 79)
    inp = corridor(primary, visited=visited)
    sub = InfoGainPlanner().choose(inp, RNG)
    assert sub is not None and sub.cell == LEFT and sub.value == 0.0
    cells = {s.cell for seed in range(20) if (s := RandomFrontierPlanner().choose(inp, rng(seed)))}
    assert cells == {LEFT}


def test_no_candidate_gives_none() -> None:
    free = np.ones((20, 20), bool)
    none_unknown = np.zeros((20, 20), bool)
    z = np.zeros((20, 20), np.float32)
    g = GridSpec(0.0, 0.0, RES, 20, 20)
    inp = PlannerInput(g, free, free, none_unknown, (10, 10), np.zeros((0, 2)), z, z)
    assert InfoGainPlanner().choose(inp, RNG) is None
    assert RandomFrontierPlanner().choose(inp, RNG) is None
    # Frontiers exist but none is reachable (a wall cuts them off).
    unknown = np.zeros((20, 20), bool)
    unknown[:, 19] = True
    free2 = ~unknown
    trav = free2.copy()
    trav[:, 15] = False
    inp = PlannerInput(g, trav, free2, unknown, (10, 5), np.zeros((0, 2)), z, z)
    assert InfoGainPlanner().choose(inp, RNG) is None
    # Both ends visited.
    visited = np.vstack([xy_of(LEFT), xy_of(RIGHT)])
    assert InfoGainPlanner().choose(corridor(visited=visited), RNG) is None


def test_secondary_only_breaks_ties() -> None:
    primary = np.full((ROWS, COLS), 0.5, np.float32)
    primary[5, 12] = 0.6  # left path: value 0.6
    secondary = zeros()
    secondary[5, 60] = 1.0  # right path: value 0.5, tie_break 1.0
    sub = InfoGainPlanner().choose(corridor(primary, secondary), RNG)
    assert sub is not None and sub.cell == LEFT
    assert sub.value == pytest.approx(0.6) and sub.tie_break == 0.0


def test_values_within_1e9_are_tied() -> None:
    primary = np.full((ROWS, COLS), 0.5, np.float32)
    scored = InfoGainPlanner().score_all(corridor(primary))
    hand = [
        Subgoal(s.cell, s.path, s.length_m, 0.5 + d, t, s.observed)
        for s, d, t in zip(scored, [1e-12, 0.0], [0.0, 0.3])
    ]
    from connav.planning.global_planner import best_subgoal

    best = best_subgoal(hand)
    assert best is not None and best.cell == RIGHT  # tied value, higher tie_break
    hand[0] = Subgoal(LEFT, scored[0].path, 2.9, 0.5 + 1e-6, 0.0, 1)
    best = best_subgoal(hand)
    assert best is not None and best.cell == LEFT


def test_robot_on_an_inflated_cell_still_plans() -> None:
    inp = corridor()
    trav = inp.traversable.copy()
    trav[ROBOT] = False
    inp2 = PlannerInput(
        GRID, trav, inp.free, inp.unknown, ROBOT, inp.visited_xy, inp.primary, inp.secondary
    )
    sub = InfoGainPlanner().choose(inp2, RNG)
    assert sub is not None and sub.cell == LEFT


# ---------------------------------------------------------------------- waypoints, observation
def test_waypoints_every_interval_and_at_the_end() -> None:
    planner = InfoGainPlanner()
    path = np.stack([np.zeros(12, np.int64), np.arange(12)], axis=1)  # +x, 11 moves
    idx, yaw = planner.waypoints(path, RES)
    assert idx.tolist() == [5, 10, 11]
    assert yaw == pytest.approx([0.0, 0.0, 0.0])
    up = path[:, ::-1]  # +y (rows)
    idx, yaw = planner.waypoints(up, RES)
    assert yaw == pytest.approx([math.pi / 2] * 3)
    idx, yaw = planner.waypoints(path[:11], RES)  # the end is a multiple of the interval
    assert idx.tolist() == [5, 10]
    idx, yaw = planner.waypoints(path[:1], RES)  # one cell: the sub-goal only
    assert idx.tolist() == [0] and yaw.tolist() == [0.0]
    # An L: 10 moves along +x then 10 along +y; the corner looks up the second leg.
    ell = np.concatenate([path[:11], np.stack([np.arange(1, 11), np.full(10, 10)], axis=1)])
    idx, yaw = planner.waypoints(ell, RES)
    assert idx.tolist() == [5, 10, 15, 20]
    assert yaw == pytest.approx([0.0, math.pi / 2, math.pi / 2, math.pi / 2])


def test_observation_is_the_union_of_fov_masks() -> None:
    planner = InfoGainPlanner()
    grid = GridSpec(0.0, 0.0, RES, 60, 70)
    # A staircase path: 3 right, 1 up, repeated; headings are not axis-aligned.
    steps = [(0, 1)] * 3 + [(1, 0)]
    moves = np.array(steps * 10)
    start = np.array([[20, 5]])
    path = np.vstack([start, start + np.cumsum(moves, axis=0)])
    got = planner.observation(path, grid)
    idx, yaw = planner.waypoints(path, RES)
    step = 2 * math.pi / planner.n_headings
    union = np.zeros(grid.shape, bool)
    for i, y in zip(idx, yaw):
        xy = grid.cell_to_world(path[i][None])[0]
        pose = SE2(float(xy[0]), float(xy[1]), round(y / step) * step)
        union |= fov_mask(grid, pose, planner.fov_radius_m, math.radians(20.0))
    np.testing.assert_array_equal(got, np.flatnonzero(union))
    sub = planner.score(
        PlannerInput(
            grid,
            np.ones(grid.shape, bool),
            np.ones(grid.shape, bool),
            np.zeros(grid.shape, bool),
            (20, 5),
            np.zeros((0, 2)),
            np.zeros(grid.shape, np.float32),
            np.zeros(grid.shape, np.float32),
        ),
        path,
    )
    assert sub.observed == int(union.sum())


def test_observation_is_clipped_to_the_grid() -> None:
    planner = InfoGainPlanner()
    grid = GridSpec(0.0, 0.0, RES, 5, 5)
    path = np.array([[2, 0], [2, 1], [2, 2], [2, 3], [2, 4]])
    seen = planner.observation(path, grid)
    assert seen.min() >= 0 and seen.max() < 25
    # Looking +x from (2, 4) at the border: its own cell only, the rest is off the grid.
    assert planner.observation(path[-1:], grid).tolist() == [2 * 5 + 4]


# ---------------------------------------------------------------------- RandomFrontierPlanner
def rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)


def test_random_frontier_same_seed_same_choice() -> None:
    inp = corridor(windows=True)
    a = RandomFrontierPlanner().choose(inp, rng(123))
    b = RandomFrontierPlanner().choose(inp, rng(123))
    assert a is not None and b is not None
    assert a.cell == b.cell
    np.testing.assert_array_equal(a.path, b.path)


def test_random_frontier_is_roughly_uniform() -> None:
    inp = corridor(windows=True)
    planner = RandomFrontierPlanner()
    _, cells = planner.candidates(inp)
    expected = {LEFT, (3, 12), (3, 52), RIGHT}
    assert {(int(r), int(c)) for r, c in cells} == expected
    n = 600
    counts = dict.fromkeys(expected, 0)
    for seed in range(n):
        sub = planner.choose(inp, rng(seed))
        assert sub is not None
        counts[sub.cell] += 1
    p = 1 / len(expected)
    sigma = math.sqrt(n * p * (1 - p))
    for cell, k in counts.items():
        assert abs(k - n * p) < 3 * sigma, (cell, counts)


# ---------------------------------------------------------------------- registry, input
def test_registry_names_and_make_planner() -> None:
    assert PLANNERS["info_gain"] is InfoGainPlanner
    assert PLANNERS["random_frontier"] is RandomFrontierPlanner
    assert InfoGainPlanner.name == "info_gain"
    p = make_planner("info_gain", fov_radius_m=2.0, waypoint_interval_m=0.3)
    assert isinstance(p, InfoGainPlanner) and p.fov_radius_m == 2.0
    assert isinstance(make_planner("random_frontier"), RandomFrontierPlanner)


def test_unknown_planner_lists_names() -> None:
    with pytest.raises(ConnavError) as e:
        make_planner("nearest")
    assert "nearest" in str(e.value)
    assert "info_gain" in str(e.value) and "random_frontier" in str(e.value)


def test_register_duplicate_and_non_subclass() -> None:
    class Other(InfoGainPlanner):
        pass

    with pytest.raises(ValueError, match="info_gain"):
        register_planner("info_gain")(Other)
    assert PLANNERS["info_gain"] is InfoGainPlanner

    class NotAPlanner:
        pass

    with pytest.raises(TypeError):
        register_planner("not_a_planner")(NotAPlanner)  # type: ignore[type-var]
    assert "not_a_planner" not in PLANNERS

    try:

        @register_planner("test_only_planner")
        class Mine(GlobalPlanner):
            def choose(self, inp: PlannerInput, rng: np.random.Generator) -> Subgoal | None:
                return None

        assert PLANNERS["test_only_planner"] is Mine and Mine.name == "test_only_planner"
        assert isinstance(make_planner("test_only_planner"), Mine)
        with pytest.raises(ValueError):
            register_planner("test_only_planner")(Mine)
    finally:
        PLANNERS.pop("test_only_planner", None)


def test_planner_input_validation() -> None:
    inp = corridor()
    with pytest.raises(ValueError, match="primary"):
        PlannerInput(
            GRID,
            inp.traversable,
            inp.free,
            inp.unknown,
            ROBOT,
            inp.visited_xy,
            zeros()[1:],
            zeros(),
        )
    with pytest.raises(ValueError, match="robot_rc"):
        PlannerInput(
            GRID, inp.traversable, inp.free, inp.unknown, (11, 0), inp.visited_xy, zeros(), zeros()
        )
    bad = zeros()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        PlannerInput(
            GRID, inp.traversable, inp.free, inp.unknown, ROBOT, inp.visited_xy, zeros(), bad
        )
    # numpy integers and an empty list are coerced (callers pass argwhere rows, [] visits).
    rc: tuple = (np.int64(5), 30)
    empty: list = []
    ok = PlannerInput(GRID, inp.traversable, inp.free, inp.unknown, rc, empty, zeros(), zeros())  # type: ignore[arg-type]
    assert ok.robot_rc == (5, 30) and ok.visited_xy.shape == (0, 2)
    with pytest.raises(ValueError):
        InfoGainPlanner(fov_deg=0.0)
