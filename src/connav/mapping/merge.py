"""Aligning a teacher's object map into the student's frame and merging it, cell by cell.

A localisation hypothesis says where the student's current view stands in the teacher's frame
(``view_in_teacher``); the student knows where it stands in its own (``view_in_student``).
Then ``student_from_teacher = view_in_student ∘ view_in_teacher⁻¹`` carries teacher-frame
points into the student's frame.

:func:`align` resamples a teacher grid into the student grid by inverse mapping: each student
cell centre goes back to the teacher frame and takes the value of the teacher cell it falls
in (nearest neighbour), so a rotation leaves no holes. Cells outside the teacher grid, or
that the teacher did not send, are 0 (no evidence).

:func:`merge_channels` pools the aligned maps of the N hypotheses: **max → primary** (with the
student's own map), **sum → secondary** (how many hypotheses agree), as in the paper.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from connav.geometry import SE2, GridSpec


def student_from_teacher(view_in_teacher: SE2, view_in_student: SE2) -> SE2:
    """The transform taking teacher-frame points to the student's frame."""
    return view_in_student @ view_in_teacher.inverse()


def align(
    teacher_values: np.ndarray,
    teacher_grid: GridSpec,
    transform: SE2,
    student_grid: GridSpec,
) -> np.ndarray:
    """``student_grid.shape`` float32: the teacher map seen through ``transform`` (teacher →
    student), nearest-neighbour, 0 outside the teacher grid."""
    tv = np.asarray(teacher_values, dtype=np.float32)
    if tv.shape != teacher_grid.shape:
        raise ValueError(f"teacher values {tv.shape} do not match its grid {teacher_grid.shape}")
    out = np.zeros(student_grid.shape, dtype=np.float32)
    nz = np.argwhere(tv > 0)
    if len(nz) == 0:
        return out
    # Only the student cells near the transformed support can receive anything.
    res_t = teacher_grid.resolution_m
    corners = teacher_grid.cell_to_world(nz)
    pts = transform.apply(corners)
    pad = 2 * max(res_t, student_grid.resolution_m)
    lo = student_grid.world_to_cell((pts.min(axis=0) - pad)[None])[0]
    hi = student_grid.world_to_cell((pts.max(axis=0) + pad)[None])[0]
    r0, c0 = max(0, int(lo[0])), max(0, int(lo[1]))
    r1, c1 = min(student_grid.rows - 1, int(hi[0])), min(student_grid.cols - 1, int(hi[1]))
    if r0 > r1 or c0 > c1:
        return out
    rr, cc = np.mgrid[r0 : r1 + 1, c0 : c1 + 1]
    cells = np.stack([rr.ravel(), cc.ravel()], axis=1)
    back = transform.inverse().apply(student_grid.cell_to_world(cells))
    src = teacher_grid.world_to_cell(back)
    ok = teacher_grid.in_bounds(src)
    vals = np.zeros(len(cells), dtype=np.float32)
    vals[ok] = tv[src[ok, 0], src[ok, 1]]
    out[r0 : r1 + 1, c0 : c1 + 1] = vals.reshape(rr.shape)
    return out


def merge_channels(
    student_primary: np.ndarray, aligned: Sequence[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """``(primary, secondary)``: the max of the student's map and every aligned teacher map,
    and the sum of the aligned teacher maps (0 when there are none)."""
    primary = np.asarray(student_primary, dtype=np.float32).copy()
    secondary = np.zeros_like(primary)
    for a in aligned:
        if a.shape != primary.shape:
            raise ValueError(
                f"aligned map {a.shape} does not match the student map {primary.shape}"
            )
        np.maximum(primary, a, out=primary)
        secondary += a
    return primary, secondary
