"""The student proxy as a network service: ZeroMQ ROUTER on the teacher, DEALER on the student.

This module holds the student's side: :class:`ZmqTransport` is the student's
:class:`~connav.transfer.transport.Transport` over a DEALER socket, with a per-request timeout
and "lazy pirate" retries (on a timeout the socket is closed and opened again), and
:class:`RemoteTeacher` says where a student finds its teacher. The teacher's side,
:class:`ProxyServer` (one ROUTER socket, a pool of worker threads fed round-robin from bounded
per-student queues), is in :mod:`~connav.transfer.server` and named here too, with its
defaults, :data:`LOG` and :class:`ServerStats`. The wire carries exactly the bytes of
``connav.transfer.messages``, one ZeroMQ frame per message, so a run over the network counts
the bytes of a run in process. CurveZMQ (:mod:`~connav.transfer.keys`: :class:`ServerKeys`,
:class:`ClientKeys`) encrypts the link and admits only listed students. The decisions (pool,
queues, limits, deadline, retries, logging) are in ``docs/network.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zmq

from connav.errors import ConnavError
from connav.transfer.keys import ClientKeys, ServerKeys, keygen, parse_endpoint
from connav.transfer.server import (
    DEFAULT_BATCH,
    DEFAULT_DEADLINE_S,
    DEFAULT_PEER_IN_FLIGHT,
    DEFAULT_PEER_QUEUE,
    DEFAULT_QUEUE,
    DEFAULT_WORKERS,
    LOG,
    SOCKET_LIMIT_BYTES,
    ProxyServer,
    ServerStats,
    check_pool_options,
)
from connav.transfer.server import READ_BATCH as READ_BATCH
from connav.transfer.server import RECEIVE_QUEUE_FRAMES as RECEIVE_QUEUE_FRAMES
from connav.transfer.workers import Handler as Handler

# The server (connav.transfer.server, its worker pool in connav.transfer.workers) and the keys
# (connav.transfer.keys) are named here too, so that these imports keep working.
__all__ = [
    "DEFAULT_BATCH",
    "DEFAULT_DEADLINE_S",
    "DEFAULT_PEER_IN_FLIGHT",
    "DEFAULT_PEER_QUEUE",
    "DEFAULT_QUEUE",
    "DEFAULT_RETRIES",
    "DEFAULT_TIMEOUT_S",
    "DEFAULT_WORKERS",
    "LOG",
    "SOCKET_LIMIT_BYTES",
    "ClientKeys",
    "ProxyServer",
    "RemoteTeacher",
    "ServerKeys",
    "ServerStats",
    "ZmqTransport",
    "check_pool_options",
    "keygen",
    "parse_endpoint",
]

DEFAULT_TIMEOUT_S = 5.0  # the student's wait for one reply
DEFAULT_RETRIES = 2  # attempts after the first, before the teacher is taken as gone


@dataclass(frozen=True)
class RemoteTeacher:
    """Where a student finds its teacher and how long it waits (picklable: a sweep's worker
    processes each connect with it)."""

    endpoint: str
    timeout_s: float = DEFAULT_TIMEOUT_S
    retries: int = DEFAULT_RETRIES
    keys: ClientKeys | None = None

    def __post_init__(self) -> None:
        parse_endpoint(self.endpoint)
        if not (math.isfinite(self.timeout_s) and self.timeout_s > 0):
            raise ConnavError(f"the teacher timeout must be > 0 s, got {self.timeout_s}")
        if self.retries < 0:
            raise ConnavError(f"the teacher retries must be >= 0, got {self.retries}")

    @staticmethod
    def from_options(
        endpoint: str,
        teacher_key: Path | str | None = None,
        client_key: Path | str | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        retries: int = DEFAULT_RETRIES,
        names: tuple[str, str, str] = ("--teacher", "--teacher-key", "--client-key"),
    ) -> RemoteTeacher:
        """Checked command-line or config values; ``names`` are what the errors call them."""
        ep = parse_endpoint(endpoint, names[0])
        if (teacher_key is None) != (client_key is None):
            raise ConnavError(f"give both {names[1]} and {names[2]}, or neither")
        keys = None
        if teacher_key is not None and client_key is not None:
            keys = ClientKeys.load(Path(teacher_key), Path(client_key), (names[1], names[2]))
        return RemoteTeacher(ep, timeout_s, retries, keys)

    def connect(self) -> ZmqTransport:
        return ZmqTransport(self.endpoint, self.timeout_s, self.retries, self.keys)


class ZmqTransport:
    """The student's transport to a remote proxy (a DEALER socket).

    One request is in flight at a time. Each attempt waits ``timeout_s`` for the reply; on a
    timeout the socket is closed (linger 0, so nothing queued is sent later) and a new one
    connects for the next attempt, ``retries`` times. When every attempt of one request has
    failed the teacher is **gone**: this and every later request return ``None`` at once, and
    :attr:`error` says why. ``bytes_up`` counts the request bytes of every attempt sent (what
    went on the link), ``bytes_down`` the reply bytes received; a run without retries counts
    exactly what :class:`~connav.transfer.transport.InProcessTransport` counts.
    """

    def __init__(
        self,
        endpoint: str,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        retries: int = DEFAULT_RETRIES,
        keys: ClientKeys | None = None,
        context: zmq.Context[Any] | None = None,
    ) -> None:
        self.endpoint = parse_endpoint(endpoint)
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ConnavError(f"the teacher timeout must be > 0 s, got {timeout_s}")
        if retries < 0:
            raise ConnavError(f"the teacher retries must be >= 0, got {retries}")
        self.timeout_s = timeout_s
        self.retries = retries
        self.keys = keys
        self._own_context = context is None
        self._ctx: zmq.Context[Any] = context if context is not None else zmq.Context()
        self._sock: zmq.Socket[Any] | None = None
        self.bytes_up = 0
        self.bytes_down = 0
        self.attempts = 0  # requests sent, retries included
        self.timeouts = 0
        self.gone = False
        self.error: str | None = None

    def _open(self) -> zmq.Socket[Any]:
        s = self._ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.MAXMSGSIZE, SOCKET_LIMIT_BYTES)  # a rogue teacher cannot flood us
        s.setsockopt(zmq.SNDTIMEO, int(self.timeout_s * 1000))
        if self.keys is not None:
            s.curve_serverkey = self.keys.server_public
            s.curve_publickey = self.keys.public
            s.curve_secretkey = self.keys.secret
        s.connect(self.endpoint)
        return s

    def _drop_socket(self) -> None:
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None

    def request(self, data: bytes) -> bytes | None:
        if self.gone:
            return None
        timeout_ms = max(1, int(self.timeout_s * 1000))
        for _ in range(self.retries + 1):
            if self._sock is None:
                self._sock = self._open()
            try:
                self._sock.send(data)
            except zmq.Again:
                pass  # not even queued within the timeout: counts as a lost attempt
            else:
                self.attempts += 1
                self.bytes_up += len(data)
                if self._sock.poll(timeout_ms, zmq.POLLIN):
                    frames = self._sock.recv_multipart()
                    if len(frames) == 1:  # our proxy replies in one frame; else not ours
                        self.bytes_down += len(frames[0])
                        return bytes(frames[0])
            self.timeouts += 1
            self._drop_socket()  # lazy pirate: a fresh socket, no late reply of this attempt
        self.gone = True
        self.error = (
            f"no reply from {self.endpoint} to {self.retries + 1} attempt(s) of "
            f"{self.timeout_s:g} s; the teacher is taken as gone"
        )
        return None

    def close(self) -> None:
        self._drop_socket()
        if self._own_context:
            self._ctx.term()

    def __enter__(self) -> ZmqTransport:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
