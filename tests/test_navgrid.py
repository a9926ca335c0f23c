"""Tests for connav.world.navgrid: inflation, components, geodesics on hand-made grids (checked
against hand computation and an independent Dijkstra), and traversability from meshes."""

from __future__ import annotations

import heapq
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy import ndimage

from conftest import PARTITION_X, PARTITION_Y, World, box_mesh
from connav.config import RobotConfig
from connav.errors import ConnavError
from connav.geometry import SE2, GridSpec
from connav.world.navgrid import NavGrid
from connav.world.scene import Scene, SceneObject

RES = 0.1
# The 16-neighbourhood's worst ratio to the Euclidean length: halfway between the directions
# of (1, 0) and (2, 1), 1 / cos(atan(1/2) / 2) = 1.02749.
ANY_BOUND = 1.0 / math.cos(math.atan(0.5) / 2)


def open_grid(rows: int, cols: int, res: float = RES) -> NavGrid:
    free = np.ones((rows, cols), dtype=bool)
    return NavGrid.from_masks(GridSpec(0.0, 0.0, res, rows, cols), free, ~free, 0.0)


def grid_from(free: np.ndarray, radius_m: float = 0.0, res: float = RES) -> NavGrid:
    free = np.asarray(free, dtype=bool)
    g = GridSpec(0.0, 0.0, res, free.shape[0], free.shape[1])
    return NavGrid.from_masks(g, free, ~free, radius_m)


def dist_cells(nav: NavGrid, a: tuple[int, int], b: tuple[int, int], conn: str) -> float:
    """Geodesic between two cells, in cells."""
    return float(nav.distance_field_cells(np.array([a]), conn)[b]) / nav.grid.resolution_m


@pytest.fixture(scope="module")
def open20() -> NavGrid:
    return open_grid(20, 20)


# ---------------------------------------------------------------- open space


def test_four_connected_is_manhattan(open20: NavGrid) -> None:
    d = open20.distance_field_cells(np.array([[3, 4]]), "4")
    r, c = np.mgrid[0:20, 0:20]
    np.testing.assert_allclose(d, (np.abs(r - 3) + np.abs(c - 4)) * RES, atol=1e-9)


@pytest.mark.parametrize(
    ("b", "expect"),
    [
        ((0, 5), 5.0),
        ((1, 1), math.sqrt(2)),
        ((1, 2), math.sqrt(5)),
        ((2, 1), math.sqrt(5)),
        ((3, 3), 3 * math.sqrt(2)),
        ((2, 4), 2 * math.sqrt(5)),
        ((1, 4), math.sqrt(5) + 2),  # one knight move and two straight ones
        ((5, 6), 4 * math.sqrt(2) + math.sqrt(5)),
    ],
)
def test_any_angle_by_hand(open20: NavGrid, b: tuple[int, int], expect: float) -> None:
    assert dist_cells(open20, (0, 0), b, "any") == pytest.approx(expect, abs=1e-9)
    # Symmetric, and the same from any corner.
    assert dist_cells(open20, b, (0, 0), "any") == pytest.approx(expect, abs=1e-9)
    assert dist_cells(open20, (19, 19), (19 - b[0], 19 - b[1]), "any") == pytest.approx(expect)


cell20 = st.tuples(st.integers(0, 19), st.integers(0, 19))


@settings(max_examples=100, deadline=None)
@given(a=cell20, b=cell20)
def test_any_angle_close_to_euclidean(
    open20: NavGrid, a: tuple[int, int], b: tuple[int, int]
) -> None:
    euclid = math.dist(a, b)
    d = dist_cells(open20, a, b, "any")
    assert euclid - 1e-9 <= d <= ANY_BOUND * euclid + 1e-9
    assert dist_cells(open20, a, b, "4") == pytest.approx(abs(a[0] - b[0]) + abs(a[1] - b[1]))
    # World-coordinate entry points agree with cell ones.
    xy = open20.grid.cell_to_world(np.array([a, b]))
    assert open20.geodesic_m(xy[0], xy[1], "any") == pytest.approx(d * RES)


def test_any_angle_within_documented_2_75_percent(open20: NavGrid) -> None:
    # The worst direction of the 16-neighbourhood, 4 cells by 1: (2 + √5) / √17 = 1.0274.
    d = dist_cells(open20, (0, 0), (1, 4), "any")
    assert d == pytest.approx(2 + math.sqrt(5))
    assert d <= 1.0275 * math.sqrt(17)


# ---------------------------------------------------------------- obstacles


def test_wall_with_gap_forces_the_detour() -> None:
    # 11 × 11 cells, a wall down column 5 with a one-cell gap at row 0.
    free = np.ones((11, 11), dtype=bool)
    free[1:, 5] = False
    nav = grid_from(free)
    a, b = (5, 2), (5, 8)
    # 4-connected: 5 up, 3 across to the gap, 3 on, 5 down.
    assert dist_cells(nav, a, b, "4") == pytest.approx(16.0)
    # Any-angle: the gap cell can only be entered straight along row 0 or by the knight move
    # from (1, 3) (which passes (1, 4) and (0, 4)). Either way each half costs
    # 2·√5 + 2 (two knight moves and two straight ones).
    assert dist_cells(nav, a, b, "any") == pytest.approx(4 * math.sqrt(5) + 4)
    # Without the wall both are direct.
    assert dist_cells(open_grid(11, 11), a, b, "4") == pytest.approx(6.0)
    assert dist_cells(open_grid(11, 11), a, b, "any") == pytest.approx(6.0)
    # Close the gap: the halves are cut apart (only one is kept as traversable).
    free[0, 5] = False
    assert math.isinf(dist_cells(grid_from(free), a, b, "any"))


def test_diagonal_does_not_cut_a_corner() -> None:
    free = np.array([[True, False], [True, True]])  # (row 0, col 1) blocked
    nav = grid_from(free)
    assert dist_cells(nav, (0, 0), (1, 1), "any") == pytest.approx(2.0)  # not √2
    assert dist_cells(grid_from(np.ones((2, 2), bool)), (0, 0), (1, 1), "any") == pytest.approx(
        math.sqrt(2)
    )


def test_knight_move_does_not_cut_a_corner() -> None:
    free = np.array([[True, False, True], [True, True, True]])
    nav = grid_from(free)
    # The knight move (0,0) -> (1,2) would pass through the blocked (0,1): 3 straight moves.
    assert dist_cells(nav, (0, 0), (1, 2), "any") == pytest.approx(3.0)  # not √5
    # Along the top row every shortcut round (0, 1) passes through it: down, two along the
    # bottom row and up again.
    assert dist_cells(nav, (0, 0), (0, 2), "any") == pytest.approx(4.0)
    free2 = np.array([[True, True, True], [True, False, True]])  # (1,1) blocked
    assert dist_cells(grid_from(free2), (0, 0), (1, 2), "any") == pytest.approx(3.0)


def _touched(dr: int, dc: int) -> list[tuple[int, int]]:
    """Offsets of the cells whose closed squares the segment between the centres of cell
    (0, 0) and cell (dr, dc) meets (Liang–Barsky clipping)."""
    p0 = np.array([0.5, 0.5])
    d = np.array([dr, dc], dtype=float)
    out = []
    for r in range(min(0, dr), max(0, dr) + 1):
        for c in range(min(0, dc), max(0, dc) + 1):
            lo, hi = 0.0, 1.0
            for k, (a, b) in enumerate(((r, r + 1), (c, c + 1))):
                if d[k] == 0:
                    if not a <= p0[k] <= b:
                        lo, hi = 1.0, 0.0
                    continue
                t0, t1 = sorted(((a - p0[k]) / d[k], (b - p0[k]) / d[k]))
                lo, hi = max(lo, t0), min(hi, t1)
            if lo <= hi + 1e-12:
                out.append((r, c))
    return out


MOVES16 = [
    (dr, dc)
    for dr in range(-2, 3)
    for dc in range(-2, 3)
    if (dr, dc) != (0, 0) and math.gcd(dr, dc) == 1 and abs(dr) + abs(dc) <= 3
]


def _reference_any(trav: np.ndarray, source: tuple[int, int]) -> np.ndarray:
    """Dijkstra over the 16-neighbourhood, a move allowed when every cell it touches is
    traversable."""
    rows, cols = trav.shape
    touched = {m: _touched(*m) for m in MOVES16}
    dist = np.full(trav.shape, np.inf)
    dist[source] = 0.0
    heap = [(0.0, source)]
    while heap:
        d0, (r, c) = heapq.heappop(heap)
        if d0 > dist[r, c]:
            continue
        for (dr, dc), cells in touched.items():
            ok = all(
                0 <= r + a < rows and 0 <= c + b < cols and trav[r + a, c + b] for a, b in cells
            )
            if ok:
                nd = d0 + math.hypot(dr, dc)
                if nd < dist[r + dr, c + dc] - 1e-12:
                    dist[r + dr, c + dc] = nd
                    heapq.heappush(heap, (nd, (r + dr, c + dc)))
    return dist


def test_reference_touched_cells() -> None:
    # The reference itself, by hand: a diagonal touches both side cells at its midpoint, a
    # knight move crosses two cells, a straight move none.
    assert sorted(_touched(1, 1)) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert sorted(_touched(1, 2)) == [(0, 0), (0, 1), (1, 1), (1, 2)]
    assert sorted(_touched(-2, 1)) == [(-2, 1), (-1, 0), (-1, 1), (0, 0)]
    assert sorted(_touched(0, -1)) == [(0, -1), (0, 0)]
    assert len(MOVES16) == 16


@settings(max_examples=60, deadline=None)
@given(
    free=hnp.arrays(bool, (7, 9), elements=st.integers(0, 9).map(lambda k: k < 7)),
    pick=st.integers(0, 10**6),
)
def test_any_angle_matches_reference_dijkstra(free: np.ndarray, pick: int) -> None:
    nav = grid_from(free)
    trav = nav.traversable
    cells = np.argwhere(trav)
    if len(cells) == 0:
        return
    src = (int(cells[pick % len(cells)][0]), int(cells[pick % len(cells)][1]))
    got = nav.distance_field_cells(np.array([src]), "any") / RES
    want = _reference_any(trav, src)
    np.testing.assert_allclose(got, want, atol=1e-9)
    # And every finite distance is at least the straight line.
    r, c = np.mgrid[0:7, 0:9]
    euclid = np.hypot(r - src[0], c - src[1])
    assert np.all(got[np.isfinite(got)] >= euclid[np.isfinite(got)] - 1e-9)


# ---------------------------------------------------------------- masks


def test_radius_inflation_removes_cells_within_the_radius() -> None:
    free = np.ones((15, 15), dtype=bool)
    free[7, 7] = False
    nav = grid_from(free, radius_m=0.25)  # 2.5 cells, plus half a cell: 3.0
    i, j = np.mgrid[0:15, 0:15]
    near_obstacle = np.hypot(i - 7, j - 7) <= 3.0
    # Cells beyond the grid are unknown: within 3 cells of the edge is out too.
    near_edge = np.minimum.reduce([i + 1, j + 1, 15 - i, 15 - j]) <= 3.0
    np.testing.assert_array_equal(nav.traversable, ~near_obstacle & ~near_edge)
    assert not nav.traversable[7, 10] and nav.traversable[7, 11]  # 3.0 vs 4.0 cells
    assert not nav.traversable[9, 9] and nav.traversable[9, 10]  # √8 vs √13 cells
    assert not nav.traversable[2, 7] and nav.traversable[3, 7]  # 3 vs 4 from the edge
    # The masks given are kept as they are.
    np.testing.assert_array_equal(nav.free_floor, free)
    np.testing.assert_array_equal(nav.obstacle, ~free)
    assert nav.robot_radius_m == 0.25


@settings(max_examples=30, deadline=None)
@given(
    free=hnp.arrays(bool, (12, 12), elements=st.integers(0, 9).map(lambda k: k < 8)),
    radius=st.sampled_from([0.0, 0.05, 0.1, 0.15, 0.18, 0.25]),
)
def test_traversable_is_clear_of_every_non_free_cell(free: np.ndarray, radius: float) -> None:
    nav = grid_from(free, radius_m=radius)
    # Independent route: distance from each cell centre to the nearest non-free cell centre,
    # with a ring of unknown cells around the grid.
    padded = np.pad(free, 1, constant_values=False)
    clearance = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * RES
    # The robot's centre may be anywhere in its cell: half a cell more than the radius.
    candidates = free & (clearance > radius + RES / 2 + 1e-9)
    assert not np.any(nav.traversable & ~candidates)
    labels, n = ndimage.label(candidates)
    if n == 0:
        assert not nav.traversable.any()
        return
    sizes = np.bincount(labels.ravel())[1:]
    assert nav.traversable.sum() == sizes.max()
    assert len(np.unique(labels[nav.traversable])) == 1


def test_largest_component_is_kept() -> None:
    free = np.zeros((6, 10), dtype=bool)
    free[:, :5] = True  # 30 cells
    free[1:4, 7:9] = True  # 6 cells, walled off
    nav = grid_from(free)
    expect = np.zeros_like(free)
    expect[:, :5] = True
    np.testing.assert_array_equal(nav.traversable, expect)
    assert nav.free_floor[2, 8]  # still free floor, just not reachable
    assert math.isinf(nav.geodesic_m(np.array([0.05, 0.05]), np.array([0.85, 0.25])))


def test_from_masks_refuses_wrong_shapes() -> None:
    g = GridSpec(0.0, 0.0, RES, 4, 5)
    with pytest.raises(ValueError, match="masks must have the grid's shape"):
        NavGrid.from_masks(g, np.ones((5, 4), bool), np.zeros((4, 5), bool), 0.0)


def test_unknown_connectivity(open20: NavGrid) -> None:
    with pytest.raises(ConnavError, match="connectivity must be '4' or 'any'"):
        open20.distance_field(np.array([0.5, 0.5]), "8")


def test_distance_field_from_several_sources(open20: NavGrid) -> None:
    d = open20.distance_field(np.array([[0.05, 0.05], [1.95, 1.95]]), "4")
    r, c = np.mgrid[0:20, 0:20]
    np.testing.assert_allclose(d, np.minimum(r + c, (19 - r) + (19 - c)) * RES, atol=1e-9)
    # Sources off the grid are ignored; none left means unreachable everywhere.
    assert np.all(np.isinf(open20.distance_field(np.array([[50.0, 50.0]]))))


def test_segment_clear() -> None:
    free = np.ones((10, 10), dtype=bool)
    free[:, 5] = False
    nav = grid_from(free)
    assert nav.segment_clear(np.array([0.15, 0.15]), np.array([0.45, 0.85]))
    assert not nav.segment_clear(np.array([0.15, 0.15]), np.array([0.75, 0.15]))
    assert not nav.segment_clear(np.array([0.15, 0.15]), np.array([-0.2, 0.15]))  # off grid


# ---------------------------------------------------------------- from a scene


def at(nav: NavGrid, x: float, y: float) -> tuple[bool, bool, bool]:
    r, c = nav.grid.world_to_cell(np.array([[x, y]]))[0]
    return bool(nav.free_floor[r, c]), bool(nav.obstacle[r, c]), bool(nav.traversable[r, c])


FREE, OBSTACLE, OUTSIDE = (True, False), (False, True), (False, False)


def test_from_scene_grid_covers_the_scene(tiny: World) -> None:
    g = tiny.nav.grid
    assert g.resolution_m == RES
    assert g.extent_m == pytest.approx((-0.1, 8.1, -0.1, 4.1))
    assert g.shape == (42, 82)


@pytest.mark.parametrize(
    ("x", "y", "kind"),
    [
        (2.05, 2.55, FREE),  # open floor
        (1.05, 3.05, FREE),
        (6.05, 0.55, FREE),
        (0.05, 2.05, OBSTACLE),  # inside the solid west wall
        (2.05, 0.05, OBSTACLE),  # south wall
        (7.95, 1.55, OBSTACLE),  # east wall
        (3.05, 1.05, OBSTACLE),  # the pillar
        (6.85, 3.25, OBSTACLE),  # under the table top at 0.7 m
        (6.55, 2.95, OBSTACLE),  # its corner
        (-0.05, 2.05, OUTSIDE),  # the grid's margin, past the floor
        (8.05, 2.05, OUTSIDE),
        (4.05, 4.05, OUTSIDE),
    ],
)
def test_from_scene_cells(tiny: World, x: float, y: float, kind: tuple[bool, bool]) -> None:
    free, obstacle, trav = at(tiny.nav, x, y)
    assert (free, obstacle) == kind
    assert trav == (kind == FREE)


def test_zero_thickness_wall_is_an_obstacle(tiny: World) -> None:
    nav = tiny.nav
    y0, y1 = PARTITION_Y
    ys = np.arange(y0 + 0.15, y1 - 0.1, RES)
    col = int(nav.grid.world_to_cell(np.array([[PARTITION_X, 1.0]]))[0, 1])
    rows = nav.grid.world_to_cell(np.c_[np.full(len(ys), PARTITION_X), ys])[:, 0]
    assert np.all(nav.obstacle[rows, col]) and not np.any(nav.free_floor[rows, col])
    # Only the cells the quad passes through: both neighbours are free floor.
    assert np.all(nav.free_floor[rows, col - 1]) and np.all(nav.free_floor[rows, col + 1])
    # Past its end (the gap up to the north wall) the floor is free.
    assert at(nav, 4.05, 3.05) == (True, False, True)
    # The wall cannot be crossed: from one side to the other goes round through the gap.
    a, b = np.array([3.75, 1.05]), np.array([4.35, 1.05])
    assert not nav.segment_clear(a, b)
    d4, dany = nav.geodesic_m(a, b, "4"), nav.geodesic_m(a, b, "any")
    assert math.isfinite(d4) and math.isfinite(dany)
    # Up past y = 2.5 and back down, and 0.6 m across.
    assert d4 >= 2 * (y1 - 1.05) + 0.6 - 1e-9
    assert dany >= 2 * math.hypot(y1 - 1.05, 0.3) - 1e-9


def test_from_scene_traversable_keeps_the_robot_clear(tiny: World) -> None:
    nav = tiny.nav
    assert not np.any(nav.traversable & ~nav.free_floor)
    assert not np.any(nav.free_floor & nav.obstacle)
    padded = np.pad(nav.free_floor, 1, constant_values=False)
    clearance = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * RES
    assert np.all(clearance[nav.traversable] > RobotConfig().radius_m)
    # Both halves of the room are one component.
    assert at(nav, 1.05, 1.05)[2] and at(nav, 6.05, 1.05)[2]
    assert math.isfinite(nav.geodesic_m(np.array([1.05, 1.05]), np.array([6.05, 1.05])))


def test_from_scene_height_band() -> None:
    """A shelf above the robot's height and a rug below obstacle_min_z do not block."""
    s = Scene(
        meshes={
            "floor": box_mesh((0, 0, -0.02), (3, 3, 0)),
            "shelf": box_mesh((0.5, 0.5, 1.2), (1.5, 1.5, 1.5)),
            "rug": box_mesh((1.5, 1.5, 0.0), (2.5, 2.5, 0.03)),
            "stool": box_mesh((0.4, 2.2, 0.0), (0.8, 2.6, 0.3)),
        },
        objects=[],
    )
    nav = NavGrid.from_scene(s, RobotConfig(), RES)
    assert at(nav, 1.05, 1.05)[:2] == FREE  # under the shelf
    assert at(nav, 2.05, 2.05)[:2] == FREE  # on the rug
    assert at(nav, 0.55, 2.45)[:2] == OBSTACLE  # the stool
    # The border of the floor is outside knowledge: the radius keeps the robot off it.
    assert at(nav, 0.05, 1.55) == (True, False, False)
    assert at(nav, 1.55, 1.55)[2]


def test_check_pose_and_check_inside(tiny: World) -> None:
    nav = tiny.nav
    ok = SE2(2.05, 2.55, 1.0)
    nav.check_inside(ok)
    nav.check_pose(ok)
    for far in (SE2(-5.0, 2.0), SE2(2.0, 9.0), SE2(8.2, 2.0)):
        with pytest.raises(ConnavError, match="outside the house"):
            nav.check_inside(far)
        with pytest.raises(ConnavError, match="outside the house"):
            nav.check_pose(far)
    margin = SE2(-0.05, 2.05)  # on the grid, but no floor
    with pytest.raises(ConnavError, match="outside the house"):
        nav.check_pose(margin)
    for wall in (SE2(0.05, 2.05), SE2(PARTITION_X, 1.05), SE2(3.05, 1.05)):
        with pytest.raises(ConnavError, match="inside a wall or object"):
            nav.check_inside(wall)
        with pytest.raises(ConnavError, match="inside a wall or object"):
            nav.check_pose(wall)
    close = SE2(0.25, 2.05)  # free floor, 0.15 m from the west wall
    nav.check_inside(close)
    with pytest.raises(ConnavError, match=r"not on free floor .*0\.18 m"):
        nav.check_pose(close)


def test_sample_free_pose(tiny: World) -> None:
    nav = tiny.nav
    for seed in range(5):
        a = nav.sample_free_pose(np.random.default_rng(seed))
        b = nav.sample_free_pose(np.random.default_rng(seed))
        assert a == b
    rng = np.random.default_rng(11)
    poses = [nav.sample_free_pose(rng) for _ in range(200)]
    xy = np.array([p.xy for p in poses])
    assert np.all(nav.is_traversable(xy))
    # Cell centres, yaw in [-pi, pi).
    centres = nav.grid.cell_to_world(nav.grid.world_to_cell(xy))
    np.testing.assert_allclose(xy, centres, atol=1e-9)
    yaws = np.array([p.yaw_rad for p in poses])
    assert np.all((yaws >= -math.pi) & (yaws < math.pi))
    assert len({(p.x_m, p.y_m) for p in poses}) > 150
    for p in poses[:20]:
        nav.check_pose(p)


def test_sample_free_pose_needs_a_traversable_cell() -> None:
    nav = grid_from(np.zeros((3, 3), dtype=bool))
    with pytest.raises(ConnavError, match="no traversable cell"):
        nav.sample_free_pose(np.random.default_rng(0))


def test_visible_objects(tiny: World) -> None:
    pillar = tiny.scene.object(2)
    ghost = SceneObject(9, "ghost", "ghost", 7.95, 2.0, 0.0, 0.0, (7.9, 1.9, 0.0), (8.0, 2.1, 0.5))
    vis = tiny.nav.visible_objects(tiny.renderer, [pillar, ghost], 0.75)
    assert vis.tolist() == [True, False]
