"""The student ↔ proxy messages: versioned CBOR maps, validated on decode.

Every message is a CBOR map with ``"v"`` (format version), ``"kind"`` and ``"id"`` (the
request id a reply repeats). Kinds and fields (``docs/protocol.md``):

=====================  ==================================================================
``object_map_query``   ``code``: the target's cell-head code as float16 bytes (``dim`` of
                       them), or ``png``: the target image (PNG/JPEG/WebP bytes); from
                       version 2 optionally ``form`` (:data:`MAP_FORMS`), ``k`` (``peaks``)
                       and ``view`` (``text``: the student's view, image bytes)
``object_map``         ``map``: the sparse map of ``connav.mapping.codec``
``localize_query``     ``png``: the student's current view (PNG/JPEG/WebP bytes)
``localize``           ``hyps``: up to 5 ``[x_m, y_m, yaw_rad, score]`` (the view's pose in
                       the teacher frame), empty when ``novel`` is true
``error``              ``error``: what was wrong with the request
``bid_query``          (version 2) ``code`` and ``dim`` as above, optionally ``png``: the
                       student's current view
``bid``                (version 2) ``peak``, ``mass_near``, ``cells``, ``place``: how good the
                       teacher's map of the target is, before asking for it
``text``               (version 2) ``text``: the answer in words (form ``text``)
=====================  ==================================================================

Versions (:data:`VERSIONS`): a kind is encoded with the version it first appeared in
(:data:`KIND_VERSION`), so the version-1 kinds keep their bytes and a version-1 peer still
reads them; an ``object_map_query`` that carries a version-2 field (``form``, ``k``,
``view``) is version 2, so a version-1 peer refuses it rather than silently answering
another question. Decoding accepts any version this side speaks from a kind's first one on.

:func:`decode` raises :class:`MessageError` naming the first thing wrong; the proxy turns it
into an ``error`` reply. Nothing here ever carries the teacher's images or embeddings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cbor2
import numpy as np

from connav.errors import ConnavError, is_int, is_number
from connav.mapping.codec import MAX_CELLS, CodecError, SparseMap, decode_map, encode_map

VERSION = 2  # the newest version this side speaks
VERSIONS = (1, 2)
MAX_MESSAGE_BYTES = 1 << 20  # 1 MiB: a 640×480 PNG fits; anything larger is refused
MAX_CODE_DIM = 4096
MAX_HYPOTHESES = 16
#: The version each kind is encoded with: the one it first appeared in.
KIND_VERSION: dict[str, int] = {
    "object_map_query": 1,
    "object_map": 1,
    "localize_query": 1,
    "localize": 1,
    "error": 1,
    "bid_query": 2,
    "bid": 2,
    "text": 2,
}
KINDS = tuple(KIND_VERSION)
#: The answers an object-map query may ask for (field ``form``, version 2; absent: ``sparse``).
MAP_FORMS = ("sparse", "dense", "peaks", "text")
MAX_PEAKS = 64  # form ``peaks``: ``k`` in 1..64
MAX_TEXT_CHARS = 300  # a ``text`` reply
_QUERY_V2_FIELDS = ("form", "k", "view")


class MessageError(ConnavError):
    """A message that does not decode or does not follow the schema."""


def map_form_problem(form: str, k: int | None) -> str | None:
    """What is wrong with asking for the object map in ``form`` with ``k`` (None: nothing):
    the forms that answer with a map, and ``k`` with ``peaks`` only. The ``text`` form is
    not a map. Both ends check it: the student before it asks, the proxy when called."""
    if form not in MAP_FORMS or form == "text":
        return f"object-map form {form!r} is not a map (sparse, dense, peaks)"
    if k is not None and form != "peaks":
        return f"k goes only with the form 'peaks', not {form!r}"
    return None


@dataclass(frozen=True)
class ObjectMapQuery:
    """``form`` None asks for today's sparse map and keeps the message version 1; any form
    (even ``"sparse"``) makes it version 2. ``k``: how many peaks (form ``peaks`` only);
    ``view``: the student's view as image bytes (form ``text`` only)."""

    request_id: int
    code: np.ndarray | None = None  # (D,) float32, from float16 on the wire
    image: bytes | None = None
    form: str | None = None
    k: int | None = None
    view: bytes | None = None


@dataclass(frozen=True)
class ObjectMapReply:
    request_id: int
    map: SparseMap


@dataclass(frozen=True)
class LocalizeQuery:
    request_id: int
    image: bytes


@dataclass(frozen=True)
class LocalizeReply:
    request_id: int
    hypotheses: tuple[tuple[float, float, float, float], ...]  # x, y, yaw, score

    @property
    def novel(self) -> bool:
        return not self.hypotheses


@dataclass(frozen=True)
class ErrorReply:
    request_id: int
    error: str


@dataclass(frozen=True)
class BidQuery:
    """Before asking for a map: how good is the teacher's map of this target? ``image``: the
    student's current view (image bytes), for ``place``."""

    request_id: int
    code: np.ndarray  # (D,) float32, from float16 on the wire
    image: bytes | None = None


@dataclass(frozen=True)
class BidReply:
    """``peak``: the best cell's probability (0 when no cell reaches 0.5); ``mass_near``: the
    share of the summed probability of the cells at p ≥ 0.5 within 1 m of the best one (0
    when none); ``cells``: how many cells reach p ≥ 0.5; ``place``: the localiser's score of
    its best hypothesis for the view sent, None without a view, a localiser, or when the view
    is novel."""

    request_id: int
    peak: float
    mass_near: float
    cells: int
    place: float | None = None


@dataclass(frozen=True)
class TextReply:
    """The object map in words (form ``text``): at most :data:`MAX_TEXT_CHARS` characters."""

    request_id: int
    text: str


Message = (
    ObjectMapQuery
    | ObjectMapReply
    | LocalizeQuery
    | LocalizeReply
    | ErrorReply
    | BidQuery
    | BidReply
    | TextReply
)


def _code_fields(code: np.ndarray) -> dict[str, Any]:  # as version 1 wrote them
    return {"code": np.asarray(code, dtype="<f2").tobytes(), "dim": int(np.asarray(code).size)}


def _map_query_fields(msg: ObjectMapQuery) -> dict[str, Any]:
    if (msg.code is None) == (msg.image is None):
        raise ValueError("an object-map query carries a code or an image, not both")
    d: dict[str, Any]
    d = _code_fields(msg.code) if msg.code is not None else {"png": bytes(msg.image or b"")}
    if msg.form is None:
        if msg.k is not None or msg.view is not None:
            raise ValueError("an object-map query's k and view go with a form")
        return d
    if msg.form not in MAP_FORMS:
        raise ValueError(f"unknown object-map form {msg.form!r} (known: {', '.join(MAP_FORMS)})")
    d["form"] = msg.form
    if (msg.k is not None) != (msg.form == "peaks"):
        raise ValueError("an object-map query carries k exactly with the form 'peaks'")
    if msg.k is not None:
        if isinstance(msg.k, bool) or not 1 <= int(msg.k) <= MAX_PEAKS:
            raise ValueError(f"k must be in 1..{MAX_PEAKS}, got {msg.k!r}")
        d["k"] = int(msg.k)
    if (msg.view is not None) != (msg.form == "text"):
        raise ValueError("an object-map query carries a view exactly with the form 'text'")
    if msg.view is not None:
        d["view"] = bytes(msg.view)
    return d


def _unit(value: float, name: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and 0.0 <= v <= 1.0):
        raise ValueError(f"a bid's {name} must be in [0, 1], got {value!r}")
    return v


def encode(msg: Message) -> bytes:
    """One message as CBOR bytes. Raises ``ValueError`` for a message that no peer could
    accept (the sender's mistake)."""
    if isinstance(msg, ObjectMapQuery):
        kind, fields = "object_map_query", _map_query_fields(msg)
    elif isinstance(msg, ObjectMapReply):
        kind, fields = "object_map", {"map": encode_map(msg.map)}
    elif isinstance(msg, LocalizeQuery):
        kind, fields = "localize_query", {"png": bytes(msg.image)}
    elif isinstance(msg, LocalizeReply):
        kind = "localize"
        fields = {"hyps": [[float(v) for v in h] for h in msg.hypotheses], "novel": msg.novel}
    elif isinstance(msg, BidQuery):
        kind, fields = "bid_query", _code_fields(msg.code)
        if msg.image is not None:
            fields["png"] = bytes(msg.image)
    elif isinstance(msg, BidReply):
        place = None if msg.place is None else float(msg.place)
        if place is not None and not math.isfinite(place):
            raise ValueError(f"a bid's place must be None or finite, got {msg.place!r}")
        if isinstance(msg.cells, bool) or not 0 <= int(msg.cells) <= MAX_CELLS:
            raise ValueError(f"a bid's cells must be in 0..{MAX_CELLS}, got {msg.cells!r}")
        kind = "bid"
        fields = {
            "peak": _unit(msg.peak, "peak"),
            "mass_near": _unit(msg.mass_near, "mass_near"),
            "cells": int(msg.cells),
            "place": place,
        }
    elif isinstance(msg, TextReply):
        if not isinstance(msg.text, str) or not 0 < len(msg.text) <= MAX_TEXT_CHARS:
            raise ValueError(f"a text reply holds 1..{MAX_TEXT_CHARS} characters")
        kind, fields = "text", {"text": msg.text}
    else:
        kind, fields = "error", {"error": str(msg.error)[:500]}
    version = KIND_VERSION[kind]
    if kind == "object_map_query" and "form" in fields:
        version = 2
    # Key order as version 1 wrote it: v, id, kind, then the fields (the bytes are the same).
    return cbor2.dumps({"v": version, "id": int(msg.request_id), "kind": kind, **fields})


def _int(d: dict[str, Any], key: str, lo: int, hi: int) -> int:
    v = d.get(key)
    if not is_int(v) or not lo <= v <= hi:
        raise MessageError(f"field {key!r} must be an integer in {lo}..{hi}, got {v!r}")
    return v


def _bytes(d: dict[str, Any], key: str) -> bytes:
    v = d.get(key)
    if not isinstance(v, bytes) or not v:
        raise MessageError(f"field {key!r} must be non-empty bytes")
    return v


def _code(d: dict[str, Any]) -> np.ndarray:
    dim = _int(d, "dim", 1, MAX_CODE_DIM)
    raw = _bytes(d, "code")
    if len(raw) != 2 * dim:
        raise MessageError(f"field 'code' holds {len(raw)} bytes, expected {2 * dim}")
    code = np.frombuffer(raw, dtype="<f2").astype(np.float32)
    if not np.all(np.isfinite(code)):
        raise MessageError("field 'code' has non-finite values")
    return code


def _number(d: dict[str, Any], key: str) -> float:
    v = d.get(key)
    if not is_number(v) or not math.isfinite(v):
        raise MessageError(f"field {key!r} must be a finite number, got {v!r}")
    return float(v)


def _probability(d: dict[str, Any], key: str) -> float:
    v = _number(d, key)
    if not 0.0 <= v <= 1.0:
        raise MessageError(f"field {key!r} must be in [0, 1], got {v!r}")
    return v


def _check_kind_version(v: int, kind: str) -> None:
    first = KIND_VERSION[kind]
    if v < first:
        raise MessageError(f"unsupported version {v} for kind {kind!r} (it needs {first})")


def _object_map_query(d: dict[str, Any], rid: int, v: int) -> ObjectMapQuery:
    if ("code" in d) == ("png" in d):
        raise MessageError("an object-map query needs exactly one of 'code' and 'png'")
    code = _code(d) if "code" in d else None
    image = None if code is not None else _bytes(d, "png")
    for key in _QUERY_V2_FIELDS:
        if key in d and v < 2:
            raise MessageError(f"field {key!r} needs version 2, the message has version {v}")
    form = d.get("form")
    if "form" in d and (not isinstance(form, str) or form not in MAP_FORMS):
        raise MessageError(f"field 'form' must be one of {', '.join(MAP_FORMS)}, got {form!r}")
    k = None
    if form == "peaks":
        k = _int(d, "k", 1, MAX_PEAKS)
    elif "k" in d:
        raise MessageError(f"field 'k' goes only with the form 'peaks', not {form!r}")
    view = None
    if form == "text":
        view = _bytes(d, "view")
    elif "view" in d:
        raise MessageError(f"field 'view' goes only with the form 'text', not {form!r}")
    return ObjectMapQuery(rid, code=code, image=image, form=form, k=k, view=view)


def _bid(d: dict[str, Any], rid: int) -> BidReply:
    peak = _probability(d, "peak")
    mass_near = _probability(d, "mass_near")
    cells = _int(d, "cells", 0, MAX_CELLS)
    if "place" not in d:
        raise MessageError("field 'place' must be null or a finite number, and is missing")
    place = None if d["place"] is None else _number(d, "place")
    if cells == 0 and (peak != 0.0 or mass_near != 0.0):
        raise MessageError("fields 'peak' and 'mass_near' must be 0 when 'cells' is 0")
    if cells > 0 and (peak < 0.5 or mass_near == 0.0):
        raise MessageError("field 'peak' must be >= 0.5 and 'mass_near' > 0 when 'cells' > 0")
    return BidReply(rid, peak, mass_near, cells, place)


def decode(data: bytes) -> Message:
    """Parse and validate one message."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise MessageError("a message must be bytes")
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageError(f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        d = cbor2.loads(bytes(data))
    except Exception as exc:  # cbor2 raises several types on garbage
        raise MessageError(f"not CBOR: {exc}") from None
    if not isinstance(d, dict):
        raise MessageError(f"a message must be a CBOR map, got {type(d).__name__}")
    v = d.get("v")
    if not is_int(v) or v not in VERSIONS:
        raise MessageError(
            f"unsupported version {v!r} (this side speaks {' and '.join(map(str, VERSIONS))})"
        )
    kind = d.get("kind")
    if not isinstance(kind, str) or kind not in KINDS:
        raise MessageError(f"unknown kind {kind!r} (known: {', '.join(KINDS)})")
    _check_kind_version(v, kind)
    rid = _int(d, "id", 0, 2**63 - 1)
    if kind == "object_map_query":
        return _object_map_query(d, rid, v)
    if kind == "object_map":
        try:
            return ObjectMapReply(rid, decode_map(d.get("map")))
        except CodecError as exc:
            raise MessageError(f"field 'map': {exc}") from None
    if kind == "localize_query":
        return LocalizeQuery(rid, _bytes(d, "png"))
    if kind == "localize":
        hyps = d.get("hyps")
        if not isinstance(hyps, list) or len(hyps) > MAX_HYPOTHESES:
            raise MessageError(f"field 'hyps' must be a list of at most {MAX_HYPOTHESES}")
        out = []
        for h in hyps:
            if not (isinstance(h, list) and len(h) == 4):
                raise MessageError("each hypothesis must be [x_m, y_m, yaw_rad, score]")
            if not all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                for v in h
            ):
                raise MessageError(f"hypothesis {h!r} has a non-finite or non-number value")
            out.append((float(h[0]), float(h[1]), float(h[2]), float(h[3])))
        if d.get("novel") is not (not out):
            raise MessageError("field 'novel' must be true exactly when 'hyps' is empty")
        return LocalizeReply(rid, tuple(out))
    if kind == "bid_query":
        if "png" in d:
            return BidQuery(rid, _code(d), _bytes(d, "png"))
        return BidQuery(rid, _code(d))
    if kind == "bid":
        return _bid(d, rid)
    if kind == "text":
        text = d.get("text")
        if not isinstance(text, str) or not 0 < len(text) <= MAX_TEXT_CHARS:
            raise MessageError(f"field 'text' must be text of 1..{MAX_TEXT_CHARS} characters")
        return TextReply(rid, text)
    err = d.get("error")
    if not isinstance(err, str):
        raise MessageError("field 'error' must be text")
    return ErrorReply(rid, err)
