"""How the student reaches a proxy: request bytes → reply bytes, every byte counted.

:class:`InProcessTransport` calls the proxy directly; the network transport
(:class:`connav.transfer.network.ZmqTransport`, ZeroMQ) carries the very same bytes.
:class:`TeacherClient` is the student's side: it encodes queries, decodes replies, and reports
a failed transfer as ``None`` (the student then goes on alone).
"""

from __future__ import annotations

import re
from typing import Protocol

import numpy as np

from connav.errors import ConnavError
from connav.mapping.codec import SparseMap
from connav.transfer.images import ImageEncoding
from connav.transfer.messages import (
    MAX_PEAKS,
    BidQuery,
    BidReply,
    LocalizeQuery,
    LocalizeReply,
    MessageError,
    ObjectMapQuery,
    ObjectMapReply,
    TextReply,
    decode,
    encode,
    map_form_problem,
)
from connav.transfer.proxy import StudentProxy

DEFAULT_PEAKS = 8  # object_map(form="peaks") without k

#: The answer forms a student asks its teacher in (``TransferConfig.answer_form``): the map
#: forms ``sparse`` (the version-1 query), ``dense`` and ``peaksK`` (the form ``peaks`` with
#: ``k = K``, 1..64; the named ones are the experiment's), and ``text`` (the map in words).
ANSWER_FORMS = ("sparse", "dense", "peaks1", "peaks5", "text")
_KNOWN_FORMS = f"sparse, dense, peaks1 … peaks{MAX_PEAKS} (e.g. peaks1, peaks5), text"


def parse_answer_form(name: str) -> tuple[str, int | None]:
    """``(form, k)`` of an answer form's name (:data:`ANSWER_FORMS`): ``"peaks5"`` →
    ``("peaks", 5)``, ``"dense"`` → ``("dense", None)``; anything else is refused naming the
    known forms."""
    if isinstance(name, str):
        if name in ("sparse", "dense", "text"):
            return name, None
        m = re.fullmatch(r"peaks([1-9][0-9]?)", name)
        if m and int(m.group(1)) <= MAX_PEAKS:
            return "peaks", int(m.group(1))
    raise ConnavError(f"unknown answer_form {name!r} (known: {_KNOWN_FORMS})")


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

    def _ask(self, msg: ObjectMapQuery | LocalizeQuery | BidQuery) -> object | None:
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

    def object_map(
        self, target_code: np.ndarray, form: str = "sparse", k: int | None = None
    ) -> SparseMap | None:
        """The teacher's map of the target: ``sparse`` (the default, a version-1 query),
        ``dense`` or ``peaks`` (``k`` of them, default :data:`DEFAULT_PEAKS`); the ``text``
        form is :meth:`describe`."""
        problem = map_form_problem(form, k)
        if problem is not None:
            raise ValueError(problem)
        code = np.asarray(target_code)
        if form == "sparse":
            query = ObjectMapQuery(self._rid(), code=code)
        else:
            peaks = (DEFAULT_PEAKS if k is None else k) if form == "peaks" else None
            query = ObjectMapQuery(self._rid(), code=code, form=form, k=peaks)
        out = self._ask(query)
        if isinstance(out, ObjectMapReply):
            return out.map
        self._refused("object-map", out)
        return None

    def bid(
        self,
        target_code: np.ndarray,
        image: np.ndarray | None = None,
        encoding: ImageEncoding | None = None,
    ) -> BidReply | None:
        """The teacher's bid for the target (and, with the student's view ``image``, how sure
        it is of the place); the view is sent in ``encoding`` (default: JPEG quality 90)."""
        data = None if image is None else (encoding or ImageEncoding()).encode(image)
        out = self._ask(BidQuery(self._rid(), np.asarray(target_code), data))
        if isinstance(out, BidReply):
            return out
        self._refused("bid", out)
        return None

    def describe(
        self, target_code: np.ndarray, view_rgb: np.ndarray, encoding: ImageEncoding | None = None
    ) -> str | None:
        """The teacher's answer in words, from the student's view ``view_rgb`` (sent in
        ``encoding``, default JPEG quality 90); read it with ``connav.transfer.verbal.parse``."""
        data = (encoding or ImageEncoding()).encode(view_rgb)
        query = ObjectMapQuery(self._rid(), code=np.asarray(target_code), form="text", view=data)
        out = self._ask(query)
        if isinstance(out, TextReply):
            return out.text
        self._refused("text", out)
        return None

    def _refused(self, what: str, out: object | None) -> None:
        if out is not None:
            self.errors.append(f"{what} query refused: {getattr(out, 'error', out)}")

    def localize(
        self, view_rgb: np.ndarray, encoding: ImageEncoding | None = None
    ) -> LocalizeReply | None:
        """Where the view stands on the teacher's map; the view is sent in ``encoding``
        (default: the camera's image, JPEG quality 90)."""
        data = (encoding or ImageEncoding()).encode(view_rgb)
        out = self._ask(LocalizeQuery(self._rid(), data))
        if isinstance(out, LocalizeReply):
            return out
        self._refused("localize", out)
        return None

    @property
    def bytes_up(self) -> int:
        return self.transport.bytes_up

    @property
    def bytes_down(self) -> int:
        return self.transport.bytes_down
