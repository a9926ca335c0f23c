"""The student proxy: a plug-in on the teacher that reads its history and answers queries.

``StudentProxy(history, matcher, localizer)`` structures the history once — the cell head's
codes of every view (keyed by the head and the image files' hashes) and what each view
covers (keyed by the depth files, poses, camera and map settings), both cached next to a
history folder in ``.connav/`` — and then answers (:class:`MapAnswers`):

* **object map**: a target code (or image) → the query-based object map over the teacher's
  history, in the teacher's frame, sparsified (top ``top_k`` cells with p ≥ 0.5);
* **localize**: a student view image → the localiser's hypotheses, or ``novel``;
* **bid**: a target code (and a view) → how good the map is (:meth:`StudentProxy.bid`);
* the object map in other **forms** (:meth:`StudentProxy.object_map`): ``dense`` (the
  whole map: every covered cell with its probability, below 0.5 too), ``peaks`` (the ``k`` best separated peaks, ``connav.mapping.peaks``) or
  ``text`` (the two best peaks in words from the student's view, :meth:`StudentProxy.describe`).

:meth:`StudentProxy.handle` takes request bytes and always returns reply bytes (an ``error``
reply for anything malformed); replies never carry the history's images or embeddings.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import math
import zipfile
from concurrent.futures import Executor
from pathlib import Path
from typing import Protocol

import numpy as np
from scipy.special import expit

from connav.data.history import History
from connav.errors import ConnavError, is_int
from connav.fileio import atomic_write_many
from connav.geometry import GridSpec
from connav.mapping.codec import MAX_SENT, SparseMap, sparsify
from connav.mapping.object_map import (
    TEACHER_MAP_CONFIG,
    ObjectMap,
    ObjectMapConfig,
    StackedViews,
    ViewGeometry,
)
from connav.mapping.peaks import find_peaks, peak_table
from connav.mapping.summary import summarize
from connav.perception import cellhead
from connav.perception.cellhead import CellMatcher
from connav.transfer import verbal
from connav.transfer.images import MAX_IMAGE_SIDE_PX, ImageError, decode_image, encode_image
from connav.transfer.localizers import LocalizeResult
from connav.transfer.messages import (
    MAX_PEAKS,
    BidQuery,
    BidReply,
    ErrorReply,
    LocalizeQuery,
    LocalizeReply,
    Message,
    MessageError,
    ObjectMapQuery,
    ObjectMapReply,
    TextReply,
    decode,
    encode,
    map_form_problem,
)
from connav.transfer.workers import spare_core

# The image codec lives in connav.transfer.images; named here too.
__all__ = [
    "MAX_IMAGE_SIDE_PX",
    "ImageError",
    "Localizer",
    "MapAnswers",
    "StudentProxy",
    "decode_image",
    "encode_image",
]


PEAK_SEPARATION_M = 1.0  # forms peaks and text: the peaks are at least this far apart
TEXT_PEAKS = 2  # form text: the best and the second guess
BID_NEAR_M = 1.0  # a bid's mass_near: the share within this of the best cell


class Localizer(Protocol):
    def localize(self, image: np.ndarray) -> LocalizeResult: ...


class _ScoreSplit:
    """A query with a core to spare splits its scores over two threads by cells.

    A server with several workers holds numpy's BLAS on one thread (the workers are the
    parallelism, ``connav.transfer.workers``), so one student's query alone would leave the
    second core idle through its matrix-vector products, the answer's largest part. When the
    server has a core to spare (:func:`~connav.transfer.workers.spare_core`: another worker
    idle, no request waiting) the cells from a block boundary near the middle on go to its
    helper thread (numpy releases the GIL). Each block is its own product either way, so the
    scores are equal bit for bit (tested)."""

    MIN_BLOCKS = 2  # below this a thread hand-off costs more than it saves

    @classmethod
    def scores(cls, matcher: CellMatcher, codes: np.ndarray, columns: np.ndarray) -> np.ndarray:
        """``matcher.scores_columns(codes, columns)``, split when a core is spare."""
        big = columns.shape[1] >= cls.MIN_BLOCKS * cellhead.SCORE_BLOCK_CELLS
        helper = spare_core() if big else None
        if helper is None:
            return matcher.scores_columns(codes, columns)
        return cls.split(matcher, codes, columns, helper)

    @staticmethod
    def split(
        matcher: CellMatcher, codes: np.ndarray, columns: np.ndarray, helper: Executor
    ) -> np.ndarray:
        """``matcher.scores_columns(codes, columns)``, the second half of the cells (from a
        block boundary) on ``helper``."""
        block = cellhead.SCORE_BLOCK_CELLS
        cut = max(columns.shape[1] // 2 // block, 1) * block
        try:
            rest = helper.submit(matcher.scores_columns, codes, columns[:, cut:])
        except RuntimeError:  # the server is stopping: its helper takes nothing more
            return matcher.scores_columns(codes, columns)
        first = matcher.scores_columns(codes, columns[:, :cut])
        return np.concatenate([first, rest.result()], axis=1)


class MapAnswers:
    """The object map of any target over one history, from what was computed once for all
    targets: the view codes as one ``(D, views × cells)`` matrix and the views' stacked
    geometry (:class:`~connav.mapping.object_map.StackedViews`). A query is the target
    code times that matrix (the head's scores of every view cell,
    ``CellHead.scores_columns``), a clip (the evidence), a
    gather-and-add over the cells that can reach even odds (``StackedViews.peaks``), and
    the top ``top_k`` cells."""

    def __init__(
        self, matcher: CellMatcher, codes: np.ndarray, views: StackedViews, top_k: int
    ) -> None:
        if len(codes) != len(views):
            raise ValueError(f"{len(codes)} views' codes for {len(views)} stacked views")
        self.matcher = matcher
        self.views = views
        self.top_k = top_k
        n, h, w, d = codes.shape
        self._shape = (n, h, w)
        # The codes as the columns of one (D, cells) matrix, the fast side of the product
        # (CellHead.scores_columns); the cells by (view, column, feature row): a query's
        # scores then hold each column's h rows side by side in memory, where the map's
        # per-column arg-max reads them (measured 1.15-1.3x faster than (view, row, column)).
        self._columns = np.ascontiguousarray(codes.transpose(3, 0, 2, 1), dtype=np.float32)
        self._columns = self._columns.reshape(d, -1)

    @property
    def codes(self) -> np.ndarray:
        """The codes ``(views, h, w, D)``, a view of the matrix's columns (no copy)."""
        n, h, w = self._shape
        return self._columns.reshape(-1, n, w, h).transpose(1, 3, 2, 0)

    def _grid_sims(self, sims: np.ndarray) -> np.ndarray:
        """One query's scores (by view, column, feature row) as ``(views, h, w)``, a view."""
        n, h, w = self._shape
        return sims.reshape(n, w, h).transpose(0, 2, 1)

    def probabilities(self, unit_codes: np.ndarray) -> list[np.ndarray]:
        """The object maps of ``B`` unit target codes ``(B, D)`` (checked by the caller) as
        ``(rows, cols)`` float32 probability grids, every cell that cannot reach even odds
        at 0. The head's scores of all ``B`` go through the history's codes block by block
        (``CellHead.scores_columns``), each equal to one query's bit for bit."""
        codes = np.asarray(unit_codes, dtype=np.float32)
        all_sims = _ScoreSplit.scores(self.matcher, codes, self._columns)
        grid = self.views.grid
        out = []
        for sims in all_sims:
            # Only cells that can reach even odds can pass the reply's threshold (p >= 0.5):
            # the map is summed there alone, every other cell is 0 (below it either way).
            cells, lo = self.views.peaks(self._grid_sims(sims))
            prob = np.zeros(grid.rows * grid.cols, dtype=np.float32)
            prob[cells] = expit(lo)
            out.append(prob.reshape(grid.shape))
        return out

    def dense_probability(self, unit_code: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(probability, covered)``: the whole object map of a unit target code (checked
        by the caller) as computed before any threshold — every covered cell with its
        probability, below even odds too (``StackedViews.logodds``, the full path), and the
        ``(rows, cols)`` mask of the cells some view covers (the others: no information)."""
        code = np.asarray(unit_code, dtype=np.float32)[None]
        sims = _ScoreSplit.scores(self.matcher, code, self._columns)[0]
        lo, covered = self.views.logodds(self._grid_sims(sims))
        return expit(lo).astype(np.float32), covered

    def query(self, unit_code: np.ndarray) -> SparseMap:
        """The sparse map of a unit target code (checked by the caller)."""
        return self.query_many(np.asarray(unit_code)[None])[0]

    def query_many(self, unit_codes: np.ndarray) -> list[SparseMap]:
        """The sparse maps of ``B`` unit target codes ``(B, D)``; see :meth:`probabilities`."""
        grid = self.views.grid
        return [sparsify(p, grid, self.top_k, 0.5) for p in self.probabilities(unit_codes)]


class StudentProxy:
    def __init__(
        self,
        history: History,
        matcher: CellMatcher,
        localizer: Localizer | None = None,
        map_config: ObjectMapConfig | None = None,
        top_k: int = 256,
        margin_m: float = 4.0,
    ) -> None:
        if history.depth_m is None:
            raise ConnavError("the proxy's object map needs the history's depth images")
        self.history = history
        self.matcher = matcher
        self.localizer = localizer
        self.top_k = top_k
        # Images far from this shape are refused (see connav.transfer.images).
        self.camera_aspect = history.camera.width_px / history.camera.height_px
        xy = history.poses[:, :2]
        self.grid = GridSpec.covering(xy.min(axis=0), xy.max(axis=0), 0.1, margin_m)
        self.map_config = map_config or TEACHER_MAP_CONFIG
        codes = self._codes()
        self._feature_grid = codes.shape[1:3]
        self.answers = MapAnswers(
            matcher, codes, StackedViews(self.grid, self.map_config, self.geometries()), top_k
        )

    @property
    def codes(self) -> np.ndarray:
        """The history's cell codes ``(views, h, w, D)`` (a view of the answers' rows)."""
        return self.answers.codes

    # ------------------------------------------------------------------ structuring
    def _cache_key(self) -> str:
        h = hashlib.sha256()
        h.update(repr(sorted(self.matcher.head.state_dict().keys())).encode())
        for v in self.matcher.head.state_dict().values():
            h.update(v.numpy().tobytes())
        h.update(repr(sorted(dataclasses.asdict(self.matcher.head.config).items())).encode())
        self.history.hash_images_into(h)
        return h.hexdigest()[:16]

    def geometries(self) -> list[ViewGeometry]:
        """What each view covers on the proxy's grid (cached next to a history folder, keyed
        by its depth images, poses, camera, grid and map settings)."""
        h, w = self._feature_grid
        path = None
        if self.history.folder is not None and self.history.depth_paths is not None:
            key = hashlib.sha256()
            for p in self.history.depth_paths:
                key.update(p.name.encode())
                key.update(hashlib.sha256(p.read_bytes()).digest())
            key.update(np.ascontiguousarray(self.history.poses, dtype=np.float64).tobytes())
            key.update(repr((self.history.camera, self.grid, self.map_config, h, w)).encode())
            path = self.history.folder / ".connav" / f"views-{key.hexdigest()[:16]}.npz"
            if path.is_file():
                try:
                    return _read_geometries(path)
                except (OSError, ValueError, KeyError, zipfile.BadZipFile):
                    pass  # a damaged cache is made again (and replaced, all or nothing)
        om = ObjectMap(self.grid, self.history.camera, self.map_config)
        depth = self.history.depth_m
        assert depth is not None  # checked in __init__
        geometries = [
            om.view_geometry(depth[i], self.history.pose(i), (h, w)) for i in range(len(depth))
        ]
        if path is not None:
            path.parent.mkdir(exist_ok=True)
            atomic_write_many({path: _geometry_bytes(geometries)})
        return geometries

    def _codes(self) -> np.ndarray:
        folder = self.history.folder
        path = None
        if folder is not None:
            path = folder / ".connav" / f"codes-{self._cache_key()}.npy"
            if path.is_file():
                return np.load(path).astype(np.float32)
        codes = self.matcher.view_codes(self.history.rgb)
        if path is not None:
            path.parent.mkdir(exist_ok=True)
            buf = io.BytesIO()
            np.save(buf, codes.astype(np.float16))
            atomic_write_many({path: buf.getvalue()})
        return codes

    # ------------------------------------------------------------------ queries
    def object_map(
        self, target_code: np.ndarray, form: str = "sparse", k: int | None = None
    ) -> SparseMap:
        """The target's object map as the student asked for it: ``sparse`` (the top
        ``top_k`` cells with p ≥ 0.5), ``dense`` (the whole map: every covered cell with its
        probability, below 0.5 too, at most ``codec.MAX_SENT``, the best kept) or ``peaks``
        (the ``k`` best peaks at least :data:`PEAK_SEPARATION_M` apart, p ≥ 0.5). The
        ``text`` form is :meth:`describe`."""
        problem = map_form_problem(form, k)
        if problem is not None:
            raise MessageError(problem)
        unit = self._unit_code(target_code)
        if form == "sparse":
            return self.answers.query(unit)
        grid = self.grid
        if form == "dense":
            whole, covered = self.answers.dense_probability(unit)
            return sparsify(whole, grid, MAX_SENT, 0.0, covered)
        prob = self.answers.probabilities(unit[None])[0]
        if not is_int(k, numpy=True) or not 1 <= k <= MAX_PEAKS:
            raise MessageError(f"the form 'peaks' needs k in 1..{MAX_PEAKS}, got {k!r}")
        cells = np.sort(find_peaks(prob, grid, int(k), PEAK_SEPARATION_M))
        return SparseMap(grid, cells, np.clip(prob.ravel()[cells], 0.0, 1.0))

    def bid(
        self, target_code: np.ndarray, image: np.ndarray | None = None, request_id: int = 0
    ) -> BidReply:
        """How good this teacher's map of the target is (``connav.mapping.summary``), and,
        for a view ``image``, the score of the localiser's best hypothesis (None without a
        view or a localiser, or when the view is novel)."""
        prob = self.answers.probabilities(self._unit_code(target_code)[None])[0]
        s = summarize(prob, self.grid, 0.5, BID_NEAR_M)
        place = None
        if image is not None and self.localizer is not None:
            res = self.localizer.localize(image)
            place = None if res.novel else float(res.hypotheses[0].score)
        return BidReply(request_id, s.peak, s.mass_near, s.cells, place)

    def describe(self, target_code: np.ndarray, view: np.ndarray) -> str:
        """The target's two best peaks in words, from the student's ``view`` (its pose in the
        teacher frame: the localiser's best hypothesis), ``connav.transfer.verbal``: "I have
        not seen the target." when no cell reaches p 0.5 (the view is then not localised),
        "I do not recognise the view you sent." when it is novel or there is no localiser."""
        prob = self.answers.probabilities(self._unit_code(target_code)[None])[0]
        cells = find_peaks(prob, self.grid, TEXT_PEAKS, PEAK_SEPARATION_M)
        if not len(cells):
            return verbal.NOT_SEEN
        if self.localizer is None:
            return verbal.NOT_RECOGNISED
        res = self.localizer.localize(view)
        if res.novel:
            return verbal.NOT_RECOGNISED
        return verbal.describe(peak_table(prob, self.grid, cells), res.hypotheses[0].pose)

    def _unit_code(self, target_code: np.ndarray) -> np.ndarray:
        """A target code checked against the head and scaled to unit length."""
        code = np.asarray(target_code, dtype=np.float32)
        if code.shape != (self.matcher.head.config.out_dim,):
            raise MessageError(
                f"target code has {code.size} values, this proxy's head uses "
                f"{self.matcher.head.config.out_dim}"
            )
        norm = float(np.linalg.norm(code))
        if not math.isfinite(norm) or norm < 1e-6:
            raise MessageError("target code must be a non-zero finite vector")
        return code / norm

    def localize(self, image: np.ndarray) -> LocalizeResult:
        if self.localizer is None:
            raise MessageError("this proxy has no localiser")
        return self.localizer.localize(image)

    def answer(self, msg: Message) -> Message:
        if isinstance(msg, ObjectMapQuery):
            if msg.code is not None:
                code = msg.code
            else:
                # A target photo comes from any camera: only its size is checked, not its
                # shape against this history's camera (as a view's is).
                code = self.matcher.target_code(decode_image(msg.image or b""))[0]
            if msg.form == "text":
                view = decode_image(msg.view or b"", self.camera_aspect)
                return TextReply(msg.request_id, self.describe(code, view))
            return ObjectMapReply(
                msg.request_id, self.object_map(code, msg.form or "sparse", msg.k)
            )
        if isinstance(msg, LocalizeQuery):
            res = self.localize(decode_image(msg.image, self.camera_aspect))
            hyps = tuple((*h.pose.as_tuple(), h.score) for h in res.hypotheses)
            return LocalizeReply(msg.request_id, hyps)
        if isinstance(msg, BidQuery):
            seen = None if msg.image is None else decode_image(msg.image, self.camera_aspect)
            return self.bid(msg.code, seen, msg.request_id)
        return ErrorReply(
            msg.request_id,
            "the proxy answers only object_map_query, localize_query and bid_query",
        )

    def handle(self, request: bytes) -> bytes:
        """One request → one reply, never raising for a bad request. Safe to call from several
        threads at once (a served proxy's workers): the structured history is only read, the
        localisers lock what they share."""
        rid = 0
        try:
            msg = decode(request)
            rid = msg.request_id
            return encode(self.answer(msg))
        except (MessageError, ImageError) as exc:
            return encode(ErrorReply(rid, str(exc)))

    def handle_many(self, requests: list[bytes]) -> list[bytes]:
        """:meth:`handle` of each request, in order, with the object-map queries that carry a
        code and ask for the sparse form answered together: their scores read the history's
        codes once (a served proxy's workers take waiting requests in batches). Their replies
        equal :meth:`handle`'s byte for byte; every other request is answered as
        :meth:`handle` does."""
        replies: list[bytes] = [b""] * len(requests)
        batch: list[tuple[int, int, np.ndarray]] = []  # position, request id, unit code
        for i, request in enumerate(requests):
            try:
                msg = decode(request)
                if (
                    isinstance(msg, ObjectMapQuery)
                    and msg.code is not None
                    and msg.form in (None, "sparse")
                ):
                    batch.append((i, msg.request_id, self._unit_code(msg.code)))
                    continue
            except (MessageError, ImageError):
                pass  # handle() writes its error reply
            replies[i] = self.handle(request)
        if batch:
            maps = self.answers.query_many(np.stack([code for _, _, code in batch]))
            for (i, rid, _), m in zip(batch, maps, strict=True):
                replies[i] = encode(ObjectMapReply(rid, m))
        return replies


_GEOMETRY_FIELDS = ("cells", "dist", "feat_col", "surf")


def _geometry_bytes(geometries: list[ViewGeometry]) -> bytes:
    buf = io.BytesIO()
    arrays = {f: np.concatenate([getattr(g, f) for g in geometries]) for f in _GEOMETRY_FIELDS}
    arrays["counts"] = np.array([len(g.cells) for g in geometries], dtype=np.int64)
    arrays["block_range"] = np.stack([g.block_range for g in geometries])
    np.savez(buf, allow_pickle=False, **arrays)
    return buf.getvalue()


def _read_geometries(path: Path) -> list[ViewGeometry]:
    with np.load(path) as z:
        ends = np.cumsum(z["counts"])[:-1]
        cells, dist, feat_col, surf = (np.split(z[f], ends) for f in _GEOMETRY_FIELDS)
        block_range = z["block_range"]
        return [
            ViewGeometry(cells[i], dist[i], feat_col[i], surf[i], block_range[i])
            for i in range(len(block_range))
        ]
