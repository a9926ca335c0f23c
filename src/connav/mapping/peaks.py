"""The best separated peaks of a probability map: greedy non-maximum suppression.

The candidates are the cells at or above ``threshold``, sorted once by probability (ties: the
lower row-major index first). The best is taken, every candidate closer than
``min_separation_m`` to it is suppressed (one vectorised distance test), and so on until
``k`` are taken or none is left. Each taken cell is the maximum of the candidates within
``min_separation_m`` of it (a local maximum at that scale); the taken cells are pairwise at
least ``min_separation_m`` apart (cell centres), best first. A shoulder of a peak (a cell
below it, nearer than the separation) is never taken.
"""

from __future__ import annotations

import math

import numpy as np

from connav.errors import is_int
from connav.geometry import GridSpec

_TOL_M = 1e-9  # cell centres exactly ``min_separation_m`` apart count as separated


def find_peaks(
    prob: np.ndarray,
    grid: GridSpec,
    k: int,
    min_separation_m: float = 1.0,
    threshold: float = 0.5,
) -> np.ndarray:
    """The linear (row-major) indices of up to ``k`` peak cells of ``prob`` (``grid.shape``),
    best first (see the module's docstring)."""
    p = np.asarray(prob, dtype=np.float32)
    if p.shape != grid.shape:
        raise ValueError(f"probabilities {p.shape} do not match the grid {grid.shape}")
    if not is_int(k, numpy=True) or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    if not (math.isfinite(min_separation_m) and min_separation_m >= 0):
        raise ValueError(f"min_separation_m must be finite and >= 0, got {min_separation_m!r}")
    flat = p.ravel()
    cand = np.flatnonzero(flat >= threshold)  # NaN never passes
    cand = cand[np.lexsort((cand, -flat[cand]))]
    rows, cols = np.divmod(cand, grid.cols)
    sep_cells = (min_separation_m - _TOL_M) / grid.resolution_m
    alive = np.ones(len(cand), dtype=bool)
    taken: list[int] = []
    start = 0
    while len(taken) < k:
        rest = np.flatnonzero(alive[start:])
        if not len(rest):
            break
        i = start + int(rest[0])
        taken.append(int(cand[i]))
        start = i + 1
        d2 = (rows[start:] - rows[i]) ** 2 + (cols[start:] - cols[i]) ** 2
        alive[start:] &= d2 >= sep_cells**2
    return np.asarray(taken, dtype=np.int64)


def peak_table(prob: np.ndarray, grid: GridSpec, cells: np.ndarray) -> np.ndarray:
    """``(n, 3)`` float64 ``[x_m, y_m, p]`` of linear cell indices ``cells`` (cell centres)."""
    idx = np.asarray(cells, dtype=np.int64)
    rc = np.stack(np.divmod(idx, grid.cols), axis=-1)
    xy = grid.cell_to_world(rc).reshape(-1, 2)
    return np.column_stack([xy, np.asarray(prob, dtype=np.float64).ravel()[idx]])
