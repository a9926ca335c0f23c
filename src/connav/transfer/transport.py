"""How the student reaches a proxy: request bytes → reply bytes, every byte counted.

:class:`InProcessTransport` calls the proxy directly; the network transport
(:class:`connav.transfer.network.ZmqTransport`, ZeroMQ) carries the very same bytes.
:class:`TeacherClient` is the student's side: it encodes queries, decodes replies, and reports
a failed transfer as ``None`` (the student then goes on alone).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from connav.mapping.codec import SparseMap
from connav.transfer.images import ImageEncoding
from connav.transfer.messages import (
    LocalizeQuery,
    LocalizeReply,
    MessageError,
    ObjectMapQuery,
    ObjectMapReply,
    decode,
    encode,
)
from connav.transfer.proxy import StudentProxy


class Transport(Protocol):
    bytes_up: int
    bytes_down: int

    def request(self, data: bytes) -> bytes | None: ...


class InProcessTransport:
    def __init__(self, proxy: StudentProxy) -> None:
        self.proxy = proxy
        self.bytes_up = 0
        self.bytes_down = 0

    def request(self, data: bytes) -> bytes | None:
        self.bytes_up += len(data)
        reply = self.proxy.handle(data)
        self.bytes_down += len(reply)
        return reply


class TeacherClient:
    """The student's end. ``errors`` lists what went wrong, for the episode's record."""

    def __init__(self, transport: Transport) -> None:
        self.transport = transport
        self._next_id = 1
        self.errors: list[str] = []

    def _ask(self, msg: ObjectMapQuery | LocalizeQuery) -> object | None:
        reply = self.transport.request(encode(msg))
        if reply is None:
            why = getattr(self.transport, "error", None)  # a network transport says why
            self.errors.append(f"no reply: {why}" if why else "no reply")
            return None
        try:
            out = decode(reply)
        except MessageError as exc:
            self.errors.append(f"bad reply: {exc}")
            return None
        if out.request_id != msg.request_id:
            self.errors.append(f"reply to request {out.request_id}, expected {msg.request_id}")
            return None
        return out

    def _rid(self) -> int:
        rid = self._next_id
        self._next_id += 1
        return rid

    def object_map(self, target_code: np.ndarray) -> SparseMap | None:
        out = self._ask(ObjectMapQuery(self._rid(), code=np.asarray(target_code)))
        if isinstance(out, ObjectMapReply):
            return out.map
        if out is not None:
            self.errors.append(f"object-map query refused: {getattr(out, 'error', out)}")
        return None

    def localize(
        self, view_rgb: np.ndarray, encoding: ImageEncoding | None = None
    ) -> LocalizeReply | None:
        """Where the view stands on the teacher's map; the view is sent in ``encoding``
        (default: the camera's image, JPEG quality 90)."""
        data = (encoding or ImageEncoding()).encode(view_rgb)
        out = self._ask(LocalizeQuery(self._rid(), data))
        if isinstance(out, LocalizeReply):
            return out
        if out is not None:
            self.errors.append(f"localize query refused: {getattr(out, 'error', out)}")
        return None

    @property
    def bytes_up(self) -> int:
        return self.transport.bytes_up

    @property
    def bytes_down(self) -> int:
        return self.transport.bytes_down
