"""The student ↔ proxy messages: versioned CBOR maps, validated on decode.

Every message is a CBOR map with ``"v"`` (format version, :data:`VERSION`), ``"kind"`` and
``"id"`` (the request id a reply repeats). Kinds and fields (``docs/protocol.md``):

=====================  ==================================================================
``object_map_query``   ``code``: the target's cell-head code as float16 bytes (``dim`` of
                       them), or ``png``: the target image (PNG/JPEG/WebP bytes)
``object_map``         ``map``: the sparse map of ``connav.mapping.codec``
``localize_query``     ``png``: the student's current view (PNG/JPEG/WebP bytes)
``localize``           ``hyps``: up to 5 ``[x_m, y_m, yaw_rad, score]`` (the view's pose in
                       the teacher frame), empty when ``novel`` is true
``error``              ``error``: what was wrong with the request
=====================  ==================================================================

:func:`decode` raises :class:`MessageError` naming the first thing wrong; the proxy turns it
into an ``error`` reply. Nothing here ever carries the teacher's images or embeddings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cbor2
import numpy as np

from connav.errors import ConnavError
from connav.mapping.codec import CodecError, SparseMap, decode_map, encode_map

VERSION = 1
MAX_MESSAGE_BYTES = 1 << 20  # 1 MiB: a 640×480 PNG fits; anything larger is refused
MAX_CODE_DIM = 4096
MAX_HYPOTHESES = 16
KINDS = ("object_map_query", "object_map", "localize_query", "localize", "error")


class MessageError(ConnavError):
    """A message that does not decode or does not follow the schema."""


@dataclass(frozen=True)
class ObjectMapQuery:
    request_id: int
    code: np.ndarray | None = None  # (D,) float32, from float16 on the wire
    image: bytes | None = None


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


Message = ObjectMapQuery | ObjectMapReply | LocalizeQuery | LocalizeReply | ErrorReply


def encode(msg: Message) -> bytes:
    d: dict[str, Any] = {"v": VERSION, "id": int(msg.request_id)}
    if isinstance(msg, ObjectMapQuery):
        d["kind"] = "object_map_query"
        if (msg.code is None) == (msg.image is None):
            raise ValueError("an object-map query carries a code or an image, not both")
        if msg.code is not None:
            d["code"] = np.asarray(msg.code, dtype="<f2").tobytes()
            d["dim"] = int(np.asarray(msg.code).size)
        else:
            d["png"] = bytes(msg.image or b"")
    elif isinstance(msg, ObjectMapReply):
        d["kind"] = "object_map"
        d["map"] = encode_map(msg.map)
    elif isinstance(msg, LocalizeQuery):
        d["kind"] = "localize_query"
        d["png"] = bytes(msg.image)
    elif isinstance(msg, LocalizeReply):
        d["kind"] = "localize"
        d["hyps"] = [[float(v) for v in h] for h in msg.hypotheses]
        d["novel"] = msg.novel
    else:
        d["kind"] = "error"
        d["error"] = str(msg.error)[:500]
    return cbor2.dumps(d)


def _int(d: dict[str, Any], key: str, lo: int, hi: int) -> int:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise MessageError(f"field {key!r} must be an integer in {lo}..{hi}, got {v!r}")
    return v


def _bytes(d: dict[str, Any], key: str) -> bytes:
    v = d.get(key)
    if not isinstance(v, bytes) or not v:
        raise MessageError(f"field {key!r} must be non-empty bytes")
    return v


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
    if d.get("v") != VERSION or isinstance(d.get("v"), bool):
        raise MessageError(f"unsupported version {d.get('v')!r} (this side speaks {VERSION})")
    kind = d.get("kind")
    if kind not in KINDS:
        raise MessageError(f"unknown kind {kind!r} (known: {', '.join(KINDS)})")
    rid = _int(d, "id", 0, 2**63 - 1)
    if kind == "object_map_query":
        if ("code" in d) == ("png" in d):
            raise MessageError("an object-map query needs exactly one of 'code' and 'png'")
        if "code" in d:
            dim = _int(d, "dim", 1, MAX_CODE_DIM)
            raw = _bytes(d, "code")
            if len(raw) != 2 * dim:
                raise MessageError(f"field 'code' holds {len(raw)} bytes, expected {2 * dim}")
            code = np.frombuffer(raw, dtype="<f2").astype(np.float32)
            if not np.all(np.isfinite(code)):
                raise MessageError("field 'code' has non-finite values")
            return ObjectMapQuery(rid, code=code)
        return ObjectMapQuery(rid, image=_bytes(d, "png"))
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
    err = d.get("error")
    if not isinstance(err, str):
        raise MessageError("field 'error' must be text")
    return ErrorReply(rid, err)
