"""Aligning a teacher map under a known SE2 and merging max → primary, sum → secondary."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from connav.geometry import SE2, GridSpec
from connav.mapping.merge import align, merge_channels, student_from_teacher

TEACHER = GridSpec(-2.0, -2.0, 0.1, 40, 40)
STUDENT = GridSpec(-5.0, -5.0, 0.1, 100, 100)


def blob(grid: GridSpec, x: float, y: float, half: int = 1) -> np.ndarray:
    v = np.zeros(grid.shape, dtype=np.float32)
    r, c = grid.world_to_cell(np.array([[x, y]]))[0]
    v[r - half : r + half + 1, c - half : c + half + 1] = 0.9
    return v


def test_a_quarter_turn_moves_the_blob_by_hand() -> None:
    # The 3 × 3 blob centred on the teacher cell of (1.05, 0.55). Rotating by +90° and moving
    # by (2, 0): (x, y) → (2 − y, x), so its centre goes to (1.45, 1.05).
    teacher = blob(TEACHER, 1.05, 0.55)
    out = align(teacher, TEACHER, SE2(2.0, 0.0, math.pi / 2), STUDENT)
    assert out.sum() == teacher.sum()  # a quarter turn maps cells one to one
    rc = np.argwhere(out > 0)
    centre = STUDENT.cell_to_world(rc).mean(axis=0)
    np.testing.assert_allclose(centre, [1.45, 1.05], atol=1e-9)
    assert out.max() == np.float32(0.9)


def test_the_identity_copies_the_map() -> None:
    teacher = blob(TEACHER, 0.35, -0.85, half=2)
    same = align(teacher, TEACHER, SE2(), TEACHER)
    np.testing.assert_array_equal(same, teacher)


@settings(max_examples=100, deadline=None)
@given(
    st.floats(-2.0, 2.0), st.floats(-2.0, 2.0), st.floats(-math.pi, math.pi),
    st.floats(-1.0, 1.0), st.floats(-1.0, 1.0),
)  # fmt: skip
def test_any_transform_puts_the_blob_where_the_transform_sends_it(
    tx: float, ty: float, yaw: float, bx: float, by: float
) -> None:
    teacher = blob(TEACHER, bx, by)
    centre_t = TEACHER.cell_to_world(np.argwhere(teacher > 0)).mean(axis=0)
    t = SE2(tx, ty, yaw)
    out = align(teacher, TEACHER, t, STUDENT)
    rc = np.argwhere(out > 0)
    assert 5 <= len(rc) <= 13  # 9 cells, resampled: a few more or fewer under rotation
    centre_s = STUDENT.cell_to_world(rc).mean(axis=0)
    assert np.hypot(*(centre_s - t.apply(centre_t))) <= 0.1


def test_student_from_teacher_round_trip() -> None:
    view_t = SE2(1.0, 2.0, 0.3)
    view_s = SE2(-0.5, 0.4, -1.2)
    t = student_from_teacher(view_t, view_s)
    # The view's own position maps onto itself; so does its heading.
    np.testing.assert_allclose(t.apply(view_t.xy), view_s.xy, atol=1e-12)
    assert math.isclose((t @ view_t).yaw_rad, view_s.yaw_rad, abs_tol=1e-12)


def test_merge_is_max_then_sum() -> None:
    own = np.array([[0.5, 0.2], [0.0, 0.7]], dtype=np.float32)
    a = np.array([[0.9, 0.0], [0.3, 0.0]], dtype=np.float32)
    b = np.array([[0.4, 0.1], [0.6, 0.0]], dtype=np.float32)
    primary, secondary = merge_channels(own, [a, b])
    np.testing.assert_allclose(primary, [[0.9, 0.2], [0.6, 0.7]])
    np.testing.assert_allclose(secondary, [[1.3, 0.1], [0.9, 0.0]])
    p0, s0 = merge_channels(own, [])
    np.testing.assert_array_equal(p0, own)
    assert not s0.any()
