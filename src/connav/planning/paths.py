"""Grid shortest paths under 4-connected moves, shared by the global and the local planner.

The paper plans on its obstacle map "using Dijkstra's algorithm, and movement is restricted to
four directions: forward, backward, left, and right". :class:`GridPaths` runs that search once
from one source cell over the traversable cells and then answers distances and paths to any
number of cells.

Every move costs one cell, and with unit weights Dijkstra's algorithm settles nodes in exactly
breadth-first order, so the search is ``scipy.sparse.csgraph.breadth_first_order``: the same
distances and a shortest-path predecessor tree, measured 6-10x faster than ``csgraph.dijkstra``
on a 500 x 500 grid (the planner's time budget is 100 ms per decision). Distances are read off
the BFS levels; the tests check them against ``csgraph.dijkstra``.

Grids are row-major ``(row = y, col = x)``; distances are in cells (moves), so a path of ``K``
cells has length ``K - 1`` cells, ``(K - 1) * resolution`` metres.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import sparse
from scipy.sparse import csgraph

from connav.geometry import GridSpec
from connav.world.navgrid import MoveLattice, move_lattice

IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]
FloatArray = NDArray[np.float64]


class GridPaths:
    """Single-source 4-connected shortest paths over ``traversable`` cells.

    ``traversable`` is a ``(rows, cols)`` bool mask of the cells the robot may occupy; ``source``
    is the ``(row, col)`` it starts from. If the source cell is not traversable it is treated as
    traversable for this search only: the robot may stand on a cell that the latest map marks as
    inflated (a new obstacle seen close by), and it must still be able to plan its way out.

    Attributes:
        distance_cells: ``(rows, cols)`` float, moves from the source (``inf`` if unreachable).
    """

    def __init__(self, traversable: ArrayLike, source: tuple[int, int]) -> None:
        trav = np.array(traversable, dtype=bool)  # a copy: the source may be set below
        if trav.ndim != 2:
            raise ValueError(f"traversable must be 2-D, got shape {trav.shape}")
        rows, cols = trav.shape
        r0, c0 = int(source[0]), int(source[1])
        if not (0 <= r0 < rows and 0 <= c0 < cols):
            raise ValueError(f"source {(r0, c0)} is outside the grid {(rows, cols)}")
        trav[r0, c0] = True
        self.shape: tuple[int, int] = (rows, cols)
        self.source: tuple[int, int] = (r0, c0)
        # Search only the bounding box of the traversable cells: no path leaves it, and a
        # robot's map is mostly unknown (a 501 x 501 grid, a few thousand known cells).
        in_rows, in_cols = np.flatnonzero(trav.any(axis=1)), np.flatnonzero(trav.any(axis=0))
        self._top, self._left = int(in_rows[0]), int(in_cols[0])
        box = trav[self._top : int(in_rows[-1]) + 1, self._left : int(in_cols[-1]) + 1]
        h, w = box.shape
        self._width = w

        # The graph has a node per cell (node id = row * w + col) and four CSR slots per
        # node, one per direction; a move that leaves the box or touches a non-traversable
        # cell is a self-loop instead, which a search ignores. No index remapping, no counting.
        n = h * w
        ids = np.arange(n, dtype=np.int32).reshape(h, w)
        slots = np.empty((h, w, 4), dtype=np.int32)
        slots[...] = ids[:, :, None]
        vertical = box[1:, :] & box[:-1, :]  # (r, c) <-> (r + 1, c)
        horizontal = box[:, 1:] & box[:, :-1]  # (r, c) <-> (r, c + 1)
        slots[1:, :, 0] = np.where(vertical, ids[:-1, :], ids[1:, :])  # up
        slots[:, 1:, 1] = np.where(horizontal, ids[:, :-1], ids[:, 1:])  # left
        slots[:, :-1, 2] = np.where(horizontal, ids[:, 1:], ids[:, :-1])  # right
        slots[:-1, :, 3] = np.where(vertical, ids[1:, :], ids[:-1, :])  # down
        indptr = np.arange(0, 4 * n + 1, 4, dtype=np.int32)
        graph = sparse.csr_matrix((np.ones(4 * n), slots.ravel(), indptr), shape=(n, n))

        start = (r0 - self._top) * w + (c0 - self._left)
        order, pred = csgraph.breadth_first_order(
            graph, start, directed=True, return_predecessors=True
        )
        self._pred = np.asarray(pred, dtype=np.int64)
        dist = np.full(n, np.inf)
        dist[order] = _bfs_levels(np.asarray(order, dtype=np.int64), self._pred, n)
        self.distance_cells: FloatArray = np.full((rows, cols), np.inf)
        self.distance_cells[self._top : self._top + h, self._left : self._left + w] = dist.reshape(
            h, w
        )

    def reachable(self, cells: ArrayLike) -> BoolArray:
        """For ``(N, 2)`` ``(row, col)`` cells, whether each is reachable (out of grid: False)."""
        c = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        rows, cols = self.shape
        ok = (c[:, 0] >= 0) & (c[:, 0] < rows) & (c[:, 1] >= 0) & (c[:, 1] < cols)
        out = np.zeros(len(c), dtype=bool)
        out[ok] = np.isfinite(self.distance_cells[c[ok, 0], c[ok, 1]])
        return out

    def path_to(self, cell: tuple[int, int] | ArrayLike) -> IntArray:
        """Cells ``(K, 2)`` from the source to ``cell``, both included; ``(0, 2)`` if unreachable.

        Consecutive cells differ by one 4-connected move, so ``K - 1 == distance_cells[cell]``.
        """
        rc = np.asarray(cell, dtype=np.int64).reshape(2)
        if not self.reachable(rc[None])[0]:
            return np.zeros((0, 2), dtype=np.int64)
        w = self._width
        node = (int(rc[0]) - self._top) * w + (int(rc[1]) - self._left)
        nodes = [node]
        # One step per cell of this path (O(K)), not per cell of the grid.
        while True:
            node = int(self._pred[node])
            if node < 0:  # the source's predecessor is csgraph's -9999
                break
            nodes.append(node)
        flat = np.array(nodes[::-1], dtype=np.int64)
        return np.stack([flat // w + self._top, flat % w + self._left], axis=1)


def _bfs_levels(order: IntArray, pred: IntArray, n: int) -> IntArray:
    """The BFS depth of each node of ``order`` (a breadth-first order from ``order[0]``).

    In a BFS order the position of each node's parent never decreases along the order, so level
    ``k + 1`` ends where parent positions reach the end of level ``k``: one ``searchsorted`` per
    level (a loop over distances, not over cells).
    """
    m = len(order)
    position = np.empty(n, dtype=np.int64)
    position[order] = np.arange(m, dtype=np.int64)
    parent_pos = np.full(m, -1, dtype=np.int64)
    parent_pos[1:] = position[pred[order[1:]]]
    bounds = [0, 1]
    while bounds[-1] < m:
        bounds.append(int(np.searchsorted(parent_pos, bounds[-1], side="left")))
    return np.repeat(np.arange(len(bounds) - 1, dtype=np.int64), np.diff(bounds))


def map_lattice(
    grid: GridSpec,
    traversable: np.ndarray,
    xy: np.ndarray,
    yaw_rad: float,
    step_m: float,
    blocked: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
) -> MoveLattice:
    """The robot's move lattice from ``xy`` (axes: ``yaw_rad`` and its left) over the box of
    the ``traversable`` cells of a map on ``grid``: a move is clear when its points, every half
    cell, stand on traversable cells, the robot's own cell always allowed (the latest map may
    count it as inflated); ``blocked`` as :func:`~connav.world.navgrid.move_lattice`."""
    xy = np.asarray(xy, dtype=np.float64)
    rows, cols = np.nonzero(traversable)
    if len(rows) == 0:
        lo = hi = xy
    else:
        lo = np.minimum(grid.cell_to_world(np.array([[rows.min(), cols.min()]]))[0], xy)
        hi = np.maximum(grid.cell_to_world(np.array([[rows.max(), cols.max()]]))[0], xy)
    own = grid.world_to_cell(xy[None])[0]

    def passable(points: np.ndarray) -> np.ndarray:
        cells = grid.world_to_cell(points.reshape(-1, 2))
        ok = grid.in_bounds(cells)
        out = np.zeros(len(cells), dtype=bool)
        out[ok] = traversable[cells[ok, 0], cells[ok, 1]]
        out |= np.all(cells == own, axis=1)  # the robot may leave its own cell
        return out.reshape(points.shape[:-1])

    return move_lattice(
        xy, yaw_rad, step_m, lo, hi, passable, grid.resolution_m / 2, margin=1, blocked=blocked
    )
