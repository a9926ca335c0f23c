from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from connav.geometry import SE2, GridSpec, fov_mask, fov_stencil, wrap_angle

TOL = 1e-9 * 1e3  # 1e-9 relative to the 1e3 m coordinate scale
coord = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
yaw = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
poses = st.builds(SE2, coord, coord, yaw)
points = st.tuples(coord, coord).map(np.array)
res_st = st.sampled_from([0.05, 0.1, 0.2, 0.25, 0.3, 1.0])
fast = settings(max_examples=200, deadline=None)


def angle_diff(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2.0 * math.pi))


def assert_se2_close(a: SE2, b: SE2, tol: float = TOL) -> None:
    assert abs(a.x_m - b.x_m) <= tol and abs(a.y_m - b.y_m) <= tol, (a, b)
    assert angle_diff(a.yaw_rad, b.yaw_rad) <= 1e-9, (a, b)


@fast
@given(poses, poses, poses)
def test_compose_associative_and_inverse(a: SE2, b: SE2, t: SE2) -> None:
    assert_se2_close((a @ b) @ t, a @ (b @ t), tol=3 * TOL)
    assert_se2_close(t @ t.inverse(), SE2())
    assert_se2_close(t.inverse() @ t, SE2())
    assert_se2_close(t.inverse().inverse(), t)


@fast
@given(poses, poses, points)
def test_apply_consistent_with_compose(a: SE2, b: SE2, p: np.ndarray) -> None:
    np.testing.assert_allclose(a.apply(b.apply(p)), (a @ b).apply(p), rtol=0, atol=3 * TOL)
    out = a.apply(np.stack([p, -p, np.zeros(2)]))
    assert out.shape == (3, 2)
    np.testing.assert_allclose(out[0], a.apply(p), atol=TOL)
    np.testing.assert_allclose(out[2], a.xy, atol=TOL)
    np.testing.assert_allclose(a.inverse().apply(a.apply(p)), p, rtol=0, atol=3 * TOL)


@fast
@given(poses, poses)
def test_matrix_round_trip_and_product(a: SE2, b: SE2) -> None:
    m = a.matrix()
    np.testing.assert_allclose(m[2], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(m[:2, :2] @ m[:2, :2].T, np.eye(2), atol=1e-12)
    assert_se2_close(SE2.from_matrix(m), a)
    np.testing.assert_allclose((a @ b).matrix(), a.matrix() @ b.matrix(), rtol=0, atol=3 * TOL)


@fast
@given(coord, coord, yaw)
def test_yaw_wrapped(x: float, y: float, th: float) -> None:
    t = SE2(x, y, th)
    assert -math.pi <= t.yaw_rad < math.pi
    assert angle_diff(t.yaw_rad, th) <= 1e-12
    assert (t.x_m, t.y_m) == (x, y)
    assert t.as_tuple() == (t.x_m, t.y_m, t.yaw_rad)


def test_se2_and_wrap_known_values() -> None:
    t = SE2(1.0, 2.0, math.pi / 2)
    np.testing.assert_allclose(t.apply([1.0, 0.0]), [1.0, 3.0], atol=1e-12)  # +x -> +y (CCW)
    assert SE2(0, 0, math.pi).yaw_rad == -math.pi
    assert_se2_close(t.inverse(), SE2(-2.0, 1.0, -math.pi / 2))
    assert wrap_angle(math.pi) == wrap_angle(-math.pi) == -math.pi
    assert wrap_angle(0) == 0.0 and type(wrap_angle(np.float32(1.0))) is float
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


def test_se2_rejects_non_finite_and_bad_matrix() -> None:
    for bad in [(math.nan, 0, 0), (0, math.nan, 0), (0, 0, math.nan), (0, math.inf, 0)]:
        with pytest.raises(ValueError):
            SE2(*bad)
    with pytest.raises(ValueError):
        SE2.from_matrix(np.eye(2))


@fast
@given(st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False))
def test_wrap_angle_scalar(a: float) -> None:
    w = wrap_angle(a)
    assert type(w) is float
    assert -math.pi <= w < math.pi
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)


@fast
@given(st.lists(st.floats(-1e4, 1e4, allow_nan=False), min_size=1, max_size=20))
def test_wrap_angle_array(angles: list[float]) -> None:
    a = np.array(angles)
    w = wrap_angle(a)
    assert isinstance(w, np.ndarray) and w.shape == a.shape
    assert np.all((w >= -math.pi) & (w < math.pi))
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-9)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-9)
    np.testing.assert_allclose(w, [wrap_angle(x) for x in angles])


def test_wrap_angle_just_below_minus_pi() -> None:
    a = float(np.nextafter(-math.pi, -4.0))  # -3.1415926535897936
    assert -math.pi <= wrap_angle(a) < math.pi  # currently returns +pi
    assert -math.pi <= SE2(0.0, 0.0, a).yaw_rad < math.pi


side = st.integers(1, 50)
grids = st.builds(GridSpec, st.floats(-100, 100), st.floats(-100, 100), res_st, side, side)
frac = st.floats(0.01, 0.99)


@fast
@given(grids, st.integers(-60, 60), st.integers(-60, 60))
def test_cell_round_trip(g: GridSpec, r: int, c: int) -> None:
    assert g.world_to_cell(g.cell_to_world([r, c])).tolist() == [r, c]
    assert bool(g.in_bounds([r, c])) == (0 <= r < g.rows and 0 <= c < g.cols)


@fast
@given(grids, st.integers(-5, 55), st.integers(-5, 55), frac, frac)
def test_point_in_cell(g: GridSpec, r: int, c: int, fx: float, fy: float) -> None:
    p = [g.origin_x_m + (c + fx) * g.resolution_m, g.origin_y_m + (r + fy) * g.resolution_m]
    assert g.world_to_cell(p).tolist() == [r, c]
    assert g.world_to_cell(np.array([p, p])).shape == (2, 2)


def test_grid_known_values() -> None:
    g = GridSpec(-1.0, 2.0, 0.5, rows=3, cols=4)
    assert g.shape == (3, 4) and g.extent_m == (-1.0, 1.0, 2.0, 3.5)
    pts = [[-0.9, 2.1], [0.9, 3.4], [-1.1, 1.9]]
    assert g.world_to_cell(pts).tolist() == [[0, 0], [2, 3], [-1, -1]]
    np.testing.assert_allclose(g.cell_to_world([2, 1]), [-0.25, 3.25])
    assert g.in_bounds([[0, 0], [2, 3], [3, 0], [0, 4], [-1, 0]]).tolist() == [1, 1, 0, 0, 0]
    gx, gy = g.cell_centres()
    assert gx.shape == gy.shape == (3, 4)
    np.testing.assert_allclose(np.stack([gx, gy], -1)[2, 1], g.cell_to_world([2, 1]))
    assert GridSpec(**g.to_dict()) == g


@fast
@given(points, st.floats(0, 50), st.floats(0, 50), res_st, st.floats(0, 2))
def test_covering(lo: np.ndarray, w: float, h: float, res: float, margin: float) -> None:
    hi = lo + np.array([w, h])
    g = GridSpec.covering(lo, hi, res, margin_m=margin)
    x0, x1, y0, y1 = g.extent_m
    eps = 1e-9 * (1 + np.abs(lo).max())
    assert x0 <= lo[0] - margin + eps and y0 <= lo[1] - margin + eps
    assert x1 >= hi[0] + margin - eps and y1 >= hi[1] + margin - eps
    assert x1 - res < hi[0] + margin or g.cols == 1  # smallest such grid
    assert y1 - res < hi[1] + margin or g.rows == 1
    inner = lo + np.array([[0.0, 0.0], [0.5, 0.5], [0.999, 0.999]]) * [w, h]
    assert g.in_bounds(g.world_to_cell(inner)).all()


BAD_RES = [(0, 0, r, 2, 2) for r in (0.0, -0.1, math.nan, math.inf)]
BAD_SHAPE_OR_ORIGIN = [(0, 0, 0.1, 0, 2), (0, 0, 0.1, 2, -1), (math.nan, 0, 0.1, 2, 2)]


@pytest.mark.parametrize("args", BAD_RES + BAD_SHAPE_OR_ORIGIN)
def test_grid_rejects_invalid(args: tuple[float, float, float, int, int]) -> None:
    with pytest.raises(ValueError):
        GridSpec(*args)


def test_covering_rejects_zero_resolution() -> None:
    with pytest.raises(ValueError), np.errstate(divide="ignore"):
        GridSpec.covering([0.0, 0.0], [1.0, 1.0], 0.0)


HAND_YAW0 = {(0, 0), (0, 1), (-1, 1), (1, 1), (0, 2), (-1, 2), (1, 2)}
HAND_YAW90 = {(0, 0), (1, 0), (1, -1), (1, 1), (2, 0), (2, -1), (2, 1)}


def test_fov_stencil_hand_computed() -> None:
    # r = 2.5 cells; +-45 deg about +x (= +col) -> |dr| <= dc; (+-2, 2) is 2.83 cells away.
    s = fov_stencil(0.25, math.pi / 4, 0.1)
    assert s.dtype == np.int64 and s.shape == (7, 2)
    assert set(map(tuple, s.tolist())) == HAND_YAW0
    assert s[:2].tolist() == [[0, 0], [0, 1]] and s[4].tolist() == [0, 2]  # sorted by distance
    # yaw = +90 deg (facing +y = +row): |dc| <= dr.
    s90 = fov_stencil(0.25, math.pi / 4, 0.1, yaw_rad=math.pi / 2)
    assert set(map(tuple, s90.tolist())) == HAND_YAW90
    assert set(map(tuple, fov_stencil(0.1, 0.01, 0.1, math.pi).tolist())) == {(0, 0), (0, -1)}


def test_fov_mask_hand_computed() -> None:
    g = GridSpec(0.0, 0.0, 0.1, rows=7, cols=7)
    m = fov_mask(g, SE2(0.35, 0.35, 0.0), 0.25, math.pi / 4)
    assert m.shape == (7, 7) and m.dtype == np.bool_
    assert set(zip(*np.nonzero(m), strict=True)) == {(3 + r, 3 + c) for r, c in HAND_YAW0}


def test_fov_stencil_rejects_bad_args() -> None:
    for args in [(0.0, 1.0, 0.1), (1.0, 1.0, 0.0), (-1.0, 1.0, 0.1)]:
        with pytest.raises(ValueError):
            fov_stencil(*args)


radius = st.floats(0.05, 2.0)
half = st.floats(0.0, math.pi)


@fast
@given(radius, half, res_st, yaw)
def test_fov_stencil_properties(rad: float, ha: float, res: float, th: float) -> None:
    s = fov_stencil(rad, ha, res, th)
    assert len({tuple(o) for o in s.tolist()}) == len(s) and s[0].tolist() == [0, 0]
    dx, dy = s[:, 1] * res, s[:, 0] * res
    dist = np.hypot(dx, dy)
    rel = np.abs(np.asarray(wrap_angle(np.arctan2(dy, dx) - th)))
    assert np.all(dist <= rad + 1e-9)
    assert np.all((rel <= ha + 1e-9) | (dist == 0))
    assert np.all(np.diff(dist) >= -1e-12)  # sorted by distance
    # completeness: every cell clearly inside the sector is present
    n = math.ceil(rad / res) + 1
    got = set(map(tuple, s.tolist()))
    for dr in range(-n, n + 1):
        for dc in range(-n, n + 1):
            d = math.hypot(dc * res, dr * res)
            a = angle_diff(math.atan2(dr, dc), th)
            if d <= rad - 1e-6 and a <= ha - 1e-6:
                assert (dr, dc) in got


@fast
@given(radius, half, res_st, yaw)
def test_fov_stencil_rotates_with_yaw(rad: float, ha: float, res: float, th: float) -> None:
    base = {(dr, dc) for dr, dc in fov_stencil(rad, ha, res, th).tolist()}
    rot = {(dr, dc) for dr, dc in fov_stencil(rad, ha, res, th + math.pi / 2).tolist()}
    # +90 deg CCW: (dx, dy) -> (-dy, dx); with dr = dy, dc = dx that is (dr, dc) -> (dc, -dr).
    assert rot == {(dc, -dr) for dr, dc in base}


@fast
@given(radius, half, res_st, yaw, st.integers(0, 29), st.integers(0, 29), st.floats(-50, 50))
def test_fov_stencil_matches_mask(
    rad: float, ha: float, res: float, th: float, r0: int, c0: int, ox: float
) -> None:
    g = GridSpec(ox, -ox / 3, res, rows=30, cols=30)
    x, y = g.cell_to_world([r0, c0])
    pose = SE2(x, y, th)
    cells = fov_stencil(rad, ha, res, pose.yaw_rad) + np.array([r0, c0])
    expected = np.zeros(g.shape, dtype=bool)
    inside = cells[g.in_bounds(cells)]
    expected[inside[:, 0], inside[:, 1]] = True
    np.testing.assert_array_equal(fov_mask(g, pose, rad, ha), expected)
