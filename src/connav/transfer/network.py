"""The student proxy as a network service: ZeroMQ ROUTER on the teacher, DEALER on the student.

:class:`ProxyServer` serves any object with ``handle(bytes) -> bytes`` (a
:class:`~connav.transfer.proxy.StudentProxy`) on one ROUTER socket, through a pool of worker
threads fed round-robin from bounded per-student queues; :class:`ZmqTransport` is the student's
:class:`~connav.transfer.transport.Transport` over a DEALER socket, with a per-request timeout
and "lazy pirate" retries (on a timeout the socket is closed and opened again). The wire
carries exactly the bytes of ``connav.transfer.messages``, one ZeroMQ frame per message, so a
run over the network counts the bytes of a run in process. CurveZMQ (:mod:`~connav.transfer.keys`:
:class:`ServerKeys`, :class:`ClientKeys`) encrypts the link and admits only listed students.
The decisions (pool, queues, limits, deadline, retries, logging) are in ``docs/network.md``.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import select
import socket
import threading
import time
import traceback
from collections import deque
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

LOG = logging.getLogger("connav.proxy")

DEFAULT_TIMEOUT_S = 5.0  # the student's wait for one reply
DEFAULT_RETRIES = 2  # attempts after the first, before the teacher is taken as gone
DEFAULT_DEADLINE_S = 2.0  # the server's limit from reading a request to having its answer
DEFAULT_WORKERS = 2  # threads computing answers: this machine has 2 cores
DEFAULT_QUEUE = 64  # requests waiting for a worker, all students together
DEFAULT_PEER_QUEUE = 16  # of those, one student's at most: four greedy ones cannot fill it
DEFAULT_PEER_IN_FLIGHT = 1  # one student's requests computed at once: its replies keep order
# libzmq closes a connection that sends a larger frame without reading it (ZMQ_MAXMSGSIZE);
# requests between MAX_MESSAGE_BYTES and this get an error reply naming their size.
SOCKET_LIMIT_BYTES = 2 * MAX_MESSAGE_BYTES
RECEIVE_QUEUE_FRAMES = 100
_POLL_MS = 100  # how often the server's loop looks at its stop flag
READ_BATCH = 64  # requests read in one turn of the loop before finished answers are sent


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
    """What the server serves. ``handle`` may be called from several worker threads at once."""

    def handle(self, request: bytes) -> bytes: ...


@dataclass
class ServerStats:
    """What a server did, by outcome (see ``docs/network.md``); written by the socket thread only."""

    requests: int = 0
    ok: int = 0
    error: int = 0  # error replies of the proxy (a malformed or refused request)
    too_large: int = 0
    bad_frames: int = 0
    late: int = 0
    internal: int = 0
    busy: int = 0  # refused at once: the queue (or the student's share of it) was full
    abandoned: int = 0  # not answered because the server stopped

    def count(self, outcome: str) -> None:
        self.requests += 1
        setattr(self, outcome, getattr(self, outcome) + 1)


_OUTCOMES = ("ok", "error", "too_large", "bad_frames", "late", "internal", "busy", "abandoned")


def check_pool_options(
    workers: int,
    queue_size: int = DEFAULT_QUEUE,
    peer_queue: int = DEFAULT_PEER_QUEUE,
    peer_in_flight: int = DEFAULT_PEER_IN_FLIGHT,
) -> None:
    """Refuse a pool size or queue bound below 1, naming the option."""
    for name, value in (
        ("--workers", workers),
        ("--queue", queue_size),
        ("peer_queue", peer_queue),
        ("peer_in_flight", peer_in_flight),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ConnavError(f"{name} must be an integer >= 1, got {value!r}")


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


@dataclass
class _Job:
    """One request read from the ROUTER, waiting for or held by a worker."""

    peer: bytes
    body: bytes
    t_read: float  # perf_counter when read: the deadline counts from here
    size: int  # bytes of the request's frames
    t_start: float = 0.0  # when handed to a worker


@dataclass
class _Done:
    """A worker's result, handed back to the socket thread."""

    job: _Job
    kind: str  # the request's kind and id, peeked by the worker
    rid: int
    reply: bytes
    reply_kind: str
    reply_rid: int
    t_done: float
    failure: tuple[str, str, str] | None  # repr, type name, traceback of a handler exception


class _Scheduler:
    """Requests waiting for a worker, one FIFO queue per student, taken round-robin.

    The ring holds the students that may be served now: something waiting and fewer than
    ``peer_in_flight`` requests being computed. ``take`` serves the ring's first student
    (its oldest request) and puts it at the ring's end if it may still be served; a student
    that leaves the ring (nothing waiting, or at its cap) comes back at the end. So with ``S``
    students waiting, each waits for at most ``S - 1`` others' requests between two of its own.
    ``admit`` refuses a request when ``queue_size`` requests wait already, or ``peer_queue``
    of that student's. Touched by the socket thread only (no lock).
    """

    def __init__(self, queue_size: int, peer_queue: int, peer_in_flight: int) -> None:
        self.queue_size = queue_size
        self.peer_queue = peer_queue
        self.peer_in_flight = peer_in_flight
        self.waiting: dict[bytes, deque[_Job]] = {}
        self.in_flight: dict[bytes, int] = {}
        self.ring: deque[bytes] = deque()  # students that may be served, next first
        self._in_ring: set[bytes] = set()
        self.n_waiting = 0

    def admit(self, job: _Job) -> str | None:
        """Queue ``job``; or, when full, why not (the text of the ``busy`` reply)."""
        if self.n_waiting >= self.queue_size:
            return (
                f"the proxy is busy: {self.n_waiting} requests wait for a worker "
                f"(at most {self.queue_size}); ask again later"
            )
        q = self.waiting.setdefault(job.peer, deque())
        if len(q) >= self.peer_queue:
            return (
                f"the proxy is busy: {len(q)} requests of this student wait for a worker "
                f"(at most {self.peer_queue} per student); ask again later"
            )
        q.append(job)
        self.n_waiting += 1
        self._enter(job.peer)
        return None

    def take(self) -> _Job | None:
        """The next request to compute, or None when no student may be served now."""
        if not self.ring:
            return None
        peer = self.ring.popleft()
        self._in_ring.discard(peer)
        q = self.waiting[peer]
        job = q.popleft()
        self.n_waiting -= 1
        if not q:  # no state is kept for a student with nothing waiting
            del self.waiting[peer]
        self.in_flight[peer] = self.in_flight.get(peer, 0) + 1
        self._enter(peer)
        return job

    def finished(self, peer: bytes) -> None:
        """A request of ``peer`` taken earlier has its reply."""
        n = self.in_flight[peer] - 1
        if n:
            self.in_flight[peer] = n
        else:
            del self.in_flight[peer]
        self._enter(peer)

    def _enter(self, peer: bytes) -> None:
        """Put ``peer`` at the ring's end if it may be served and is not in it."""
        if (
            peer not in self._in_ring
            and self.waiting.get(peer)
            and self.in_flight.get(peer, 0) < self.peer_in_flight
        ):
            self.ring.append(peer)
            self._in_ring.add(peer)

    def clear(self) -> list[_Job]:
        """Every waiting request, oldest first; the queues are empty afterwards."""
        jobs = sorted((j for q in self.waiting.values() for j in q), key=lambda j: j.t_read)
        self.waiting.clear()
        self.ring.clear()
        self._in_ring.clear()
        self.n_waiting = 0
        return jobs


class _Pool:
    """Worker threads that compute ``handler.handle``. Jobs go in through a queue; each result
    comes back through another queue with one byte on a socket pair, which the socket thread
    polls beside its ROUTER (no busy polling, and no ZeroMQ socket outside the socket thread,
    so a worker stuck in the handler cannot block the context's termination)."""

    def __init__(self, handler: Handler, n: int) -> None:
        self.handler = handler
        self.jobs: queue.SimpleQueue[_Job | None] = queue.SimpleQueue()
        self.done: queue.SimpleQueue[_Done] = queue.SimpleQueue()
        self.wake_r, self._wake_w = socket.socketpair()
        self.wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._wake_lock = threading.Lock()  # no wake-up byte into a closed socket
        self._closed = False
        self.idle = n
        self.running: dict[int, _Job] = {}  # id(job) → job, for the socket thread
        self.threads = [
            threading.Thread(target=self._run, name=f"connav-proxy-worker-{i}", daemon=True)
            for i in range(n)
        ]
        for t in self.threads:
            t.start()

    def submit(self, job: _Job) -> None:
        self.idle -= 1
        self.running[id(job)] = job
        job.t_start = time.perf_counter()
        self.jobs.put(job)

    def results(self) -> list[_Done]:
        """The results in so far (the socket thread's call); their workers are idle again."""
        try:
            while self.wake_r.recv(4096):
                pass
        except (BlockingIOError, OSError):
            pass
        out = []
        while True:
            try:
                d = self.done.get_nowait()
            except queue.Empty:
                break
            if self.running.pop(id(d.job), None) is not None:  # else abandoned at stop
                out.append(d)
            self.idle += 1
        return out

    def _run(self) -> None:
        while True:
            job = self.jobs.get()
            if job is None:
                return
            kind, rid = _peek(job.body)
            reply, reply_kind, reply_rid, failure = b"", "invalid", 0, None
            try:
                out = self.handler.handle(job.body)
                if not isinstance(out, bytes):
                    raise TypeError(f"the handler returned {type(out).__name__}, not bytes")
                reply = out
            except BaseException as exc:  # a handler bug must not stop a worker
                failure = (repr(exc), type(exc).__name__, traceback.format_exc())
            else:
                reply_kind, reply_rid = _peek(reply)
            self.done.put(
                _Done(job, kind, rid, reply, reply_kind, reply_rid, time.perf_counter(), failure)
            )
            with self._wake_lock:
                if not self._closed:
                    try:
                        self._wake_w.send(b"\0")
                    except (BlockingIOError, OSError):
                        pass  # a full pair wakes the loop already

    def close(self, timeout_s: float) -> int:
        """Let every worker finish its job and end; join them within ``timeout_s`` in all;
        close the socket pair. Returns how many are still running (stuck in the handler)."""
        for _ in self.threads:
            self.jobs.put(None)
        end = time.monotonic() + timeout_s
        for t in self.threads:
            t.join(max(0.0, end - time.monotonic()))
        with self._wake_lock:
            if not self._closed:
                self._closed = True
                self._wake_w.close()
                self.wake_r.close()
        return sum(t.is_alive() for t in self.threads)


class ProxyServer:
    """A ROUTER socket serving ``handler`` through a pool of worker threads until
    :attr:`stop_event` is set.

    :meth:`serve` runs the socket loop in the calling thread (the ``connav proxy serve``
    command, whose SIGTERM/SIGINT set the event); :meth:`start` / :meth:`stop` run it in a
    background thread (tests, benchmarks). :attr:`endpoint` is the bound address
    (``tcp://127.0.0.1:0`` binds a free port).

    Only the socket thread touches the ROUTER: it reads requests, queues them per student and
    hands them round-robin to ``workers`` threads that call ``handler.handle`` (so a handler
    must allow concurrent calls); results come back to it to be sent. At most ``queue_size``
    requests wait for a worker, at most ``peer_queue`` of one student's, and at most
    ``peer_in_flight`` of one student's are computed at once.

    Every request gets exactly one reply, an ``error`` reply when it is bad: a frame over
    ``max_message_bytes``, a message that is not one frame, a malformed or refused request, an
    answer ready later than ``deadline_s`` after the request was read (queue wait included),
    an exception of the handler, a full queue (``busy``), or a stop before it was answered
    (``abandoned``). Frames over :data:`SOCKET_LIMIT_BYTES` are dropped by libzmq with the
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
        workers: int = DEFAULT_WORKERS,
        queue_size: int = DEFAULT_QUEUE,
        peer_queue: int = DEFAULT_PEER_QUEUE,
        peer_in_flight: int = DEFAULT_PEER_IN_FLIGHT,
    ) -> None:
        if not (math.isfinite(deadline_s) and deadline_s > 0):
            raise ConnavError(f"--deadline-s must be > 0, got {deadline_s}")
        if not 0 < max_message_bytes <= SOCKET_LIMIT_BYTES:
            raise ConnavError(f"max_message_bytes must be in 1..{SOCKET_LIMIT_BYTES}")
        check_pool_options(workers, queue_size, peer_queue, peer_in_flight)
        self.handler = handler
        self.bind = parse_endpoint(bind, "--bind", bind=True)
        self.keys = keys
        self.deadline_s = deadline_s
        self.max_message_bytes = max_message_bytes
        self.log = logger
        self.workers = workers
        self.queue_size = queue_size
        self.peer_queue = peer_queue
        self.peer_in_flight = peer_in_flight
        self.stop_event = threading.Event()
        self.endpoint: str | None = None
        self.stats = ServerStats()
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._failure: BaseException | None = None

    # ------------------------------------------------------------------ running
    def serve(self, on_ready: Callable[[str], None] | None = None) -> None:
        """Bind, start the workers, call ``on_ready(endpoint)``, serve until
        :attr:`stop_event` is set, wind down (see ``docs/network.md``), close everything;
        returns then."""
        ctx: zmq.Context[Any] = zmq.Context()
        auth = None
        sock = None
        pool = None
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
            pool = _Pool(self.handler, self.workers)
            sched = _Scheduler(self.queue_size, self.peer_queue, self.peer_in_flight)
            self._event(
                "start",
                endpoint=self.endpoint,
                curve=self.keys is not None,
                workers=self.workers,
                queue=self.queue_size,
            )
            self._ready.set()
            if on_ready is not None:
                on_ready(self.endpoint)
            self._loop(sock, pool, sched)
            self._wind_down(sock, pool, sched)
        finally:
            if pool is not None:
                stuck = pool.close(self.deadline_s)
                if stuck:  # a thread cannot be killed: it ends with the process (daemon)
                    self._event("workers_left_running", count=stuck)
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

    def _loop(self, sock: zmq.Socket[Any], pool: _Pool, sched: _Scheduler) -> None:
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        poller.register(pool.wake_r, zmq.POLLIN)
        while not self.stop_event.is_set():
            events = dict(poller.poll(_POLL_MS))
            # Results first: each frees a worker for the requests read next.
            for d in pool.results():
                self._answered(sock, sched, d)
            if sock in events:
                for _ in range(READ_BATCH):
                    try:
                        frames = sock.recv_multipart(zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    self._admit(sock, sched, frames)
            self._dispatch(sock, pool, sched)

    def _wind_down(self, sock: zmq.Socket[Any], pool: _Pool, sched: _Scheduler) -> None:
        """After the stop: nothing more is read; waiting requests get an ``abandoned`` reply
        at once; answers being computed get ``deadline_s`` to finish (later ones would be
        late anyway) and are sent; any still running then get an ``abandoned`` reply."""
        for job in sched.clear():
            self._finish_job(sock, job, "abandoned", "the proxy stopped before answering")
        end = time.monotonic() + self.deadline_s
        while pool.running and time.monotonic() < end:
            remaining_ms = max(1, int((end - time.monotonic()) * 1000))
            select.select([pool.wake_r], [], [], min(remaining_ms, _POLL_MS) / 1000)
            for d in pool.results():
                self._answered(sock, sched, d)
        for job in list(pool.running.values()):
            self._finish_job(sock, job, "abandoned", "the proxy stopped before answering")
        pool.running.clear()  # their results, if they ever come, are dropped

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

    def stop(self, timeout_s: float | None = None) -> None:
        """Set the stop flag and wait for the thread (not when called from inside it); by
        default as long as winding down may take (twice the deadline) plus 10 s."""
        self.stop_event.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(2 * self.deadline_s + 10.0 if timeout_s is None else timeout_s)

    def __enter__(self) -> ProxyServer:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ requests
    def _admit(self, sock: zmq.Socket[Any], sched: _Scheduler, frames: list[bytes]) -> None:
        """A request just read: answered at once when it is refused, else queued."""
        t0 = time.perf_counter()
        body = frames[1:]
        size = sum(len(f) for f in body)
        job = _Job(frames[0], body[0] if len(body) == 1 else b"", t0, size)
        if len(body) != 1:
            error = f"a request is one ZeroMQ frame, got {len(body)}"
            self._finish(sock, job, "invalid", 0, t0, "bad_frames", b"", error)
            return
        if size > self.max_message_bytes:
            kind, rid = _peek(body[0][:4096])  # the head names its kind; no need to read on
            error = f"request of {size} bytes exceeds {self.max_message_bytes}"
            self._finish(sock, job, kind, rid, t0, "too_large", b"", error)
            return
        busy = sched.admit(job)
        if busy is not None:
            kind, rid = _peek(body[0])  # the id, so that the student matches the reply
            self._finish(sock, job, kind, rid, t0, "busy", b"", busy)

    def _dispatch(self, sock: zmq.Socket[Any], pool: _Pool, sched: _Scheduler) -> None:
        """Hand waiting requests to idle workers, round-robin between students."""
        while pool.idle > 0:
            job = sched.take()
            if job is None:
                return
            waited_s = time.perf_counter() - job.t_read
            if waited_s > self.deadline_s:  # it would be late whatever the answer: skip it
                sched.finished(job.peer)
                error = (
                    f"the request waited {waited_s * 1000:.0f} ms for a worker, over the "
                    f"proxy's deadline of {self.deadline_s * 1000:.0f} ms"
                )
                self._finish_job(sock, job, "late", error)
                continue
            pool.submit(job)

    def _answered(self, sock: zmq.Socket[Any], sched: _Scheduler, d: _Done) -> None:
        """A worker's result: classified (ok, error, late, internal) and sent."""
        job = d.job
        sched.finished(job.peer)
        rid, reply, error = d.reply_rid, d.reply, None
        elapsed_s = d.t_done - job.t_read
        if d.failure is not None:
            text, type_name, tb = d.failure
            self._event("handler_failed", kind=d.kind, error=text, traceback=tb)
            outcome, rid = "internal", d.rid
            error = f"internal error of the proxy ({type_name})"
        elif elapsed_s > self.deadline_s:
            outcome = "late"
            error = (
                f"the answer took {elapsed_s * 1000:.0f} ms, over the proxy's "
                f"deadline of {self.deadline_s * 1000:.0f} ms"
            )
        else:
            outcome = "error" if d.reply_kind == "error" else "ok"
        self._finish(sock, job, d.kind, rid, job.t_start, outcome, reply, error)

    def _finish_job(self, sock: zmq.Socket[Any], job: _Job, outcome: str, error: str) -> None:
        """An error reply to a queued request that no worker answered."""
        kind, rid = _peek(job.body)
        t_start = job.t_start or time.perf_counter()
        self._finish(sock, job, kind, rid, t_start, outcome, b"", error)

    def _finish(
        self,
        sock: zmq.Socket[Any],
        job: _Job,
        kind: str,
        rid: int,
        t_start: float,
        outcome: str,
        reply: bytes,
        error: str | None,
    ) -> None:
        """Send the one reply of a request, count it, log its line."""
        peer, size, t_read = job.peer, job.size, job.t_read
        if outcome not in ("ok", "error"):
            reply = encode(ErrorReply(rid, error or outcome))
        sock.send_multipart([peer, reply])  # a ROUTER never blocks: a gone peer's is dropped
        self.stats.count(outcome)
        line: dict[str, Any] = {
            "peer": peer.hex(),
            "kind": kind,
            "bytes_in": size,
            "bytes_out": len(reply),
            "latency_ms": round((time.perf_counter() - t_read) * 1000, 3),
            "queue_ms": round((t_start - t_read) * 1000, 3),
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
