"""The student proxy as a network service: ZeroMQ ROUTER on the teacher, DEALER on the student.

:class:`ProxyServer` serves any object with ``handle(bytes) -> bytes`` (a
:class:`~connav.transfer.proxy.StudentProxy`) on one ROUTER socket, one request at a time,
fair-queued between its students; :class:`ZmqTransport` is the student's
:class:`~connav.transfer.transport.Transport` over a DEALER socket, with a per-request timeout
and "lazy pirate" retries (on a timeout the socket is closed and opened again). The wire
carries exactly the bytes of ``connav.transfer.messages``, one ZeroMQ frame per message, so a
run over the network counts the bytes of a run in process. CurveZMQ (:mod:`~connav.transfer.keys`:
:class:`ServerKeys`, :class:`ClientKeys`) encrypts the link and admits only listed students.
The decisions (limits, deadline, retries, logging) are in ``docs/network.md``.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cbor2
import zmq

from connav.errors import ConnavError
from connav.transfer.keys import ClientKeys, ServerKeys, keygen, parse_endpoint
from connav.transfer.messages import KINDS, MAX_MESSAGE_BYTES, ErrorReply, encode

# keygen, parse_endpoint and the key classes live in connav.transfer.keys; named here too.
__all__ = [
    "DEFAULT_DEADLINE_S",
    "DEFAULT_RETRIES",
    "DEFAULT_TIMEOUT_S",
    "LOG",
    "SOCKET_LIMIT_BYTES",
    "ClientKeys",
    "ProxyServer",
    "RemoteTeacher",
    "ServerKeys",
    "ZmqTransport",
    "keygen",
    "parse_endpoint",
]

LOG = logging.getLogger("connav.proxy")

DEFAULT_TIMEOUT_S = 5.0  # the student's wait for one reply
DEFAULT_RETRIES = 2  # attempts after the first, before the teacher is taken as gone
DEFAULT_DEADLINE_S = 2.0  # the server's limit on computing one answer
# libzmq closes a connection that sends a larger frame without reading it (ZMQ_MAXMSGSIZE);
# requests between MAX_MESSAGE_BYTES and this get an error reply naming their size.
SOCKET_LIMIT_BYTES = 2 * MAX_MESSAGE_BYTES
RECEIVE_QUEUE_FRAMES = 100
_POLL_MS = 100  # how often the server's loop looks at its stop flag


# --------------------------------------------------------------------------- student side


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


# --------------------------------------------------------------------------- teacher side


class Handler(Protocol):
    def handle(self, request: bytes) -> bytes: ...


@dataclass
class ServerStats:
    """What a server did, by outcome (see ``docs/network.md``)."""

    requests: int = 0
    ok: int = 0
    error: int = 0  # error replies of the proxy (a malformed or refused request)
    too_large: int = 0
    bad_frames: int = 0
    late: int = 0
    internal: int = 0

    def count(self, outcome: str) -> None:
        self.requests += 1
        setattr(self, outcome, getattr(self, outcome) + 1)


def _peek(data: bytes) -> tuple[str, int]:
    """A message's ``kind`` and ``id`` for the log, without validating it ("invalid", 0)."""
    try:
        d = cbor2.loads(data)
    except Exception:  # cbor2 raises several types on garbage
        return "invalid", 0
    if not isinstance(d, dict):
        return "invalid", 0
    kind = d.get("kind")
    rid = d.get("id")
    if isinstance(rid, bool) or not isinstance(rid, int) or not 0 <= rid < 2**63:
        rid = 0
    return (str(kind) if kind in KINDS else "invalid"), rid


class ProxyServer:
    """A ROUTER socket serving ``handler`` until :attr:`stop_event` is set.

    :meth:`serve` runs in the calling thread (the ``connav proxy serve`` command, whose
    SIGTERM/SIGINT set the event); :meth:`start` / :meth:`stop` run it in a background thread
    (tests, benchmarks). :attr:`endpoint` is the bound address (``tcp://127.0.0.1:0`` binds a
    free port). Every request gets one reply, an ``error`` reply when it is bad: a frame over
    ``max_message_bytes``, a message that is not one frame, a malformed or refused request, an
    answer computed later than ``deadline_s`` after the request was read, or an exception of
    the handler. Frames over :data:`SOCKET_LIMIT_BYTES` are dropped by libzmq with the
    connection. One JSON log line per request on :data:`LOG` (``connav.proxy``).
    """

    def __init__(
        self,
        handler: Handler,
        bind: str = "tcp://127.0.0.1:0",
        keys: ServerKeys | None = None,
        deadline_s: float = DEFAULT_DEADLINE_S,
        max_message_bytes: int = MAX_MESSAGE_BYTES,
        logger: logging.Logger = LOG,
    ) -> None:
        if not (math.isfinite(deadline_s) and deadline_s > 0):
            raise ConnavError(f"--deadline-s must be > 0, got {deadline_s}")
        if not 0 < max_message_bytes <= SOCKET_LIMIT_BYTES:
            raise ConnavError(f"max_message_bytes must be in 1..{SOCKET_LIMIT_BYTES}")
        self.handler = handler
        self.bind = parse_endpoint(bind, "--bind", bind=True)
        self.keys = keys
        self.deadline_s = deadline_s
        self.max_message_bytes = max_message_bytes
        self.log = logger
        self.stop_event = threading.Event()
        self.endpoint: str | None = None
        self.stats = ServerStats()
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._failure: BaseException | None = None

    # ------------------------------------------------------------------ running
    def serve(self, on_ready: Callable[[str], None] | None = None) -> None:
        """Bind, call ``on_ready(endpoint)``, serve until :attr:`stop_event` is set, close
        everything; returns then."""
        ctx: zmq.Context[Any] = zmq.Context()
        auth = None
        sock = None
        try:
            if self.keys is not None:
                from zmq.auth.thread import ThreadAuthenticator

                # ZAP on this context: a handshake with a key outside allow_dir is refused
                # before any message reaches the loop (the student hears nothing at all).
                auth = ThreadAuthenticator(ctx)
                auth.start()
                auth.configure_curve(domain="*", location=str(self.keys.allow_dir))
            sock = ctx.socket(zmq.ROUTER)
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.MAXMSGSIZE, SOCKET_LIMIT_BYTES)
            # Frames queued per student before libzmq stops reading its connection (TCP
            # back-pressure, nothing dropped): bounds what one student can make us buffer.
            sock.setsockopt(zmq.RCVHWM, RECEIVE_QUEUE_FRAMES)
            if self.keys is not None:
                sock.curve_server = True
                sock.curve_publickey = self.keys.public
                sock.curve_secretkey = self.keys.secret
            try:
                sock.bind(self.bind)
            except zmq.ZMQError as exc:
                raise ConnavError(f"cannot bind {self.bind}: {exc}") from None
            self.endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
            self._event("start", endpoint=self.endpoint, curve=self.keys is not None)
            self._ready.set()
            if on_ready is not None:
                on_ready(self.endpoint)
            while not self.stop_event.is_set():
                if not sock.poll(_POLL_MS, zmq.POLLIN):
                    continue
                try:
                    frames = sock.recv_multipart(zmq.NOBLOCK)
                except zmq.Again:
                    continue
                self._serve_one(sock, frames)
        finally:
            if sock is not None:
                sock.close(linger=0)
            if auth is not None:
                auth.stop()
            ctx.term()
            if self.endpoint is not None:
                s = self.stats
                self._event(
                    "stop",
                    endpoint=self.endpoint,
                    requests=s.requests,
                    **{k: getattr(s, k) for k in _OUTCOMES},
                )

    def start(self, timeout_s: float = 10.0) -> ProxyServer:
        """Serve in a daemon thread; returns once bound (raises what binding raised)."""

        def run() -> None:
            try:
                self.serve()
            except BaseException as exc:
                self._failure = exc
                self._ready.set()

        self._thread = threading.Thread(target=run, name="connav-proxy-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            self.stop()
            raise ConnavError(f"the proxy server did not bind {self.bind} in {timeout_s} s")
        if self._failure is not None:
            raise self._failure
        return self

    def stop(self, timeout_s: float = 10.0) -> None:
        """Set the stop flag and wait for the thread (not when called from inside it)."""
        self.stop_event.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout_s)

    def __enter__(self) -> ProxyServer:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ one request
    def _serve_one(self, sock: zmq.Socket[Any], frames: list[bytes]) -> None:
        t0 = time.perf_counter()
        peer = frames[0]
        body = frames[1:]
        kind, rid = "invalid", 0
        size = sum(len(f) for f in body)
        error = None
        reply = b""
        if len(body) != 1:
            outcome = "bad_frames"
            error = f"a request is one ZeroMQ frame, got {len(body)}"
        elif size > self.max_message_bytes:
            kind, rid = _peek(body[0][:4096])  # the head names its kind; no need to read on
            outcome = "too_large"
            error = f"request of {size} bytes exceeds {self.max_message_bytes}"
        else:
            kind, _ = _peek(body[0])
            try:
                reply = self.handler.handle(body[0])
            except Exception as exc:  # a handler bug must not stop the service
                self._event(
                    "handler_failed", kind=kind, error=repr(exc), traceback=traceback.format_exc()
                )
                outcome = "internal"
                error = f"internal error of the proxy ({type(exc).__name__})"
            else:
                reply_kind, rid = _peek(reply)
                elapsed_s = time.perf_counter() - t0
                if elapsed_s > self.deadline_s:
                    outcome = "late"
                    error = (
                        f"the answer took {elapsed_s * 1000:.0f} ms, over the proxy's "
                        f"deadline of {self.deadline_s * 1000:.0f} ms"
                    )
                elif reply_kind == "error":
                    outcome = "error"
                else:
                    outcome = "ok"
        if outcome not in ("ok", "error"):
            reply = encode(ErrorReply(rid, error or outcome))
        sock.send_multipart([peer, reply])
        self.stats.count(outcome)
        line: dict[str, Any] = {
            "peer": peer.hex(),
            "kind": kind,
            "bytes_in": size,
            "bytes_out": len(reply),
            "latency_ms": round((time.perf_counter() - t0) * 1000, 3),
            "outcome": outcome,
        }
        if outcome == "error":
            try:
                line["error"] = str(cbor2.loads(reply).get("error", ""))[:200]
            except Exception:
                pass
        elif error is not None:
            line["error"] = error
        self._event("request", **line)

    def _event(self, event: str, **fields: Any) -> None:
        self.log.info(json.dumps({"event": event, **fields}))


_OUTCOMES = ("ok", "error", "too_large", "bad_frames", "late", "internal")
