"""How good an object map is, in three numbers (a teacher's bid before it sends the map).

Of the cells at or above ``threshold`` (the ones a sparse reply would send):

* ``peak``: the best cell's probability (0 when there is none);
* ``mass_near``: the share of their summed probability that lies within ``near_m`` of the best
  cell (cell centres, inclusive): 1 for a single blob under ``near_m`` in radius, small for a
  map spread over the house (0 when there is none);
* ``cells``: how many there are.

The best cell is the first maximum in row-major order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from connav.geometry import GridSpec

_TOL_M = 1e-9


@dataclass(frozen=True)
class MapSummary:
    peak: float
    mass_near: float
    cells: int


def summarize(
    prob: np.ndarray, grid: GridSpec, threshold: float = 0.5, near_m: float = 1.0
) -> MapSummary:
    """The summary of ``prob`` (``grid.shape`` probabilities), see the module's docstring."""
    p = np.asarray(prob, dtype=np.float32)
    if p.shape != grid.shape:
        raise ValueError(f"probabilities {p.shape} do not match the grid {grid.shape}")
    if not (math.isfinite(near_m) and near_m >= 0):
        raise ValueError(f"near_m must be finite and >= 0, got {near_m!r}")
    flat = p.ravel()
    cand = np.flatnonzero(flat >= threshold)
    if not len(cand):
        return MapSummary(0.0, 0.0, 0)
    values = flat[cand].astype(np.float64)
    best = int(np.argmax(values))
    rows, cols = np.divmod(cand, grid.cols)
    d_m = np.hypot(rows - rows[best], cols - cols[best]) * grid.resolution_m
    share = values[d_m <= near_m + _TOL_M].sum() / values.sum()
    return MapSummary(float(min(values[best], 1.0)), float(min(share, 1.0)), len(cand))
