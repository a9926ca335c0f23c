"""The query-based object map: per cell, the likelihood that the target is there, from the
similarity between the target image and the posed views that cover the cell.

This one estimator serves the student (its own views) and the teacher's proxy (the teacher's
history). A view *covers* the cells within ``radius_m`` (3.2 m) of it, inside its field of view,
and not behind the first surface its depth image sees along that bearing (occlusion): a cell is
covered when its distance is at most the surface range plus ``surface_band_m``.

Estimators (``ObjectMapConfig.estimator``):

* ``"paper"`` — one similarity per view, spread over every covered cell of its 40° wedge, fused as
  an occupancy-grid update: each view adds the log-odds
  ``g(s) = clip(gain · ((s − μ) / σ − offset_sd), ±cap)`` to its covered cells, where ``μ, σ``
  are the mean and spread of the similarities of all views in the map (a per-query
  calibration). Most views do not show the target, so an average view is evidence *against*
  the cells it covers: only views ``offset_sd`` spreads above the mean add to them.
* ``"bearing"`` — one similarity per feature-map column, placed by bearing and depth: the cells
  within ``surface_band_m`` of the surface seen along a column get that column's ``g(s)``; the
  cells the view sees through, in front of the surface, get ``−free_evidence`` (the target
  would have blocked the view). It uses the camera's whole horizontal FOV.

Either takes similarities from ``connav.perception.similarity`` (learned or ``oracle``).
The map is recomputed from the stored per-view records when read, so the calibration always
uses every view seen so far; records are sparse (cell index, similarity index).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy import sparse
from scipy.special import expit

from connav.config import CameraConfig
from connav.errors import ConnavError
from connav.fileio import atomic_write_many
from connav.geometry import SE2, GridSpec, wrap_angle
from connav.mapping.ros_maps import probability_to_ros, ros_map_files
from connav.world.render import pinhole_directions

ESTIMATORS = ("paper", "bearing")
CALIBRATIONS = ("zscore", "logit")
FUSIONS = ("sum", "max")


@dataclass(frozen=True)
class ObjectMapConfig:
    estimator: str = "bearing"
    radius_m: float = 3.2
    fov_deg: float = 40.0  # the paper's wedge, used by the "paper" estimator
    surface_band_m: float = 0.35
    surface_min_z_m: float = 0.05  # depth returns above this height are surfaces, not floor
    gain: float = 1.0
    # "logit" (default): s − logit_offset, for similarities that are log-odds already (the
    # cell head's scores; the offset is the prior log-odds of a cell showing the target).
    # "zscore": (s − μ) / σ − offset_sd over the map's views, for any similarity (cosines).
    calibration: str = "logit"
    logit_offset: float = 4.0
    offset_sd: float = 1.0  # zscore: similarities this many spreads above the mean are neutral
    cap: float = 8.0  # evidence for a cell is clipped at +cap …
    negative_cap: float = 4.0  # … and against it at −negative_cap
    free_evidence: float = 0.3
    # How views' evidence for one cell combines. "sum" (default): the occupancy-grid log-odds
    # update, every view an independent observation. "max": evidence *for* a cell is the
    # strongest view's alone, evidence against it still sums. One drive's views follow each
    # other 0.25 m apart and see a look-alike again and again: summed, five glimpses of it
    # outweigh the one clear view of the target.
    fusion: str = "sum"
    # A map that claims nothing (no cell above even odds) at ``logit_offset`` is read again at
    # this lower offset (``calibration="logit"`` only; None: never). One drive may see its
    # target once, from afar: its best score then falls short of the offset, the map says
    # nothing, and the student searches as if it had no teacher.
    fallback_offset: float | None = None
    # Where in a feature cell's block of depth ranges its evidence goes ("bearing"): this
    # quantile of the block's surface ranges (0.5, the median, by default). An object stands
    # in front of the wall its block also shows; a lower quantile leans to the near surface.
    range_quantile: float = 0.5

    def __post_init__(self) -> None:
        _check_config(self)  # a config file's bad name is refused when it is read


def _check_config(cfg: ObjectMapConfig) -> None:
    """A ``ConnavError`` naming the setting of ``cfg`` that is not one of the known ones."""
    for name, value, known in (
        ("estimator", cfg.estimator, ESTIMATORS),
        ("calibration", cfg.calibration, CALIBRATIONS),
        ("fusion", cfg.fusion, FUSIONS),
    ):
        if value not in known:
            raise ConnavError(f"unknown object-map {name} {value!r} (known: {', '.join(known)})")
    q = cfg.range_quantile
    if not (isinstance(q, (int, float)) and 0.0 <= q <= 1.0):
        raise ConnavError(f"object-map range_quantile {q!r} must be in [0, 1]")
    fb = cfg.fallback_offset
    if fb is not None:
        if cfg.calibration != "logit":
            raise ConnavError("an object-map fallback_offset needs calibration 'logit'")
        if not (math.isfinite(fb) and fb < cfg.logit_offset):
            raise ConnavError(
                f"object-map fallback_offset {fb!r} must be a number below logit_offset "
                f"{cfg.logit_offset!r}"
            )


def _fallback(cfg: ObjectMapConfig) -> ObjectMapConfig | None:
    """The config a map that claims nothing under ``cfg`` is read again with (None: none)."""
    if cfg.fallback_offset is None:
        return None
    return replace(cfg, logit_offset=cfg.fallback_offset, fallback_offset=None)


def _claims(logodds: np.ndarray) -> bool:
    """Whether a map's log-odds claim the target somewhere (a cell above even odds)."""
    return bool(len(logodds)) and bool(np.max(logodds) > 0)


#: The teacher's map, which a proxy serves: one drive's 224 px views, each cell seen by a few.
#: A view's cell counts as evidence from a head score of 6 (the student's own 128 px map, with
#: many views per cell, from 4), read again from 4 when nothing reaches 6; a cell's evidence
#: for the target is its strongest view's (``fusion="max"``), placed at the 35th percentile of
#: its block's surface ranges: all chosen on the validation houses, ``docs/object_map.md``.
TEACHER_MAP_CONFIG = ObjectMapConfig(
    logit_offset=6.0, fusion="max", fallback_offset=4.0, range_quantile=0.35
)
#: The teacher's map for each shipped cell head (``SHIPPED_HEADS``): the first head's was 4.
TEACHER_MAP_CONFIGS = {
    "blocks": TEACHER_MAP_CONFIG,
    "closeups": TEACHER_MAP_CONFIG,
    "colour": TEACHER_MAP_CONFIG,
    "ensemble": TEACHER_MAP_CONFIG,
    "features": ObjectMapConfig(),
}

#: The map settings for cosine similarities (the paper's, and the untrained ``learned`` and
#: ``oracle`` ablations): per-query z-scores.
COSINE_MAP_CONFIG = ObjectMapConfig(calibration="zscore", cap=4.0, negative_cap=4.0)


def _spread(sims: np.ndarray) -> tuple[float, float]:
    """Mean and spread of all the map's similarities, for the z-score (spread 1 if none)."""
    s = np.asarray(sims, dtype=np.float64).ravel()
    sd = float(s.std()) if len(s) > 1 else 0.0
    return float(s.mean()), (sd if sd > 1e-9 else 1.0)


def evidence(sims: np.ndarray, cfg: ObjectMapConfig, mu: float, sd: float) -> np.ndarray:
    """Log-odds evidence of similarities under ``cfg.calibration`` (``mu, sd`` are used by the
    z-score only), clipped to ``[−negative_cap, cap]``."""
    if cfg.calibration == "logit":
        z = np.asarray(sims).astype(np.float64) - cfg.logit_offset
    else:
        z = (sims - mu) / sd - cfg.offset_sd
    return np.clip(cfg.gain * z, -cfg.negative_cap, cfg.cap)


def _block_ranges(horizontal: np.ndarray, h: int, w: int, quantile: float = 0.5) -> np.ndarray:
    """``(h, w)`` quantile (0.5: the median) of the finite ranges [m] inside each feature
    cell's block of the ``(H, W)`` image (``inf`` where a block has none), interpolated
    between order statistics as ``np.quantile`` does: where a feature cell's evidence goes."""
    rows = np.linspace(0, horizontal.shape[0], h + 1).round().astype(int)
    cols = np.linspace(0, horizontal.shape[1], w + 1).round().astype(int)
    if horizontal.shape[0] % h == 0 and horizontal.shape[1] % w == 0:
        # Equal blocks: sort each once (inf last) and read it among its finite values.
        blocks = horizontal.reshape(h, rows[1], w, cols[1]).transpose(0, 2, 1, 3).reshape(h, w, -1)
        return _sorted_quantile(np.sort(blocks, axis=2), quantile)
    ranked = np.full(
        (h, w, int(np.diff(rows).max() * np.diff(cols).max())), np.inf, horizontal.dtype
    )
    for i in range(h):
        for j in range(w):
            block = horizontal[rows[i] : rows[i + 1], cols[j] : cols[j + 1]].ravel()
            ranked[i, j, : block.size] = np.sort(block)
    return _sorted_quantile(ranked, quantile)


def _sorted_quantile(ranked: np.ndarray, quantile: float) -> np.ndarray:
    """The ``quantile`` of the finite values of each row of ``ranked`` (sorted along its last
    axis, ``inf`` last; ``inf`` for a row without one), as float64. At 0.5 this is the median
    bit for bit: both weights are exact halves."""
    n = np.isfinite(ranked).sum(axis=-1)
    pos = quantile * np.maximum(n - 1, 0)
    below = np.floor(pos).astype(np.int64)
    lo = np.take_along_axis(ranked, below[..., None], axis=-1)[..., 0]
    hi = np.take_along_axis(ranked, np.minimum(below + 1, np.maximum(n - 1, 0))[..., None], axis=-1)
    frac = (pos - below).astype(ranked.dtype)  # in the ranges' own precision, as before
    with np.errstate(invalid="ignore"):  # inf * 0 where a row has no finite value
        value = lo * (1 - frac) + hi[..., 0] * frac
    return np.where(n > 0, value, np.full(n.shape, np.inf))


@dataclass(frozen=True)
class ViewGeometry:
    """The cells one view covers (linear indices), their distance [m], the feature column
    their bearing falls in, the first surface's range along it [m], and the median range of
    each feature cell's block [m] (``(h, w)``, ``inf`` without a surface)."""

    cells: np.ndarray
    dist: np.ndarray
    feat_col: np.ndarray
    surf: np.ndarray
    block_range: np.ndarray


@dataclass(frozen=True)
class _Record:
    cells: np.ndarray  # (K,) int64 linear cell indices
    sim_index: np.ndarray  # (K,) int64 index into sims, or -1 for "seen free"
    sims: np.ndarray  # (S,) float32 similarities of this view


class ObjectMap:
    """Accumulates posed views and their similarities to one target."""

    def __init__(
        self, grid: GridSpec, camera: CameraConfig, config: ObjectMapConfig | None = None
    ) -> None:
        self.grid = grid
        self.camera = camera
        self.config = config or ObjectMapConfig()
        self._records: list[_Record] = []
        self._cache: np.ndarray | None = None
        self._prob_of: np.ndarray | None = None  # the log-odds ``_prob`` was computed from
        self._prob = np.zeros((0, 0), dtype=np.float32)
        dirs = pinhole_directions(camera.width_px, camera.height_px, camera.hfov_deg)
        self._dirs = dirs.reshape(camera.height_px, camera.width_px, 3)
        r = self.config.radius_m
        n = math.ceil(r / grid.resolution_m) + 1
        d = np.arange(-n, n + 1)
        dr, dc = np.meshgrid(d, d, indexing="ij")
        keep = np.hypot(dr, dc) * grid.resolution_m <= r + grid.resolution_m
        self._offsets = np.stack([dr[keep], dc[keep]], axis=1)

    # ------------------------------------------------------------------ geometry
    def _horizontal(self, depth_m: np.ndarray) -> np.ndarray:
        """``(H, W)`` horizontal distance [m] of each pixel's return; ``inf`` for floor
        returns and no return."""
        cam = self.camera
        if depth_m.shape != (cam.height_px, cam.width_px):
            raise ValueError(f"depth shape {depth_m.shape} does not match the camera")
        p = math.radians(cam.pitch_deg)
        axis = self._dirs[:, :, 0]
        length = np.where(depth_m > 0, depth_m / np.maximum(axis, 1e-6), np.nan)
        local = self._dirs * length[:, :, None]
        # Pitch about the camera's y axis: x forward, z up.
        x = local[:, :, 0] * math.cos(p) - local[:, :, 2] * math.sin(p)
        z = local[:, :, 0] * math.sin(p) + local[:, :, 2] * math.cos(p) + cam.height_m
        horizontal = np.hypot(x, local[:, :, 1])
        surface = (z > self.config.surface_min_z_m) & np.isfinite(horizontal)
        return np.where(surface, horizontal, np.inf)

    def surface_range(self, depth_m: np.ndarray) -> np.ndarray:
        """``(W,)`` horizontal distance [m] to the nearest non-floor return in each pixel
        column (``inf`` where the column sees only floor or nothing)."""
        return self._horizontal(depth_m).min(axis=0)

    def view_geometry(
        self, depth_m: np.ndarray, pose: SE2, feature_shape: tuple[int, int]
    ) -> ViewGeometry:
        """What a view covers, independent of any target: computed once per view and reused
        for every query (``add_view(..., geometry=)``). ``feature_shape`` is ``(h, w)`` of the
        similarity grid (``(1, 1)`` for one similarity per view)."""
        cfg = self.config
        horizontal = self._horizontal(depth_m)
        rng_col = horizontal.min(axis=0)
        origin = self.grid.world_to_cell(pose.xy[None])[0]
        cells = origin + self._offsets
        cells = cells[self.grid.in_bounds(cells)]
        rel = self.grid.cell_to_world(cells) - pose.xy
        dist = np.hypot(rel[:, 0], rel[:, 1])
        bearing = np.asarray(wrap_angle(np.arctan2(rel[:, 1], rel[:, 0]) - pose.yaw_rad))
        bearing = np.where(dist < 1e-6, 0.0, bearing)  # the view's own cell: straight ahead
        half_hfov = math.radians(self.camera.hfov_deg) / 2
        half = math.radians(cfg.fov_deg) / 2 if cfg.estimator == "paper" else half_hfov
        inside = (np.abs(bearing) <= half + 1e-9) & (dist <= cfg.radius_m + 1e-9)
        cells, dist, bearing = cells[inside], dist[inside], bearing[inside]
        # The pixel column each cell's bearing falls in (left of the image = positive bearing).
        w_px = self.camera.width_px
        focal = 0.5 * w_px / math.tan(half_hfov)
        col = np.floor(0.5 * w_px - focal * np.tan(bearing)).astype(np.int64).clip(0, w_px - 1)
        surf = np.minimum(rng_col[col], cfg.radius_m)
        h, w = feature_shape
        block_range = _block_ranges(horizontal, h, w, cfg.range_quantile)
        linear = (cells[:, 0] * self.grid.cols + cells[:, 1]).astype(np.int64)
        return ViewGeometry(linear, dist, (col * w) // w_px, surf, block_range)

    def add_view(
        self,
        depth_m: np.ndarray | None,
        pose: SE2 | None,
        similarity: float | np.ndarray,
        geometry: ViewGeometry | None = None,
    ) -> None:
        """Add one view at ``pose`` (map frame) with its similarity: a scalar for ``paper``;
        for ``bearing`` a ``(w,)`` array per feature column, or ``(h, w)`` per feature cell (the
        evidence of a column then goes to the depth of its best cell). With ``geometry`` (from
        :meth:`view_geometry` of the same view) the depth and pose are not needed."""
        cfg = self.config
        sims = np.asarray(similarity, dtype=np.float32)
        if not np.all(np.isfinite(sims)):
            raise ValueError("similarities must be finite")
        grid_sims = sims.reshape(1, -1) if sims.ndim <= 1 else sims
        if cfg.estimator == "paper":
            grid_sims = grid_sims.reshape(1, 1) if grid_sims.size == 1 else grid_sims
        if geometry is None:
            if depth_m is None or pose is None:
                raise ValueError("add_view needs depth and pose, or a view geometry")
            geometry = self.view_geometry(depth_m, pose, grid_sims.shape)
        g = geometry
        if cfg.estimator == "paper":
            keep = g.dist <= g.surf + cfg.surface_band_m
            cells = g.cells[keep]
            sim_index = np.zeros(len(cells), dtype=np.int64)
            flat_sims = np.array([float(sims.max())], dtype=np.float32)
        else:
            h, w = grid_sims.shape
            if g.block_range.shape != (h, w):
                raise ValueError(
                    f"similarity grid {grid_sims.shape} does not match the view geometry "
                    f"{g.block_range.shape}"
                )
            best_row = np.argmax(grid_sims, axis=0)  # (w,)
            flat_sims = grid_sims[best_row, np.arange(w)]
            place = g.block_range[best_row, np.arange(w)]
            target_range = np.minimum(place[g.feat_col], cfg.radius_m)
            at_target = np.abs(g.dist - target_range) <= cfg.surface_band_m
            seen_free = g.dist < g.surf - cfg.surface_band_m
            keep = at_target | seen_free
            cells = g.cells[keep]
            sim_index = np.where(at_target[keep], g.feat_col[keep], -1).astype(np.int64)
        self._records.append(_Record(cells, sim_index, flat_sims))
        self._cache = None

    # ------------------------------------------------------------------ reading
    @property
    def n_views(self) -> int:
        return len(self._records)

    def logodds(self) -> np.ndarray:
        """``grid.shape`` float32 summed log-odds (0 where no view covered a cell)."""
        if self._cache is not None:
            return self._cache
        out = self._fused(self.config)
        again = _fallback(self.config)
        if again is not None and not _claims(out):
            out = self._fused(again)
        self._cache = out.reshape(self.grid.shape).astype(np.float32)
        return self._cache

    def _fused(self, cfg: ObjectMapConfig) -> np.ndarray:
        """``(cells,)`` float64 log-odds of every view's evidence under ``cfg``."""
        size = self.grid.rows * self.grid.cols
        if not self._records:
            return np.zeros(size, dtype=np.float64)
        mu, sd = _spread(np.concatenate([r.sims for r in self._records]))
        cells = np.concatenate([r.cells for r in self._records])
        ev = []
        for r in self._records:
            g = evidence(r.sims, cfg, mu, sd)
            ev.append(np.where(r.sim_index >= 0, g[np.maximum(r.sim_index, 0)], -cfg.free_evidence))
        return _fuse(cells, np.concatenate(ev), size, cfg.fusion)

    def probability(self) -> np.ndarray:
        """The primary channel: ``sigmoid(logodds)`` in [0, 1]; 0.5 where nothing is known
        (read-only: kept until the next view)."""
        lo = self.logodds()
        if self._prob_of is not lo:
            self._prob = expit(lo).astype(np.float32)
            self._prob.flags.writeable = False
            self._prob_of = lo
        return self._prob

    def to_ros(self, image: str = "map.pgm") -> tuple[dict[str, Any], np.ndarray]:
        """The probability as ``map_server`` reads it (``scale`` mode, the cell value is
        100·p): :func:`connav.mapping.ros_maps.probability_to_ros`."""
        return probability_to_ros(self.probability(), self.grid, image)

    def save_ros(self, path_yaml: Path) -> None:
        """Write ``path_yaml`` and its PGM beside it (same stem), both or neither; creates
        the folder."""
        p = Path(path_yaml)
        files = ros_map_files(p, *self.to_ros(image=p.with_suffix(".pgm").name))
        p.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_many(files)

    def covered(self) -> np.ndarray:
        """Cells that at least one view covered."""
        mask = np.zeros(self.grid.rows * self.grid.cols, dtype=bool)
        for r in self._records:
            mask[r.cells] = True
        return mask.reshape(self.grid.shape)

    def best_cell(self) -> tuple[int, int] | None:
        """The covered cell of highest log-odds, or None before any view."""
        if not self._records:
            return None
        lo = np.where(self.covered(), self.logodds(), -np.inf)
        r, c = np.unravel_index(int(np.argmax(lo)), lo.shape)
        return (int(r), int(c))


def _fuse(cells: np.ndarray, weights: np.ndarray, size: int, fusion: str) -> np.ndarray:
    """``(size,)`` float64 log-odds of evidence ``weights`` on ``cells`` (repeats allowed):
    summed, or (``"max"``) evidence against summed and for the strongest one alone."""
    if fusion == "sum":
        return np.bincount(cells, weights=weights, minlength=size)
    out = np.bincount(cells, weights=np.minimum(weights, 0.0), minlength=size)
    up = weights > 0
    strongest = np.zeros(size)
    np.maximum.at(strongest, cells[up], weights[up])
    return out + strongest


def _argmax_rows(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.argmax(s, axis=1)`` and the maxima of finite ``(N, h, w)`` values (the first of
    equal maxima), in either memory layout: the maxima by ``h - 1`` element-wise passes over
    the ``(N, w)`` slices, then the first row that holds each, from the last row up. On the
    proxy's rows (``MapAnswers``: a column's ``h`` rows side by side) that measured 1.15-1.5x
    faster than ``np.argmax`` along the short axis, which loops per column."""
    h = s.shape[1]
    best = s[:, 0, :].copy()
    for k in range(1, h):
        np.maximum(best, s[:, k, :], out=best)
    row = np.full(best.shape, h - 1, dtype=np.intp)
    for k in range(h - 2, -1, -1):
        row = np.where(s[:, k, :] == best, k, row)
    return row, best


class StackedViews:
    """The geometry of many views stacked once, so that the map of any query is a few
    vectorised steps (the proxy's path: one history, many targets). ``logodds(sims)`` equals
    adding every view to an :class:`ObjectMap` with the same config, to float rounding (a test
    checks it); its band tests are made in ObjectMap's precision, so both put the same cells
    in a column's ± ``surface_band_m``, at the band's edges too.

    What does not depend on the target is computed here, once. For ``bearing`` a query's map
    is a constant (the "seen free" evidence, −``free_evidence`` per covering view) plus, for
    each (view, feature column), the column's evidence on the cells near the range of its best
    feature cell. Entries are grouped by (view, column) and sorted by distance, so those cells
    are one contiguous run for each of the column's ``h`` feature cells: its start and length
    are stored, and a query gathers one run per column and adds it up (``np.bincount``; with
    ``fusion="max"`` the evidence for a cell is the largest of its entries, the evidence
    against it their sum). For ``paper`` the map is a sparse (cells × views) matrix times the
    views' evidence.
    """

    def __init__(
        self, grid: GridSpec, config: ObjectMapConfig, geometries: list[ViewGeometry]
    ) -> None:
        if not geometries:
            raise ConnavError("no views to stack")
        self.grid = grid
        self.config = config
        size = grid.rows * grid.cols
        n = [len(g.cells) for g in geometries]
        view = np.repeat(np.arange(len(geometries), dtype=np.int64), n)
        cells = np.concatenate([g.cells for g in geometries]).astype(np.int64)
        # Distances and ranges in the dtypes ObjectMap.add_view has them (float64 distances,
        # the surface ranges as the depth gave them), so that its band tests and these agree
        # on every cell, the band's edges included.
        dist = np.concatenate([g.dist for g in geometries]).astype(np.float64)
        feat_col = np.concatenate([g.feat_col for g in geometries]).astype(np.int64)
        surf = np.concatenate([g.surf for g in geometries])
        self.block_range = np.stack([g.block_range for g in geometries]).astype(np.float64)
        band = config.surface_band_m
        if config.estimator == "paper":
            keep = dist <= surf + band
            self._paper = sparse.csr_matrix(
                (np.ones(int(keep.sum())), (cells[keep], view[keep])),
                shape=(size, len(geometries)),
            )
            self._covered = np.bincount(cells[keep], minlength=size) > 0
            return
        _, h, w = self.block_range.shape
        column = view * w + feat_col  # the (view, column) group of each entry
        order = np.lexsort((dist, column))
        column, cells, dist = column[order], cells[order], dist[order]
        seen_free = dist < surf[order] - band
        # The tables are kept in the smallest exact dtypes (a 1,000-view history: ~9 MB, not
        # ~25): cells and columns as int32, the seen-free flag as bool, the run bits in one
        # byte while h <= 8.
        index_type = np.int32 if max(size, len(geometries) * w) < 2**31 else np.int64
        self._cells = cells.astype(index_type)
        # A seen-free cell that also gets a column's evidence gets that instead of −free.
        self._seen_free = seen_free
        self._free_lo = -config.free_evidence * np.bincount(cells[seen_free], minlength=size)
        self._covered = np.bincount(cells[seen_free], minlength=size) > 0
        groups = len(geometries) * w
        first = np.searchsorted(column, np.arange(groups))
        self._run_start = np.empty((groups, h), dtype=np.int64)
        self._run_len = np.empty((groups, h), dtype=np.int64)
        flat_range = self.block_range.transpose(0, 2, 1).reshape(groups, h)
        in_run = np.zeros(len(cells), dtype=np.uint32)  # bit r: in its column's run of row r
        for r in range(h):
            # The same test as ObjectMap.add_view's, entry by entry: contiguous in distance.
            target_range = np.minimum(flat_range[column, r], config.radius_m)
            at_target = np.abs(dist - target_range) <= band
            before = ~at_target & (dist < target_range)
            self._run_start[:, r] = first + np.bincount(column[before], minlength=groups)
            self._run_len[:, r] = np.bincount(column[at_target], minlength=groups)
            if h <= _MAX_MASK_ROWS:
                in_run |= at_target.astype(np.uint32) << np.uint32(r)
        # The same entries by cell (CSR): what :meth:`peaks` sums for a few cells only.
        self._by_cell: tuple[np.ndarray, ...] | None = None
        if h <= _MAX_MASK_ROWS:
            by_cell = np.argsort(cells, kind="stable")
            self._by_cell = (
                np.searchsorted(cells[by_cell], np.arange(size + 1)),  # each cell's first entry
                column[by_cell].astype(index_type),
                in_run[by_cell].astype(np.uint8 if h <= 8 else np.uint16 if h <= 16 else np.uint32),
                seen_free[by_cell],
            )

    def __len__(self) -> int:
        return len(self.block_range)

    def _free_back(self, seen_free: np.ndarray) -> np.ndarray:
        """What a seen-free entry gives back when a column's evidence replaces its −free."""
        return np.where(seen_free, self.config.free_evidence, 0.0)

    def _g(self, sims: np.ndarray, cfg: ObjectMapConfig) -> np.ndarray:
        if cfg.calibration == "logit":  # no z-score: the spread is not needed
            return evidence(sims, cfg, 0.0, 1.0)
        return evidence(sims, cfg, *_spread(sims))

    def _checked(self, sims: np.ndarray) -> np.ndarray:
        s = np.asarray(sims, dtype=np.float32)
        if s.ndim != 3 or s.shape[0] != len(self) or s.shape[1:] != self.block_range.shape[1:]:
            raise ValueError(f"similarities {s.shape} do not match the stacked views")
        return s

    def logodds(self, sims: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(logodds, covered)`` on the grid for ``(N, h, w)`` similarities (a map that
        claims nothing read again at the config's ``fallback_offset``, as ObjectMap does)."""
        s = self._checked(sims)
        rows = None if self.config.estimator == "paper" else self._column_rows(s)
        lo, covered = self._logodds(s, rows, self.config)
        again = _fallback(self.config)
        if again is not None and not _claims(lo.ravel()):
            lo, covered = self._logodds(s, rows, again)
        return lo, covered

    def _logodds(
        self,
        s: np.ndarray,
        rows: tuple[np.ndarray, np.ndarray] | None,
        cfg: ObjectMapConfig,
    ) -> tuple[np.ndarray, np.ndarray]:
        if rows is None:  # the paper's estimator: one similarity per view
            g = self._g(s.reshape(len(s), -1).max(axis=1), cfg)
            if cfg.fusion == "sum":
                lo = self._paper @ g
            else:
                lo = self._paper @ np.minimum(g, 0.0)
                lo += self._paper.multiply(np.maximum(g, 0.0)[None, :]).max(axis=1).toarray()[:, 0]
            return lo.reshape(self.grid.shape).astype(np.float32), self._covered.reshape(
                self.grid.shape
            )
        best_row, best = rows
        g = self._g(best, cfg)
        run = np.arange(len(g)) * s.shape[1] + best_row
        length = self._run_len.ravel()[run]
        index = _concat_runs(self._run_start.ravel()[run], length)
        cells = self._cells[index]
        size = len(self._free_lo)
        back = self._free_back(self._seen_free[index])
        if cfg.fusion == "sum":
            weights = np.repeat(g, length) + back
            lo = self._free_lo + np.bincount(cells, weights=weights, minlength=size)
        else:
            lo = self._free_lo + np.bincount(cells, weights=back, minlength=size)
            lo += _fuse(cells, np.repeat(g, length).astype(np.float64), size, "max")
        covered = self._covered.copy()
        covered[cells] = True
        return lo.reshape(self.grid.shape).astype(np.float32), covered.reshape(self.grid.shape)

    def peaks(self, sims: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(cells, logodds)``: the covered cells that can reach even odds (log-odds ≥ 0,
        linear indices, sorted) and their log-odds, the same as :meth:`logodds` gives there to
        float rounding; every other cell's log-odds is below 0. Only a column with evidence
        ≥ 0 can lift a cell there (the rest of a cell's terms are negative), so only the
        cells of those columns' runs are summed, entry by entry (the proxy's path). A map
        that claims nothing is read again at the config's ``fallback_offset``."""
        if self.config.estimator == "paper" or self._by_cell is None:
            lo, covered = self.logodds(sims)
            near = np.flatnonzero(covered.ravel() & (lo.ravel() > -1e-3))
            return near, lo.ravel()[near]
        s = self._checked(sims)
        rows = self._column_rows(s)  # the same for a second reading: only the offset differs
        cand, lo = self._peaks(s, rows, self.config, self._by_cell)
        again = _fallback(self.config)
        if again is not None and not _claims(lo):
            cand, lo = self._peaks(s, rows, again, self._by_cell)
        return cand, lo

    def _peaks(
        self,
        s: np.ndarray,
        rows: tuple[np.ndarray, np.ndarray],
        cfg: ObjectMapConfig,
        by_cell: tuple[np.ndarray, ...],
    ) -> tuple[np.ndarray, np.ndarray]:
        best_row, best = rows
        g = self._g(best, cfg)
        lifting = np.flatnonzero(g >= 0)
        run = lifting * s.shape[1] + best_row[lifting]
        index = _concat_runs(self._run_start.ravel()[run], self._run_len.ravel()[run])
        # The distinct cells, sorted: a boolean scatter does what np.unique would, no sort.
        mark = np.zeros(self.grid.rows * self.grid.cols, dtype=bool)
        mark[self._cells[index]] = True
        cand = np.flatnonzero(mark)
        first, column, in_run, seen_free = by_cell
        count = first[cand + 1] - first[cand]
        entry = _concat_runs(first[cand], count)
        col = column[entry]
        taken = (in_run[entry] >> best_row.astype(in_run.dtype)[col]) & 1  # 0 or 1
        # g + free_evidence where the entry was seen free, in float64 as _free_back adds it;
        # times 0 where its column's best row does not take the cell (a sum of +-0 is 0).
        terms = g.astype(np.float64)[col]
        up = None
        if cfg.fusion == "max":
            up = np.maximum(terms, 0.0)  # the evidence for: a cell's strongest entry counts
            terms -= up  # the rest is evidence against, summed with the seen-free terms
            up *= taken
        np.add(terms, self.config.free_evidence, out=terms, where=seen_free[entry])
        terms *= taken
        owner = np.repeat(np.arange(len(cand)), count)
        lo = self._free_lo[cand] + np.bincount(owner, weights=terms, minlength=len(cand))
        if up is not None and len(cand):  # every candidate has an entry: no empty run
            lo += np.maximum.reduceat(up, np.cumsum(count) - count)
        return cand, lo.astype(np.float32)

    def _column_rows(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per (view, column), flat: the feature row of its best similarity and that
        similarity (what the evidence is read from, under any offset)."""
        best_row, best = _argmax_rows(s)
        return best_row.ravel(), best.ravel()


#: Feature rows a per-entry bit mask can hold (taller feature maps sum every cell).
_MAX_MASK_ROWS = 32


def _concat_runs(start: np.ndarray, length: np.ndarray) -> np.ndarray:
    """The indices ``start[k] … start[k] + length[k] − 1`` of every run, concatenated."""
    offset = np.cumsum(length) - length
    return np.repeat(start - offset, length) + np.arange(int(length.sum()))
