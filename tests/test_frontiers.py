"""Tests for connav.planning.frontiers and connav.planning.paths on hand-drawn grids, with the
expected frontier cells, clusters, representatives and path lengths counted by hand."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import sparse
from scipy.sparse import csgraph

from connav.geometry import GridSpec
from connav.planning.frontiers import candidate_subgoals, frontier_clusters, frontier_mask
from connav.planning.paths import GridPaths

RES = 0.1


def parse(rows: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """``.`` free, ``?`` unknown, ``#`` occupied (neither): the (free, unknown) masks."""
    a = np.array([list(r.replace(" ", "")) for r in rows])
    return a == ".", a == "?"


def cells_of(mask: np.ndarray) -> set[tuple[int, int]]:
    return {(int(r), int(c)) for r, c in np.argwhere(mask)}


def as_set(cells: np.ndarray) -> set[tuple[int, int]]:
    return {(int(r), int(c)) for r, c in cells}


# 6 x 8: free on the left and bottom, an unknown block top right, one occupied cell.
MAP_A = [
    ". . . . ? ? ? ?",
    ". . . . ? ? ? ?",
    ". . . . . ? ? ?",
    ". . # . . ? ? ?",
    ". . . . . . . .",
    ". . . . . . . .",
]
FRONTIER_A = {(0, 3), (1, 3), (2, 4), (3, 4), (4, 5), (4, 6), (4, 7)}

# The same with (3, 4) occupied: the frontier breaks into two 8-connected pieces.
MAP_B = [
    ". . . . ? ? ? ?",
    ". . . . ? ? ? ?",
    ". . . . . ? ? ?",
    ". . # . # ? ? ?",
    ". . . . . . . .",
    ". . . . . . . .",
]


# ---------------------------------------------------------------------- frontier_mask
def test_frontier_mask_hand_drawn() -> None:
    free, unknown = parse(MAP_A)
    assert cells_of(frontier_mask(free, unknown)) == FRONTIER_A


def test_frontier_mask_occupied_and_border_are_not_frontier() -> None:
    free, unknown = parse(MAP_B)
    got = cells_of(frontier_mask(free, unknown))
    assert got == {(0, 3), (1, 3), (2, 4), (4, 5), (4, 6), (4, 7)}
    # Everything known: the grid border does not count as unknown.
    assert not frontier_mask(np.ones((4, 5), bool), np.zeros((4, 5), bool)).any()


def test_frontier_mask_needs_a_4_neighbour() -> None:
    free, unknown = parse(
        [
            ". . .",
            ". . .",
            ". . ?",
        ]
    )
    # (1, 1) touches the unknown corner only diagonally.
    assert cells_of(frontier_mask(free, unknown)) == {(1, 2), (2, 1)}


def test_frontier_mask_shape_mismatch() -> None:
    with pytest.raises(ValueError, match="shape"):
        frontier_mask(np.ones((3, 3), bool), np.ones((3, 4), bool))


# ---------------------------------------------------------------------- frontier_clusters
def test_clusters_eight_connectivity_joins_diagonals() -> None:
    free, unknown = parse(MAP_A)
    clusters = frontier_clusters(frontier_mask(free, unknown), min_cells=3)
    # (1,3)-(2,4) and (3,4)-(4,5) touch only diagonally: one cluster of 7.
    assert len(clusters) == 1
    assert as_set(clusters[0]) == FRONTIER_A
    assert clusters[0].shape == (7, 2) and clusters[0].dtype == np.int64


def test_clusters_split_and_ordered_by_label() -> None:
    free, unknown = parse(MAP_B)
    clusters = frontier_clusters(frontier_mask(free, unknown), min_cells=3)
    assert [c.tolist() for c in clusters] == [
        [[0, 3], [1, 3], [2, 4]],
        [[4, 5], [4, 6], [4, 7]],
    ]
    assert frontier_clusters(frontier_mask(free, unknown), min_cells=4) == []


def test_clusters_min_cells_filtering() -> None:
    mask = np.zeros((5, 9), bool)
    mask[0, 0] = True  # 1 cell
    mask[0, 3:5] = True  # 2 cells
    mask[3, 0:3] = True  # 3 cells (first cell (3, 0))
    mask[2, 7], mask[3, 8], mask[4, 7] = True, True, True  # 3 cells, diagonal chain
    sizes = lambda k: [len(c) for c in frontier_clusters(mask, min_cells=k)]  # noqa: E731
    assert sizes(1) == [1, 2, 3, 3]
    assert sizes(2) == [2, 3, 3]
    assert sizes(3) == [3, 3]
    assert sizes(4) == []
    # Label order: the row-major order of each component's first cell.
    got = frontier_clusters(mask, min_cells=3)
    assert got[0].tolist() == [[2, 7], [3, 8], [4, 7]]
    assert got[1].tolist() == [[3, 0], [3, 1], [3, 2]]
    assert frontier_clusters(np.zeros((3, 3), bool)) == []


# ---------------------------------------------------------------------- candidate_subgoals
GRID_10 = GridSpec(0.0, 0.0, RES, 10, 10)
# centroid (0.5, 2.0); squared distances (0,0) 4.25, (0,1) 1.25, (0,2) 0.25, (0,3) 1.25,
# (1,3) 1.25, (2,3) 3.25.
L_CLUSTER = np.array([[0, 0], [0, 1], [0, 2], [0, 3], [1, 3], [2, 3]], dtype=np.int64)


def test_representative_is_nearest_reachable_to_centroid() -> None:
    reach = np.ones((10, 10), bool)
    got = candidate_subgoals([L_CLUSTER], reach, GRID_10, np.zeros((0, 2)))
    assert got.tolist() == [[0, 2]]
    # (0, 2) unreachable: (0, 1), (0, 3), (1, 3) tie at 1.25, the first in row-major order wins.
    reach[0, 2] = False
    assert candidate_subgoals([L_CLUSTER], reach, GRID_10, np.zeros((0, 2))).tolist() == [[0, 1]]
    # Only the far ends reachable: (2, 3) at 3.25 beats (0, 0) at 4.25.
    reach[:] = False
    reach[0, 0] = reach[2, 3] = True
    assert candidate_subgoals([L_CLUSTER], reach, GRID_10, np.zeros((0, 2))).tolist() == [[2, 3]]


def test_clusters_without_reachable_cell_dropped() -> None:
    line = np.array([[5, 1], [5, 2], [5, 3], [5, 4], [5, 5]], dtype=np.int64)  # centroid (5, 3)
    reach = np.zeros((10, 10), bool)
    reach[5, 2] = reach[5, 4] = True  # tie at distance 1 -> (5, 2)
    got = candidate_subgoals([L_CLUSTER, line], reach, GRID_10, np.zeros((0, 2)))
    assert got.tolist() == [[5, 2]]
    assert candidate_subgoals([L_CLUSTER], reach, GRID_10, []).shape == (0, 2)
    assert candidate_subgoals([], reach, GRID_10, []).shape == (0, 2)


def test_visited_radius_excludes_candidate() -> None:
    grid = GridSpec(0.0, 0.0, RES, 60, 60)
    cluster = np.array([[5, 5]], dtype=np.int64)  # centre (0.55, 0.55) m
    reach = np.ones(grid.shape, bool)
    near = np.array([[0.55 + 0.9, 0.55]])
    far = np.array([[0.55, 0.55 + 1.1]])
    assert candidate_subgoals([cluster], reach, grid, near).shape == (0, 2)
    assert candidate_subgoals([cluster], reach, grid, far).tolist() == [[5, 5]]
    # Any visited position counts, and the radius is a parameter.
    assert candidate_subgoals([cluster], reach, grid, np.vstack([far, near])).shape == (0, 2)
    assert candidate_subgoals([cluster], reach, grid, near, visited_radius_m=0.8).tolist() == [
        [5, 5]
    ]


def test_cluster_reaching_out_of_visited_radius_keeps_its_far_part() -> None:
    # A frontier line y = 0.55 m, x = 0.05 .. 2.95 m (cols 0..29); the robot stood at
    # (0.50, 0.55). Cols 0..14 (x <= 1.45) are within 1 m; the rest, cols 15..29, have their
    # centroid at col 22. The whole line's centroid (col 14.5) lies inside the radius: choosing
    # the representative first would drop the cluster.
    grid = GridSpec(0.0, 0.0, RES, 60, 60)
    line = np.stack([np.full(30, 5), np.arange(30)], axis=1).astype(np.int64)
    reach = np.ones(grid.shape, bool)
    assert candidate_subgoals([line], reach, grid, [[0.50, 0.55]]).tolist() == [[5, 22]]
    reach[5, 22] = False  # cols 21 and 23 tie: the first in row-major order
    assert candidate_subgoals([line], reach, grid, [[0.50, 0.55]]).tolist() == [[5, 21]]
    # Repeated visited positions change nothing; standing at x = 3.0 removes cols 20..29 (x >= 2.05).
    got = candidate_subgoals([line], reach, grid, [[0.50, 0.55], [0.50, 0.55], [3.0, 0.55]])
    assert got.tolist() == [[5, 17]]


# ---------------------------------------------------------------------- GridPaths
def assert_valid_path(path: np.ndarray, trav: np.ndarray, a: tuple[int, int], b: tuple[int, int]):
    assert tuple(path[0]) == a and tuple(path[-1]) == b
    steps = np.abs(np.diff(path, axis=0)).sum(axis=1)
    assert np.all(steps == 1)  # 4-connected moves
    inner = path[1:]
    assert np.all(trav[inner[:, 0], inner[:, 1]])


def test_open_grid_path_is_manhattan_plus_one() -> None:
    trav = np.ones((10, 12), bool)
    gp = GridPaths(trav, (1, 2))
    path = gp.path_to((7, 9))
    assert len(path) == 6 + 7 + 1
    assert gp.distance_cells[7, 9] == 13.0
    assert gp.distance_cells[1, 2] == 0.0
    assert_valid_path(path, trav, (1, 2), (7, 9))
    assert gp.path_to((1, 2)).tolist() == [[1, 2]]
    rr, cc = np.mgrid[0:10, 0:12]
    np.testing.assert_array_equal(gp.distance_cells, np.abs(rr - 1) + np.abs(cc - 2))


def test_wall_forces_hand_counted_detour() -> None:
    trav = np.ones((7, 7), bool)
    trav[0:6, 3] = False  # a wall in column 3 with a gap at row 6
    gp = GridPaths(trav, (0, 0))
    # Down 6 to row 6, across 6 to column 6, up 6 to row 0: 18 moves, 19 cells.
    path = gp.path_to((0, 6))
    assert len(path) == 19
    assert gp.distance_cells[0, 6] == 18.0
    assert_valid_path(path, trav, (0, 0), (0, 6))
    assert (6, 3) in as_set(path)
    assert np.isinf(gp.distance_cells[0, 3])  # the wall itself


def test_unreachable_gives_empty_path_and_inf() -> None:
    trav = np.ones((5, 5), bool)
    trav[:, 2] = False
    gp = GridPaths(trav, (2, 0))
    assert gp.path_to((2, 4)).shape == (0, 2)
    assert np.isinf(gp.distance_cells[2, 4])
    assert gp.reachable(np.array([[2, 4], [0, 0], [2, 1], [-1, 0], [5, 5]])).tolist() == [
        False,
        True,
        True,
        False,
        False,
    ]
    assert gp.path_to((9, 9)).shape == (0, 2)  # outside the grid: unreachable


def test_non_traversable_source_is_searched_from() -> None:
    trav = np.ones((4, 4), bool)
    trav[1, 1] = False  # the robot stands on a cell the map marks inflated
    gp = GridPaths(trav, (1, 1))
    assert not trav[1, 1]  # the caller's mask is left alone
    assert gp.distance_cells[1, 1] == 0.0
    assert len(gp.path_to((3, 3))) == 5
    # Other non-traversable cells stay blocked.
    trav2 = np.zeros((3, 3), bool)
    gp2 = GridPaths(trav2, (1, 1))
    assert gp2.path_to((1, 1)).tolist() == [[1, 1]]
    assert np.isinf(gp2.distance_cells).sum() == 8
    one = GridPaths(np.zeros((1, 1), bool), (0, 0))
    assert one.path_to((0, 0)).tolist() == [[0, 0]] and one.distance_cells.tolist() == [[0.0]]


def test_source_outside_grid() -> None:
    with pytest.raises(ValueError, match="outside"):
        GridPaths(np.ones((3, 3), bool), (3, 0))


def reference_dijkstra(trav: np.ndarray, src: tuple[int, int]) -> np.ndarray:
    """An independent 4-connected csgraph.dijkstra over every cell (blocked cells isolated)."""
    rows, cols = trav.shape
    t = trav.copy()
    t[src] = True
    ids = np.arange(rows * cols).reshape(rows, cols)
    a, b = [], []
    for r in range(rows):
        for c in range(cols):
            for dr, dc in ((0, 1), (1, 0)):
                r2, c2 = r + dr, c + dc
                if r2 < rows and c2 < cols and t[r, c] and t[r2, c2]:
                    a.append(ids[r, c])
                    b.append(ids[r2, c2])
    g = sparse.csr_matrix((np.ones(len(a)), (a, b)), shape=(rows * cols, rows * cols))
    d = csgraph.dijkstra(g, directed=False, indices=int(ids[src]))
    return np.asarray(d).reshape(rows, cols)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_distances_match_csgraph_dijkstra(seed: int) -> None:
    rng = np.random.default_rng(seed)
    trav = rng.random((23, 31)) > 0.3
    src = (int(rng.integers(23)), int(rng.integers(31)))
    gp = GridPaths(trav, src)
    np.testing.assert_array_equal(gp.distance_cells, reference_dijkstra(trav, src))
    for cell in np.argwhere(np.isfinite(gp.distance_cells))[::17]:
        path = gp.path_to(cell)
        assert len(path) == gp.distance_cells[cell[0], cell[1]] + 1
        assert_valid_path(path, trav, src, (int(cell[0]), int(cell[1])))
