"""Detector-aware search: choose where to look from next.

The paper's planner scores frontier cells of the obstacle map; what finds a target, though, is
the detector's 1.6 m, 40° cone. This planner's candidates are **viewpoints**: a node of the
robot's own move lattice (``robot + step_m · (i, j)`` along its map's axes, an edge where the
straight move is clear on the current map, :func:`~connav.world.navgrid.move_lattice`) and one
of ``headings`` (8: the 45° turns), from which the detector would sweep cells that are not yet
checked (:class:`~connav.mapping.coverage.DetectorCoverage`).

**What a cell is worth** (:func:`search_values`), on the student's map:

* swept cells and excluded cells: 0 (the detector has checked them, or they cannot be checked);
* unswept cells that are not free floor (surfaces, unknown space): the object map's primary
  score, but never below ``prior`` (the object map's value where it has no evidence, 0.5): the
  learned similarity may raise a cell's turn, and only the ideal detector clears one;
* unswept free floor: its primary score where the object map has evidence for it (above
  ``prior``), else 0 — the depth camera saw floor there, so no object stands on it.

**The simulated observation** from a viewpoint is the detector's cone: ``rays`` rays over the
detector's field of view, each marched cell by cell to ``range_m`` (a sample that rounds to a
cell beyond it repeats the ray's last cell) and stopped by (and including) the first occupied
cell; unknown cells are seen through (they may well be free).

**The value of a viewpoint** follows the paper's rule on that observation: the max of the cell
values it would sweep; ties (within 1e-9) by the max of the ``secondary`` channel, then the
lower cost — its moves, its turns (from the robot's heading for a turn in place, 2 for any
drive) and ``anchor_weight`` times the straight-line distance from the start [moves] of the
nearest cell it would sweep: look near the start first, from wherever that is seen best —,
then the more cells of positive value it would sweep. Among viewpoints that would sweep
nothing above ``prior``, the distance is measured from the input's ``anchor_xy`` instead
when it has one (``SearchConfig.anchor``: where to explore towards when the evidence cannot
be checked from any reachable view), by default along the shortest way round the walls of
the current map, unknown space taken as passable (``SearchConfig.anchor_distance``,
:func:`_route_moves`): the way to evidence behind a wall is through the door, not the
wall nearest to it. A viewpoint that would sweep fewer than ``min_new_cells`` such cells is
not a candidate unless no viewpoint sweeps that many (then the leftovers: a small target
may show only a few cells).
The robot's own node is a candidate too: a turn in place wins whenever a turn checks as much
as a drive.

**Cost of planning.** Viewpoints near cells worth more than ``prior`` (or with a secondary
score) are all evaluated; the others in chunks, cheapest first by a lower bound of their
cost, until no chunk left can be cheaper than the best candidate so far.
:class:`RandomViewpointPlanner` (the ``frontier`` baseline of this student) takes the
candidates of one random region (a ``region_m`` tile) instead, and keeps to that region until
it holds no candidate (``region_stay``).

Grids are row-major ``(row = y, col = x)`` in the robot's map frame; headings are yaw [rad]
counter-clockwise from +x.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import minimum_filter
from skimage.graph import MCP_Geometric

from connav.geometry import GridSpec, disk_cells, wrap_angle
from connav.planning.search_space import (
    FACE_MOVES,
    ConeSweep,
    SearchConfig,
    SearchInput,
    Viewpoint,
    cone_table,
    lattice_of,
    route_to,
    search_values,
)

# The planner's config, input, result and cone live in connav.planning.search_space.
__all__ = [
    "FACE_MOVES",
    "ConeSweep",
    "RandomViewpointPlanner",
    "SearchConfig",
    "SearchInput",
    "Viewpoint",
    "ViewpointPlanner",
    "cone_table",
    "lattice_of",
    "route_to",
    "search_values",
]

IntArray = NDArray[np.int64]

_TIE_EPS = 1e-9
_CHUNK = 256


class ViewpointPlanner:
    """The search's global planner: the best viewpoint by the paper's rule (module docstring).

    Args:
        range_m: the detector's range [m] (the paper: 1.6 m).
        fov_deg: the detector's full field of view [deg] (the paper: 40°).
        config: :class:`SearchConfig`.
    """

    random = False

    def __init__(self, range_m: float, fov_deg: float, config: SearchConfig | None = None) -> None:
        if not range_m > 0 or not 0 < fov_deg <= 360:
            raise ValueError(f"need range_m > 0 and 0 < fov_deg <= 360, got {range_m}, {fov_deg}")
        self.range_m = float(range_m)
        self.fov_deg = float(fov_deg)
        self.config = config or SearchConfig()
        self._distance_cache: dict[tuple[GridSpec, float, tuple[float, float]], np.ndarray] = {}
        self._region: tuple[int, int] | None = None  # the frontier baseline's current region

    # ------------------------------------------------------------------ evaluation
    def _moves_from(self, grid: GridSpec, step_m: float, xy: tuple[float, float]) -> np.ndarray:
        """Each cell's straight-line distance from ``xy`` [moves]; the start's (the origin)
        and the latest other point's are kept."""
        key = (grid, step_m, xy)
        if key not in self._distance_cache:
            rc = np.indices(grid.shape).reshape(2, -1).T
            cells_xy = grid.cell_to_world(rc)
            d = np.hypot(cells_xy[:, 0] - xy[0], cells_xy[:, 1] - xy[1]) / step_m
            for old in [k for k in self._distance_cache if k[2] != (0.0, 0.0)]:
                del self._distance_cache[old]
            self._distance_cache[key] = d.astype(np.float32).reshape(grid.shape)
        return self._distance_cache[key]

    def sweep(
        self,
        cells: IntArray,
        value: np.ndarray,
        secondary: np.ndarray | None,
        occupied: np.ndarray,
        resolution_m: float,
    ) -> ConeSweep:
        """The simulated cone from each of ``(M, 2)`` viewpoint cells along every heading
        (``secondary`` None: all zero), as a :class:`ConeSweep`."""
        g = value.shape
        table, weight = cone_table(
            self.range_m,
            self.fov_deg,
            float(resolution_m),
            self.config.headings,
            self.config.rays,
        )
        lo, hi = table.reshape(-1, 2).min(axis=0), table.reshape(-1, 2).max(axis=0)
        if (
            cells[:, 0].min() + lo[0] >= 0
            and cells[:, 0].max() + hi[0] < g[0]
            and cells[:, 1].min() + lo[1] >= 0
            and cells[:, 1].max() + hi[1] < g[1]
        ):
            # Every cone on the grid (the usual case): offsets of the flat index suffice.
            offsets = table[..., 0] * g[1] + table[..., 1]
            flat = (cells[:, 0] * g[1] + cells[:, 1])[:, None, None, None] + offsets[None]
            blocked = occupied.reshape(-1)[flat]
            visible = np.ones(flat.shape, dtype=bool)
        else:
            r = cells[:, None, None, None, 0] + table[None, ..., 0]
            c = cells[:, None, None, None, 1] + table[None, ..., 1]
            inside = (r >= 0) & (r < g[0]) & (c >= 0) & (c < g[1])
            flat = np.where(inside, r * g[1] + c, 0)
            blocked = ~inside | occupied.reshape(-1)[flat]
            visible = inside
        # Cells up to and including the first blocked one along each ray.
        visible[..., 1:] &= ~np.logical_or.accumulate(blocked, axis=-1)[..., :-1]
        v = np.where(visible, value.reshape(-1)[flat], np.float32(0.0))
        m = v.shape[0]
        vh = v.reshape(m, v.shape[1], -1)
        best = vh.argmax(axis=-1)
        vmax = np.take_along_axis(vh, best[..., None], axis=-1)[..., 0]
        if secondary is None:
            smax = np.zeros(vmax.shape, dtype=np.float32)
        else:
            s = np.where(visible, secondary.reshape(-1)[flat], np.float32(0.0))
            smax = s.reshape(m, s.shape[1], -1).max(axis=-1)
        # Distinct positive cells per heading: rays overlap near the viewpoint, and each
        # sample weighs 1 / (its heading's samples in its cell).
        pos = visible & (v > 0)
        count = np.where(pos, weight[None], 0.0).reshape(m, v.shape[1], -1).sum(axis=-1)
        flat = flat.reshape(m, v.shape[1], -1)
        best_flat = np.take_along_axis(flat, best[..., None], axis=-1)[..., 0]
        return ConeSweep(vmax, smax, count, best_flat, pos.reshape(flat.shape), flat)

    def choose(self, inp: SearchInput, rng: np.random.Generator) -> Viewpoint | None:
        """The next viewpoint; when none would sweep ``min_new_cells`` cells, one that sweeps
        any (the leftovers: a small target may show only a few cells); None when nothing is
        left to check."""
        best = self._choose(inp, rng, self.config.min_new_cells)
        if best is None and self.config.min_new_cells > 1:
            best = self._choose(inp, rng, 1)
        return best

    def _choose(
        self, inp: SearchInput, rng: np.random.Generator, min_cells: int
    ) -> Viewpoint | None:
        cfg = self.config
        res = inp.grid.resolution_m
        value = search_values(inp, cfg.prior)
        secondary = np.asarray(inp.secondary, dtype=np.float32)
        occupied = np.asarray(inp.occupied, dtype=bool)
        lattice = lattice_of(inp)
        hops = lattice.hops
        reach = np.flatnonzero(np.isfinite(hops))
        node_cells = inp.grid.world_to_cell(lattice.xy.reshape(-1, 2)[reach])
        ok = inp.grid.in_bounds(node_cells)
        reach, node_cells = reach[ok], node_cells[ok]
        if len(reach) == 0:
            return None
        # One cell more than the range: the cone's rays round to cells.
        radius_cells = self.range_m / res + 1.0
        keep = _near(value > 0, node_cells, radius_cells)
        reach, node_cells = reach[keep], node_cells[keep]
        anchor = (
            (0.0, 0.0)
            if inp.anchor_xy is None
            else (float(inp.anchor_xy[0]), float(inp.anchor_xy[1]))
        )
        node_anchor = np.hypot(*(lattice.xy.reshape(-1, 2)[reach] - anchor).T) / inp.step_m
        if len(reach) == 0:
            return None
        yaw = float(inp.robot_yaw_rad)
        turn = 2.0 * math.pi / cfg.headings
        # Turns from the robot's heading to each view heading (a drive turns on its way too).
        heading_turns = np.abs(
            np.round(np.asarray(wrap_angle(turn * np.arange(cfg.headings) - yaw)) / turn)
        )
        moves_all = hops[reach]
        start_moves = self._moves_from(inp.grid, inp.step_m, (0.0, 0.0))
        anchor_moves: np.ndarray | None = None  # made when first needed (below)
        # The cost in actions, at least: the moves, two turns on the way, the anchor (a cone's
        # cells lie within its range of the node's cell: their distance from the start is at
        # least the node's less the range and a cell).
        near_low = np.maximum(node_anchor - (self.range_m + res) / inp.step_m, 0.0)
        low = moves_all + np.where(moves_all > 0, 2.0, 0.0) + cfg.anchor_weight * near_low
        # Viewpoints near a cell worth more than ``prior`` (or with a secondary score) may win
        # on value: they are all evaluated; the others only win on cost, nearest first.
        high = _near(
            (value > cfg.prior + _TIE_EPS) | ((secondary > 0) & (value > 0)),
            node_cells,
            radius_cells,
        )
        if self.random:
            # The frontier baseline: the nodes of one random region (a tile of
            # ``region_m``) that holds a candidate, chosen among by cost as below.
            tile = np.floor(lattice.xy.reshape(-1, 2)[reach] / cfg.region_m).astype(np.int64)
            tiles, tile_id = np.unique(tile, axis=0, return_inverse=True)
            tile_id = tile_id.ravel()
            order = rng.permutation(len(tiles))
            if cfg.region_stay and self._region is not None:
                # The region drawn last comes first while it still holds a candidate.
                here = np.flatnonzero((tiles == np.array(self._region)).all(axis=1))
                order = np.concatenate([here, order[order != here[0]]]) if len(here) else order
            chunks = [np.flatnonzero(tile_id == t) for t in order]
            n_top = len(chunks)  # no early stop: each region is tried in turn
        else:
            rest = np.flatnonzero(~high)
            rest = rest[np.lexsort((rest, low[rest]))]
            top = np.flatnonzero(high)
            chunks = [top[i : i + _CHUNK] for i in range(0, len(top), _CHUNK)]
            n_top = len(chunks)
            chunks += [rest[i : i + _CHUNK] for i in range(0, len(rest), _CHUNK)]
        cone_secondary = secondary if secondary.any() else None
        best: tuple[tuple[float, ...], int, int, int] | None = None
        for k, idx in enumerate(chunks):
            if len(idx) == 0:
                continue
            if best is not None and not self.random and k >= n_top:
                # Nothing left is worth more than ``prior``; stop once nothing left is cheaper.
                if -best[0][0] > cfg.prior + _TIE_EPS:
                    break
                if best[0][2] <= low[idx[0]]:
                    break
            cone = self.sweep(node_cells[idx], value, cone_secondary, occupied, res)
            valid = cone.count >= min_cells - 1e-6
            if not valid.any():
                continue
            mi, hi = np.nonzero(valid)
            moves = moves_all[idx[mi]]
            cost = moves + np.where(moves > 0, 2.0, heading_turns[hi])
            vmax = cone.vmax[mi, hi]
            above = vmax > cfg.prior + _TIE_EPS
            level = np.where(above, vmax, cfg.prior)
            # Views of evidence look near the start first; views of the prior only, near the
            # anchor (the start too unless the input says otherwise). A view of the prior
            # loses to any view of evidence, so its anchor term is needed only when neither
            # this chunk nor the best so far has one (the route costs ~6 ms to make).
            near = cone.nearest(start_moves, mi, hi)
            if (
                anchor != (0.0, 0.0)
                and not above.any()
                and (best is None or -best[0][0] <= cfg.prior + _TIE_EPS)
            ):
                if anchor_moves is None:
                    anchor_moves = (
                        _route_moves(inp, anchor)
                        if cfg.anchor_distance == "route"
                        else self._moves_from(inp.grid, inp.step_m, anchor)
                    )
                near = cone.nearest(anchor_moves, mi, hi)
            cost = cost + cfg.anchor_weight * near
            keys = np.stack([-level, -cone.smax[mi, hi], cost, -cone.count[mi, hi]], axis=1)
            j = _lexbest(keys)
            key = tuple(float(x) for x in keys[j])
            cand = (key, int(idx[mi[j]]), int(hi[j]), int(cone.best_flat[mi[j], hi[j]]))
            if best is None or _better(cand[0], best[0]):
                best = cand
            if self.random:
                break  # the first region (in random order) that holds a candidate
        if best is None:
            return None
        _, i, h, bflat = best
        if self.random:
            self._region = (int(tile[i, 0]), int(tile[i, 1]))
        cone = self.sweep(node_cells[i : i + 1], value, cone_secondary, occupied, res)
        cl = np.unique(cone.flat[0, h][cone.pos[0, h]])
        node = int(reach[i])
        cols = inp.grid.cols
        return Viewpoint(
            xy=lattice.xy.reshape(-1, 2)[node].copy(),
            heading_rad=2.0 * math.pi * h / cfg.headings,
            route=route_to(lattice, node),
            value=float(cone.vmax[0, h]),
            tie_break=float(cone.smax[0, h]),
            new_cells=int(cone.count[0, h]),
            claimed=cl.astype(np.int64),
            best_cell=(bflat // cols, bflat % cols),
        )


class RandomViewpointPlanner(ViewpointPlanner):
    """The ``frontier`` baseline of the search student, as the paper's picks a random
    frontier region: a uniformly random region (a ``region_m`` tile of the lattice, drawn
    with the episode's ``rng``) among those that hold a candidate, and its best candidate by
    cost, ignoring the object map. With ``region_stay`` (the default) the region drawn last
    is kept while it still holds a candidate: a region is searched out before the next is
    drawn, rather than a new draw sending the robot across the house at every sub-goal. One
    planner per episode (it remembers its region)."""

    random = True


def _near(mask: np.ndarray, cells: IntArray, radius_cells: float) -> np.ndarray:
    """Whether each of ``cells`` lies within ``radius_cells`` of a cell of ``mask`` (computed
    over the cells' bounding box only)."""
    n = int(math.ceil(radius_cells))
    r0 = max(0, int(cells[:, 0].min()) - n)
    c0 = max(0, int(cells[:, 1].min()) - n)
    r1 = min(mask.shape[0], int(cells[:, 0].max()) + n + 1)
    c1 = min(mask.shape[1], int(cells[:, 1].max()) + n + 1)
    box = np.ascontiguousarray(mask[r0:r1, c0:c1], dtype=np.uint8)
    kernel = disk_cells(radius_cells).astype(np.uint8)
    grown = cv2.dilate(box, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return grown[cells[:, 0] - r0, cells[:, 1] - c0].astype(bool)


_SIDES = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], dtype=bool)
_CORNERS = np.array([[1, 0, 1], [0, 0, 0], [1, 0, 1]], dtype=bool)

#: A cell the map holds occupied costs this many free cells to cross: a way round is
#: preferred up to ~100 m, and a wall cell still gets a finite distance.
_WALL_COST = 1000.0


def _route_moves(inp: SearchInput, xy: tuple[float, float]) -> np.ndarray:
    """Each cell's distance [moves] from ``xy`` by the shortest way round the walls on the
    current map (8-connected, free and unknown cells passable, occupied ones at
    ``_WALL_COST``), over the box of the known cells and ``xy``; inf outside it. A lower
    bound of it is the straight-line distance."""
    grid = inp.grid
    rc = grid.world_to_cell(np.asarray(xy, dtype=np.float64)[None])[0]
    rc = np.clip(rc, 0, np.array(grid.shape) - 1)  # an anchor off the grid: its nearest cell
    known = np.asarray(inp.occupied, dtype=bool) | np.asarray(inp.free, dtype=bool)
    known[rc[0], rc[1]] = True  # the box holds the anchor
    # The box by reductions along each axis (no index arrays), as OccupancyMap.traversable.
    rows, cols = np.flatnonzero(known.any(axis=1)), np.flatnonzero(known.any(axis=0))
    pad = 20  # the detector's range and a few cells: every cell a view would sweep
    r0, r1 = max(0, rows[0] - pad), min(grid.rows, rows[-1] + pad + 1)
    c0, c1 = max(0, cols[0] - pad), min(grid.cols, cols[-1] + pad + 1)
    occ = np.asarray(inp.occupied, dtype=bool)[r0:r1, c0:c1]
    costs = np.where(occ, _WALL_COST, 1.0)
    start = (int(rc[0] - r0), int(rc[1] - c0))
    costs[start] = 1.0
    cum, _ = MCP_Geometric(costs, fully_connected=True).find_costs([start])
    # A wall cell is as far as its nearest open neighbour and the step to it: a view of it
    # needs to stand by it, not to cross it (entering it at _WALL_COST would put every
    # surface ~50 m farther than the unknown space beside it).
    open_cum = np.where(occ, np.inf, cum)
    side = minimum_filter(open_cum, footprint=_SIDES, mode="constant", cval=np.inf) + 1.0
    corner = minimum_filter(open_cum, footprint=_CORNERS, mode="constant", cval=np.inf)
    beside = np.minimum(side, corner + math.sqrt(2.0))
    cum = np.where(occ, np.minimum(cum, beside), cum)
    out = np.full(grid.shape, np.inf, dtype=np.float32)
    out[r0:r1, c0:c1] = cum * (grid.resolution_m / inp.step_m)
    return out


def _lexbest(keys: np.ndarray) -> int:
    """Index of the lexicographically smallest row, each column compared within 1e-9."""
    idx = np.arange(len(keys))
    for col in range(keys.shape[1]):
        k = keys[idx, col]
        idx = idx[k <= k.min() + _TIE_EPS]
        if len(idx) == 1:
            break
    return int(idx[0])


def _better(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    for x, y in zip(a, b):
        if x < y - _TIE_EPS:
            return True
        if x > y + _TIE_EPS:
            return False
    return False
