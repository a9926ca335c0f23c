"""The served proxy's worker pool (``ProxyServer(workers=…)``): a slow request does not hold
up other students; a full queue gives ``busy`` error replies, and every request still gets
exactly one reply; a greedy student does not delay another by more than one request; the
deadline counts the queue wait; stopping answers what it can, abandons the rest with an error
reply and leaves no thread behind; a real proxy answers concurrent students exactly as it
answers in process; the synthetic localiser's draws stay paired across threads.

Fake handlers wait on events (or sleep a fixed time) so that the order of events is fixed;
every socket binds or connects to 127.0.0.1, every wait is bounded.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cbor2
import numpy as np
import pytest
import zmq

from conftest import tiny_proxy
from connav.errors import ConnavError
from connav.geometry import SE2
from connav.transfer.localizers import PlaceClasses, SyntheticLocalizer
from connav.transfer.messages import VERSION, ErrorReply, decode
from connav.transfer.network import LOG, ProxyServer, ZmqTransport
from test_cli import assert_error, run

WAIT_S = 10.0  # the longest any step of these tests waits for a reply or an event


def query(rid: int, tag: bytes = b"") -> bytes:
    """A request the server can read the kind and id of (the fake handlers do not validate)."""
    return cbor2.dumps({"v": VERSION, "kind": "localize_query", "id": rid, "png": tag})


class Gated:
    """Echoes a request; one holding ``b"block"`` waits until :attr:`gate` is set (at most
    WAIT_S), one holding ``b"slow"`` sleeps ``slow_s``. Records what it was asked, in order."""

    def __init__(self, slow_s: float = 1.0) -> None:
        self.slow_s = slow_s
        self.gate = threading.Event()
        self.started = threading.Event()  # a blocking or slow request has begun
        self.seen: list[int] = []
        self._lock = threading.Lock()

    def handle(self, request: bytes) -> bytes:
        d = cbor2.loads(request)
        with self._lock:
            self.seen.append(d["id"])
        if d["png"] == b"block":
            self.started.set()
            self.gate.wait(WAIT_S)
        elif d["png"] == b"slow":
            self.started.set()
            time.sleep(self.slow_s)
        return request


class Batching(Gated):
    """:class:`Gated` with ``handle_many``: records the size of every batch it is given;
    ``fail`` makes ``handle_many`` raise (the pool then asks ``handle`` one by one)."""

    def __init__(self, fail: bool = False) -> None:
        super().__init__()
        self.fail = fail
        self.batches: list[int] = []

    def handle_many(self, requests: list[bytes]) -> list[bytes]:
        with self._lock:
            self.batches.append(len(requests))
        if self.fail:
            raise RuntimeError("the batch path is broken")
        return [self.handle(r) for r in requests]


class Sleepy:
    """Echoes a request after ``delay_s``; counts its calls."""

    def __init__(self, delay_s: float) -> None:
        self.delay_s = delay_s
        self.calls = 0
        self._lock = threading.Lock()

    def handle(self, request: bytes) -> bytes:
        with self._lock:
            self.calls += 1
        time.sleep(self.delay_s)
        return request


@pytest.fixture
def ctx() -> Iterator[zmq.Context[Any]]:
    c: zmq.Context[Any] = zmq.Context()
    yield c
    c.term()


@pytest.fixture
def dealers(ctx: zmq.Context[Any]) -> Iterator[list[zmq.Socket[Any]]]:
    """Raw DEALER sockets a test connects (several requests in flight); closed afterwards."""
    socks: list[zmq.Socket[Any]] = []
    yield socks
    for s in socks:
        s.close(linger=0)


def dealer(ctx: zmq.Context[Any], socks: list[zmq.Socket[Any]], endpoint: str) -> zmq.Socket[Any]:
    s = ctx.socket(zmq.DEALER)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(endpoint)
    socks.append(s)
    return s


def receive(sock: zmq.Socket[Any], n: int, wait_s: float = WAIT_S) -> list[bytes]:
    """``n`` one-frame replies, each within ``wait_s``."""
    out = []
    for _ in range(n):
        assert sock.poll(int(wait_s * 1000), zmq.POLLIN), f"no reply after {len(out)} of {n}"
        frames = sock.recv_multipart()
        assert len(frames) == 1
        out.append(bytes(frames[0]))
    return out


def request_lines(caplog: pytest.LogCaptureFixture) -> list[dict[str, Any]]:
    lines = [json.loads(r.getMessage()) for r in caplog.records if r.name == LOG.name]
    return [ln for ln in lines if ln.get("event") == "request"]


def server_threads() -> set[str]:
    return {t.name for t in threading.enumerate() if t.name.startswith("connav-proxy")}


# --------------------------------------------------------------------------- serving


def test_a_slow_request_does_not_hold_up_other_students(caplog) -> None:  # type: ignore[no-untyped-def]
    caplog.set_level(logging.INFO, logger=LOG.name)
    handler = Gated(slow_s=1.0)
    with ProxyServer(handler, "tcp://127.0.0.1:0", workers=2) as server:
        assert server.endpoint is not None
        ep = server.endpoint
        slow_reply: list[bytes | None] = []

        def slow_student() -> None:
            with ZmqTransport(ep, timeout_s=WAIT_S, retries=0) as t:
                slow_reply.append(t.request(query(0, b"slow")))

        th = threading.Thread(target=slow_student)
        th.start()
        assert handler.started.wait(WAIT_S)
        t0 = time.perf_counter()
        with ZmqTransport(ep, timeout_s=WAIT_S, retries=0) as t:
            for k in range(1, 21):
                assert t.request(query(k)) == query(k)
        fast_s = time.perf_counter() - t0
        assert not slow_reply, "the slow request was answered before the fast ones"
        th.join(WAIT_S)
        assert slow_reply == [query(0, b"slow")]
    # 20 answers while one request sleeps 1 s: well under that second.
    assert fast_s < 0.5, fast_s
    assert server.stats.ok == server.stats.requests == 21
    lines = request_lines(caplog)
    assert len(lines) == 21 and all("queue_ms" in ln and ln["queue_ms"] >= 0 for ln in lines)
    assert lines[-1]["latency_ms"] >= 1000  # the slow one is the last answered


def test_a_full_queue_gives_busy_replies_and_one_reply_each(ctx, dealers, caplog) -> None:  # type: ignore[no-untyped-def]
    caplog.set_level(logging.INFO, logger=LOG.name)
    handler = Gated()
    with ProxyServer(handler, "tcp://127.0.0.1:0", workers=1, queue_size=4, peer_queue=4) as server:
        assert server.endpoint is not None
        a = dealer(ctx, dealers, server.endpoint)
        a.send(query(0, b"block"))
        assert handler.started.wait(WAIT_S)  # request 0 holds the only worker
        for rid in range(1, 10):
            a.send(query(rid))
        # 1..4 wait; 5..9 find the queue full and are refused at once, the worker still busy.
        busy = [decode(r) for r in receive(a, 5)]
        assert all(isinstance(b, ErrorReply) and "busy" in b.error for b in busy), busy
        assert [b.request_id for b in busy] == [5, 6, 7, 8, 9]
        assert "4 requests wait for a worker (at most 4)" in busy[0].error  # type: ignore[union-attr]
        handler.gate.set()
        # Then the answers, in the order asked (one of a student's requests at a time).
        assert receive(a, 5) == [query(rid, b"block" if rid == 0 else b"") for rid in range(5)]
        assert not a.poll(200, zmq.POLLIN)  # and nothing more: one reply per request
    s = server.stats
    assert (s.requests, s.ok, s.busy) == (10, 5, 5)
    assert handler.seen == [0, 1, 2, 3, 4]  # the refused never reached the handler
    lines = request_lines(caplog)
    assert sorted(ln["outcome"] for ln in lines) == ["busy"] * 5 + ["ok"] * 5
    assert all("busy" in ln["error"] for ln in lines if ln["outcome"] == "busy")


def test_one_student_holds_at_most_its_share_of_the_queue(ctx, dealers) -> None:  # type: ignore[no-untyped-def]
    handler = Gated()
    with ProxyServer(handler, "tcp://127.0.0.1:0", workers=1, queue_size=8, peer_queue=2) as server:
        assert server.endpoint is not None
        a = dealer(ctx, dealers, server.endpoint)
        b = dealer(ctx, dealers, server.endpoint)
        a.send(query(0, b"block"))
        assert handler.started.wait(WAIT_S)
        for rid in range(1, 5):
            a.send(query(rid))
        refused = [decode(r) for r in receive(a, 2)]
        assert [r.request_id for r in refused] == [3, 4]
        assert all(isinstance(r, ErrorReply) and "per student" in r.error for r in refused)
        b.send(query(100))  # the queue has room for another student
        assert not b.poll(200, zmq.POLLIN)  # queued, not refused
        handler.gate.set()
        assert receive(b, 1) == [query(100)]
        assert receive(a, 3) == [query(0, b"block"), query(1), query(2)]
    assert (server.stats.busy, server.stats.ok) == (2, 4)
    # Round-robin: the other student's request came before the greedy one's second.
    assert handler.seen == [0, 100, 1, 2]


def test_a_greedy_student_delays_another_by_at_most_one_request(ctx, dealers) -> None:  # type: ignore[no-untyped-def]
    """One worker, 40 ms per answer: a student with 30 requests in the queue (1.2 s of work)
    delays another student's requests by at most the one being computed."""
    handler = Sleepy(0.04)
    with ProxyServer(handler, "tcp://127.0.0.1:0", workers=1, peer_queue=30) as server:
        assert server.endpoint is not None
        greedy = dealer(ctx, dealers, server.endpoint)
        for rid in range(30):
            greedy.send(query(rid))
        # Until the server has read the greedy requests (the first is being answered).
        deadline = time.monotonic() + WAIT_S
        while handler.calls == 0 and time.monotonic() < deadline:
            time.sleep(0.005)
        lat = []
        with ZmqTransport(server.endpoint, timeout_s=WAIT_S, retries=0) as t:
            for k in range(5):
                t0 = time.perf_counter()
                assert t.request(query(1000 + k)) == query(1000 + k)
                lat.append(time.perf_counter() - t0)
        greedy_done = server.stats.ok - 5
        assert receive(greedy, 30) == [query(rid) for rid in range(30)]
    # Each waited for at most one greedy answer and its own (2 × 40 ms), not for the queue.
    assert max(lat) < 0.3, lat
    assert greedy_done < 15, greedy_done  # the greedy student was far from done meanwhile


def test_the_deadline_counts_the_queue_wait() -> None:
    """One worker, 0.3 s per answer, a 0.5 s deadline, three requests at once: the first is
    answered, the second's answer is late (0.3 s queued + 0.3 s), the third has waited past
    the deadline before a worker is free and is not computed at all."""
    handler = Sleepy(0.3)
    ctx: zmq.Context[Any] = zmq.Context()
    with ProxyServer(handler, "tcp://127.0.0.1:0", workers=1, deadline_s=0.5) as server:
        assert server.endpoint is not None
        s = ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.connect(server.endpoint)
        try:
            for rid in range(3):
                s.send(query(rid))
            first, second, third = receive(s, 3)
        finally:
            s.close(linger=0)
    ctx.term()
    assert first == query(0)
    late = decode(second)
    assert isinstance(late, ErrorReply) and late.request_id == 1
    assert "the answer took" in late.error and "deadline of 500 ms" in late.error
    skipped = decode(third)
    assert isinstance(skipped, ErrorReply) and skipped.request_id == 2
    assert "waited" in skipped.error and "deadline of 500 ms" in skipped.error
    assert handler.calls == 2
    assert (server.stats.ok, server.stats.late) == (1, 2)


# --------------------------------------------------------------------------- options, stop


def test_pool_options_are_checked(tmp_path: Path) -> None:
    for kwargs, name in (
        ({"workers": 0}, "--workers"),
        ({"workers": True}, "--workers"),
        ({"queue_size": 0}, "--queue"),
        ({"peer_queue": 0}, "peer_queue"),
        ({"peer_in_flight": -1}, "peer_in_flight"),
        ({"batch": 0}, "--batch"),
    ):
        with pytest.raises(ConnavError, match=f"{name} must be an integer >= 1"):
            ProxyServer(Sleepy(0), "tcp://127.0.0.1:0", **kwargs)
    assert_error(run("proxy", "serve", "--history", tmp_path, "--workers", 0), "--workers")
    assert_error(run("proxy", "serve", "--history", tmp_path, "--queue", 0), "--queue")
    assert_error(run("proxy", "serve", "--history", tmp_path, "--batch", 0), "--batch")


def test_stop_answers_what_it_can_and_leaves_no_thread(ctx, dealers, caplog) -> None:  # type: ignore[no-untyped-def]
    caplog.set_level(logging.INFO, logger=LOG.name)
    before = set(threading.enumerate())
    handler = Gated()
    server = ProxyServer(handler, "tcp://127.0.0.1:0", workers=3).start()
    assert server.endpoint is not None
    assert len(server_threads()) == 4  # the socket thread and three workers
    a = dealer(ctx, dealers, server.endpoint)
    a.send(query(0, b"block"))
    assert handler.started.wait(WAIT_S)
    a.send(query(1))
    a.send(query(2))  # both wait: one of a student's requests is computed at a time
    server.stop_event.set()
    # The waiting ones are abandoned at once; the one being computed is let finish.
    abandoned = [decode(r) for r in receive(a, 2)]
    assert [r.request_id for r in abandoned] == [1, 2]
    assert all(isinstance(r, ErrorReply) and "stopped" in r.error for r in abandoned)
    handler.gate.set()
    assert receive(a, 1) == [query(0, b"block")]
    server.stop()
    assert set(threading.enumerate()) == before and not server_threads()
    assert (server.stats.ok, server.stats.abandoned, server.stats.requests) == (1, 2, 3)
    stop = json.loads(caplog.records[-1].getMessage())
    assert stop["event"] == "stop" and stop["abandoned"] == 2 and stop["busy"] == 0


def test_stop_abandons_an_answer_past_the_deadline(ctx, dealers) -> None:  # type: ignore[no-untyped-def]
    before = set(threading.enumerate())
    handler = Gated()
    server = ProxyServer(handler, "tcp://127.0.0.1:0", workers=1, deadline_s=0.5).start()
    assert server.endpoint is not None
    a = dealer(ctx, dealers, server.endpoint)
    a.send(query(7, b"block"))
    assert handler.started.wait(WAIT_S)
    t0 = time.perf_counter()
    server.stop_event.set()
    (reply,) = receive(a, 1)
    waited = time.perf_counter() - t0
    out = decode(reply)
    assert isinstance(out, ErrorReply) and out.request_id == 7 and "stopped" in out.error
    assert 0.4 < waited < 3.0  # it had the deadline to finish
    handler.gate.set()  # the worker ends within the wait for it
    server.stop()
    assert set(threading.enumerate()) == before
    assert (server.stats.abandoned, server.stats.requests) == (1, 1)


# --------------------------------------------------------------------------- real proxy


@pytest.fixture(scope="module")
def proxy(tiny):  # type: ignore[no-untyped-def]
    return tiny_proxy(tiny)


def _queue_behind_a_held_request(
    ctx: zmq.Context[Any], dealers: list[zmq.Socket[Any]], server: ProxyServer, h: Gated, n: int
) -> tuple[zmq.Socket[Any], list[zmq.Socket[Any]]]:
    """A request that holds the one worker, then one request (ids 1..n) from each of ``n``
    more students; returns once the server has read them all (bounded), the worker held."""
    assert server.endpoint is not None
    first = dealer(ctx, dealers, server.endpoint)
    first.send(query(100, b"block"))
    assert h.started.wait(WAIT_S)
    socks = [dealer(ctx, dealers, server.endpoint) for _ in range(n)]
    for i, s in enumerate(socks):
        s.send(query(i + 1))
    end = time.monotonic() + WAIT_S
    while server.waiting() < n + 1:  # the held request and the n behind it
        assert time.monotonic() < end, f"the server did not read {n} requests in {WAIT_S} s"
        time.sleep(0.01)
    return first, socks


def _replies_in_order(first: zmq.Socket[Any], socks: list[zmq.Socket[Any]]) -> None:
    assert cbor2.loads(receive(first, 1)[0])["id"] == 100
    for i, s in enumerate(socks):
        assert cbor2.loads(receive(s, 1)[0])["id"] == i + 1


@pytest.mark.parametrize("batch, sizes", [(8, [6]), (4, [4, 2])])
def test_a_worker_takes_what_waits_in_one_batch(ctx, dealers, batch, sizes) -> None:  # type: ignore[no-untyped-def]
    """One worker held by a request; six students' requests wait; once it is free they go
    to ``handle_many`` in batches of at most ``batch``, each student's reply its own."""
    h = Batching()
    with ProxyServer(h, "tcp://127.0.0.1:0", workers=1, batch=batch) as server:
        first, socks = _queue_behind_a_held_request(ctx, dealers, server, h, 6)
        h.gate.set()
        _replies_in_order(first, socks)
    assert h.batches == sizes  # the first request came alone: handle, not handle_many
    assert server.stats.ok == server.stats.requests == 7


def test_a_failing_batch_is_answered_one_by_one(ctx, dealers) -> None:  # type: ignore[no-untyped-def]
    h = Batching(fail=True)
    with ProxyServer(h, "tcp://127.0.0.1:0", workers=1) as server:
        first, socks = _queue_behind_a_held_request(ctx, dealers, server, h, 3)
        h.gate.set()
        _replies_in_order(first, socks)
    assert h.batches == [3]
    assert sorted(h.seen) == [1, 2, 3, 100]  # each asked once more through handle
    assert server.stats.ok == 4


def _blas_threads() -> int:
    import threadpoolctl

    return min(i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas")


def test_numpy_s_blas_runs_on_one_thread_while_a_pool_serves() -> None:
    """Several workers: one BLAS thread each while any such server runs (overlapping servers
    counted); the process's setting is back once the last stops; one worker leaves it."""
    import threadpoolctl

    with threadpoolctl.threadpool_limits(2, user_api="blas"):
        before = _blas_threads()
        with ProxyServer(Sleepy(0), "tcp://127.0.0.1:0", workers=1):
            assert _blas_threads() == before
        a = ProxyServer(Sleepy(0), "tcp://127.0.0.1:0", workers=2).start()
        b = ProxyServer(Sleepy(0), "tcp://127.0.0.1:0", workers=2).start()
        assert _blas_threads() == 1
        a.stop()
        assert _blas_threads() == 1
        b.stop()
        assert _blas_threads() == before


@pytest.mark.parametrize("batch", [1, 8])
def test_concurrent_students_get_the_in_process_answers(proxy, batch) -> None:  # type: ignore[no-untyped-def]
    """Four students at once, object-map queries (by code and by image: CNN calls in two
    workers at once) and localize queries: every reply byte for byte the in-process one, with
    one request per worker turn and in batches."""
    from connav.transfer.messages import LocalizeQuery, ObjectMapQuery, encode
    from connav.transfer.proxy import encode_image

    h = proxy.history
    codes = proxy.matcher.target_code(h.rgb[:4])
    queries = [encode(ObjectMapQuery(i + 1, code=c)) for i, c in enumerate(codes)]
    queries += [encode(ObjectMapQuery(10 + i, image=encode_image(h.rgb[i]))) for i in (2, 5)]
    queries += [encode(LocalizeQuery(20 + i, encode_image(h.rgb[i]))) for i in (1, 6)]
    expected = [proxy.handle(q) for q in queries]
    assert not any(isinstance(decode(e), ErrorReply) for e in expected)
    errors: list[str] = []
    with ProxyServer(proxy, "tcp://127.0.0.1:0", workers=2, batch=batch) as server:
        assert server.endpoint is not None
        ep = server.endpoint

        def student(i: int) -> None:
            with ZmqTransport(ep, timeout_s=30.0, retries=0) as t:
                for k in range(12):
                    j = (i * 3 + k) % len(queries)
                    if t.request(queries[j]) != expected[j]:
                        errors.append(f"student {i}, request {k}")

        threads = [threading.Thread(target=student, args=(i,)) for i in range(4)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(60)
        assert not any(th.is_alive() for th in threads)
    assert not errors, errors[:5]
    assert server.stats.ok == server.stats.requests == 48


def test_synthetic_draws_stay_paired_across_threads() -> None:
    """P^E 0.5: four threads × 50 calls take the generator's draws two by two, so they give
    the same answers (in some order) as 200 calls in one thread."""
    poses = np.array([[0.5 + i, 0.5 + j, 0.0] for i in range(6) for j in range(6)])
    truth = SE2(2.5, 2.5, 0.0)

    def make() -> SyntheticLocalizer:
        return SyntheticLocalizer(
            PlaceClasses(poses), 0.5, lambda _img: truth, np.random.default_rng(5)
        )

    def key(res: Any) -> tuple[tuple[float, ...], ...]:
        return tuple(h.pose.as_tuple() for h in res.hypotheses)

    serial = make()
    want = sorted(key(serial.localize()) for _ in range(200))
    shared = make()
    got: list[tuple[tuple[float, ...], ...]] = []
    lock = threading.Lock()
    start = threading.Barrier(4)

    def caller() -> None:
        start.wait(WAIT_S)
        mine = [key(shared.localize()) for _ in range(50)]
        with lock:
            got.extend(mine)

    threads = [threading.Thread(target=caller) for _ in range(4)]
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # threads switch often: unpaired draws would show
    try:
        for th in threads:
            th.start()
        for th in threads:
            th.join(WAIT_S)
    finally:
        sys.setswitchinterval(interval)
    assert sorted(got) == want
    assert len(set(want)) > 1  # P^E 0.5 does fail sometimes: the test can tell pairs apart


class SpareRecorder:
    """Echoes a request; records whether its worker was given the helper thread
    (``spare_core``), and runs a trivial task on the helper when it was."""

    def __init__(self) -> None:
        self.spare: list[bool] = []

    def handle(self, request: bytes) -> bytes:
        from connav.transfer.workers import spare_core

        helper = spare_core()
        self.spare.append(helper is not None)
        if helper is not None:
            assert helper.submit(lambda: 7).result(WAIT_S) == 7
        return request


@pytest.mark.parametrize(("workers", "spare"), [(2, True), (1, False)])
def test_a_lone_request_may_take_the_idle_core(workers, spare) -> None:  # type: ignore[no-untyped-def]
    """One student, one request at a time: with two workers the other is idle and nothing
    waits, so the worker is given the pool's helper thread; with one worker there is none;
    outside a worker there is none; the helper thread ends with the server."""
    from connav.transfer.workers import spare_core

    handler = SpareRecorder()
    with ProxyServer(handler, "tcp://127.0.0.1:0", workers=workers) as server:
        assert server.endpoint is not None
        with ZmqTransport(server.endpoint, timeout_s=WAIT_S, retries=0) as t:
            for i in range(3):
                assert t.request(query(i)) == query(i)
    assert handler.spare == [spare] * 3
    assert spare_core() is None
    assert not server_threads()


def test_a_split_answer_is_the_in_process_answer(proxy, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """With a core to spare the proxy scores the history's cells in two threads (here with
    blocks small enough that every query is split): every served reply is the in-process
    one byte for byte, and the queries were split."""
    from connav.perception import cellhead
    from connav.transfer import proxy as proxy_module
    from connav.transfer.messages import ObjectMapQuery, encode

    codes = proxy.matcher.target_code(proxy.history.rgb[:4])
    queries = [encode(ObjectMapQuery(i + 1, code=c)) for i, c in enumerate(codes)]
    monkeypatch.setattr(cellhead, "SCORE_BLOCK_CELLS", 8)
    expected = [proxy.handle(q) for q in queries]  # in process: not split (no worker)
    monkeypatch.setattr(proxy_module._ScoreSplit, "MIN_BLOCKS", 1)
    splits = []
    split = proxy_module._ScoreSplit.split

    def counted(*args: Any) -> np.ndarray:
        splits.append(1)
        return split(*args)

    monkeypatch.setattr(proxy_module._ScoreSplit, "split", staticmethod(counted))
    with ProxyServer(proxy, "tcp://127.0.0.1:0", workers=2) as server:
        assert server.endpoint is not None
        with ZmqTransport(server.endpoint, timeout_s=30.0, retries=0) as t:
            got = [t.request(q) for q in queries]
    assert got == expected
    assert len(splits) == len(queries)
