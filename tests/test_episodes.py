"""Episodes of the two scenarios (``connav.data.episodes``) on generated house 0, and the path
helpers on hand-made grids.

The episodes of the first five targets are built once per module (about 0.4 s each).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from connav.data.episodes import (
    SCENARIOS,
    Episode,
    any_angle_path,
    detectable_cells,
    make_episode,
    resample_path,
)
from connav.errors import ConnavError
from connav.geometry import GridSpec, wrap_angle
from connav.world.navgrid import _MOVES, NavGrid, move_passes

N_TARGETS = 5
STEP = 0.25  # RobotConfig().step_m


@pytest.fixture(scope="module")
def episodes(house) -> dict[tuple[int, str], Episode]:  # type: ignore[no-untyped-def]
    out = {}
    for obj in house.scene.targets[:N_TARGETS]:
        for sc in SCENARIOS:
            out[(obj.id, sc)] = make_episode(
                house.scene, house.nav, house.renderer, obj.id, sc, 0, house.config
            )
    return out


def on_cell_centre(grid: GridSpec, xy: np.ndarray) -> bool:
    centre = grid.cell_to_world(grid.world_to_cell(xy[None]))[0]
    return bool(np.allclose(centre, xy, atol=1e-9))


def sees(renderer, eye_xy: np.ndarray, height_m: float, target) -> bool:  # type: ignore[no-untyped-def]
    """A ray at camera height from ``eye_xy`` towards the target's centre hits the target."""
    eye = np.array([eye_xy[0], eye_xy[1], height_m])
    v = target.centre - eye
    hits = renderer.cast(eye[None], (v / np.linalg.norm(v))[None])
    return bool(hits.hit[0] and renderer.face_object[hits.face[0]] == target.id)


# ---------------------------------------------------------------------- episode properties
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_student_start(house, episodes, scenario: str) -> None:  # type: ignore[no-untyped-def]
    nav = house.nav
    for obj in house.scene.targets[:N_TARGETS]:
        ep = episodes[(obj.id, scenario)]
        assert ep.scenario == scenario and ep.target_id == obj.id and ep.seed == 0
        s = ep.student_start
        assert nav.is_traversable(s.xy[None])[0]
        assert on_cell_centre(nav.grid, s.xy)
        # The ring is on cell centres, so the 0.1 m tolerance holds exactly.
        assert abs(np.hypot(*(s.xy - obj.centre[:2])) - 3.2) <= 0.1 + 1e-9
        assert abs(math.remainder(s.yaw_rad, math.pi / 2)) < 1e-9
        rc = nav.grid.world_to_cell(s.xy[None])[0]
        assert len(ep.goal_cells) > 0
        assert not np.any(np.all(ep.goal_cells == rc, axis=1)), "starts already detecting it"
        # ... and the goal region is reachable from it under the four moves.
        assert np.isfinite(nav.distance_field_cells(ep.goal_cells, "4")[rc[0], rc[1]])


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_teacher_start_sees_the_target(house, episodes, scenario: str) -> None:  # type: ignore[no-untyped-def]
    nav, cfg = house.nav, house.config
    for obj in house.scene.targets[:N_TARGETS]:
        t = episodes[(obj.id, scenario)].teacher_start
        assert nav.is_traversable(t.xy[None])[0] and on_cell_centre(nav.grid, t.xy)
        d = float(np.hypot(*(t.xy - obj.centre[:2])))
        assert 1.0 - 1e-9 <= d <= 3.2 + 1e-9
        assert sees(house.renderer, t.xy, cfg.camera.height_m, obj)
        bearing = math.atan2(obj.centre[1] - t.y_m, obj.centre[0] - t.x_m)
        assert abs(float(wrap_angle(t.yaw_rad - bearing))) <= math.radians(20.0) + 1e-9


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_teacher_goal(house, episodes, scenario: str) -> None:  # type: ignore[no-untyped-def]
    nav = house.nav
    for obj in house.scene.targets[:N_TARGETS]:
        ep = episodes[(obj.id, scenario)]
        if scenario == "start_goal":
            assert ep.teacher_goal.x_m == ep.student_start.x_m
            assert ep.teacher_goal.y_m == ep.student_start.y_m
        else:
            assert nav.is_traversable(ep.teacher_goal.xy[None])[0]
            far = nav.distance_field(ep.teacher_start.xy[None], "any")
            rc = nav.grid.world_to_cell(ep.teacher_goal.xy[None])[0]
            assert far[rc[0], rc[1]] >= 5.0


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_teacher_path_runs_from_start_to_goal(house, episodes, scenario: str) -> None:  # type: ignore[no-untyped-def]
    for obj in house.scene.targets[:N_TARGETS]:
        ep = episodes[(obj.id, scenario)]
        path = ep.teacher_path
        assert path.ndim == 2 and path.shape[1] == 3 and len(path) >= 2
        np.testing.assert_array_equal(path[0], ep.teacher_start.as_tuple())
        assert np.hypot(*(path[-1, :2] - ep.teacher_goal.xy)) <= 0.3
        gaps = np.hypot(*np.diff(path[:, :2], axis=0).T)
        assert np.all(gaps <= STEP + 1e-6) and np.all(gaps > 0)
        assert np.all(np.isfinite(path))
        assert ep.to_json()["teacher_views"] == len(path)


def test_every_teacher_pose_is_on_a_traversable_cell(house, episodes) -> None:  # type: ignore[no-untyped-def]
    bad = []
    for (oid, sc), ep in sorted(episodes.items()):
        ok = house.nav.is_traversable(ep.teacher_path[:, :2])
        bad += [(oid, sc, tuple(np.round(p, 2))) for p in ep.teacher_path[~ok]]
    assert bad == []


def test_episodes_are_deterministic(house, episodes) -> None:  # type: ignore[no-untyped-def]
    for obj in house.scene.targets[:2]:
        for sc in SCENARIOS:
            a = episodes[(obj.id, sc)]
            b = make_episode(house.scene, house.nav, house.renderer, obj.id, sc, 0, house.config)
            assert a.to_json() == b.to_json()
            assert (a.student_start, a.teacher_start, a.teacher_goal) == (
                b.student_start,
                b.teacher_start,
                b.teacher_goal,
            )
            np.testing.assert_array_equal(a.teacher_path, b.teacher_path)
            np.testing.assert_array_equal(a.goal_cells, b.goal_cells)


def test_another_seed_gives_other_starts(house, episodes) -> None:  # type: ignore[no-untyped-def]
    moved = []
    for obj in house.scene.targets[:N_TARGETS]:
        other = make_episode(
            house.scene, house.nav, house.renderer, obj.id, "start", 1, house.config
        )
        assert other.seed == 1
        moved.append(other.student_start != episodes[(obj.id, "start")].student_start)
        # The goal region does not depend on the seed.
        np.testing.assert_array_equal(other.goal_cells, episodes[(obj.id, "start")].goal_cells)
    assert any(moved)


def test_scenarios_draw_different_starts(house, episodes) -> None:  # type: ignore[no-untyped-def]
    """The scenario is part of the seed: the two scenarios of a target differ somewhere."""
    assert any(
        episodes[(o.id, "start")].student_start != episodes[(o.id, "start_goal")].student_start
        for o in house.scene.targets[:N_TARGETS]
    )


# ---------------------------------------------------------------------- detectable cells
def test_detectable_cells_are_close_and_traversable(house, episodes) -> None:  # type: ignore[no-untyped-def]
    nav = house.nav
    for obj in house.scene.targets[:N_TARGETS]:
        cells = episodes[(obj.id, "start")].goal_cells
        assert cells.shape[1] == 2 and len(cells) > 0
        assert np.all(nav.traversable[cells[:, 0], cells[:, 1]])
        xy = nav.grid.cell_to_world(cells)
        d = np.hypot(*(xy - obj.centre[:2]).T)
        half_diag = 0.5 * math.hypot(*(np.subtract(obj.bbox_max, obj.bbox_min)[:2]))
        assert np.all(d <= 1.6 + half_diag + 1e-9)
        assert not np.any(d >= 3.0)
        assert len(np.unique(cells, axis=0)) == len(cells)
    obj = house.scene.targets[0]
    direct = detectable_cells(nav, house.renderer, obj.centre, obj.id, house.config)
    np.testing.assert_array_equal(direct, episodes[(obj.id, "start")].goal_cells)


def test_detectable_cells_in_the_tiny_room(tiny) -> None:  # type: ignore[no-untyped-def]
    """The pillar (x 2.95..3.15, y 0.95..1.15) seen along y = 1.05: its west face is 1.5 m from
    x = 1.45 (detected) and 1.7 m from x = 1.25 (not); from x = 1.55 (1.4 m) it is detected
    while from x = 4.55 (1.4 m to its east face) the partition at x = 4.03 hides it."""
    pillar = tiny.scene.object(2)
    cells = detectable_cells(tiny.nav, tiny.renderer, pillar.centre, 2, tiny.config)
    found = {tuple(c) for c in cells.tolist()}
    grid = tiny.nav.grid

    def rc(x: float) -> tuple[int, int]:
        assert tiny.nav.is_traversable(np.array([[x, 1.05]]))[0]
        return tuple(grid.world_to_cell(np.array([x, 1.05])).tolist())

    assert rc(2.05) in found and rc(1.45) in found and rc(1.55) in found
    assert rc(1.25) not in found and rc(4.55) not in found
    xy = grid.cell_to_world(cells)
    assert np.all(np.hypot(*(xy - pillar.centre[:2]).T) <= 1.6 + math.hypot(0.1, 0.1) + 1e-9)


def test_a_long_target_is_detected_from_beyond_its_centre_s_range() -> None:
    """A cabinet 3 m long (x 1.0..4.0, y 1.9..2.1, 1.5 m tall) in an empty 8 x 4 m room:
    from (5.2, 2.0), 2.7 m from its centre but 1.2 m from its east end, the robot facing the
    centre sees that end within 1.6 m, so the cell is detectable; from (5.75, 2.0), 1.75 m
    from the end, it is not. Every detectable cell lies within 1.6 m of the cabinet's
    footprint."""
    from conftest import WALL_H, coloured_box
    from connav.config import WorldConfig
    from connav.world.render import Renderer
    from connav.world.scene import Scene, SceneObject

    lo, hi = (1.0, 1.9, 0.0), (4.0, 2.1, 1.5)
    t = 0.1
    meshes = {
        "floor": coloured_box((0.0, 0.0, -0.02), (8.0, 4.0, 0.0), (128, 128, 128)),
        "wall_s": coloured_box((0, 0, 0), (8, t, WALL_H), (200, 180, 160)),
        "wall_n": coloured_box((0, 4 - t, 0), (8, 4, WALL_H), (160, 180, 200)),
        "wall_w": coloured_box((0, t, 0), (t, 4 - t, WALL_H), (180, 200, 160)),
        "wall_e": coloured_box((8 - t, t, 0), (8, 4 - t, WALL_H), (200, 160, 180)),
        "obj0005_body": coloured_box(lo, hi, (40, 90, 200)),
    }
    cabinet = SceneObject(5, "cabinet", "cabinet", 2.5, 2.0, 0.0, 0.0, lo, hi)
    scene = Scene(meshes=meshes, objects=[cabinet])
    cfg = WorldConfig()
    nav = NavGrid.from_scene(scene, cfg.robot, 0.1)
    cells = detectable_cells(nav, Renderer(scene), cabinet.centre, 5, cfg)
    found = {tuple(c) for c in cells.tolist()}
    near, far = np.array([[5.2, 2.0]]), np.array([[5.75, 2.0]])
    assert nav.is_traversable(near)[0] and nav.is_traversable(far)[0]
    assert tuple(nav.grid.world_to_cell(near)[0].tolist()) in found
    assert tuple(nav.grid.world_to_cell(far)[0].tolist()) not in found
    xy = nav.grid.cell_to_world(cells)
    gap = np.hypot(
        np.maximum(np.maximum(lo[0] - xy[:, 0], xy[:, 0] - hi[0]), 0.0),
        np.maximum(np.maximum(lo[1] - xy[:, 1], xy[:, 1] - hi[1]), 0.0),
    )
    assert np.all(gap <= 1.6 + 1e-9)


# ---------------------------------------------------------------------- path helpers
def test_resample_straight_line() -> None:
    path = resample_path(np.array([[0.0, 0.0], [1.0, 0.0]]), 0.25, 0.7)
    np.testing.assert_allclose(path[:, 0], [0.0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(path[:, 1], 0.0)
    np.testing.assert_allclose(path[:, 2], [0.7, 0.0, 0.0, 0.0, 0.0])


def test_resample_corner_and_short_tail() -> None:
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    path = resample_path(pts, 0.5, -1.0)
    np.testing.assert_allclose(path[:, :2], [[0, 0], [0.5, 0], [1, 0], [1, 0.5], [1, 1]])
    # Heading towards the point one step ahead; the last pose keeps the one before it.
    np.testing.assert_allclose(path[:, 2], [-1.0, 0.0, math.pi / 2, math.pi / 2, math.pi / 2])
    tail = resample_path(np.array([[0.0, 0.0], [0.0, 0.9]]), 0.25, 0.0)
    np.testing.assert_allclose(tail[:, 1], [0.0, 0.25, 0.5, 0.75])
    single = resample_path(np.array([[2.0, 3.0], [2.0, 3.0]]), 0.25, 1.2)
    np.testing.assert_allclose(single, [[2.0, 3.0, 1.2]])


def open_nav(rows: int = 30, cols: int = 40) -> NavGrid:
    grid = GridSpec(0.0, 0.0, 0.1, rows, cols)
    free = np.ones(grid.shape, dtype=bool)
    return NavGrid.from_masks(grid, free, ~free, 0.0)


OPEN = open_nav()
ALLOWED = {(dr, dc) for a, b in _MOVES["any"] for dr, dc in ((a, b), (-a, -b))}


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 29), st.integers(0, 39), st.integers(0, 29), st.integers(0, 39))
def test_any_angle_path_in_the_open_is_nearly_straight(r0: int, c0: int, r1: int, c1: int) -> None:
    assert OPEN.traversable.all()
    grid = OPEN.grid
    a, b = grid.cell_to_world(np.array([r0, c0])), grid.cell_to_world(np.array([r1, c1]))
    pts = any_angle_path(OPEN, a, b)
    np.testing.assert_allclose(pts[0], a)
    np.testing.assert_allclose(pts[-1], b)
    steps = {tuple(m) for m in np.diff(grid.world_to_cell(pts), axis=0).tolist()}
    assert steps <= ALLOWED
    length = float(np.hypot(*np.diff(pts, axis=0).T).sum())
    straight = float(np.hypot(*(b - a)))
    assert straight - 1e-9 <= length <= 1.03 * straight + 1e-9


def test_any_angle_path_around_a_wall() -> None:
    """A wall across x = 2.0..2.1 for y < 2.5: the path goes over its end, never through it."""
    grid = GridSpec(0.0, 0.0, 0.1, 30, 40)
    free = np.ones(grid.shape, dtype=bool)
    free[0:25, 20] = False
    nav = NavGrid.from_masks(grid, free, ~free, 0.0)
    a, b = np.array([1.05, 0.55]), np.array([3.05, 0.55])
    pts = any_angle_path(nav, a, b)
    np.testing.assert_allclose(pts[[0, -1]], [a, b])
    assert np.all(nav.is_traversable(pts))
    assert pts[:, 1].max() >= 2.5  # over the end of the wall
    # It crosses x = 2.05 at y >= 2.55 (the centre row of the first free cell above the wall,
    # since no move may pass through a wall cell): at least two legs of hypot(1.0, 2.0).
    leg = 2 * math.hypot(1.0, 2.0)
    length = float(np.hypot(*np.diff(pts, axis=0).T).sum())
    # The path is the move graph's shortest one: its length is the distance field's value.
    assert length == pytest.approx(float(nav.distance_field(b[None], "any")[5, 10]))
    # No corner may be cut next to the wall's end, so the graph pays a little more there than
    # the 2.75 % it pays in open space (4.625 m against 4.472 m).
    assert leg - 1e-9 <= length <= 1.04 * leg


def test_any_angle_path_does_not_cut_corners() -> None:
    """An open 8 × 5 grid with one blocked cell (1, 0): from (0, 0) to (6, 3) the knight moves
    (2, 1) are not allowed from (0, 0) (they pass through (1, 0)), yet the path takes them."""
    grid = GridSpec(0.0, 0.0, 0.1, 8, 5)
    free = np.ones(grid.shape, dtype=bool)
    free[1, 0] = False
    nav = NavGrid.from_masks(grid, free, ~free, 0.0)
    pts = any_angle_path(nav, grid.cell_to_world(np.array([0, 0])), grid.cell_to_world([6, 3]))
    cells = grid.world_to_cell(pts)
    for u, v in itertools.pairwise(cells):
        dr, dc = (int(x) for x in v - u)
        for pr, pc in move_passes(dr, dc):
            assert nav.traversable[u[0] + pr, u[1] + pc], (u.tolist(), v.tolist())


def test_any_angle_path_unreachable_goal() -> None:
    grid = GridSpec(0.0, 0.0, 0.1, 10, 20)
    free = np.ones(grid.shape, dtype=bool)
    free[:, 10] = False  # two halves; only the larger (west, 10 columns) stays traversable
    nav = NavGrid.from_masks(grid, free, ~free, 0.0)
    west, east = np.array([0.55, 0.55]), np.array([1.55, 0.55])
    assert nav.is_traversable(west[None])[0] and not nav.is_traversable(east[None])[0]
    with pytest.raises(ConnavError, match="no path"):
        any_angle_path(nav, east, west)


# ---------------------------------------------------------------------- bad input
def test_unknown_scenario_is_refused(house) -> None:  # type: ignore[no-untyped-def]
    oid = house.scene.targets[0].id
    with pytest.raises(ConnavError, match="unknown scenario 'goal'"):
        make_episode(house.scene, house.nav, house.renderer, oid, "goal", 0, house.config)


def test_non_target_and_unknown_objects_are_refused(tiny) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ConnavError, match=r"object 1 \(table\) is not a target"):
        make_episode(tiny.scene, tiny.nav, tiny.renderer, 1, "start", 0, tiny.config)
    with pytest.raises(ConnavError, match="unknown object id 99"):
        make_episode(tiny.scene, tiny.nav, tiny.renderer, 99, "start_goal", 0, tiny.config)


def test_lattice_counts_the_robots_own_moves() -> None:
    """A 4 m × 1 m free strip (cells 0.1 m, radius 0: every free cell is traversable). From
    (0.55, 0.55) the 0.25 m moves reach x = 0.55 + 0.25 k; a goal cell at x ∈ [2.5, 2.6] holds
    node k = 8 (x = 2.55): 8 moves, 2.0 m."""
    from connav.data.episodes import lattice_distance_m, lattice_steps

    grid = GridSpec(0.0, 0.0, 0.1, 10, 40)
    free = np.ones(grid.shape, dtype=bool)
    nav = NavGrid.from_masks(grid, free, ~free, 0.0)
    xy, hops = lattice_steps(nav, np.array([0.55, 0.55]), 0.25)
    at = {(round(x, 2), round(y, 2)): h for (x, y), h in zip(xy, hops)}
    assert at[(0.55, 0.55)] == 0 and at[(2.55, 0.55)] == 8 and at[(1.05, 0.05)] == 4
    goal = np.zeros(grid.shape, dtype=bool)
    goal[5, 25] = True
    assert lattice_distance_m(nav, np.array([0.55, 0.55]), goal, 0.25) == pytest.approx(2.0)
    # A wall across x ∈ [1.5, 1.6] with a one-cell gap at y ∈ [0.2, 0.3] (row 2): the 0.1 m
    # geodesic passes through it, but the nodes sit at y = 0.05, 0.30, 0.55, … and y = 0.30
    # is in row 3, so no move crosses the wall.
    free[:, 15] = False
    free[2, 15] = True
    nav = NavGrid.from_masks(grid, free, ~free, 0.0)
    assert np.isfinite(nav.distance_field(np.array([[0.55, 0.55]]))[5, 25])
    assert lattice_distance_m(nav, np.array([0.55, 0.55]), goal, 0.25) == math.inf
