"""Tests for connav.mapping.occupancy: hand-computed walls, floors, ceilings and one-column
cameras; accumulation and clamping; inflation; the map_server export; input validation; and an
end-to-end check against the tiny scene's navigation grid."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy import ndimage

from conftest import World, read_pgm
from connav.config import CameraConfig
from connav.geometry import SE2, GridSpec
from connav.mapping.occupancy import OccupancyConfig, OccupancyMap
from connav.world.render import pinhole_directions

HIT, MISS = np.float32(0.85), np.float32(-0.4)
RES = 0.1
# 61 × 61 cells of 0.1 m centred on the origin: cell centres at whole tenths, so the robot
# (at a centre) and a wall at x = 2.0 (through a row of centres) never sit on a boundary.
SQUARE = GridSpec(-3.05, -3.05, RES, 61, 61)


def robot_frame_centres(grid: GridSpec, pose: SE2) -> tuple[np.ndarray, np.ndarray]:
    """Cell centres ``(rows, cols)`` in the robot frame [m]."""
    gx, gy = grid.cell_centres()
    p = pose.inverse().apply(np.stack([gx.ravel(), gy.ravel()], axis=1))
    return p[:, 0].reshape(grid.shape), p[:, 1].reshape(grid.shape)


# ---------------------------------------------------------------- a wall ahead, pitch 0

WALL_D = 2.0
FLAT = CameraConfig(pitch_deg=0.0)  # 128 × 128, hfov 70°, eye at 0.75 m


def wall_depth(camera: CameraConfig, d: float) -> np.ndarray:
    """A plane perpendicular to the optical axis at ``d``: z-depth is ``d`` at every pixel."""
    return np.full((camera.height_px, camera.width_px), d, dtype=np.float32)


def check_wall_map(m: OccupancyMap, pose: SE2, d: float, half_fov_rad: float) -> None:
    xr, yr = robot_frame_centres(m.grid, pose)
    lo = m.logodds
    # Only the three values one update can give.
    assert set(np.unique(lo).tolist()) <= {0.0, float(HIT), float(MISS)}
    # Occupied cells are the wall's: within one cell of x = d, inside the FOV's width.
    half_width = d * math.tan(half_fov_rad)
    occ = m.occupied
    assert occ.sum() > 0
    assert np.all(np.abs(xr[occ] - d) <= RES + 1e-9)
    assert np.all(np.abs(yr[occ]) <= half_width + RES)
    # ... and every wall cell well inside the FOV is hit, once (+0.85, not 2 × or 100 ×).
    wall = (np.abs(xr - d) < RES / 2) & (np.abs(yr) <= half_width - 1.5 * RES)
    assert wall.sum() >= 2 * int(half_width / RES) - 3
    assert np.all(lo[wall] == HIT)
    # Cells wholly inside the wedge (their circumscribed circle clear of both edges, with a
    # degree to spare for the strided outermost columns) and short of the wall: one miss.
    rc = RES / math.sqrt(2) + 1e-6
    a = half_fov_rad - math.radians(1.0)
    inside = (xr * math.sin(a) - np.abs(yr) * math.cos(a) >= rc) & (xr <= d - RES)
    own = (np.abs(xr) < 1e-9) & (np.abs(yr) < 1e-9)  # the robot's own cell: rays start there
    assert own.sum() == 1
    expect_free = inside | own
    assert expect_free.sum() > 150
    assert np.all(lo[expect_free] == MISS)
    assert np.all(m.free[expect_free])
    # Beyond the wall, and wholly outside the wedge (behind the robot too): never observed.
    beyond = xr >= d + RES
    outside = np.abs(yr) * math.cos(half_fov_rad) - xr * math.sin(half_fov_rad) >= rc
    assert beyond.sum() > 0 and outside.sum() > 0
    assert np.all(lo[beyond | outside] == 0)
    assert np.all(m.unknown[beyond | outside])


@pytest.mark.parametrize(
    "pose",
    [SE2(0.0, 0.0, 0.0), SE2(0.0, 0.0, math.pi / 2), SE2(0.5, -0.3, math.pi / 2)],
    ids=["yaw0", "yaw90", "yaw90-shifted"],
)
def test_flat_wall_ahead(pose: SE2) -> None:
    m = OccupancyMap(SQUARE, FLAT)
    m.update(wall_depth(FLAT, WALL_D), pose)
    check_wall_map(m, pose, WALL_D, math.radians(FLAT.hfov_deg) / 2)


def test_yaw_90_puts_the_wall_along_plus_y() -> None:
    pose = SE2(0.0, 0.0, math.pi / 2)
    m = OccupancyMap(SQUARE, FLAT)
    m.update(wall_depth(FLAT, WALL_D), pose)
    xy = SQUARE.cell_to_world(np.argwhere(m.occupied))
    np.testing.assert_allclose(xy[:, 1], WALL_D, atol=1e-9)  # a row of cells at y = 2.0
    assert xy[:, 0].min() < -1.0 and xy[:, 0].max() > 1.0  # spanning the FOV in x
    # Nothing towards +x, where the wall was at yaw 0.
    gx, gy = SQUARE.cell_centres()
    assert np.all(m.logodds[(gx > 1.6) & (np.abs(gy) < 0.5)] == 0)


def test_rotated_maps_agree() -> None:
    """The yaw-90 map is the yaw-0 map turned a quarter (the grid is square about 0)."""
    a, b = OccupancyMap(SQUARE, FLAT), OccupancyMap(SQUARE, FLAT)
    a.update(wall_depth(FLAT, WALL_D), SE2())
    b.update(wall_depth(FLAT, WALL_D), SE2(0.0, 0.0, math.pi / 2))
    # Robot-frame (x, y) → world (-y, x): cell (row, col) of a is cell (col, 60 - row) of b,
    # a clockwise quarter turn of the array.
    np.testing.assert_array_equal(np.rot90(a.logodds, k=-1), b.logodds)


# ---------------------------------------------------------------- the floor, pitch -30°


def floor_depth(camera: CameraConfig) -> np.ndarray:
    """z-depth of the plane z = 0 seen by ``camera`` (0 for rays at or above the horizon)."""
    u = pinhole_directions(camera.width_px, camera.height_px, camera.hfov_deg).astype(float)
    p = math.radians(camera.pitch_deg)
    dz = math.sin(p) * u[:, 0] + math.cos(p) * u[:, 2]  # world z of each unit ray
    with np.errstate(divide="ignore"):
        t = np.where(dz < 0, camera.height_m / -dz, 0.0)  # ray length to z = 0
    return (t * u[:, 0]).reshape(camera.height_px, camera.width_px).astype(np.float32)


def test_floor_only_marks_misses() -> None:
    cam = CameraConfig(pitch_deg=-30.0)
    depth = floor_depth(cam)
    assert np.any(depth == 0) and np.any(depth > 0)  # the top rows look above the horizon
    grid = GridSpec(-5.05, -5.05, RES, 101, 101)  # the floor is seen out to ~3.9 m
    m = OccupancyMap(grid, cam)
    m.update(depth, SE2())
    lo = m.logodds
    assert not m.occupied.any()
    assert set(np.unique(lo).tolist()) == {0.0, float(MISS)}
    # Along the optical axis the floor is seen (or crossed) from the robot out to the
    # 4 m range limit: 3-D range 4 m at 0.75 m height is sqrt(16 - 0.5625) = 3.93 m out.
    gx, gy = grid.cell_centres()
    axis = (np.abs(gy) < 1e-9) & (gx > -1e-9) & (gx < 3.8 + 1e-9)
    assert axis.sum() == 39 and np.all(lo[axis] == MISS)
    assert np.all(lo[np.hypot(gx, gy) > math.sqrt(16 - 0.75**2) + RES] == 0)
    assert np.all(lo[gx < -RES] == 0)


# ---------------------------------------------------------------- one-column cameras

# 1 × 4 pixels, hfov 10°: f = 0.5 / tan 5° = 5.715 px; the rows look up by atan(1.5 / f) =
# 14.7° and atan(0.5 / f) = 5.0°, then down by 5.0° and 14.7°, all straight ahead (y = 0).
COLUMN = CameraConfig(width_px=1, height_px=4, hfov_deg=10.0, pitch_deg=0.0)
STRIDE1 = OccupancyConfig(pixel_stride=1)
LINE = GridSpec(-0.05, -0.55, RES, 11, 51)  # row 5 is y = 0; column k is x = k / 10


def line_of(m: OccupancyMap) -> np.ndarray:
    """The y = 0 row; asserts that nothing else was touched."""
    others = np.delete(m.logodds, 5, axis=0)
    assert np.all(others == 0)
    return m.logodds[5]


def expect_line(values: dict[tuple[int, int], np.float32]) -> np.ndarray:
    """A y = 0 row with ``values`` over half-open column ranges."""
    out = np.zeros(LINE.cols, dtype=np.float32)
    for (a, b), v in values.items():
        out[a:b] = v
    return out


def test_hit_cell_crossed_by_a_farther_ray_stays_a_hit() -> None:
    depth = np.array([[np.nan], [1.0], [2.0], [np.inf]], dtype=np.float32)
    # Row 1: (1.0, 0, 0.75 + 1.0 · 0.0875 = 0.84) hit; row 2: (2.0, 0, 0.575) hit, whose ray
    # crosses the cell of row 1's hit. Rows 0 and 3: NaN and inf are no return.
    m = OccupancyMap(LINE, COLUMN, STRIDE1)
    m.update(depth, SE2())
    want = expect_line({(0, 10): MISS, (10, 11): HIT, (11, 20): MISS, (20, 21): HIT})
    np.testing.assert_array_equal(line_of(m), want)


def test_many_points_in_one_cell_count_once() -> None:
    # Rows 1 and 2 both land in the cell at x = 2.0 (z = 0.925 and 0.575): one hit.
    depth = np.array([[0.0], [2.0], [2.0], [0.0]], dtype=np.float32)
    m = OccupancyMap(LINE, COLUMN, STRIDE1)
    m.update(depth, SE2())
    np.testing.assert_array_equal(line_of(m), expect_line({(0, 20): MISS, (20, 21): HIT}))


def test_range_limit_is_the_3d_range() -> None:
    # Row 2 (down 5°) at z-depth 3.99 is 3.99 / cos 5° = 4.005 m away: dropped. At 3.98 it
    # is 3.995 m away: kept, a hit at (3.98, 0, 0.40) in the cell at x = 4.0.
    m = OccupancyMap(LINE, COLUMN, STRIDE1)
    m.update(np.array([[0.0], [0.0], [3.99], [0.0]], dtype=np.float32), SE2())
    assert np.all(m.logodds == 0)
    m.update(np.array([[0.0], [0.0], [3.98], [0.0]], dtype=np.float32), SE2())
    np.testing.assert_array_equal(line_of(m), expect_line({(0, 40): MISS, (40, 41): HIT}))


# 1 × 2 pixels, hfov 90°: f = 0.5 px, the two rows look up and down by 45°.
UPDOWN = CameraConfig(width_px=1, height_px=2, hfov_deg=90.0, pitch_deg=0.0, height_m=0.72)


def test_ray_above_the_band_is_clipped_where_it_leaves_it() -> None:
    # Up 45° to (2.0, 0, 2.72), above the band: the ray leaves z = 1.0 at x = 0.28, so the
    # cells at 0.0 .. 0.3 are seen free, and nothing is hit.
    m = OccupancyMap(LINE, UPDOWN, STRIDE1)
    m.update(np.array([[2.0], [0.0]], dtype=np.float32), SE2())
    np.testing.assert_array_equal(line_of(m), expect_line({(0, 4): MISS}))


def test_floor_point_marks_its_own_cell() -> None:
    # Down 45° from 0.72 m meets the floor at x = 0.72 (z-depth 0.72): cells 0.0 .. 0.7.
    m = OccupancyMap(LINE, UPDOWN, STRIDE1)
    m.update(np.array([[0.0], [0.72]], dtype=np.float32), SE2())
    np.testing.assert_array_equal(line_of(m), expect_line({(0, 8): MISS}))


def test_eye_above_the_band_marks_only_the_part_inside_it() -> None:
    # Eye at 1.5 m: the downward ray enters the band (z <= 1.0) at x = 0.5 and meets the floor
    # at x = 1.5; the upward one never enters it.
    high = CameraConfig(width_px=1, height_px=2, hfov_deg=90.0, pitch_deg=0.0, height_m=1.5)
    m = OccupancyMap(LINE, high, STRIDE1)
    m.update(np.array([[3.0], [1.5]], dtype=np.float32), SE2())
    np.testing.assert_array_equal(line_of(m), expect_line({(5, 16): MISS}))


def test_points_off_the_grid_are_ignored() -> None:
    # The robot stands at x = 4.0, near the grid's +x edge (4.05): the hit at 6.0 and the
    # ray beyond the edge mark nothing; the cell it stands in is still crossed.
    m = OccupancyMap(LINE, COLUMN, STRIDE1)
    m.update(np.array([[0.0], [2.0], [0.0], [0.0]], dtype=np.float32), SE2(4.0, 0.0, 0.0))
    np.testing.assert_array_equal(line_of(m), expect_line({(40, 51): MISS}))


# ---------------------------------------------------------------- accumulation and clamping


@pytest.mark.parametrize(
    ("n", "hit", "miss"), [(1, 0.85, -0.4), (3, 2.55, -1.2), (7, 5.0, -2.8), (13, 5.0, -5.0)]
)
def test_updates_accumulate_and_clamp(n: int, hit: float, miss: float) -> None:
    m = OccupancyMap(LINE, COLUMN, STRIDE1)
    depth = np.array([[0.0], [1.0], [0.0], [0.0]], dtype=np.float32)
    for _ in range(n):
        m.update(depth, SE2())
    row = line_of(m)
    np.testing.assert_allclose(row[:10], miss, rtol=1e-6)
    np.testing.assert_allclose(row[10], hit, rtol=1e-6)
    assert np.all(row[11:] == 0)
    assert m.logodds.dtype == np.float32


def test_a_later_miss_wears_a_hit_down() -> None:
    m = OccupancyMap(LINE, COLUMN, STRIDE1)
    m.update(np.array([[0.0], [1.0], [0.0], [0.0]], dtype=np.float32), SE2())
    assert m.occupied[5, 10]
    for _ in range(3):  # the obstacle moved away: the cell at 1.0 is now seen through
        m.update(np.array([[0.0], [2.0], [0.0], [0.0]], dtype=np.float32), SE2())
    np.testing.assert_allclose(m.logodds[5, 10], 0.85 - 3 * 0.4, rtol=1e-6)
    assert m.unknown[5, 10]  # -0.35: no longer occupied, not yet free
    m.update(np.array([[0.0], [2.0], [0.0], [0.0]], dtype=np.float32), SE2())
    assert m.free[5, 10]


def test_classes_and_probability() -> None:
    grid = GridSpec(0.0, 0.0, RES, 1, 6)
    m = OccupancyMap(grid, COLUMN)
    m.logodds[0] = [-5.0, -0.4, -0.39, 0.6, 0.61, 5.0]
    np.testing.assert_array_equal(m.free[0], [True, True, False, False, False, False])
    np.testing.assert_array_equal(m.occupied[0], [False, False, False, False, True, True])
    np.testing.assert_array_equal(m.unknown[0], [False, False, True, True, False, False])
    p = m.probability
    assert p.dtype == np.float32 and p.shape == grid.shape
    np.testing.assert_allclose(p[0], 1 / (1 + np.exp(-m.logodds[0].astype(float))), rtol=1e-6)
    m.logodds[0, 0] = 0.0
    assert m.probability[0, 0] == np.float32(0.5)


# ---------------------------------------------------------------- traversable


def test_traversable_inflates_occupied_cells_like_the_navgrid() -> None:
    grid = GridSpec(0.0, 0.0, RES, 11, 11)
    m = OccupancyMap(grid, COLUMN)
    m.logodds[:] = -1.0
    m.logodds[5, 5] = 1.0  # occupied
    m.logodds[0, :] = 0.0  # unknown: not traversable, but does not block its neighbours
    trav = m.traversable(0.18)  # radius 1.8 cells + half a cell = 2.3 cells
    rr, cc = np.mgrid[0:11, 0:11]
    dist = np.hypot(rr - 5, cc - 5)
    expect = (dist > 2.3) & (rr > 0)
    np.testing.assert_array_equal(trav, expect)
    # e.g. (3, 0) cells away is clear, (2, 1) = 2.24 is not, (2, 2) = 2.83 is.
    assert trav[5, 8] and not trav[7, 6] and trav[7, 7]
    assert trav[1, 0]  # next to unknown cells and the grid's edge
    with pytest.raises(ValueError, match="robot_radius_m"):
        m.traversable(-0.1)


def test_traversable_matches_a_distance_transform_on_random_maps() -> None:
    """An independent route: free cells whose distance to the nearest occupied cell exceeds
    radius + half a cell (cell units), on random maps with all three classes."""
    rng = np.random.default_rng(7)
    for _ in range(30):
        rows, cols = int(rng.integers(3, 60)), int(rng.integers(3, 60))
        m = OccupancyMap(GridSpec(0.0, 0.0, RES, rows, cols), COLUMN)
        m.logodds[:] = rng.choice([-1.0, 0.0, 1.0], size=(rows, cols), p=[0.8, 0.15, 0.05])
        radius_m = float(rng.uniform(0.0, 0.4))
        if m.occupied.any():
            dist = ndimage.distance_transform_edt(~m.occupied)
        else:
            dist = np.full((rows, cols), np.inf)
        expect = m.free & (dist > radius_m / RES + 0.5)
        np.testing.assert_array_equal(m.traversable(radius_m), expect)


# ---------------------------------------------------------------- map_server export


@pytest.fixture
def small_map() -> OccupancyMap:
    """3 rows × 4 columns at 0.05 m from (1.0, -2.0); row 0 is the lowest y."""
    m = OccupancyMap(GridSpec(1.0, -2.0, 0.05, 3, 4), COLUMN)
    m.logodds[:] = [
        [1.0, -1.0, 0.0, 0.6],  # occupied, free, unknown, unknown (0.6 is not above 0.6)
        [-0.4, 0.61, -0.39, 5.0],  # free, occupied, unknown, occupied
        [0.0, 0.0, -5.0, 0.0],  # unknown, unknown, free, unknown
    ]
    return m


# The image's row 0 is the grid's top row (row 2); 0 occupied, 254 free, 205 unknown.
SMALL_PGM = np.array(
    [[205, 205, 254, 205], [254, 0, 205, 0], [0, 254, 205, 205]],
    dtype=np.uint8,
)


def test_to_ros_by_hand(small_map: OccupancyMap) -> None:
    meta, img = small_map.to_ros()
    assert img.dtype == np.uint8 and img.shape == (3, 4)
    np.testing.assert_array_equal(img, SMALL_PGM)
    assert meta == {
        "image": "map.pgm",
        "resolution": 0.05,
        "origin": [1.0, -2.0, 0.0],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
        "mode": "trinary",
    }
    # map_server (negate 0) reads p = (255 - v) / 255 back into the same three classes.
    p = (255 - img.astype(float)) / 255
    np.testing.assert_array_equal(p > 0.65, np.flipud(small_map.occupied))
    np.testing.assert_array_equal(p < 0.196, np.flipud(small_map.free))


def test_save_ros_round_trip(small_map: OccupancyMap, tmp_path: Path) -> None:
    path = tmp_path / "maps" / "office.yaml"
    small_map.save_ros(path)
    assert sorted(p.name for p in path.parent.iterdir()) == ["office.pgm", "office.yaml"]
    meta = yaml.safe_load(path.read_text(encoding="utf-8"))
    assert meta["image"] == "office.pgm"
    assert meta == {**small_map.to_ros()[0], "image": "office.pgm"}
    assert (tmp_path / "maps" / "office.pgm").read_bytes().startswith(b"P5\n4 3\n255\n")
    np.testing.assert_array_equal(read_pgm(tmp_path / "maps" / "office.pgm"), SMALL_PGM)
    # Saving again replaces both files.
    small_map.logodds[:] = 0.0
    small_map.save_ros(path)
    assert np.all(read_pgm(tmp_path / "maps" / "office.pgm") == 205)
    with pytest.raises(ValueError, match="YAML path"):
        small_map.save_ros(tmp_path / "map.pgm")


# ---------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("depth", "match"),
    [
        (np.zeros((4, 2), dtype=np.float32), r"shape \(4, 2\)"),
        (np.zeros((2, 4), dtype=np.float32), r"shape \(2, 4\)"),
        (np.zeros((4, 1, 1), dtype=np.float32), r"2-D"),
        (np.zeros(4, dtype=np.float32), r"2-D"),
        (np.zeros((4, 1), dtype=np.uint16), "dtype uint16"),
        (np.zeros((4, 1), dtype=np.int64), "dtype int64"),
        (np.zeros((4, 1), dtype=bool), "dtype bool"),
        (np.array([[0.0], [-1.0], [np.nan], [0.0]], dtype=np.float32), "negative"),
    ],
)
def test_update_refuses_bad_depth(depth: np.ndarray, match: str) -> None:
    m = OccupancyMap(LINE, COLUMN, STRIDE1)
    with pytest.raises(ValueError, match=match):
        m.update(depth, SE2())
    assert np.all(m.logodds == 0)


def test_non_finite_depth_is_no_return() -> None:
    """NaN and ±inf are treated like 0 (REP 117: no measurement / too far / too close)."""
    good = np.array([[0.0], [1.0], [0.0], [0.0]], dtype=np.float32)
    a, b = OccupancyMap(LINE, COLUMN, STRIDE1), OccupancyMap(LINE, COLUMN, STRIDE1)
    a.update(good, SE2())
    b.update(np.array([[np.nan], [1.0], [np.inf], [-np.inf]], dtype=np.float32), SE2())
    np.testing.assert_array_equal(a.logodds, b.logodds)
    b.update(np.full((4, 1), np.nan), SE2())  # float64 is fine too; all NaN changes nothing
    np.testing.assert_array_equal(a.logodds, b.logodds)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"hit_logodds": 0.0}, "hit_logodds > 0"),
        ({"miss_logodds": 0.1}, "miss_logodds"),
        ({"free_below": 0.0}, "free_below < 0"),
        ({"occupied_above": 6.0}, "occupied_above"),
        ({"max_range_m": 0.0}, "max_range_m"),
        ({"pixel_stride": 0}, "pixel_stride"),
        ({"pixel_stride": 1.5}, "pixel_stride"),
        ({"obstacle_min_z_m": 1.0}, "obstacle_min_z_m < obstacle_max_z_m"),
        ({"clamp_logodds": math.inf}, "finite"),
    ],
)
def test_config_refuses_bad_values(kwargs: dict[str, float], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        OccupancyConfig(**kwargs)  # type: ignore[arg-type]


def test_map_refuses_a_bad_camera() -> None:
    with pytest.raises(ValueError, match="camera needs"):
        OccupancyMap(LINE, CameraConfig(width_px=0))


# ---------------------------------------------------------------- end to end


def test_rendered_views_agree_with_the_navgrid(tiny: World) -> None:
    """Depth from the renderer at a few poses of the tiny room (map frame = world frame):
    every occupied cell is within 0.15 m (one cell, diagonals included) of an obstacle of the
    navgrid, and >= 90 % of the free cells are free floor."""
    nav, camera = tiny.nav, tiny.config.camera
    m = OccupancyMap(nav.grid, camera)
    poses = [
        SE2(1.05, 1.95, 0.0),
        SE2(1.05, 1.95, math.pi / 2),
        SE2(1.05, 1.95, -math.pi / 2),
        SE2(2.05, 3.05, -math.pi / 4),
        SE2(6.05, 1.45, math.pi / 2),  # towards the table
        SE2(6.05, 1.45, math.pi),  # towards the partition
    ]
    for pose in poses:
        nav.check_pose(pose)
        m.update(tiny.renderer.render(pose, camera).depth_m, pose)
    occupied, free = m.occupied, m.free
    assert occupied.sum() > 150 and free.sum() > 1000
    near_obstacle = ndimage.binary_dilation(nav.obstacle, structure=np.ones((3, 3), dtype=bool))
    assert not np.any(occupied & ~near_obstacle)
    assert (free & nav.free_floor).sum() >= 0.9 * free.sum()
    # The partition (x = 4.03) seen from the east, around y = 1.45: a run of occupied cells.
    r, c = nav.grid.world_to_cell([[4.03, 1.45]])[0]
    assert occupied[r - 3 : r + 4, c].all()
