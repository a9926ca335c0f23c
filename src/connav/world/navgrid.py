"""Traversability at 0.1 m from the meshes, geodesic distances, free-pose sampling.

A cell is *free floor* when rays cast straight down from the top of the robot's height band
(2×2 per cell) all first meet a surface at floor level; it is an *obstacle* when any of them
meets a surface inside the band ``(obstacle_min_z_m, height_m]`` or starts inside a solid
(its first hit is a back face, as inside a wall). *Traversable* cells are
free floor farther than the robot radius plus half a cell from every obstacle or unknown
cell (so a robot anywhere in a traversable cell keeps its disc off obstacles), and in the
largest 4-connected component (the house, not a sealed cupboard).

Geodesics (Dijkstra on a move graph over traversable cells, ``scipy.sparse.csgraph``): ``"4"``
is the exact shortest path under 4-connected moves (one resolution per move); ``"any"``
approximates any-angle paths with a 16-neighbourhood (moves of (1,0), (1,1) and (2,1) cells,
none cutting a corner), within 2.75 % of the Euclidean length in open space
(the bound is 1 / cos(atan(1/2) / 2)).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from connav.config import RobotConfig
from connav.errors import ConnavError
from connav.geometry import SE2, GridSpec, disk_cells
from connav.world.scene import Scene, SceneObject

# Moves in the positive half-plane only: the graph is undirected.
_MOVES = {
    "4": [(0, 1), (1, 0)],
    "any": [(0, 1), (1, 0), (1, 1), (1, -1), (1, 2), (2, 1), (1, -2), (2, -1)],
}


def move_passes(dr: int, dc: int) -> list[tuple[int, int]]:
    """Cells (offsets) a straight move of ``(dr, dc)`` passes through besides its ends."""
    if abs(dr) + abs(dc) <= 1:
        return []
    if abs(dr) == 1 and abs(dc) == 1:
        return [(dr, 0), (0, dc)]
    # Knight moves (1, 2) and (2, 1): the two cells the segment crosses on its way.
    if abs(dr) == 2:
        return [(dr // 2, 0), (dr // 2, dc)]
    return [(0, dc // 2), (dr, dc // 2)]


def _slice_cells(triangles: np.ndarray, heights: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Cells crossed by the cross-sections of ``triangles`` ``(F, 3, 3)`` at ``heights`` [m]."""
    out = np.zeros(grid.shape, dtype=bool)
    tri = triangles.astype(np.float64)
    zmin, zmax = tri[:, :, 2].min(axis=1), tri[:, :, 2].max(axis=1)
    for h in heights:
        t = tri[(zmin < h) & (zmax > h)]
        if len(t) == 0:
            continue
        sd = t[:, :, 2] - h
        pts = []
        for a, b in ((0, 1), (1, 2), (2, 0)):
            sa, sb = sd[:, a], sd[:, b]
            cross = (sa * sb) < 0
            w = np.where(cross, sa / np.where(cross, sa - sb, 1.0), np.nan)
            pts.append(t[:, a, :2] + w[:, None] * (t[:, b, :2] - t[:, a, :2]))
        p = np.stack(pts, axis=1)  # (K, 3 edges, 2); exactly two edges cross
        valid = ~np.isnan(p[:, :, 0])
        keep = valid.sum(axis=1) == 2
        p, valid = p[keep], valid[keep]
        order = np.argsort(~valid, axis=1, kind="stable")[:, :2]
        seg = np.take_along_axis(p, order[:, :, None], axis=1)  # (K, 2, 2)
        length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
        n = np.maximum(2, np.ceil(length / (grid.resolution_m / 3)).astype(np.int64) + 1)
        m = int(n.max()) if len(n) else 2
        f = np.linspace(0.0, 1.0, m)
        samples = seg[:, None, 0] + f[None, :, None] * (seg[:, None, 1] - seg[:, None, 0])
        cells = grid.world_to_cell(samples.reshape(-1, 2))
        ok = grid.in_bounds(cells)
        out[cells[ok, 0], cells[ok, 1]] = True
    return out


@dataclass
class NavGrid:
    """Traversability of one scene on a grid (world frame, z-up, metres)."""

    grid: GridSpec
    free_floor: np.ndarray  # (rows, cols) bool
    obstacle: np.ndarray  # (rows, cols) bool
    traversable: np.ndarray  # (rows, cols) bool
    robot_radius_m: float
    _index: np.ndarray | None = field(default=None, repr=False)
    _graphs: dict[str, sparse.csr_matrix] = field(default_factory=dict, repr=False)

    @staticmethod
    def from_scene(scene: Scene, robot: RobotConfig, resolution_m: float = 0.1) -> NavGrid:
        from connav.world.render import Renderer

        renderer = Renderer(scene)
        lo, hi = scene.bounds()
        grid = GridSpec.covering(lo[:2], hi[:2], resolution_m, margin_m=resolution_m)
        gx, gy = grid.cell_centres()
        q = resolution_m / 4.0
        sub = [(-q, -q), (-q, q), (q, -q), (q, q)]
        xs = np.concatenate([(gx + dx).ravel() for dx, _ in sub])
        ys = np.concatenate([(gy + dy).ravel() for _, dy in sub])
        top = robot.height_m
        origins = np.stack([xs, ys, np.full_like(xs, top)], axis=1)
        dirs = np.tile(np.array([0.0, 0.0, -1.0]), (len(xs), 1))
        hits = renderer.cast(origins, dirs)
        z = np.where(hits.hit, top - hits.distance_m, -np.inf).reshape(len(sub), *grid.shape)
        # A first hit seen from its back side means the ray started inside a solid (a wall).
        nz = renderer.face_normal[np.maximum(hits.face, 0), 2]
        inside = (hits.hit & (nz < -1e-3)).reshape(len(sub), *grid.shape)
        floor_z = robot.obstacle_min_z_m
        blocked = np.any((z > floor_z) | inside, axis=0)
        # Horizontal slices through the band catch walls of any kind: solid boxes and the
        # zero-thickness wall surfaces of scanned meshes, which rays from above never meet.
        heights = np.arange(floor_z + 0.05, robot.height_m, 0.15)
        blocked |= _slice_cells(renderer.triangles, heights, grid)
        floor = np.all(np.isfinite(z) & (z <= floor_z) & (z > -0.5), axis=0)
        return NavGrid.from_masks(grid, floor & ~blocked, blocked, robot.radius_m)

    @staticmethod
    def from_masks(
        grid: GridSpec, free_floor: np.ndarray, obstacle: np.ndarray, robot_radius_m: float
    ) -> NavGrid:
        """Traversability from hand-made masks (tests, imported occupancy maps)."""
        if free_floor.shape != grid.shape or obstacle.shape != grid.shape:
            raise ValueError("masks must have the grid's shape")
        # The robot's centre may be anywhere in its cell: inflate by half a cell more.
        disk = disk_cells(robot_radius_m / grid.resolution_m + 0.5)
        not_free = ~free_floor.astype(bool)
        near = ndimage.binary_dilation(not_free, structure=disk, border_value=1)
        trav = free_floor.astype(bool) & ~near
        labels, count = ndimage.label(trav)
        if count > 1:
            sizes = np.bincount(labels.ravel())
            sizes[0] = 0
            trav = labels == int(np.argmax(sizes))
        return NavGrid(grid, free_floor.astype(bool), obstacle.astype(bool), trav, robot_radius_m)

    # ------------------------------------------------------------------ queries
    def is_traversable(self, points_xy: np.ndarray) -> np.ndarray:
        cells = self.grid.world_to_cell(np.atleast_2d(points_xy))
        ok = self.grid.in_bounds(cells)
        out = np.zeros(len(cells), dtype=bool)
        out[ok] = self.traversable[cells[ok, 0], cells[ok, 1]]
        return out

    def segment_clear(self, a_xy: np.ndarray, b_xy: np.ndarray, step_m: float = 0.02) -> bool:
        """Whether the straight segment from ``a`` to ``b`` stays on traversable cells."""
        a, b = np.asarray(a_xy, dtype=float), np.asarray(b_xy, dtype=float)
        n = max(2, int(math.ceil(np.linalg.norm(b - a) / step_m)) + 1)
        pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        return bool(np.all(self.is_traversable(pts)))

    def distance_field(self, sources_xy: np.ndarray, connectivity: str = "4") -> np.ndarray:
        """Geodesic distance [m] from the nearest source to every cell (inf if unreachable)."""
        cells = self.grid.world_to_cell(np.atleast_2d(sources_xy))
        return self.distance_field_cells(cells, connectivity)

    def distance_field_cells(self, cells_rc: np.ndarray, connectivity: str = "4") -> np.ndarray:
        """Geodesic distance [m] from the nearest of ``cells_rc`` ``(K, 2)`` to every cell."""
        graph = self._graph(connectivity)
        cells = np.atleast_2d(np.asarray(cells_rc, dtype=np.int64))
        cells = cells[self.grid.in_bounds(cells)]
        cells = cells[self.traversable[cells[:, 0], cells[:, 1]]]
        out = np.full(self.grid.shape, np.inf)
        if len(cells) == 0:
            return out
        index = self._node_index()
        sources = np.unique(index[cells[:, 0], cells[:, 1]])
        dist = csgraph.dijkstra(graph, directed=False, indices=sources, min_only=True)
        out[self.traversable] = dist * self.grid.resolution_m
        return out

    def _node_index(self) -> np.ndarray:
        if self._index is None:
            index = np.full(self.grid.shape, -1, dtype=np.int64)
            index[self.traversable] = np.arange(int(self.traversable.sum()))
            self._index = index
        return self._index

    def _graph(self, connectivity: str) -> sparse.csr_matrix:
        """The move graph over traversable cells, edge weights in cells; built once."""
        if connectivity not in _MOVES:
            raise ConnavError(f"connectivity must be '4' or 'any', got {connectivity!r}")
        if connectivity in self._graphs:
            return self._graphs[connectivity]
        index = self._node_index()
        trav = self.traversable
        rows, cols = trav.shape
        src, dst, weight = [], [], []
        for dr, dc in _MOVES[connectivity]:
            ok = np.zeros_like(trav)
            r0, r1 = max(0, -dr), rows - max(0, dr)
            c0, c1 = max(0, -dc), cols - max(0, dc)
            ok[r0:r1, c0:c1] = trav[r0:r1, c0:c1] & trav[r0 + dr : r1 + dr, c0 + dc : c1 + dc]
            # A long move may not cut a corner: the cells it passes through must be free.
            for pr, pc in move_passes(dr, dc):
                ok[r0:r1, c0:c1] &= trav[r0 + pr : r1 + pr, c0 + pc : c1 + pc]
            r, c = np.nonzero(ok)
            src.append(index[r, c])
            dst.append(index[r + dr, c + dc])
            weight.append(np.full(len(r), math.hypot(dr, dc)))
        n = int(trav.sum())
        g = sparse.csr_matrix(
            (np.concatenate(weight), (np.concatenate(src), np.concatenate(dst))), shape=(n, n)
        )
        self._graphs[connectivity] = g
        return g

    def geodesic_m(self, a_xy: np.ndarray, b_xy: np.ndarray, connectivity: str = "4") -> float:
        d = self.distance_field(np.asarray(b_xy), connectivity)
        cell = self.grid.world_to_cell(np.atleast_2d(a_xy))[0]
        if not self.grid.in_bounds(cell[None])[0]:
            return math.inf
        return float(d[cell[0], cell[1]])

    def sample_free_pose(self, rng: np.random.Generator) -> SE2:
        """A traversable cell centre with a uniformly random yaw."""
        rc = np.argwhere(self.traversable)
        if len(rc) == 0:
            raise ConnavError("the scene has no traversable cell")
        cell = rc[int(rng.integers(len(rc)))]
        xy = self.grid.cell_to_world(cell[None])[0]
        return SE2(float(xy[0]), float(xy[1]), float(rng.uniform(-math.pi, math.pi)))

    def check_inside(self, pose: SE2) -> None:
        """Raise a clear error unless ``pose`` stands on free floor inside the house."""
        lo_x, hi_x, lo_y, hi_y = self.grid.extent_m
        cell = self.grid.world_to_cell(pose.xy[None])[0]
        if not (lo_x <= pose.x_m < hi_x and lo_y <= pose.y_m < hi_y) or (
            not self.free_floor[cell[0], cell[1]] and not self.obstacle[cell[0], cell[1]]
        ):
            raise ConnavError(
                f"pose ({pose.x_m:.2f}, {pose.y_m:.2f}) is outside the house "
                f"(x {lo_x:.1f}..{hi_x:.1f}, y {lo_y:.1f}..{hi_y:.1f} m)"
            )
        if not self.free_floor[cell[0], cell[1]]:
            raise ConnavError(f"pose ({pose.x_m:.2f}, {pose.y_m:.2f}) is inside a wall or object")

    def check_pose(self, pose: SE2) -> None:
        """Raise a clear error unless ``pose`` stands on a traversable cell."""
        self.check_inside(pose)
        if not self.is_traversable(pose.xy[None])[0]:
            raise ConnavError(
                f"pose ({pose.x_m:.2f}, {pose.y_m:.2f}) is not on free floor "
                f"(inside a wall or object, or closer than {self.robot_radius_m} m to one)"
            )

    def visible_objects(
        self,
        renderer: object,
        objects: list[SceneObject],
        camera_height_m: float,
        min_range_m: float = 0.6,
        max_range_m: float = 1.5,
    ) -> np.ndarray:
        """For each object, whether some traversable cell ``min..max_range`` from its centre
        sees it: a ray at camera height towards the centre or the top of its box hits it."""
        from connav.world.render import Renderer

        assert isinstance(renderer, Renderer)
        gx, gy = self.grid.cell_centres()
        tx, ty = gx[self.traversable], gy[self.traversable]
        origins, dirs, owner = [], [], []
        for o in objects:
            c = o.centre
            d = np.hypot(tx - c[0], ty - c[1])
            near = np.nonzero((d >= min_range_m) & (d <= max_range_m))[0]
            if len(near) == 0:
                continue
            near = near[:: max(1, len(near) // 24)]  # a spread of up to ~24 viewpoints
            eye = np.stack([tx[near], ty[near], np.full(len(near), camera_height_m)], axis=1)
            for aim_z in (c[2], 0.8 * o.bbox_max[2] + 0.2 * o.bbox_min[2]):
                v = np.array([c[0], c[1], aim_z]) - eye
                origins.append(eye)
                dirs.append(v / np.linalg.norm(v, axis=1, keepdims=True))
                owner.append(np.full(len(near), o.id))
        visible = np.zeros(len(objects), dtype=bool)
        if not origins:
            return visible
        hits = renderer.cast(np.concatenate(origins), np.concatenate(dirs))
        hit_obj = np.where(hits.hit, renderer.face_object[np.maximum(hits.face, 0)], -1)
        seen = set(np.concatenate(owner)[hit_obj == np.concatenate(owner)].tolist())
        index = {o.id: i for i, o in enumerate(objects)}
        for oid in seen:
            visible[index[oid]] = True
        return visible


@dataclass(frozen=True)
class MoveLattice:
    """Where a robot's own straight moves take it: the nodes ``origin + step_m · (i·u + j·v)``
    (``u`` its heading, ``v`` its left) over a box, an edge between neighbours whose move is
    clear, and the fewest moves from the origin (node ``i = j = 0``) to every node."""

    xy: np.ndarray  # (na, nb, 2) node positions [m]
    i: np.ndarray  # (na,) move counts along u
    j: np.ndarray  # (nb,) move counts along v
    hops: np.ndarray  # (na * nb,) fewest moves from the origin, inf where unreachable
    pred: np.ndarray  # (na * nb,) the node before each on one such path (scipy's convention)

    @property
    def origin(self) -> int:
        return int(np.flatnonzero(self.i == 0)[0] * len(self.j) + np.flatnonzero(self.j == 0)[0])

    def first_move(self, node: int) -> tuple[int, int]:
        """The first move ``(di, dj)`` of the path from the origin to ``node`` (reachable,
        not the origin)."""
        origin = self.origin
        while self.pred[node] != origin:
            node = int(self.pred[node])
        na, nb = len(self.i), len(self.j)
        a, b = np.unravel_index(node, (na, nb))
        return int(self.i[a]), int(self.j[b])


def move_lattice(
    origin_xy: np.ndarray,
    yaw_rad: float,
    step_m: float,
    lo_xy: np.ndarray,
    hi_xy: np.ndarray,
    passable: Callable[[np.ndarray], np.ndarray],
    sample_m: float,
    margin: int = 0,
    blocked: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
) -> MoveLattice:
    """Breadth-first search over the move lattice that covers the box ``[lo_xy, hi_xy]`` (plus
    ``margin`` nodes a side). ``passable(points (..., 2)) -> bool (...)`` says where the robot
    may stand; a move is clear when both its ends and points every ``<= sample_m`` along it
    are passable (the simulator checks a move so), and ``blocked(a (..., 2), b (..., 2)) ->
    bool (...)``, when given, does not rule out the move between the nodes at ``a`` and ``b``
    (moves the robot has seen refused)."""
    s = np.asarray(origin_xy, dtype=np.float64)
    c, sn = math.cos(yaw_rad), math.sin(yaw_rad)
    u, v = np.array([c, sn]), np.array([-sn, c])
    lo, hi = np.asarray(lo_xy, dtype=np.float64), np.asarray(hi_xy, dtype=np.float64)
    rel = np.array([[lo[0], lo[1]], [lo[0], hi[1]], [hi[0], lo[1]], [hi[0], hi[1]]]) - s
    a, b = rel @ u / step_m, rel @ v / step_m
    ia = np.arange(math.floor(a.min()) - margin, math.ceil(a.max()) + margin + 1)
    ib = np.arange(math.floor(b.min()) - margin, math.ceil(b.max()) + margin + 1)
    na, nb = len(ia), len(ib)
    grid_a, grid_b = np.meshgrid(ia, ib, indexing="ij")
    xy = s + step_m * (grid_a[..., None] * u + grid_b[..., None] * v)  # (na, nb, 2)
    node_ok = passable(xy)
    t = np.linspace(0.0, 1.0, max(2, int(math.ceil(step_m / sample_m)) + 1))[1:-1]
    idx = np.arange(na * nb).reshape(na, nb)
    src_parts, dst_parts = [], []
    for axis, d in ((0, u), (1, v)):
        start = xy[:-1, :] if axis == 0 else xy[:, :-1]
        clear = passable(start[..., None, :] + (t[:, None] * step_m) * d).all(axis=-1)
        ends = (
            (node_ok[:-1, :] & node_ok[1:, :]) if axis == 0 else (node_ok[:, :-1] & node_ok[:, 1:])
        )
        keep = clear & ends
        if blocked is not None:
            end = xy[1:, :] if axis == 0 else xy[:, 1:]
            keep &= ~blocked(start, end)
        src_parts.append((idx[:-1, :] if axis == 0 else idx[:, :-1])[keep])
        dst_parts.append((idx[1:, :] if axis == 0 else idx[:, 1:])[keep])
    src, dst = np.concatenate(src_parts), np.concatenate(dst_parts)
    graph = sparse.csr_matrix((np.ones(len(src)), (src, dst)), shape=(na * nb, na * nb))
    here = int(np.flatnonzero(ia == 0)[0] * nb + np.flatnonzero(ib == 0)[0])
    hops, pred = csgraph.shortest_path(
        graph, directed=False, unweighted=True, indices=here, return_predecessors=True
    )
    return MoveLattice(xy, ia, ib, hops, pred)
