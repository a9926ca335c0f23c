"""Tests for connav.eval.metrics on hand-built grids (0.1 m cells, origin (0, 0), robot radius
0): every shortest path ``l`` and path length ``p`` is counted by hand in cells.

With radius 0, ``NavGrid.from_masks`` inflates by 0.5 cell, a disc that holds only the cell
itself, so traversable == free (checked on every grid, border cells included)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from connav.eval.metrics import (
    EpisodeMetrics,
    episode_metrics,
    goal_distance_field,
    path_length_m,
    soft_spl,
    spl,
)
from connav.geometry import GridSpec
from connav.world.navgrid import NavGrid

RES = 0.1
SQRT5 = math.sqrt(5.0)


def grid_from(free: np.ndarray) -> NavGrid:
    free = np.asarray(free, dtype=bool)
    nav = NavGrid.from_masks(GridSpec(0, 0, RES, *free.shape), free, ~free, robot_radius_m=0.0)
    assert np.array_equal(nav.traversable, free)
    return nav


def centres(*cells: tuple[int, int]) -> np.ndarray:
    """World ``(x, y)`` of cell centres ``(row, col)``: x = (col + 0.5) · 0.1."""
    return np.array([[(c + 0.5) * RES, (r + 0.5) * RES] for r, c in cells])


def goals(*cells: tuple[int, int]) -> np.ndarray:
    return np.array(cells, dtype=np.int64)


@pytest.fixture(scope="module")
def corridor() -> NavGrid:
    """3 × 25 cells, all free; the agent walks along row 1."""
    return grid_from(np.ones((3, 25), dtype=bool))


@pytest.fixture(scope="module")
def walled() -> NavGrid:
    """10 × 13 cells with a wall in column 6, rows 0–5; the gap is rows 6–9."""
    free = np.ones((10, 13), dtype=bool)
    free[0:6, 6] = False
    return grid_from(free)


@pytest.fixture(scope="module")
def open12() -> NavGrid:
    return grid_from(np.ones((12, 12), dtype=bool))


# ---------------------------------------------------------------- scalar formulas


def test_from_masks_radius_zero_keeps_every_free_cell() -> None:
    free = np.ones((4, 5), dtype=bool)
    free[2, 2] = False
    nav = NavGrid.from_masks(GridSpec(0, 0, RES, 4, 5), free, ~free, robot_radius_m=0.0)
    assert np.array_equal(nav.traversable, free)  # border cells and neighbours of (2, 2) stay


def test_path_length_by_hand() -> None:
    assert path_length_m(np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 0.0]])) == pytest.approx(9.0)
    assert path_length_m(np.array([[1.0, 2.0]])) == 0.0
    assert path_length_m(np.zeros((0, 2))) == 0.0
    assert path_length_m(np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]])) == pytest.approx(
        math.sqrt(2.0)
    )


@settings(max_examples=60, deadline=None)
@given(
    path=hnp.arrays(
        np.float64,
        st.tuples(st.integers(1, 12), st.just(2)),
        elements=st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False),
    ),
    shift=hnp.arrays(np.float64, 2, elements=st.floats(-100.0, 100.0)),
)
def test_path_length_properties(path: np.ndarray, shift: np.ndarray) -> None:
    length = path_length_m(path)
    assert path_length_m(path[::-1]) == pytest.approx(length, rel=1e-12, abs=1e-12)
    assert path_length_m(path + shift) == pytest.approx(length, rel=1e-9, abs=1e-9)
    assert length >= float(np.linalg.norm(path[-1] - path[0])) - 1e-9


def test_spl_formula() -> None:
    assert spl(True, 2.0, 2.0) == 1.0
    assert spl(True, 2.0, 4.0) == 0.5
    assert spl(True, 2.0, 1.0) == 1.0  # capped
    assert spl(False, 2.0, 2.0) == 0.0
    assert spl(True, 0.0, 3.0) == 1.0  # started in the goal region
    assert spl(True, 0.0, 0.0) == 1.0
    assert spl(False, math.inf, 3.0) == 0.0


@pytest.mark.parametrize(
    ("args", "name"),
    [
        ((True, -1.0, 1.0), "shortest_m"),
        ((True, math.nan, 1.0), "shortest_m"),
        ((True, math.inf, 1.0), "shortest_m"),
        ((False, math.nan, 1.0), "shortest_m"),
        ((True, 1.0, -0.1), "path_m"),
        ((True, 1.0, math.inf), "path_m"),
        ((False, 1.0, math.nan), "path_m"),
    ],
)
def test_spl_rejects_bad_input(args: tuple[bool, float, float], name: str) -> None:
    with pytest.raises(ValueError, match=name):
        spl(*args)


def test_soft_spl_formula() -> None:
    # progress (1 - 1/2) = 0.5, efficiency 2 / max(2, 1) = 1
    assert soft_spl(2.0, 1.0, 2.0, 1.0) == pytest.approx(0.5)
    # progress 0.75, efficiency 2 / 4.5
    assert soft_spl(2.0, 4.5, 2.0, 0.5) == pytest.approx(0.75 * 2.0 / 4.5)
    assert soft_spl(2.0, 3.0, 2.0, 2.5) == 0.0  # farther than at the start: clipped
    assert soft_spl(2.0, 0.0, 2.0, 2.0) == 0.0  # stayed
    assert soft_spl(2.0, 2.0, 2.0, 0.0) == pytest.approx(1.0)
    assert soft_spl(2.0, 1.0, 2.0, math.inf) == 0.0
    assert soft_spl(0.0, 0.0, 0.0, 0.0) == 1.0
    assert soft_spl(0.0, 1.0, 0.0, 0.3) == 0.0


@pytest.mark.parametrize(
    ("args", "name"),
    [
        ((-1.0, 1.0, 1.0, 1.0), "shortest_m"),
        ((1.0, math.nan, 1.0, 1.0), "path_m"),
        ((1.0, 1.0, math.inf, 1.0), "start_distance_m"),
        ((1.0, 1.0, 1.0, -1.0), "end_distance_m"),
        ((1.0, 1.0, 1.0, math.nan), "end_distance_m"),
    ],
)
def test_soft_spl_rejects_bad_input(args: tuple[float, float, float, float], name: str) -> None:
    with pytest.raises(ValueError, match=name):
        soft_spl(*args)


# ---------------------------------------------------------------- episodes on grids


def test_straight_corridor(corridor: NavGrid) -> None:
    goal = goals((1, 22))
    # start (1, 2), goal (1, 22): 20 moves = 2.0 m; the path along row 1 is 2.0 m too.
    m = episode_metrics(corridor, goal, centres((1, 2), (1, 12), (1, 22)), True, 20)
    assert m.shortest_m == pytest.approx(2.0)
    assert m.shortest_geodesic_m == pytest.approx(2.0)
    assert m.path_length_m == pytest.approx(2.0)
    assert m.spl == pytest.approx(1.0)
    assert m.spl_geodesic == pytest.approx(1.0)
    assert m.soft_spl == pytest.approx(1.0)
    assert m.distance_to_goal == 0.0
    assert m.steps == 20


def test_corridor_detour_out_and_back(corridor: NavGrid) -> None:
    # 1 m out to col 12, 1 m back to col 2, then the 2 m to the goal: p = 4, SPL = 2 / 4.
    path = centres((1, 2), (1, 12), (1, 2), (1, 22))
    m = episode_metrics(corridor, goals((1, 22)), path, True, 40)
    assert m.path_length_m == pytest.approx(4.0)
    assert m.spl == pytest.approx(0.5)
    assert m.spl_geodesic == pytest.approx(0.5)
    assert m.soft_spl == pytest.approx(0.5)


def test_detour_around_wall(walled: NavGrid) -> None:
    start, goal = (1, 3), (1, 9)
    # 4-connected: up 5 (rows 1→6), right 6 (cols 3→9), down 5 = 16 moves = 1.6 m.
    route4 = [(r, 3) for r in range(1, 7)] + [(6, c) for c in range(4, 10)]
    route4 += [(r, 9) for r in range(5, 0, -1)]
    # Any-angle: knights (1,3)→(3,4)→(5,5), straight (6,5), (6,6), (6,7), (5,7), knights
    # (3,8)→(1,9): 4 √5 + 4 cells; no knight cuts a wall cell (each passes only free cells).
    route_any = [(1, 3), (3, 4), (5, 5), (6, 5), (6, 6), (6, 7), (5, 7), (3, 8), (1, 9)]
    l4, l_any = 1.6, (4 * SQRT5 + 4) * RES
    # Euclidean lower bound: centre to the wall tip's corners (0.6, 0.6), (0.7, 0.6) and down.
    euclid = 2 * math.hypot(0.6 - 0.35, 0.6 - 0.15) + 0.1
    assert euclid < l_any < l4

    m = episode_metrics(walled, goals(goal), centres(*route4), True, 30)
    assert m.shortest_m == pytest.approx(l4)
    assert m.shortest_geodesic_m == pytest.approx(l_any)
    assert m.path_length_m == pytest.approx(l4)
    assert m.spl == pytest.approx(1.0)
    assert m.spl_geodesic == pytest.approx(l_any / l4)  # 0.809
    assert m.soft_spl == pytest.approx(l_any / l4)

    # The any-angle route is shorter than the 4-connected l: SPL capped, SPL_geodesic exact.
    m = episode_metrics(walled, goals(goal), centres(*route_any), True, 30)
    assert m.path_length_m == pytest.approx(l_any)
    assert m.spl == 1.0
    assert m.spl_geodesic == pytest.approx(1.0)
    assert start == route4[0] == route_any[0]


def test_goal_distance_field(walled: NavGrid) -> None:
    f4 = goal_distance_field(walled, goals((1, 9)), "4")
    fa = goal_distance_field(walled, goals((1, 9)), "any")
    assert f4[1, 3] == pytest.approx(1.6)
    assert fa[1, 3] == pytest.approx((4 * SQRT5 + 4) * RES)
    assert f4[1, 9] == 0.0
    assert np.all(np.isinf(f4[0:6, 6]))  # wall cells
    assert np.all(fa <= f4 + 1e-12)
    with pytest.raises(ValueError, match="connectivity"):
        goal_distance_field(walled, goals((1, 9)), "8")


@pytest.mark.parametrize(
    ("end", "d_end", "p", "expect"),
    [
        # closer: 1 m of 2 left, walked 1 m → (1 − 1/2) · 2 / max(2, 1) = 0.5
        ((1, 12), 1.0, 1.0, 0.5),
        # farther: back 2 cells to col 0, d_end = 2.2 m > 2 → 0
        ((1, 0), 2.2, 0.2, 0.0),
        # stayed: d_end = 2 → 0
        ((1, 2), 2.0, 0.0, 0.0),
    ],
)
def test_failure(
    corridor: NavGrid, end: tuple[int, int], d_end: float, p: float, expect: float
) -> None:
    m = episode_metrics(corridor, goals((1, 22)), centres((1, 2), end), False, 10)
    assert not m.success
    assert m.spl == 0.0
    assert m.spl_geodesic == 0.0
    assert m.distance_to_goal == pytest.approx(d_end)
    assert m.path_length_m == pytest.approx(p)
    assert m.soft_spl == pytest.approx(expect)


def test_failure_with_wandering(corridor: NavGrid) -> None:
    # cols 2 → 17 → 2 → 17: p = 4.5 m, d_end = 0.5 m → 0.75 · 2 / 4.5
    path = centres((1, 2), (1, 17), (1, 2), (1, 17))
    m = episode_metrics(corridor, goals((1, 22)), path, False, 45)
    assert m.soft_spl == pytest.approx(0.75 * 2.0 / 4.5)


def test_success_path_shorter_than_l(open12: NavGrid) -> None:
    # Diagonal from (1, 1) to the goal (5, 5): 4-connected l = 8 moves = 0.8 m, the path
    # 4 √2 cells = 0.566 m → SPL capped at 1; the any-angle l is the diagonal itself.
    m = episode_metrics(open12, goals((5, 5)), centres((1, 1), (5, 5)), True, 6)
    assert m.shortest_m == pytest.approx(0.8)
    assert m.shortest_geodesic_m == pytest.approx(0.4 * math.sqrt(2.0))
    assert m.path_length_m == pytest.approx(0.4 * math.sqrt(2.0))
    assert m.spl == 1.0
    assert m.spl_geodesic == pytest.approx(1.0)
    # Start near the right edge of cell (1, 1), stop on the left edge of the goal cell (1, 5):
    # p = 0.50 − 0.19 = 0.31 m < l = 0.4 m under both measures → both capped at 1.
    path = np.array([[0.19, 0.15], [0.50, 0.15]])
    m = episode_metrics(open12, goals((1, 5)), path, True, 3)
    assert m.path_length_m == pytest.approx(0.31)
    assert m.shortest_m == pytest.approx(0.4)
    assert m.shortest_geodesic_m == pytest.approx(0.4)
    assert m.spl == 1.0
    assert m.spl_geodesic == 1.0
    assert m.soft_spl == 1.0
    assert m.distance_to_goal == 0.0


def test_several_goal_cells(open12: NavGrid, corridor: NavGrid) -> None:
    m = episode_metrics(corridor, goals((1, 22), (1, 7)), centres((1, 2), (1, 7)), True, 5)
    assert m.shortest_m == pytest.approx(0.5)
    assert m.spl == pytest.approx(1.0)
    # From (2, 2): goal A (6, 6) is 8 moves 4-connected but 4 √2 = 5.66 cells any-angle;
    # goal B (2, 9) is 7 cells under both. Each measure takes its own nearest.
    m = episode_metrics(open12, goals((6, 6), (2, 9)), centres((2, 2), (2, 9)), True, 7)
    assert m.shortest_m == pytest.approx(0.7)
    assert m.shortest_geodesic_m == pytest.approx(0.4 * math.sqrt(2.0))
    assert m.path_length_m == pytest.approx(0.7)
    assert m.spl == pytest.approx(1.0)
    assert m.spl_geodesic == pytest.approx(0.4 * math.sqrt(2.0) / 0.7)


def test_start_in_goal_region(corridor: NavGrid) -> None:
    m = episode_metrics(corridor, goals((1, 2)), centres((1, 2)), True, 0)
    assert (m.spl, m.spl_geodesic, m.soft_spl, m.path_length_m) == (1.0, 1.0, 1.0, 0.0)


def test_episode_metrics_record(corridor: NavGrid) -> None:
    m = episode_metrics(corridor, goals((1, 22)), centres((1, 2), (1, 22)), True, 20)
    d = m.as_dict()
    assert list(d) == [f.name for f in dataclasses.fields(EpisodeMetrics)]
    assert d["success"] is True and d["steps"] == 20
    assert d["spl"] == pytest.approx(1.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.spl = 0.0  # type: ignore[misc]


# ---------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("positions", "match"),
    [
        (np.array([[0.25, 0.15], [np.nan, 0.15]]), "finite"),
        (np.array([[0.25, np.inf]]), "finite"),
        (np.zeros((0, 2)), "at least 1"),
        (np.array([0.25, 0.15]), "shape"),
        (np.zeros((2, 3)), "shape"),
    ],
)
def test_bad_positions(corridor: NavGrid, positions: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        episode_metrics(corridor, goals((1, 22)), positions, False, 1)


@pytest.mark.parametrize(
    "goal_cells",
    [
        np.array([[1, 25]]),
        np.array([[-1, 3]]),
        np.array([[3, 0]]),
        np.zeros((0, 2), dtype=np.int64),
        np.array([1, 22]),
        np.array([[1.0, 22.0]]),
    ],
)
def test_bad_goal_cells(corridor: NavGrid, goal_cells: np.ndarray) -> None:
    with pytest.raises(ValueError, match="goal_cells_rc"):
        episode_metrics(corridor, goal_cells, centres((1, 2)), False, 1)
    with pytest.raises(ValueError, match="goal_cells_rc"):
        goal_distance_field(corridor, goal_cells, "4")


def test_bad_steps(corridor: NavGrid) -> None:
    for steps in (-1, 1.5, True):
        with pytest.raises(ValueError, match="steps"):
            episode_metrics(corridor, goals((1, 22)), centres((1, 2)), False, steps)  # type: ignore[arg-type]


def test_unreachable() -> None:
    # Two rooms split by a full wall in col 5: the smaller (cols 6–7) is not traversable.
    free = np.ones((4, 8), dtype=bool)
    free[:, 5] = False
    nav = NavGrid.from_masks(GridSpec(0, 0, RES, 4, 8), free, ~free, robot_radius_m=0.0)
    assert nav.traversable[:, :5].all() and not nav.traversable[:, 5:].any()
    with pytest.raises(ValueError, match="unreachable"):
        episode_metrics(nav, goals((1, 7)), centres((1, 1)), False, 1)  # goal cut off
    with pytest.raises(ValueError, match="unreachable"):
        episode_metrics(nav, goals((1, 1)), centres((1, 7)), False, 1)  # start cut off
    with pytest.raises(ValueError, match="unreachable"):
        episode_metrics(nav, goals((1, 1)), np.array([[-0.5, 0.15]]), False, 1)  # off the grid
    with pytest.raises(ValueError, match="last position"):
        episode_metrics(nav, goals((1, 1)), centres((1, 2), (1, 5)), False, 1)  # ends in a wall
