"""The teacher's side of the network service: :class:`ProxyServer`, a ZeroMQ ROUTER socket
that serves any object with ``handle(bytes) -> bytes`` (a
:class:`~connav.transfer.proxy.StudentProxy`) through a pool of worker threads fed
round-robin from bounded per-student queues (:mod:`~connav.transfer.workers`). Every request
gets one reply, counted by outcome (:class:`ServerStats`) and logged as one JSON line on
:data:`LOG`; the server's defaults and limits are here too. The student's side is
:mod:`~connav.transfer.network`, which names every public name of this module too. The
decisions (pool, queues, limits, deadline, logging) are in ``docs/network.md``.
"""

from __future__ import annotations

import json
import logging
import math
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cbor2
import zmq

from connav.errors import ConnavError, is_int
from connav.transfer.keys import ServerKeys, parse_endpoint
from connav.transfer.messages import MAX_MESSAGE_BYTES, ErrorReply, encode
from connav.transfer.workers import Handler, _Done, _Job, _OneBlasThread, _peek, _Pool, _Scheduler

LOG = logging.getLogger("connav.proxy")

DEFAULT_DEADLINE_S = 2.0  # the server's limit from reading a request to having its answer
DEFAULT_WORKERS = 2  # threads computing answers: this machine has 2 cores
DEFAULT_QUEUE = 64  # requests waiting for a worker, all students together
DEFAULT_PEER_QUEUE = 16  # of those, one student's at most: four greedy ones cannot fill it
DEFAULT_PEER_IN_FLIGHT = 1  # one student's requests computed at once: its replies keep order
# Waiting requests one worker takes at once (a handler with handle_many answers them
# together: the proxy's object-map queries then share one read of the history's codes).
DEFAULT_BATCH = 8
# libzmq closes a connection that sends a larger frame without reading it (ZMQ_MAXMSGSIZE);
# requests between MAX_MESSAGE_BYTES and this get an error reply naming their size.
SOCKET_LIMIT_BYTES = 2 * MAX_MESSAGE_BYTES
RECEIVE_QUEUE_FRAMES = 100
_POLL_MS = 100  # how often the server's loop looks at its stop flag
READ_BATCH = 64  # requests read in one turn of the loop before finished answers are sent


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
    batch: int = DEFAULT_BATCH,
) -> None:
    """Refuse a pool size, queue bound or batch size below 1, naming the option."""
    for name, value in (
        ("--workers", workers),
        ("--queue", queue_size),
        ("peer_queue", peer_queue),
        ("peer_in_flight", peer_in_flight),
        ("--batch", batch),
    ):
        if not is_int(value) or value < 1:
            raise ConnavError(f"{name} must be an integer >= 1, got {value!r}")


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
        batch: int = DEFAULT_BATCH,
    ) -> None:
        if not (math.isfinite(deadline_s) and deadline_s > 0):
            raise ConnavError(f"--deadline-s must be > 0, got {deadline_s}")
        if not 0 < max_message_bytes <= SOCKET_LIMIT_BYTES:
            raise ConnavError(f"max_message_bytes must be in 1..{SOCKET_LIMIT_BYTES}")
        check_pool_options(workers, queue_size, peer_queue, peer_in_flight, batch)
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
        self.batch = batch
        self.stop_event = threading.Event()
        self.endpoint: str | None = None
        self.stats = ServerStats()
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._failure: BaseException | None = None
        self._read = 0  # requests read from the socket (the socket thread's count)
        self._one_blas = False  # this server holds numpy's BLAS on one thread

    # ------------------------------------------------------------------ running
    def serve(self, on_ready: Callable[[str], None] | None = None) -> None:
        """Bind, start the workers, call ``on_ready(endpoint)``, serve until
        :attr:`stop_event` is set, wind down (see ``docs/network.md``), close everything;
        returns then."""
        direct = self._thread is None  # not through start(), which holds the BLAS setting
        if direct:
            self._hold_blas()
        try:
            self._serve(on_ready)
        finally:
            if direct:
                self._release_blas()

    def _hold_blas(self) -> None:
        if self.workers > 1 and not self._one_blas:
            _OneBlasThread.enter()
            self._one_blas = True

    def _release_blas(self) -> None:
        if self._one_blas:
            _OneBlasThread.exit()
            self._one_blas = False

    def _serve(self, on_ready: Callable[[str], None] | None) -> None:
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
                batch=self.batch,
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
            pool.spare = pool.idle > 0 and sched.n_waiting == 0  # for the workers running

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

        self._hold_blas()
        self._thread = threading.Thread(target=run, name="connav-proxy-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            self.stop()
            raise ConnavError(f"the proxy server did not bind {self.bind} in {timeout_s} s")
        if self._failure is not None:
            self._release_blas()
            raise self._failure
        return self

    def stop(self, timeout_s: float | None = None) -> None:
        """Set the stop flag and wait for the thread (not when called from inside it); by
        default as long as winding down may take (twice the deadline) plus 10 s."""
        self.stop_event.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(2 * self.deadline_s + 10.0 if timeout_s is None else timeout_s)
            self._release_blas()

    def waiting(self) -> int:
        """Requests read and not yet answered (queued or being computed)."""
        return self._read - self.stats.requests

    def __enter__(self) -> ProxyServer:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ requests
    def _admit(self, sock: zmq.Socket[Any], sched: _Scheduler, frames: list[bytes]) -> None:
        """A request just read: answered at once when it is refused, else queued."""
        t0 = time.perf_counter()
        self._read += 1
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
        """Hand waiting requests to idle workers, round-robin between students: to each, when
        the handler answers batches, its share of what waits (at most ``batch``)."""
        while pool.idle > 0:
            share = -(-sched.n_waiting // pool.idle) if pool.batches else 1
            jobs: list[_Job] = []
            while len(jobs) < min(max(share, 1), self.batch):
                job = sched.take()
                if job is None:
                    break
                waited_s = time.perf_counter() - job.t_read
                if waited_s > self.deadline_s:  # it would be late whatever the answer: skip it
                    sched.finished(job.peer)
                    error = (
                        f"the request waited {waited_s * 1000:.0f} ms for a worker, over the "
                        f"proxy's deadline of {self.deadline_s * 1000:.0f} ms"
                    )
                    self._finish_job(sock, job, "late", error)
                    continue
                jobs.append(job)
            if not jobs:
                return
            # Set before the worker starts: what this batch may take (spare_core).
            pool.spare = pool.idle > 1 and sched.n_waiting == 0
            pool.submit(jobs)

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
        # Counted before it is sent: a student holding its reply finds it in the stats.
        self.stats.count(outcome)
        sock.send_multipart([peer, reply])  # a ROUTER never blocks: a gone peer's is dropped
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
