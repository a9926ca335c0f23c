"""The detector-aware search planner (``connav.planning.viewpoints``) on hand-made grids.

The grid is 0.1 m from (−0.05, −0.05), so cell (r, c) is centred at (0.1 c, 0.1 r) and the
robot's move lattice (0.25 m) from (1.0, 1.0) visits x = 1.0 + 0.25 i.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from connav.errors import ConnavError
from connav.geometry import GridSpec
from connav.planning.viewpoints import (
    RandomViewpointPlanner,
    SearchConfig,
    SearchInput,
    Viewpoint,
    ViewpointPlanner,
    cone_table,
    search_values,
)

GRID = GridSpec(-0.05, -0.05, 0.1, 40, 100)  # 4 m x 10 m


def room(occupied_cells: list[tuple[int, int]] = ()) -> dict[str, np.ndarray]:  # type: ignore[assignment]
    """A 4 m x 10 m room: walls on the border, free inside, every cell swept."""
    occ = np.zeros(GRID.shape, dtype=bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    for r, c in occupied_cells:
        occ[r, c] = True
    free = ~occ
    trav = np.zeros(GRID.shape, dtype=bool)
    trav[3:-3, 3:-3] = True
    trav &= ~_grow(occ, 2)
    return {"occupied": occ, "free": free, "traversable": trav}


def _grow(mask: np.ndarray, n: int) -> np.ndarray:
    out = mask.copy()
    for _ in range(n):
        g = out.copy()
        g[1:] |= out[:-1]
        g[:-1] |= out[1:]
        g[:, 1:] |= out[:, :-1]
        g[:, :-1] |= out[:, 1:]
        out = g
    return out


def make_input(maps: dict[str, np.ndarray], swept: np.ndarray, **kw: object) -> SearchInput:
    p = kw.pop("primary", np.full(GRID.shape, 0.5, dtype=np.float32))
    args = dict(
        grid=GRID,
        traversable=maps["traversable"],
        occupied=maps["occupied"],
        free=maps["free"],
        swept=swept,
        primary=p,
        secondary=np.zeros(GRID.shape, dtype=np.float32),
        excluded=np.zeros(GRID.shape, dtype=bool),
        robot_xy=np.array([1.0, 1.0]),
        robot_yaw_rad=0.0,
        step_m=0.25,
    )
    args.update(kw)
    return SearchInput(**args)  # type: ignore[arg-type]


def test_cone_table_looks_along_its_heading_and_counts_cells_once() -> None:
    table, weight = cone_table(1.6, 40.0, 0.1, 8, 11)
    assert table.shape == (8, 11, 17, 2)
    # The central ray of heading 0 runs along +col, of heading 2 (90°) along +row.
    assert table[0, 5, :, 1].tolist() == list(range(17)) and not table[0, 5, :, 0].any()
    assert table[2, 5, :, 0].tolist() == list(range(17)) and not table[2, 5, :, 1].any()
    for h in range(8):
        cells = {tuple(o) for o in table[h].reshape(-1, 2)}
        assert weight[h].sum() == pytest.approx(len(cells))
        # Every offset within the 1.6 m range, and within ±20° (plus rounding) of the heading.
        d = np.hypot(*table[h].reshape(-1, 2).T.astype(float))
        assert d.max() <= 16.0 + 0.71


def test_search_values_by_hand() -> None:
    grid = GridSpec(0.0, 0.0, 0.1, 1, 5)
    free = np.array([[True, True, False, False, False]])
    swept = np.array([[False, False, False, True, False]])
    excluded = np.array([[False, False, False, False, True]])
    primary = np.array([[0.3, 0.9, 0.2, 0.9, 0.9]], dtype=np.float32)
    inp = SearchInput(
        grid=grid,
        traversable=free,
        occupied=~free,
        free=free,
        swept=swept,
        primary=primary,
        secondary=np.zeros((1, 5), dtype=np.float32),
        excluded=excluded,
        robot_xy=np.array([0.05, 0.05]),
        robot_yaw_rad=0.0,
        step_m=0.25,
    )
    # Free floor: only evidence above the prior counts; a surface never falls below the prior;
    # swept and excluded cells are worth nothing.
    assert search_values(inp, 0.5).tolist() == [[0.0, pytest.approx(0.9), 0.5, 0.0, 0.0]]


def test_goes_to_look_at_the_only_unswept_surface() -> None:
    maps = room([(20, 70), (20, 71), (21, 70), (21, 71)])  # a 0.2 m box at (7.0, 2.0)
    swept = np.ones(GRID.shape, dtype=bool)
    box = np.zeros(GRID.shape, dtype=bool)
    box[20:22, 70:72] = True
    swept[box] = False
    planner = ViewpointPlanner(1.6, 40.0, SearchConfig(min_new_cells=1))
    vp = planner.choose(make_input(maps, swept), np.random.default_rng(0))
    assert vp is not None
    # The default asks a viewpoint to check at least 8 cells, but takes fewer when nothing
    # else is left: the same choice.
    dflt = ViewpointPlanner(1.6, 40.0).choose(make_input(maps, swept), np.random.default_rng(0))
    assert dflt is not None and np.allclose(dflt.xy, vp.xy) and dflt.heading_rad == vp.heading_rad
    # It stands within range of the box, looks at it, and its route is lattice moves.
    centre = np.array([7.05, 2.05])
    claimed = GRID.cell_to_world(np.stack(np.unravel_index(vp.claimed, GRID.shape), axis=1))
    # Within range of the claimed cells (from the viewpoint's cell centre: 0.0708 m off).
    assert np.hypot(*(claimed - vp.xy).T).max() <= 1.6 + 0.0708
    bearing = math.atan2(centre[1] - vp.xy[1], centre[0] - vp.xy[0])
    assert abs(math.remainder(bearing - vp.heading_rad, 2 * math.pi)) <= math.radians(45)
    steps = np.diff(vp.route, axis=0)
    assert np.allclose(np.sort(np.abs(steps), axis=1), [[0.0, 0.25]] * len(steps))
    assert np.allclose(vp.route[0], [1.0, 1.0]) and np.allclose(vp.route[-1], vp.xy)
    assert set(vp.claimed.tolist()) <= set(np.flatnonzero(box).tolist())
    assert vp.value == pytest.approx(0.5) and vp.best_cell in {
        (20, 70),
        (20, 71),
        (21, 70),
        (21, 71),
    }
    # The nearest such viewpoint: no node nearer the start sees the box (the cost counts the
    # distance from the start too, and this start is the robot's position).
    assert vp.moves <= round((7.05 - 1.6 - 1.0) / 0.25) + round(1.0 / 0.25) + 2


def test_higher_value_wins_over_a_nearer_prior_cell() -> None:
    maps = room([(10, 20), (30, 85)])
    swept = np.ones(GRID.shape, dtype=bool)
    swept[10, 20] = swept[30, 85] = False
    primary = np.full(GRID.shape, 0.5, dtype=np.float32)
    primary[30, 85] = 0.9
    cfg = SearchConfig(min_new_cells=1)
    inp = make_input(maps, swept, primary=primary)
    vp = ViewpointPlanner(1.6, 40.0, cfg).choose(inp, np.random.default_rng(0))
    assert vp is not None and vp.best_cell == (30, 85) and vp.value == pytest.approx(0.9)
    # Without the evidence the nearer cell wins.
    vp = ViewpointPlanner(1.6, 40.0, cfg).choose(make_input(maps, swept), np.random.default_rng(0))
    assert vp is not None and vp.best_cell == (10, 20)


def test_a_wall_hides_what_lies_behind_it() -> None:
    # A wall across the room at x = 5.0 (col 50) with the unswept box behind it at col 53:
    # from the robot's side no cone reaches it, and the lattice cannot pass the wall.
    cells = [(r, 50) for r in range(40)] + [(20, 53), (21, 53)]
    maps = room(cells)
    swept = np.ones(GRID.shape, dtype=bool)
    swept[20:22, 53] = False
    vp = ViewpointPlanner(1.6, 40.0).choose(make_input(maps, swept, **{}), np.random.default_rng(0))
    assert vp is None  # nothing checkable is left on this side: the search is over


def test_nothing_left_and_excluded_cells() -> None:
    maps = room([(20, 70)])
    swept = np.ones(GRID.shape, dtype=bool)
    planner = ViewpointPlanner(1.6, 40.0, SearchConfig(min_new_cells=1))
    assert planner.choose(make_input(maps, swept), np.random.default_rng(0)) is None
    swept[18:23, 68:73] = False
    excluded = np.zeros(GRID.shape, dtype=bool)
    excluded[18:23, 68:73] = True
    inp = make_input(maps, swept, excluded=excluded)
    assert planner.choose(inp, np.random.default_rng(0)) is None
    assert planner.choose(make_input(maps, swept), np.random.default_rng(0)) is not None


def test_random_planner_is_seeded_and_picks_a_candidate() -> None:
    maps = room([(5, 20), (5, 21), (34, 80), (34, 81)])
    swept = np.ones(GRID.shape, dtype=bool)
    swept[4:7, 19:23] = swept[33:36, 79:83] = False
    cfg = SearchConfig(min_new_cells=1)

    def first_pick(seed: int) -> Viewpoint | None:  # a fresh planner: a new episode
        return RandomViewpointPlanner(1.6, 40.0, cfg).choose(
            make_input(maps, swept), np.random.default_rng(seed)
        )

    picks = [first_pick(s) for s in range(8)]
    assert all(p is not None for p in picks)
    again = first_pick(3)
    assert again is not None and np.allclose(again.xy, picks[3].xy)  # type: ignore[union-attr]
    assert {p.best_cell[1] // 50 for p in picks if p is not None} == {0, 1}  # both patches


def test_random_planner_searches_its_region_out_before_the_next() -> None:
    # Two unswept patches 6 m apart, each two cells: the region drawn first keeps the
    # search until nothing is left in it, whatever the later draws.
    maps = room([(5, 20), (5, 21), (34, 80), (34, 81)])
    swept = np.ones(GRID.shape, dtype=bool)
    swept[4:7, 19:23] = swept[33:36, 79:83] = False
    for stay in (True, False):
        sides = []
        for seed in range(6):
            planner = RandomViewpointPlanner(
                1.6, 40.0, SearchConfig(min_new_cells=1, region_stay=stay)
            )
            rng = np.random.default_rng(seed)
            first = planner.choose(make_input(maps, swept), rng)
            second = planner.choose(make_input(maps, swept), rng)
            assert first is not None and second is not None
            sides.append((first.best_cell[1] // 50, second.best_cell[1] // 50))
        if stay:
            assert all(a == b for a, b in sides)
            # Its region swept, the next one.
            done = swept.copy()
            patch = (
                (slice(4, 7), slice(19, 23))
                if sides[-1][0] == 0
                else (slice(33, 36), slice(79, 83))
            )
            done[patch] = True
            nxt = planner.choose(make_input(maps, done), rng)
            assert nxt is not None and nxt.best_cell[1] // 50 != sides[-1][0]
        else:
            assert any(a != b for a, b in sides)  # redrawn each time


def test_bad_input_is_refused() -> None:
    maps = room()
    with pytest.raises(ValueError, match="shape"):
        make_input(maps, np.ones((3, 3), dtype=bool))
    with pytest.raises(ValueError, match="finite"):
        make_input(maps, np.ones(GRID.shape, dtype=bool), primary=np.full(GRID.shape, np.nan))
    with pytest.raises(ConnavError, match="prior"):
        SearchConfig(prior=1.5)


def test_refused_moves_leave_the_lattice() -> None:
    from connav.planning.viewpoints import lattice_of

    maps = room()
    swept = np.ones(GRID.shape, dtype=bool)
    free = make_input(maps, swept)
    blocked = make_input(maps, swept, blocked_moves=frozenset({(4, 4, 5, 4), (5, 4, 4, 4)}))

    def hops_to(inp: SearchInput, xy: tuple[float, float]) -> float:
        lat = lattice_of(inp)
        node = int(np.argmin(np.hypot(*(lat.xy.reshape(-1, 2) - xy).T)))
        return float(lat.hops[node])

    # The robot stands at (1.0, 1.0) = node (4, 4); the move east to (1.25, 1.0) is refused:
    # the way round (north, east, south) takes three moves, and the node beyond it four.
    assert hops_to(free, (1.25, 1.0)) == 1 and hops_to(blocked, (1.25, 1.0)) == 3
    assert hops_to(free, (1.5, 1.0)) == 2 and hops_to(blocked, (1.5, 1.0)) == 4
    assert hops_to(blocked, (1.0, 1.25)) == 1  # other moves are untouched


def test_the_anchor_is_where_the_cells_lie_not_where_the_robot_stands() -> None:
    """Two equal unswept segments, 1.4 m ahead of and behind the robot (which faces the far
    one). By the viewpoint's own distance from the start, looking ahead costs nothing and
    wins; by the cells' distance from the start, the segment near the start goes first."""
    grid = GridSpec(-5.05, -0.05, 0.1, 40, 100)  # x in [-5, 5], y in [0, 4]; start (0, 0)
    occ = np.zeros(grid.shape, dtype=bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    near = np.zeros(grid.shape, dtype=bool)
    far = np.zeros(grid.shape, dtype=bool)
    near[6, 44:57] = True  # y = 0.6 m, x in [-0.6, 0.6]: 0.6 m from the start
    far[34, 44:57] = True  # y = 3.4 m: 3.4 m from the start
    occ |= near | far
    trav = np.zeros(grid.shape, dtype=bool)
    trav[3:-3, 3:-3] = True
    trav &= ~_grow(occ, 2)
    swept = ~(near | far)
    inp = SearchInput(
        grid=grid,
        traversable=trav,
        occupied=occ,
        free=~occ,
        swept=swept,
        primary=np.full(grid.shape, 0.5, dtype=np.float32),
        secondary=np.zeros(grid.shape, dtype=np.float32),
        excluded=np.zeros(grid.shape, dtype=bool),
        robot_xy=np.array([0.0, 2.0]),
        robot_yaw_rad=math.pi / 2,
        step_m=0.25,
    )
    vp = ViewpointPlanner(1.6, 40.0).choose(inp, np.random.default_rng(0))
    assert vp is not None
    assert set(vp.claimed.tolist()) <= set(np.flatnonzero(near).tolist())
    assert vp.best_cell[0] == 6
    assert abs(math.remainder(vp.heading_rad - 1.5 * math.pi, 2 * math.pi)) <= math.radians(45)
    # Without the anchor the robot just looks ahead: no move, no turn.
    plain = ViewpointPlanner(1.6, 40.0, SearchConfig(anchor_weight=0.0)).choose(
        inp, np.random.default_rng(0)
    )
    assert (
        plain is not None and plain.moves == 0 and plain.heading_rad == pytest.approx(math.pi / 2)
    )
    assert set(plain.claimed.tolist()) <= set(np.flatnonzero(far).tolist())


def test_cones_on_the_grid_and_across_its_edge_agree() -> None:
    """The cone takes a shortcut when every cone of a batch lies on the grid; padding the
    grid with unknown space must not change what any cone sees."""
    rng = np.random.default_rng(3)
    value = np.where(rng.random(GRID.shape) < 0.5, 0.5, 0.0).astype(np.float32)
    occupied = rng.random(GRID.shape) < 0.05
    secondary = rng.random(GRID.shape).astype(np.float32)
    cells = np.array([[20, 50], [5, 3], [35, 90], [20, 20]])  # the last three near an edge
    planner = ViewpointPlanner(1.6, 40.0)
    edge = planner.sweep(cells, value, secondary, occupied, 0.1)
    pad = 20
    big = ViewpointPlanner(1.6, 40.0).sweep(
        cells + pad,
        np.pad(value, pad),
        np.pad(secondary, pad),
        np.pad(occupied, pad, constant_values=True),  # beyond the edge: as if blocked
        0.1,
    )
    for name in ("vmax", "smax", "count"):
        np.testing.assert_array_equal(getattr(big, name), getattr(edge, name))
    np.testing.assert_array_equal(big.pos, edge.pos)
    cols = GRID.cols + 2 * pad
    r, c = np.divmod(big.flat[big.pos], cols)
    np.testing.assert_array_equal((r - pad) * GRID.cols + (c - pad), edge.flat[edge.pos])


def _two_boxes() -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The room with two 0.2 m boxes, west at (2.0, 2.0) and east at (8.0, 2.0), every cell
    swept but theirs: two views of the prior alone, 3 m either side of (5.0, 2.0)."""
    west = [(20, 20), (20, 21), (21, 20), (21, 21)]
    east = [(20, 80), (20, 81), (21, 80), (21, 81)]
    maps = room(west + east)
    swept = np.ones(GRID.shape, dtype=bool)
    for r, c in west + east:
        swept[r, c] = False
    return maps, swept


def test_views_of_the_prior_look_near_the_anchor_first() -> None:
    maps, swept = _two_boxes()
    planner = ViewpointPlanner(1.6, 40.0, SearchConfig(min_new_cells=1))
    rng = np.random.default_rng(0)
    here = np.array([5.0, 2.0])

    def chosen(anchor: tuple[float, float] | None) -> Viewpoint:
        vp = planner.choose(make_input(maps, swept, robot_xy=here, anchor_xy=anchor), rng)
        assert vp is not None
        return vp

    # As far to drive either way: the start (the map origin) is nearer the west box.
    assert chosen(None).xy[0] < 5.0
    assert chosen((9.0, 2.0)).xy[0] > 5.0
    assert chosen((1.0, 2.0)).xy[0] < 5.0
    # An anchor at the origin is the start itself: the same viewpoint.
    a, b = chosen(None), chosen((0.0, 0.0))
    assert np.array_equal(a.xy, b.xy) and a.heading_rad == b.heading_rad


def test_views_of_evidence_ignore_the_anchor() -> None:
    """A 6 m shelf (y 2.0-2.1, x 2.0-8.0) holds evidence all along, and every view of it is
    worth the same: the cost decides, and it measures from the start, whatever the anchor."""
    cells = [(r, c) for r in (20, 21) for c in range(20, 81)]
    maps = room(cells)
    swept = np.ones(GRID.shape, dtype=bool)
    primary = np.full(GRID.shape, 0.5, dtype=np.float32)
    for r, c in cells:
        swept[r, c] = False
        primary[r, c] = 0.9
    planner = ViewpointPlanner(1.6, 40.0, SearchConfig(min_new_cells=1, anchor_weight=4.0))
    rng = np.random.default_rng(0)
    here = np.array([5.0, 1.0])

    def chosen(anchor: tuple[float, float] | None) -> Viewpoint:
        inp = make_input(maps, swept, robot_xy=here, primary=primary, anchor_xy=anchor)
        vp = planner.choose(inp, rng)
        assert vp is not None and vp.value == pytest.approx(0.9)
        return vp

    plain, pulled = chosen(None), chosen((9.0, 2.0))
    assert plain.xy[0] < 5.0  # towards the start's end of the shelf
    assert np.array_equal(plain.xy, pulled.xy) and plain.heading_rad == pulled.heading_rad


def test_bad_anchors_are_refused() -> None:
    maps, swept = _two_boxes()
    for bad in ((math.nan, 0.0), (1.0, 2.0, 3.0), (math.inf, 1.0)):
        with pytest.raises(ValueError, match="anchor_xy"):
            make_input(maps, swept, anchor_xy=bad)
    with pytest.raises(ConnavError, match="unknown anchor 'peak'"):
        SearchConfig(anchor="peak")


def test_the_students_anchor_is_the_best_unswept_teacher_cell() -> None:
    """``SearchStudent._anchor`` on hand-set maps: the aligned copies' best cell above the
    prior that is not swept (excluded or not), None with ``anchor="start"``, without an
    alignment, or once every cell above the prior is swept."""
    import types

    from connav.agent import AgentConfig
    from connav.search_student import SearchStudent

    a = np.full(GRID.shape, 0.5, dtype=np.float32)
    b = np.full(GRID.shape, 0.5, dtype=np.float32)
    a[10, 30] = 0.8  # cell centre (3.0, 1.0)
    b[25, 60] = 0.9  # (6.0, 2.5), the best
    swept = np.zeros(GRID.shape, dtype=bool)
    fake = types.SimpleNamespace(
        config=AgentConfig(search=SearchConfig(anchor="teacher")),
        teacher_aligned=[a, b],
        coverage=types.SimpleNamespace(swept=swept),
        grid=GRID,
    )
    assert SearchStudent._anchor(fake) == pytest.approx((6.0, 2.5))  # type: ignore[arg-type]
    swept[25, 60] = True
    assert SearchStudent._anchor(fake) == pytest.approx((3.0, 1.0))  # type: ignore[arg-type]
    swept[10, 30] = True
    assert SearchStudent._anchor(fake) is None  # type: ignore[arg-type]
    swept[:] = False
    fake.teacher_aligned = []
    assert SearchStudent._anchor(fake) is None  # type: ignore[arg-type]
    fake.teacher_aligned = [a, b]
    assert AgentConfig().search.anchor == "teacher"  # the default
    fake.config = AgentConfig(search=SearchConfig(anchor="start"))
    assert SearchStudent._anchor(fake) is None  # type: ignore[arg-type]


def test_the_students_anchor_takes_the_best_hypothesis_of_equal_peaks() -> None:
    """Five copies of one capped peak tie; the anchor is the top hypothesis's peak, as the
    primary channel ranks them, not whichever copy's peak comes first in row order (the
    second copy's here, row 5 against row 30)."""
    import types

    from connav.agent import AgentConfig
    from connav.search_student import RANK_DISCOUNT, SearchStudent, ranked_copies

    first = np.full(GRID.shape, 0.5, dtype=np.float32)
    second = np.full(GRID.shape, 0.5, dtype=np.float32)
    first[30, 20] = 1.0  # (2.0, 3.0): the top hypothesis's peak
    second[5, 70] = 1.0  # (7.0, 0.5): the same value, earlier in row order
    fake = types.SimpleNamespace(
        config=AgentConfig(),
        teacher_aligned=[first, second],
        coverage=types.SimpleNamespace(swept=np.zeros(GRID.shape, dtype=bool)),
        grid=GRID,
    )
    assert SearchStudent._anchor(fake) == pytest.approx((2.0, 3.0))  # type: ignore[arg-type]
    fake.teacher_aligned = [second, first]
    assert SearchStudent._anchor(fake) == pytest.approx((7.0, 0.5))  # type: ignore[arg-type]
    # The discount: rank k's copy times 1 - k / 1000, the top copy untouched.
    ranked = ranked_copies([first, second, second])
    assert ranked[0] is not first and np.array_equal(ranked[0], first)
    assert ranked[2][5, 70] == pytest.approx(1.0 - 2 * RANK_DISCOUNT)
    assert RANK_DISCOUNT == 1e-3


def _wall_with_a_door() -> dict[str, np.ndarray]:
    """The room split along y = 2.0 (row 20) by a wall from its west end to x = 8.9: the one
    way between the halves is the 1 m door at its east end (x 9.0-9.8). The robot's half
    (south, rows 1-19) is mapped; the north half is unknown."""
    maps = room([(20, c) for c in range(90)])
    north = np.zeros(GRID.shape, dtype=bool)
    north[21:-1, 1:-1] = True
    maps["free"] = maps["free"] & ~north
    maps["traversable"] = maps["traversable"] & ~north & (np.indices(GRID.shape)[0] < 18)
    return maps


def test_the_route_from_an_anchor_goes_through_the_door() -> None:
    """``_route_moves`` by hand: from the anchor at (1.0, 3.0) (cell (30, 10), unknown space
    north of the wall) to the cell (10, 10) straight south of it, the 8-connected way runs
    through the door's west edge, cell (20, 90): twice 70 straight and 10 diagonal cells. A
    wall cell is its nearest open neighbour's distance and the step to it, and no cell is
    nearer by the route than by the straight line."""
    from connav.planning.viewpoints import _route_moves

    maps = _wall_with_a_door()
    swept = np.ones(GRID.shape, dtype=bool)
    inp = make_input(maps, swept)
    moves = _route_moves(inp, (1.0, 3.0))
    per_cell = 0.1 / 0.25  # moves per cell
    leg = 70 + 10 * math.sqrt(2)
    assert moves[30, 10] == pytest.approx(0.0)
    assert moves[10, 10] == pytest.approx(2 * leg * per_cell, rel=1e-6)
    assert moves[30, 50] == pytest.approx(40 * per_cell, rel=1e-6)  # the same side: a line
    # The wall cell (20, 50) from the north, where the anchor is: 9 diagonal cells and 30
    # straight to its open neighbour (21, 49), and a diagonal step onto the wall.
    assert moves[20, 50] == pytest.approx((30 + 10 * math.sqrt(2)) * per_cell, rel=1e-6)
    rc = np.indices(GRID.shape)
    straight = np.hypot(rc[0] - 30, rc[1] - 10) * per_cell
    assert np.all(moves >= straight - 1e-4)


def test_a_route_anchor_explores_by_the_door_a_straight_one_by_the_wall() -> None:
    """Two unswept boxes in the robot's (south) half: one against the wall, 1.2 m straight
    south of the anchor (north of the wall), one by the door. From the robot, as far to
    drive either way, a straight-line anchor picks the box against the wall; the route
    anchor the box by the door, the way to the anchor."""
    maps = _wall_with_a_door()
    west = [(17, 10), (17, 11), (18, 10), (18, 11)]  # (1.0, 1.7), behind the wall from it
    east = [(10, 94), (10, 95), (11, 94), (11, 95)]  # (9.4, 1.0), beside the door
    for r, c in west + east:
        maps["occupied"][r, c] = True
        maps["free"][r, c] = False
    maps["traversable"] &= ~_grow(maps["occupied"], 2)
    swept = np.ones(GRID.shape, dtype=bool)
    for r, c in west + east:
        swept[r, c] = False
    rng = np.random.default_rng(0)
    here = np.array([5.25, 1.0])

    def chosen(distance: str) -> Viewpoint:
        cfg = SearchConfig(min_new_cells=1, anchor_weight=4.0, anchor_distance=distance)
        inp = make_input(maps, swept, robot_xy=here, anchor_xy=(1.0, 3.0))
        vp = ViewpointPlanner(1.6, 40.0, cfg).choose(inp, rng)
        assert vp is not None
        return vp

    by_line, by_route = chosen("straight"), chosen("route")
    west_flat = {r * GRID.cols + c for r, c in west}
    east_flat = {r * GRID.cols + c for r, c in east}
    assert set(by_line.claimed.tolist()) & west_flat and by_line.xy[0] < 5.0
    assert set(by_route.claimed.tolist()) & east_flat and by_route.xy[0] > 5.0
    with pytest.raises(ConnavError, match="unknown anchor_distance 'manhattan'"):
        SearchConfig(anchor_distance="manhattan")
