"""The proxy server's workers: one FIFO queue of waiting requests per student, taken
round-robin (:class:`_Scheduler`); the threads that compute the answers (:class:`_Pool`); the
records passed between them and the socket thread (:class:`_Job`, :class:`_Done`); what a
handler is (:class:`Handler`) and a message's kind and id peeked for the log (:func:`_peek`).
Internal to :class:`~connav.transfer.server.ProxyServer`; the decisions are in
``docs/network.md``.
"""

from __future__ import annotations

import queue
import socket
import threading
import time
import traceback
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Protocol

import cbor2
import threadpoolctl

from connav.errors import is_int
from connav.transfer.messages import KINDS


class Handler(Protocol):
    """What the server serves. ``handle`` may be called from several worker threads at once.
    A handler may also have ``handle_many(requests) -> replies`` (one reply per request, in
    order), which a worker calls with a batch of waiting requests (see :class:`_Pool`)."""

    def handle(self, request: bytes) -> bytes: ...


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
    if not is_int(rid) or not 0 <= rid < 2**63:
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
    frees_worker: bool = True  # the last result of its batch: the worker is idle again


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


class _OneBlasThread:
    """numpy's BLAS on one thread while any server with several workers runs (counted, so
    that the last to stop restores what was set before the first). The workers are the
    parallelism: each worker's matrix product on two BLAS threads of its own has four threads
    spinning on two cores (16 students: p99 ~50 ms against ~38 ms on one BLAS thread).
    OpenBLAS's thread count is the process's, and threadpoolctl lets only one Python thread
    (the first that set it, normally the main thread) change it: so the server calls this
    from the thread that starts and stops it; from any other thread it changes nothing."""

    _lock = threading.Lock()
    _users = 0
    _limits: threadpoolctl.ThreadpoolLimiter | None = None

    @classmethod
    def enter(cls) -> None:
        with cls._lock:
            if cls._users == 0:
                cls._limits = threadpoolctl.threadpool_limits(1, user_api="blas")
            cls._users += 1

    @classmethod
    def exit(cls) -> None:
        with cls._lock:
            cls._users -= 1
            if cls._users == 0 and cls._limits is not None:
                cls._limits.restore_original_limits()
                cls._limits = None


_worker = threading.local()  # in a pool's worker thread: .pool, the pool


def spare_core() -> ThreadPoolExecutor | None:
    """In a server's worker thread, while another worker is idle and no request waits (as
    the socket thread last saw it): the pool's helper thread, to give part of the job being
    computed to; None otherwise, and in any other thread. A handler splits its work on it
    (``connav.transfer.proxy``): alone, one student's answer would leave the other core
    idle, since the server holds numpy's BLAS on one thread."""
    pool = getattr(_worker, "pool", None)
    return pool.helper if pool is not None and pool.spare else None


class _Pool:
    """Worker threads that compute ``handler.handle``. Batches of jobs go in through a queue;
    a batch of several goes to ``handler.handle_many`` when the handler has it (a failure
    there falls back to ``handle`` job by job, so that it is told apart); each result comes
    back through another queue with one byte on a socket pair, which the socket thread
    polls beside its ROUTER (no busy polling, and no ZeroMQ socket outside the socket thread,
    so a worker stuck in the handler cannot block the context's termination)."""

    def __init__(self, handler: Handler, n: int) -> None:
        self.handler = handler
        self.batches = callable(getattr(handler, "handle_many", None))  # worth batching
        self.jobs: queue.SimpleQueue[list[_Job] | None] = queue.SimpleQueue()
        self.done: queue.SimpleQueue[_Done] = queue.SimpleQueue()
        self.wake_r, self._wake_w = socket.socketpair()
        self.wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._wake_lock = threading.Lock()  # no wake-up byte into a closed socket
        self._closed = False
        self.idle = n
        # Another worker idle and nothing waiting: set by the socket thread, read by the
        # workers (spare_core); the helper thread they may then give work to.
        self.spare = False
        self.helper = (
            ThreadPoolExecutor(1, thread_name_prefix="connav-proxy-helper") if n > 1 else None
        )
        self.running: dict[int, _Job] = {}  # id(job) → job, for the socket thread
        self.threads = [
            threading.Thread(target=self._run, name=f"connav-proxy-worker-{i}", daemon=True)
            for i in range(n)
        ]
        for t in self.threads:
            t.start()

    def submit(self, jobs: list[_Job]) -> None:
        """Hand ``jobs`` (at least one) to one idle worker."""
        self.idle -= 1
        t = time.perf_counter()
        for job in jobs:
            self.running[id(job)] = job
            job.t_start = t
        self.jobs.put(jobs)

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
            self.idle += d.frees_worker
        return out

    def _run(self) -> None:
        _worker.pool = self
        while True:
            jobs = self.jobs.get()
            if jobs is None:
                return
            replies = self._many(jobs) if len(jobs) > 1 else None
            for i, job in enumerate(jobs):
                kind, rid = _peek(job.body)
                reply, reply_kind, reply_rid, failure = b"", "invalid", 0, None
                try:
                    out = self.handler.handle(job.body) if replies is None else replies[i]
                    if not isinstance(out, bytes):
                        raise TypeError(f"the handler returned {type(out).__name__}, not bytes")
                    reply = out
                except BaseException as exc:  # a handler bug must not stop a worker
                    failure = (repr(exc), type(exc).__name__, traceback.format_exc())
                else:
                    reply_kind, reply_rid = _peek(reply)
                last = i == len(jobs) - 1
                done = _Done(
                    job, kind, rid, reply, reply_kind, reply_rid, time.perf_counter(), failure, last
                )
                self.done.put(done)
                self._wake()

    def _wake(self) -> None:
        """One byte on the socket pair: the socket thread has a result to send."""
        with self._wake_lock:
            if not self._closed:
                try:
                    self._wake_w.send(b"\0")
                except (BlockingIOError, OSError):
                    pass  # a full pair wakes the loop already

    def _many(self, jobs: list[_Job]) -> list[bytes] | None:
        """``handler.handle_many`` of the jobs' requests; None (answer them one by one) when
        the handler has no such method or it fails."""
        many = getattr(self.handler, "handle_many", None)
        if many is None:
            return None
        try:
            out = list(many([job.body for job in jobs]))
        except Exception:
            return None
        return out if len(out) == len(jobs) else None

    def close(self, timeout_s: float) -> int:
        """Let every worker finish its job and end; join them within ``timeout_s`` in all;
        close the socket pair. Returns how many are still running (stuck in the handler)."""
        for _ in self.threads:
            self.jobs.put(None)
        end = time.monotonic() + timeout_s
        for t in self.threads:
            t.join(max(0.0, end - time.monotonic()))
        if self.helper is not None:  # its work is a part of a job (short): joined
            self.helper.shutdown(wait=True, cancel_futures=True)
        with self._wake_lock:
            if not self._closed:
                self._closed = True
                self._wake_w.close()
                self.wake_r.close()
        return sum(t.is_alive() for t in self.threads)
