"""Frontiers of the explored map and the candidate sub-goals the global planner scores.

A *frontier* cell is a free cell with an unknown 4-neighbour. Frontier cells are grouped into
8-connected clusters; each big enough cluster proposes one sub-goal. Following the paper, "any
area within a one-meter radius of a previously visited location is considered free of the target
object and will not be selected as a future sub-goal": a cluster's cells that close to a visited
position cannot be its sub-goal, and the sub-goal is the remaining reachable cell nearest the
centroid of the remaining cells. (Choosing the representative first and dropping the whole
cluster when it falls inside the radius loses big clusters whose centroid lies next to the
robot — the unseen ring around its own footprint joins them — and ended episodes "explored"
after the first look-around.)

Grids are row-major ``(row = y, col = x)`` in the robot's map frame.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage
from scipy.spatial import cKDTree

from connav.geometry import GridSpec

IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

_EIGHT = np.ones((3, 3), dtype=bool)


def frontier_mask(free: ArrayLike, unknown: ArrayLike) -> BoolArray:
    """Free cells with at least one unknown 4-neighbour; beyond the grid border is not unknown."""
    f = np.asarray(free, dtype=bool)
    u = np.asarray(unknown, dtype=bool)
    if f.shape != u.shape or f.ndim != 2:
        raise ValueError(f"free and unknown must be equal 2-D shapes, got {f.shape}, {u.shape}")
    near = np.zeros_like(u)
    near[1:, :] |= u[:-1, :]
    near[:-1, :] |= u[1:, :]
    near[:, 1:] |= u[:, :-1]
    near[:, :-1] |= u[:, 1:]
    return f & near


def frontier_clusters(mask: ArrayLike, min_cells: int = 3) -> list[IntArray]:
    """8-connected components of ``mask`` with at least ``min_cells`` cells.

    Each is a ``(K, 2)`` int64 array of ``(row, col)`` in row-major order; the list is ordered by
    ``scipy.ndimage.label``'s label (the row-major order of each component's first cell).
    """
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {m.shape}")
    labels, count = ndimage.label(m, structure=_EIGHT)
    if count == 0:
        return []
    flat = np.flatnonzero(labels)  # row-major
    lab = labels.ravel()[flat]
    order = np.argsort(lab, kind="stable")
    flat, lab = flat[order], lab[order]
    sizes = np.bincount(lab, minlength=count + 1)[1:]
    cells = np.stack(np.unravel_index(flat, m.shape), axis=1).astype(np.int64)
    groups = np.split(cells, np.cumsum(sizes)[:-1])
    return [g for g, s in zip(groups, sizes) if s >= min_cells]


def candidate_subgoals(
    clusters: list[IntArray],
    reachable_mask: ArrayLike,
    grid: GridSpec,
    visited_xy: ArrayLike,
    visited_radius_m: float = 1.0,
) -> IntArray:
    """One representative ``(row, col)`` per cluster, ``(M, 2)`` int64, in cluster order.

    A cluster's cells whose centre lies within ``visited_radius_m`` (inclusive) of any of the
    ``(N, 2)`` visited positions ``visited_xy`` [m, map frame] are out; the representative is
    the reachable cell among the rest nearest (Euclidean, in cells) to the centroid of the rest
    (ties: the first in row-major order). Clusters left without a reachable cell are dropped.
    """
    reach = np.asarray(reachable_mask, dtype=bool)
    if reach.shape != grid.shape:
        raise ValueError(f"reachable_mask has shape {reach.shape}, the grid {grid.shape}")
    visited = np.unique(np.asarray(visited_xy, dtype=np.float64).reshape(-1, 2), axis=0)
    tree = cKDTree(visited) if len(visited) else None
    reps: list[IntArray] = []
    for cells in clusters:  # a few dozen clusters, each vectorised
        if tree is not None:
            d, _ = tree.query(grid.cell_to_world(cells), k=1)
            cells = cells[d > visited_radius_m]
        if not len(cells):
            continue
        ok = reach[cells[:, 0], cells[:, 1]]
        if not ok.any():
            continue
        centroid = cells.mean(axis=0)
        cand = cells[ok]
        d2 = np.sum((cand - centroid) ** 2, axis=1)
        reps.append(cand[int(np.argmin(d2))])
    if not reps:
        return np.zeros((0, 2), dtype=np.int64)
    return np.stack(reps).astype(np.int64)
