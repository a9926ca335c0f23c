"""The query-based object map (``connav.mapping.object_map``) and the similarities it fuses
(``connav.perception.similarity``).

Depth images are built analytically. The camera is 32 × 8 px, 60° hfov, unpitched, 0.75 m up,
so its focal length is F = 16 / tan 30° = 16·√3 px and pixel column p looks along the azimuth
atan((15.5 − p) / F) (left positive). A wall perpendicular to the optical axis at distance d
gives a z-depth of d in every pixel whose ray meets it (the lowest row drops 3.5 / F · d below
the camera, so for d < 5.5 m every row meets the wall above the 0.05 m floor threshold), and
the horizontal range of column p is d / cos(azimuth p).

The map grid is 0.1 m from (−5, −5): cell centres sit at odd multiples of 0.05 m, so a view at
the origin (a cell corner) has no cell at exactly the 3.2 m radius or on its own position.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import expit

from connav.config import CameraConfig
from connav.errors import ConnavError
from connav.geometry import SE2, GridSpec
from connav.mapping.object_map import COSINE_MAP_CONFIG, ObjectMap, ObjectMapConfig, StackedViews
from connav.perception.similarity import (
    cell_similarity,
    column_similarity,
    oracle_cell_similarity,
    oracle_column_similarity,
    oracle_view_similarity,
    view_similarity,
)

CAM = CameraConfig(width_px=32, height_px=8, hfov_deg=60.0, height_m=0.75, pitch_deg=0.0)
W, H = CAM.width_px, CAM.height_px
F = 0.5 * W / math.tan(math.radians(30.0))  # 16·√3 px
PIX_AZ = np.arctan((W / 2 - (np.arange(W) + 0.5)) / F)  # azimuth of each pixel centre
GRID = GridSpec(-5.0, -5.0, 0.1, 100, 100)
ORIGIN = SE2(0.0, 0.0, 0.0)
BAND = 0.35
RADIUS = 3.2
fast = settings(max_examples=40, deadline=None)


def wall(d: float) -> np.ndarray:
    """The z-depth image of a wall perpendicular to the optical axis at ``d`` m."""
    return np.full((H, W), d, dtype=np.float32)


def paper(**kw: float) -> ObjectMap:
    """The z-score calibration of cosine similarities (the paper's setting)."""
    return ObjectMap(GRID, CAM, dataclasses.replace(COSINE_MAP_CONFIG, estimator="paper", **kw))


def bearing_map(**kw: float) -> ObjectMap:
    return ObjectMap(GRID, CAM, dataclasses.replace(COSINE_MAP_CONFIG, estimator="bearing", **kw))


def cell_polar(pose: SE2) -> tuple[np.ndarray, np.ndarray]:
    """Distance [m] and bearing [rad] (relative to the pose's heading) of every cell centre."""
    gx, gy = GRID.cell_centres()
    dx, dy = gx - pose.x_m, gy - pose.y_m
    rel = np.arctan2(dy, dx) - pose.yaw_rad
    return np.hypot(dx, dy), np.arctan2(np.sin(rel), np.cos(rel))


def wedge(pose: SE2, half_deg: float = 20.0) -> np.ndarray:
    dist, bearing = cell_polar(pose)
    return (dist <= RADIUS) & (np.abs(bearing) <= math.radians(half_deg))


def g(sims: np.ndarray, gain: float = 1.0, offset: float = 1.0, cap: float = 4.0) -> np.ndarray:
    """The log-odds of each view, calibrated over all of them (population spread)."""
    s = np.asarray(sims, dtype=np.float32).astype(np.float64)
    return np.clip(gain * ((s - s.mean()) / s.std() - offset), -cap, cap)


# ---------------------------------------------------------------------- surface range
@fast
@given(st.floats(0.3, 5.4))
def test_surface_range_of_a_perpendicular_wall_is_d_over_cos_azimuth(d: float) -> None:
    expected = d * np.sqrt(1.0 + ((W / 2 - (np.arange(W) + 0.5)) / F) ** 2)
    got = paper().surface_range(wall(d))
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    np.testing.assert_allclose(got, d / np.cos(PIX_AZ), rtol=1e-5)


@fast
@given(st.floats(-25.0, 0.0), st.floats(0.4, 4.0))
def test_surface_range_with_pitch_matches_forward_geometry(pitch_deg: float, dist: float) -> None:
    """A pitched camera in front of a wall at horizontal distance ``dist``: rays that meet the
    floor first are floor returns; the range of a column is its nearest wall hit above 5 cm."""
    cam = CameraConfig(width_px=W, height_px=H, hfov_deg=60.0, height_m=0.75, pitch_deg=pitch_deg)
    p = math.radians(pitch_deg)
    u = np.arange(W) + 0.5 - W / 2
    v = np.arange(H) + 0.5 - H / 2
    cc, rr = np.meshgrid(u, v)
    local = np.stack([np.full_like(cc, F), -cc, -rr], axis=-1)
    local /= np.linalg.norm(local, axis=-1, keepdims=True)
    wx = local[..., 0] * math.cos(p) - local[..., 2] * math.sin(p)
    wz = local[..., 0] * math.sin(p) + local[..., 2] * math.cos(p)
    t_wall = dist / wx
    t_floor = np.where(wz < 0, cam.height_m / np.maximum(-wz, 1e-12), np.inf)
    t = np.minimum(t_wall, t_floor)
    depth = (t * local[..., 0]).astype(np.float32)
    z_hit = cam.height_m + t_wall * wz
    on_wall = (t_wall <= t_floor) & (z_hit > 0.05)
    horiz = np.where(on_wall, np.hypot(dist, t_wall * local[..., 1]), np.inf)
    expected = horiz.min(axis=0)
    # Columns with a row right at the 5 cm threshold are ambiguous in float32.
    clear = ~np.any(np.abs(z_hit - 0.05) < 2e-3, axis=0)
    got = ObjectMap(GRID, cam, ObjectMapConfig(estimator="paper")).surface_range(depth)
    assert got.shape == (W,)
    assert np.array_equal(np.isinf(got[clear]), np.isinf(expected[clear]))
    fin = clear & np.isfinite(expected)
    np.testing.assert_allclose(got[fin], expected[fin], rtol=1e-4)


def test_floor_only_and_empty_images_have_no_surface() -> None:
    v = np.arange(H) + 0.5 - H / 2  # > 0 below the horizon
    floor = np.where(v > 0, CAM.height_m * F / v, 0.0)[:, None] * np.ones((1, W))
    om = paper()
    assert np.all(np.isinf(om.surface_range(floor.astype(np.float32))))
    assert np.all(np.isinf(om.surface_range(np.zeros((H, W), dtype=np.float32))))


# ---------------------------------------------------------------------- paper estimator
def test_paper_view_without_occlusion_covers_exactly_the_wedge() -> None:
    om = paper()
    om.add_view(wall(5.0), ORIGIN, 0.7)  # the wall is beyond the 3.2 m radius
    expected = wedge(ORIGIN)
    assert expected.sum() > 300
    assert np.array_equal(om.covered(), expected)
    # One view: no spread, so σ falls back to 1 and g = −offset_sd = −1 on every covered cell.
    np.testing.assert_allclose(om.logodds()[expected], -1.0)
    assert np.all(om.logodds()[~expected] == 0.0)


@pytest.mark.parametrize("d", [1.0, 1.5, 2.3])
def test_paper_view_stops_at_the_wall(d: float) -> None:
    om = paper()
    om.add_view(wall(d), ORIGIN, 0.3)
    dist, bearing = cell_polar(ORIGIN)
    limit = np.minimum(d / np.cos(bearing), RADIUS) + BAND
    expected = wedge(ORIGIN) & (dist <= limit)
    # Cells within 3 cm of the occlusion limit depend on which pixel column they fall in
    # (one pixel is 2° at most: 2.3 m · sin 20° / cos² 20° · 0.035 rad < 3 cm).
    clear = np.abs(dist - limit) >= 0.03
    assert (~clear & wedge(ORIGIN)).sum() < 0.2 * expected.sum()
    assert expected.sum() < wedge(ORIGIN).sum()  # the wall does hide something
    assert np.array_equal(om.covered()[clear], expected[clear])


def test_paper_logodds_sum_the_calibrated_evidence_of_each_view() -> None:
    sims = [0.9, 0.1, 0.2]
    poses = [SE2(0.0, 0.0, 0.0), SE2(0.4, 0.2, math.pi / 6), SE2(2.0, 1.5, math.pi)]
    om = paper(gain=2.0, cap=3.0, negative_cap=3.0)
    for pose, s in zip(poses, sims):
        om.add_view(wall(5.0), pose, s)
    # μ = 0.4, σ = sqrt(0.38 / 3); g = clip(2 (z − 1), ±3).
    mu, sd = 0.4, math.sqrt((0.5**2 + 0.3**2 + 0.2**2) / 3)
    hand = [float(np.clip(2 * ((s - mu) / sd - 1), -3, 3)) for s in sims]
    np.testing.assert_allclose(hand, [0.80979, -3.0, -3.0], atol=1e-4)
    np.testing.assert_allclose(g(np.array(sims), gain=2.0, cap=3.0), hand, atol=1e-6)
    masks = [wedge(p) for p in poses]
    assert np.any(masks[0] & masks[1]) and np.any(masks[1] & masks[2])
    expected = sum(gi * m for gi, m in zip(hand, masks))
    np.testing.assert_allclose(om.logodds(), expected, atol=1e-5)
    np.testing.assert_allclose(om.probability(), expit(expected), atol=1e-5)
    assert np.array_equal(om.covered(), masks[0] | masks[1] | masks[2])
    assert om.n_views == 3


def test_paper_two_views_above_and_below_the_mean() -> None:
    """Two views: z = ±1, so the high one is neutral (g = 0) and the low one gets −2."""
    a, b = SE2(0.0, 0.0, 0.0), SE2(0.0, 0.0, math.pi / 2)
    om = paper()
    om.add_view(wall(5.0), a, 0.8)
    om.add_view(wall(5.0), b, 0.2)
    lo = om.logodds()
    np.testing.assert_allclose(lo[wedge(a)], 0.0, atol=1e-6)
    np.testing.assert_allclose(lo[wedge(b)], -2.0, atol=1e-6)
    # Adding a third view re-calibrates the first two: now μ = 0.5, σ = √0.06.
    om.add_view(wall(5.0), SE2(0.0, 0.0, math.pi), 0.5)
    sd = math.sqrt(0.06)
    np.testing.assert_allclose(lo[wedge(a)], 0.0, atol=1e-6)  # the old array is untouched
    np.testing.assert_allclose(om.logodds()[wedge(a)], 0.3 / sd - 1, atol=1e-5)
    np.testing.assert_allclose(om.logodds()[wedge(b)], -0.3 / sd - 1, atol=1e-5)
    np.testing.assert_allclose(om.logodds()[wedge(SE2(0, 0, math.pi))], -1.0, atol=1e-5)


def test_paper_uses_the_largest_of_several_similarities() -> None:
    om = paper()
    om.add_view(wall(5.0), ORIGIN, np.array([0.1, 0.9, 0.3]))
    om.add_view(wall(5.0), SE2(0.0, 0.0, math.pi), 0.5)
    np.testing.assert_allclose(om.logodds()[wedge(ORIGIN)], 0.0, atol=1e-6)  # 0.9 vs 0.5


# ---------------------------------------------------------------------- bearing estimator
def test_bearing_estimator_places_evidence_at_the_surface_of_each_column() -> None:
    d = 2.0
    sims = np.array([[0.1, 0.2, 0.0, 0.3], [0.0, 0.0, 0.9, 0.0]], dtype=np.float32)
    om = bearing_map()
    om.add_view(wall(d), ORIGIN, sims)
    col_sims = np.array([0.1, 0.2, 0.9, 0.3])  # the best row of each column
    g_col = g(col_sims)
    np.testing.assert_allclose(g_col[2], (0.9 - 0.375) / math.sqrt(0.096875) - 1, atol=1e-5)
    # Each feature column spans 8 pixel columns; its evidence goes to the median range of
    # its best block: for column 2 (pixels 16..23) the mean of pixels 19 and 20.
    pix_range = d / np.cos(PIX_AZ)
    target = np.array([np.median(pix_range[8 * j : 8 * j + 8]) for j in range(4)])
    assert target[2] == pytest.approx((pix_range[19] + pix_range[20]) / 2)

    dist, bearing = cell_polar(ORIGIN)
    u = W / 2 - F * np.tan(np.clip(bearing, -1.5, 1.5))  # position across the image [px]
    inside = (np.abs(bearing) <= math.radians(30.0) + 1e-9) & (dist <= RADIUS + 1e-9)
    j = np.clip(np.floor(u).astype(int) // 8, 0, 3)
    surf = np.minimum(d / np.cos(bearing), RADIUS)
    t = np.minimum(target[j], RADIUS)
    at = inside & (np.abs(dist - t) <= BAND)
    free = inside & ~at & (dist < surf - BAND)
    # Leave out the half-pixel next to a feature-column boundary and cells within 5 cm of the
    # free-space limit: which pixel column they fall in is a matter of rounding.
    clear = inside & (np.min(np.abs(u[..., None] - np.array([8, 16, 24])), axis=-1) >= 1.0)
    clear &= np.abs(dist - (surf - BAND)) >= 0.05
    lo, cov = om.logodds(), om.covered()
    for k in range(4):
        sel = clear & at & (j == k)
        assert sel.sum() > 10
        np.testing.assert_allclose(lo[sel], g_col[k], atol=1e-5)
    assert (clear & free).sum() > 50
    np.testing.assert_allclose(lo[clear & free], -0.3, atol=1e-6)
    nothing = clear & ~at & ~free
    assert nothing.sum() > 10  # behind the wall, beyond its band
    assert not cov[nothing].any() and np.all(lo[nothing] == 0.0)
    assert np.array_equal(cov[clear], (at | free)[clear])
    assert not cov[~inside].any()

    best = om.best_cell()
    assert best is not None
    assert at[best] and j[best] == 2
    assert abs(dist[best] - target[2]) <= BAND


def test_bearing_estimator_single_hot_column_and_per_column_similarities() -> None:
    """A (w,) similarity vector: the hot column's wall band is the best place."""
    om = bearing_map()
    om.add_view(wall(1.5), ORIGIN, np.array([0.0, 1.0, 0.0, 0.0], dtype=np.float32))
    best = om.best_cell()
    assert best is not None
    dist, bearing = cell_polar(ORIGIN)
    u = W / 2 - F * np.tan(np.clip(bearing, -1.5, 1.5))
    ranges = 1.5 / np.cos(PIX_AZ[8:16])  # column 1 spans pixels 8..15 (u in [8, 16])
    target = (ranges[3] + ranges[4]) / 2  # the median of its block
    top = np.argwhere(om.logodds() == om.logodds()[best])
    assert len(top) > 10 and tuple(top[0]) == best
    # Half a pixel of slack at the span's ends.
    assert np.all((u[tuple(top.T)] >= 7.5) & (u[tuple(top.T)] <= 16.5))
    assert np.all(np.abs(dist[tuple(top.T)] - target) <= BAND + 1e-6)
    # g(hot) = 3 / √3 − 1 = √3 − 1; the others −1 / √3 − 1.
    assert om.logodds()[best] == pytest.approx(math.sqrt(3) - 1, abs=1e-5)
    assert om.logodds().min() == pytest.approx(-1 / math.sqrt(3) - 1, abs=1e-5)


# ---------------------------------------------------------------------- equivariance
def _offsets(om: ObjectMap, rc: tuple[int, int], k: int) -> frozenset[tuple[int, int]]:
    """Covered cells relative to ``rc``, rotated back by −k·90°, without the view's own cell and
    the cells at exactly the radius (tested on their own below)."""
    off = np.argwhere(om.covered()) - np.array(rc)
    for _ in range(k):
        off = np.stack([-off[:, 1], off[:, 0]], axis=1)  # (dr, dc) -> (−dc, dr): rotate −90°
    return frozenset(
        (int(a), int(b)) for a, b in off if (a, b) != (0, 0) and a * a + b * b != 32 * 32
    )


@fast
@given(st.integers(36, 63), st.integers(36, 63), st.integers(0, 3), st.sampled_from([1.5, 5.0]))
def test_paper_coverage_is_rotation_and_translation_equivariant(
    row: int, col: int, k: int, d: float
) -> None:
    ref = paper()
    ref.add_view(wall(d), SE2(0.05, 0.05, 0.0), 0.5)  # the centre of cell (50, 50)
    expected = _offsets(ref, (50, 50), 0)
    assert len(expected) > 100
    xy = GRID.cell_to_world(np.array([row, col]))
    om = paper()
    om.add_view(wall(d), SE2(float(xy[0]), float(xy[1]), k * math.pi / 2), 0.5)
    assert _offsets(om, (row, col), k) == expected


def test_own_cell_coverage_does_not_depend_on_yaw() -> None:
    xy = GRID.cell_to_world(np.array([50, 50]))  # exactly the centre of cell (50, 50)
    seen = []
    for yaw in (0.0, math.pi / 2):
        om = paper()
        om.add_view(wall(5.0), SE2(float(xy[0]), float(xy[1]), yaw), 0.5)
        seen.append(bool(om.covered()[50, 50]))
    assert seen[0] == seen[1]


def test_cell_at_exactly_the_radius_is_translation_invariant() -> None:
    seen = []
    for rc in ((50, 50), (53, 67)):
        om = paper()
        xy = GRID.cell_to_world(np.array(rc))
        om.add_view(wall(5.0), SE2(float(xy[0]), float(xy[1]), 0.0), 0.5)
        seen.append(bool(om.covered()[rc[0], rc[1] + 32]))
    assert seen[0] == seen[1]


def test_cell_behind_a_surface_edge_is_not_covered() -> None:
    # Pixels 0..6 see a wall at z-depth 1.0 (range ≤ 1.06 m), pixels 7..31 a wall at 5 m.
    depth = wall(5.0)
    depth[:, :7] = 1.0
    # The cell centred at (2.25, 0.75): bearing atan(1/3) = 18.43°, 2.37 m away. Its image
    # position 16 − F/3 = 6.76 px lies in pixel 6 (centre 6.5, 18.92°), not pixel 7 (17.07°).
    x, y = 2.25, 0.75
    u = W / 2 - F * (y / x)
    assert 6.5 < u < 7.0
    rc = GRID.world_to_cell(np.array([x, y]))
    om = paper()
    om.add_view(depth, ORIGIN, 0.5)
    assert not om.covered()[rc[0], rc[1]]  # hidden by pixel 6's surface at 1.06 m (+0.35)


# ---------------------------------------------------------------------- API edges
def test_unknown_estimator_is_refused() -> None:
    with pytest.raises(ConnavError, match="unknown object-map estimator 'nope'"):
        ObjectMap(GRID, CAM, ObjectMapConfig(estimator="nope"))


@pytest.mark.parametrize("shape", [(H, W - 1), (H + 1, W), (W, H)])
def test_wrong_depth_shape_is_refused(shape: tuple[int, int]) -> None:
    om = bearing_map()
    with pytest.raises(ValueError, match="does not match the camera"):
        om.add_view(np.ones(shape, dtype=np.float32), ORIGIN, 0.5)
    with pytest.raises(ValueError, match="does not match the camera"):
        om.surface_range(np.ones(shape, dtype=np.float32))
    assert om.n_views == 0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_similarity_is_refused(bad: float) -> None:
    for om in (paper(), bearing_map()):
        with pytest.raises(ValueError, match="finite"):
            om.add_view(wall(2.0), ORIGIN, np.array([0.1, bad, 0.2, 0.3]))
        assert om.n_views == 0 and om.best_cell() is None


def test_empty_map_reads() -> None:
    om = bearing_map()
    assert om.best_cell() is None and om.n_views == 0
    assert not om.covered().any()
    assert om.logodds().shape == GRID.shape and np.all(om.logodds() == 0.0)
    assert np.all(om.probability() == 0.5)


def test_probability_range_and_unknown_cells() -> None:
    om = bearing_map()
    om.add_view(wall(2.0), ORIGIN, np.array([0.0, 1.0, 0.0, 0.0]))
    om.add_view(wall(1.2), SE2(0.3, 0.4, 2.0), np.array([0.5, 0.2, 0.9, 0.1]))
    p = om.probability()
    assert p.dtype == np.float32 and np.all((p >= 0) & (p <= 1))
    assert np.all(p[~om.covered()] == 0.5)
    assert np.any(p > 0.5) and np.any(p < 0.5)
    best = om.best_cell()
    assert best is not None and om.covered()[best]
    assert p[best] == p[om.covered()].max()


def test_logodds_is_cached_and_add_view_invalidates_it() -> None:
    om = paper()
    om.add_view(wall(5.0), ORIGIN, 0.2)
    first = om.logodds()
    assert om.logodds() is first
    om.add_view(wall(5.0), ORIGIN, 0.8)
    second = om.logodds()
    assert second is not first and om.logodds() is second
    # Two equal-footprint views with z = ±1: g = 0 and −2 sum to −2.
    np.testing.assert_allclose(second[wedge(ORIGIN)], -2.0, atol=1e-6)
    np.testing.assert_allclose(first[wedge(ORIGIN)], -1.0, atol=1e-6)


# ---------------------------------------------------------------------- similarities
def test_view_similarity_is_the_cosine_hand_example() -> None:
    target = np.array([3.0, 4.0])  # unit (0.6, 0.8)
    views = np.array([[1.0, 0.0], [0.0, 2.0], [3.0, 4.0], [-4.0, 3.0], [-6.0, -8.0]])
    got = view_similarity(target, views)
    assert got.dtype == np.float32 and got.shape == (5,)
    np.testing.assert_allclose(got, [0.6, 0.8, 1.0, 0.0, -1.0], atol=1e-6)


def test_cell_and_column_similarity_are_per_cell_cosines() -> None:
    rng = np.random.default_rng(3)
    fm = rng.normal(size=(2, 5, 3, 4)).astype(np.float32)
    target = rng.normal(size=5).astype(np.float32)
    expected = np.einsum("nchw,c->nhw", fm, target) / (
        np.linalg.norm(fm, axis=1) * np.linalg.norm(target)
    )
    cells = cell_similarity(target, fm)
    assert cells.shape == (2, 3, 4) and cells.dtype == np.float32
    np.testing.assert_allclose(cells, expected, atol=1e-5)
    cols = column_similarity(target, fm)
    assert cols.shape == (2, 4)
    np.testing.assert_allclose(cols, expected.max(axis=1), atol=1e-5)
    # A cell equal to a positive multiple of the target has cosine 1.
    fm2 = fm.copy()
    fm2[1, :, 2, 3] = 7.0 * target
    assert cell_similarity(target, fm2)[1, 2, 3] == pytest.approx(1.0, abs=1e-6)


def _ids() -> np.ndarray:
    img0 = np.array(
        [
            [5, 5, 0, 0, 0, 0],
            [5, 5, 0, 0, 0, 0],
            [0, 0, 0, 0, 0, 5],
            [0, 0, 0, 0, 0, 5],
        ]
    )
    img1 = np.full((4, 6), 7)
    img1[3, 3] = 5
    return np.stack([img0, img1]).astype(np.int32)


def test_oracle_view_similarity_is_the_target_pixel_fraction() -> None:
    np.testing.assert_allclose(oracle_view_similarity(_ids(), 5), [6 / 24, 1 / 24])
    np.testing.assert_allclose(oracle_view_similarity(_ids(), 7), [0.0, 23 / 24])
    np.testing.assert_allclose(oracle_view_similarity(_ids(), 9), [0.0, 0.0])


def test_oracle_column_similarity_per_strip() -> None:
    got = oracle_column_similarity(_ids(), 5, 3)  # strips of columns 0-1, 2-3, 4-5
    np.testing.assert_allclose(got, [[4 / 8, 0.0, 2 / 8], [0.0, 1 / 8, 0.0]])
    # Four strips over six columns: edges round(0, 1.5, 3, 4.5, 6) = 0, 2, 3, 4, 6.
    got4 = oracle_column_similarity(_ids(), 5, 4)
    np.testing.assert_allclose(got4, [[4 / 8, 0.0, 0.0, 2 / 8], [0.0, 0.0, 1 / 4, 0.0]])


def test_oracle_cell_similarity_per_block() -> None:
    got = oracle_cell_similarity(_ids(), 5, 2, 3)  # blocks of 2 rows × 2 columns
    assert got.shape == (2, 2, 3)
    np.testing.assert_allclose(got[0], [[1.0, 0.0, 0.0], [0.0, 0.0, 0.5]])
    np.testing.assert_allclose(got[1], [[0.0, 0.0, 0.0], [0.0, 0.25, 0.0]])
    # Averaging the blocks of a row band gives the column strips back.
    np.testing.assert_allclose(got.mean(axis=1), oracle_column_similarity(_ids(), 5, 3))


def test_logit_calibration_by_hand() -> None:
    """Head scores are log-odds already: evidence = clip(s − offset, −negative_cap, cap), with
    no dependence on the other views (unlike the z-score)."""
    om = ObjectMap(GRID, CAM, ObjectMapConfig(estimator="bearing"))  # offset 4, caps 8 / 4
    cfg = om.config
    assert (cfg.calibration, cfg.logit_offset, cfg.cap, cfg.negative_cap) == ("logit", 4, 8, 4)
    sims = np.array([[20.0, 5.0, 1.0, -30.0]], dtype=np.float32)  # one row, four columns
    om.add_view(wall(2.0), ORIGIN, sims)
    lo = om.logodds()
    rc = GRID.world_to_cell(np.array([[2.0, 0.0]]))[0]
    values = set(np.round(np.unique(lo[lo != 0]).astype(np.float64), 4).tolist())
    # 20 → +8 (capped), 5 → +1, 1 → −3, −30 → −4 (capped); seen-free cells −0.3.
    assert values <= {8.0, 1.0, -3.0, -4.0, -0.3}
    assert {8.0, 1.0, -3.0, -4.0} <= values
    # The wall straight ahead is where the middle columns' evidence goes.
    assert lo[rc[0], rc[1]] in (1.0, -3.0)
    # Adding a second view leaves the first view's evidence unchanged where they do not overlap.
    om.add_view(wall(2.0), SE2(0.0, 0.0, math.pi), sims)
    assert om.logodds()[rc[0], rc[1]] == lo[rc[0], rc[1]]


def test_max_fusion_takes_the_strongest_view_for_and_sums_the_views_against() -> None:
    """Three views of the same wall cell from the same pose, scores 9, 7 and 2 at offset 4
    (evidence +5, +3, −2): summed 6; fused by "max" 5 − 2 = 3. A seen-free cell in front of
    the wall: −0.3 per view either way (−0.9)."""
    rc = GRID.world_to_cell(np.array([[2.0, 0.0]]))[0]
    front = GRID.world_to_cell(np.array([[1.0, 0.0]]))[0]
    out = {}
    for fusion in ("sum", "max"):
        om = ObjectMap(GRID, CAM, ObjectMapConfig(fusion=fusion))  # bearing, logit, offset 4
        for score in (9.0, 7.0, 2.0):
            om.add_view(wall(2.0), ORIGIN, np.full((1, 4), score, dtype=np.float32))
        out[fusion] = om.logodds()
        assert out[fusion][front[0], front[1]] == pytest.approx(-0.9)
    assert out["sum"][rc[0], rc[1]] == pytest.approx(6.0)
    assert out["max"][rc[0], rc[1]] == pytest.approx(3.0)
    with pytest.raises(ConnavError, match="fusion 'mean'"):
        ObjectMap(GRID, CAM, ObjectMapConfig(fusion="mean"))


def test_a_map_that_claims_nothing_is_read_again_at_the_fallback_offset() -> None:
    """Offset 6, fallback 4, the strongest view's evidence. One view of the wall ahead scoring
    5: at 6 its cell gets 5 − 6 = −1 and no cell is above even odds, so the map is read at 4:
    +1 there, the seen-free cells −0.3 either way. A second view elsewhere scoring 7 (+1 at
    6) claims the target, so the first view's cell keeps −1."""
    cfg = ObjectMapConfig(logit_offset=6.0, fusion="max", fallback_offset=4.0)
    rc = GRID.world_to_cell(np.array([[2.0, 0.0]]))[0]
    front = GRID.world_to_cell(np.array([[1.0, 0.0]]))[0]
    behind = GRID.world_to_cell(np.array([[-2.0, 0.0]]))[0]
    without = ObjectMap(GRID, CAM, dataclasses.replace(cfg, fallback_offset=None))
    om = ObjectMap(GRID, CAM, cfg)
    for m in (without, om):
        m.add_view(wall(2.0), ORIGIN, np.full((1, 4), 5.0, dtype=np.float32))
    assert without.logodds()[rc[0], rc[1]] == pytest.approx(-1.0)
    assert without.logodds().max() == 0.0  # no claim: only uncovered cells reach 0
    assert om.logodds()[rc[0], rc[1]] == pytest.approx(1.0)
    assert om.logodds()[front[0], front[1]] == pytest.approx(-0.3)
    om.add_view(wall(2.0), SE2(0.0, 0.0, math.pi), np.full((1, 4), 7.0, dtype=np.float32))
    assert om.logodds()[rc[0], rc[1]] == pytest.approx(-1.0)
    assert om.logodds()[behind[0], behind[1]] == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"fallback_offset": 4.0, "calibration": "zscore"}, "needs calibration 'logit'"),
        ({"fallback_offset": 4.0}, "fallback_offset 4.0 must be a number below logit_offset 4.0"),
        ({"fallback_offset": 7.0, "logit_offset": 6.0}, "below logit_offset 6.0"),
        ({"fallback_offset": float("nan")}, "fallback_offset nan"),
        ({"range_quantile": 1.5}, "range_quantile 1.5 must be in \\[0, 1\\]"),
        ({"range_quantile": float("nan")}, "range_quantile nan"),
    ],
)
def test_a_bad_fallback_offset_or_range_quantile_is_refused_when_the_config_is_made(
    kw: dict[str, object], match: str
) -> None:
    with pytest.raises(ConnavError, match=match):
        ObjectMapConfig(**kw)  # type: ignore[arg-type]


@fast
@given(
    st.integers(0, 10_000),
    st.sampled_from(["bearing", "paper"]),
    st.sampled_from(["logit", "zscore"]),
    st.sampled_from(["sum", "max"]),
    st.sampled_from([None, 1.0]),
)
def test_stacked_views_equal_view_by_view(
    seed: int, estimator: str, calibration: str, fusion: str, fallback: float | None
) -> None:
    rng = np.random.default_rng(seed)
    if calibration == "zscore":
        fallback = None  # the fallback reads head scores (log-odds) only
    cfg = ObjectMapConfig(
        estimator=estimator, calibration=calibration, fusion=fusion, fallback_offset=fallback
    )
    om = ObjectMap(GRID, CAM, cfg)
    geoms, sims = [], []
    for _ in range(6):
        pose = SE2(*rng.uniform(-2, 2, size=2), rng.uniform(-math.pi, math.pi))
        depth = rng.uniform(0.5, 4.0, size=(H, W)).astype(np.float32)
        s = rng.normal(0, 4, size=(2, 4)).astype(np.float32)
        g = om.view_geometry(depth, pose, (2, 4))
        om.add_view(None, None, s, geometry=g)
        geoms.append(g)
        sims.append(s)
    lo, covered = StackedViews(GRID, cfg, geoms).logodds(np.stack(sims))
    np.testing.assert_allclose(lo, om.logodds(), atol=1e-4)
    assert np.array_equal(covered, om.covered())


def test_probability_is_kept_until_the_next_view_and_read_only() -> None:
    om = paper()
    om.add_view(wall(5.0), ORIGIN, 0.8)
    p = om.probability()
    assert om.probability() is p and not p.flags.writeable
    expect = 1.0 / (1.0 + np.exp(-om.logodds().astype(np.float64)))
    np.testing.assert_allclose(p, expect, rtol=1e-6)
    om.add_view(wall(5.0), SE2(0.0, 0.0, math.pi), 0.2)
    q = om.probability()
    assert q is not p and not np.array_equal(q, p)


def test_block_range_quantile_by_hand() -> None:
    """One block of eight pixels, an object at 1 m over three of them and the wall behind at
    3 m over four, one pixel without a surface: the median of the seven finite ranges is the
    wall's 3 m; the 35th percentile lies 0.35 · 6 = 2.1 places up them, between the third
    (1 m) and the fourth (3 m): 1 + 0.1 · 2 = 1.2 m, at the object."""
    from connav.mapping.object_map import _block_ranges

    block = np.array([[1.0, 3.0, 1.0, 3.0], [3.0, np.inf, 1.0, 3.0]], dtype=np.float32)
    assert _block_ranges(block, 1, 1)[0, 0] == 3.0
    assert _block_ranges(block, 1, 1, 0.35)[0, 0] == pytest.approx(1.2, abs=1e-6)
    assert _block_ranges(block, 1, 1, 0.0)[0, 0] == 1.0
    assert _block_ranges(np.full((2, 4), np.inf), 1, 1, 0.35)[0, 0] == np.inf


@fast
@given(
    st.integers(0, 10_000),
    st.sampled_from([(1, 1), (2, 4), (4, 4), (3, 5), (7, 7)]),
    st.floats(0.0, 1.0),
    st.sampled_from([0.5, 0.0, 0.35, 1.0]),
)
def test_block_ranges_are_each_blocks_quantile_of_its_finite_ranges(
    seed: int, shape: tuple[int, int], inf_share: float, quantile: float
) -> None:
    """Against ``np.median`` (0.5, bit for bit) and ``np.quantile`` (others, to rounding)."""
    from connav.mapping.object_map import _block_ranges

    rng = np.random.default_rng(seed)
    h, w = shape
    image = rng.uniform(0.2, 5.0, size=(28, 35)).round(1)  # ties, as real ranges have
    image[rng.random(image.shape) < inf_share] = np.inf
    rows = np.linspace(0, 28, h + 1).round().astype(int)
    for hh, ww in ((28, 35), (28, 28)):  # blocks unequal, and equal where 28 divides
        img = image[:hh, :ww]
        cols = np.linspace(0, ww, w + 1).round().astype(int)
        expect = np.full(shape, np.inf)
        for i in range(h):
            for j in range(w):
                block = img[rows[i] : rows[i + 1], cols[j] : cols[j + 1]]
                finite = block[np.isfinite(block)]
                if len(finite):
                    expect[i, j] = (
                        np.median(finite) if quantile == 0.5 else np.quantile(finite, quantile)
                    )
        got = _block_ranges(img, h, w, quantile)
        if quantile == 0.5:
            assert np.array_equal(got, expect)
        else:
            np.testing.assert_allclose(got, expect, rtol=1e-12)


@fast
@given(
    st.integers(0, 10_000),
    st.sampled_from(["bearing", "paper"]),
    st.floats(-9.0, 6.0),
    st.sampled_from(["sum", "max"]),
    st.sampled_from([None, 1.0]),
)
def test_peaks_are_the_cells_that_can_reach_even_odds(
    seed: int, estimator: str, shift: float, fusion: str, fallback: float | None
) -> None:
    """``peaks`` holds every covered cell of log-odds >= 0 with the dense map's value there,
    and every covered cell it leaves out is below 0 (``shift`` moves the similarities across
    the evidence threshold, from no positive column to many; with a fallback offset, both
    read a map without a claim again at it)."""
    rng = np.random.default_rng(seed)
    cfg = ObjectMapConfig(estimator=estimator, fusion=fusion, fallback_offset=fallback)
    om = ObjectMap(GRID, CAM, cfg)
    geoms, sims = [], []
    for _ in range(6):
        pose = SE2(*rng.uniform(-2, 2, size=2), rng.uniform(-math.pi, math.pi))
        depth = rng.uniform(0.5, 4.0, size=(H, W)).astype(np.float32)
        geoms.append(om.view_geometry(depth, pose, (2, 4)))
        sims.append((rng.normal(0, 3, size=(2, 4)) + cfg.logit_offset + shift).astype(np.float32))
    stacked = StackedViews(GRID, cfg, geoms)
    lo, covered = stacked.logodds(np.stack(sims))
    cells, peak_lo = stacked.peaks(np.stack(sims))
    assert np.all(np.diff(cells) > 0)
    np.testing.assert_allclose(peak_lo, lo.ravel()[cells], atol=1e-5)
    left = np.setdiff1d(np.flatnonzero(covered.ravel()), cells)
    assert np.all(lo.ravel()[left] < 0)
    assert set(np.flatnonzero(covered.ravel() & (lo.ravel() >= 0))) <= set(cells.tolist())


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(1, 4),
    h=st.integers(1, 7),
    w=st.integers(1, 7),
    levels=st.integers(1, 4),
    seed=st.integers(0, 2**32 - 1),
)
def test_argmax_rows_is_numpys_first_maximum_in_either_layout(
    n: int, h: int, w: int, levels: int, seed: int
) -> None:
    """The per-column arg-max the map reads: ``np.argmax(axis=1)`` (the first of equal maxima,
    few distinct values make ties) and the maxima, on a C-ordered ``(N, h, w)`` array and on
    the proxy's ``(N, w, h)`` rows seen as ``(N, h, w)``."""
    from connav.mapping.object_map import _argmax_rows

    rng = np.random.default_rng(seed)
    s = rng.integers(0, levels, size=(n, h, w)).astype(np.float32)
    column_major = np.ascontiguousarray(s.transpose(0, 2, 1)).transpose(0, 2, 1)
    for a in (s, column_major):
        row, best = _argmax_rows(a)
        assert np.array_equal(row, np.argmax(s, axis=1))
        assert np.array_equal(best, s.max(axis=1))
