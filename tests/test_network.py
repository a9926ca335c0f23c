"""The proxy as a network service (``connav.transfer.network``, ``connav proxy``): an episode
over loopback equals the in-process one record for record; CurveZMQ admits only allowed
students; a server stopped mid-episode leaves the student alone with the failure recorded;
retries, the deadline, the log; ``connav proxy serve`` under a bounded load (16 students × 50
queries: no error, bounded memory) and stopped by SIGTERM; bad command-line input.

Every socket binds or connects to 127.0.0.1; every wait is bounded.
"""

from __future__ import annotations

import json
import logging
import os
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from connav.agent import AgentConfig
from connav.data.history import write_history
from connav.errors import ConnavError
from connav.eval.episode import EpisodeRunner, TransferConfig
from connav.eval.runner import SweepConfig, validate
from connav.transfer.messages import (
    ErrorReply,
    LocalizeQuery,
    LocalizeReply,
    ObjectMapQuery,
    ObjectMapReply,
    decode,
    encode,
)
from connav.transfer.network import (
    LOG,
    ClientKeys,
    ProxyServer,
    RemoteTeacher,
    ServerKeys,
    ZmqTransport,
    keygen,
    parse_endpoint,
)
from connav.transfer.proxy import encode_image
from connav.transfer.transport import InProcessTransport
from test_cli import assert_error, assert_ok, run

CONNAV = Path(sys.executable).with_name("connav")
TRANSFER = TransferConfig(teacher_camera_px=128, p_error=0.3)  # P^E > 0: the random stream counts
AGENT = AgentConfig(max_steps=40)


@pytest.fixture(scope="module")
def runner(house):  # type: ignore[no-untyped-def]
    return EpisodeRunner(house.scene, house.config)


@pytest.fixture(scope="module")
def target(runner) -> int:  # type: ignore[no-untyped-def]
    return int(runner.scene.targets[1].id)


class Echo:
    """A handler that answers the reversed bytes, after ``delay_s`` on its first ``slow`` calls."""

    def __init__(self, delay_s: float = 0.0, slow: int = 0) -> None:
        self.delay_s = delay_s
        self.slow = slow
        self.calls = 0

    def handle(self, request: bytes) -> bytes:
        self.calls += 1
        if self.calls <= self.slow:
            time.sleep(self.delay_s)
        return request[::-1]


# --------------------------------------------------------------------------- episodes


@pytest.mark.slow
def test_an_episode_over_loopback_equals_the_in_process_one(runner, target) -> None:  # type: ignore[no-untyped-def]
    local = runner.run(target, "start", "proposed", 0, AGENT, transfer=TRANSFER)
    # The proxy exactly as run() builds it in process (fresh synthetic localiser), served.
    proxy = runner.configured_proxy(runner.episode(target, "start", 0), TRANSFER)
    with ProxyServer(proxy, "tcp://127.0.0.1:0") as server:
        assert server.endpoint is not None and server.endpoint.startswith("tcp://127.0.0.1:")
        remote = runner.run(
            target,
            "start",
            "proposed",
            0,
            AGENT,
            transfer=TRANSFER,
            teacher=RemoteTeacher(server.endpoint, timeout_s=30.0, retries=0),
        )
    a, b = local.record(), remote.record()
    assert b.pop("teacher") == server.endpoint and b.pop("transfer_error") is None
    a.pop("wall_s"), b.pop("wall_s")
    assert a == b
    assert a["bytes_up"] > 0 and a["bytes_down"] > 0 and a["localizations"] >= 1
    assert not a["transfer_failed"]
    assert remote.trace.positions_world == local.trace.positions_world
    # One request for the map, one per localisation; every one answered.
    assert server.stats.requests == server.stats.ok == 1 + a["localizations"]


@pytest.mark.slow
def test_an_auction_over_loopback_equals_the_in_process_one(runner, target) -> None:  # type: ignore[no-untyped-def]
    """Three teachers served on three sockets, in the order the runner gives them in process:
    the student bids to each, takes the same one and runs the same episode; only which
    endpoint it took is said instead of whether it was its own."""
    import dataclasses

    many = dataclasses.replace(TRANSFER, teachers=3)
    local = runner.run(target, "start_goal", "proposed", 0, AGENT, transfer=many)
    eps, _own = runner.teacher_episodes(runner.episode(target, "start_goal", 0), 3)
    proxies = [runner.configured_proxy(e, TRANSFER) for e in eps]
    servers = [ProxyServer(p, "tcp://127.0.0.1:0").start() for p in proxies]
    try:
        teachers = [RemoteTeacher(str(s.endpoint), timeout_s=30.0, retries=0) for s in servers]
        remote = runner.run(
            target, "start_goal", "proposed", 0, AGENT, transfer=TRANSFER, teacher=teachers
        )
    finally:
        for s in servers:
            s.stop()
    a, b = local.record(), remote.record()
    assert b.pop("transfer_error") is None and b["teachers"] == 3
    taken = b.pop("teacher")
    assert b.pop("chosen_own") is None and a.pop("chosen_own") in (True, False)
    asked = [s for s in servers if s.stats.requests > 1]  # a bid, then the map and more
    assert len(asked) <= 1 and all(s.stats.requests >= 1 for s in servers)  # all bid
    if asked:
        assert taken == asked[0].endpoint
    a.pop("wall_s"), b.pop("wall_s"), a.pop("teacher_map_error_m"), b.pop("teacher_map_error_m")
    assert a == b


class _StopAfter:
    """The proxy, whose server stops (sockets closed) right after its ``n``-th reply."""

    def __init__(self, proxy: Any, n: int) -> None:
        self.proxy = proxy
        self.n = n
        self.server: ProxyServer | None = None

    def handle(self, request: bytes) -> bytes:
        reply: bytes = self.proxy.handle(request)
        self.n -= 1
        if self.n == 0 and self.server is not None:
            self.server.stop_event.set()
        return reply


@pytest.mark.slow
def test_a_teacher_gone_mid_episode_leaves_the_student_alone(runner, target) -> None:  # type: ignore[no-untyped-def]
    alone = runner.run(target, "start", "wo_merge", 0, AGENT)
    proxy = runner.configured_proxy(runner.episode(target, "start", 0), TRANSFER)
    handler = _StopAfter(proxy, 1)  # the map is answered, then the teacher is gone
    server = ProxyServer(handler, "tcp://127.0.0.1:0")
    handler.server = server
    server.start()
    assert server.endpoint is not None
    try:
        out = runner.run(
            target,
            "start",
            "proposed",
            0,
            AGENT,
            transfer=TRANSFER,
            teacher=RemoteTeacher(server.endpoint, timeout_s=0.3, retries=1),
        )
    finally:
        server.stop()
    rec = out.record()
    assert rec["transfer_failed"] is True
    assert rec["transfer_error"].startswith(f"no reply: no reply from {server.endpoint}")
    assert "taken as gone" in rec["transfer_error"]
    assert server.stats.requests == 1 and rec["bytes_down"] > 0
    # Without an alignment the teacher's map never counts: the student ran as wo_merge.
    assert out.trace.end_reason == alone.trace.end_reason and out.trace.steps == alone.trace.steps
    assert out.trace.positions_world == alone.trace.positions_world
    assert out.metrics == alone.metrics


# --------------------------------------------------------------------------- transport


def test_transport_counts_bytes_as_in_process_and_retries() -> None:
    with ProxyServer(Echo(delay_s=0.5, slow=1), "tcp://127.0.0.1:0", deadline_s=5.0) as server:
        assert server.endpoint is not None
        with ZmqTransport(server.endpoint, timeout_s=0.4, retries=3) as t:
            # The first attempt times out (the handler sleeps); the second gets the answer.
            assert t.request(b"abcdef") == b"fedcba"
            assert (t.attempts, t.timeouts, t.bytes_up, t.bytes_down) == (2, 1, 12, 6)
            assert t.request(b"xy") == b"yx" and t.bytes_up == 14 and not t.gone

    class Reverse:
        def handle(self, data: bytes) -> bytes:
            return data[::-1]

    local = InProcessTransport(Reverse())  # type: ignore[arg-type]
    with ProxyServer(Echo(), "tcp://127.0.0.1:0") as server:
        assert server.endpoint is not None
        with ZmqTransport(server.endpoint, timeout_s=5.0, retries=0) as t:
            for n in (1, 100, 10_000, 500_000):
                data = os.urandom(n)
                assert t.request(data) == local.request(data)
            assert (t.bytes_up, t.bytes_down) == (local.bytes_up, local.bytes_down)


def test_a_dead_teacher_costs_one_retry_budget_then_nothing() -> None:
    with ProxyServer(Echo(), "tcp://127.0.0.1:0") as server:
        endpoint = server.endpoint
    assert endpoint is not None
    with ZmqTransport(endpoint, timeout_s=0.2, retries=2) as t:
        t0 = time.perf_counter()
        assert t.request(b"hello") is None
        assert 0.55 <= time.perf_counter() - t0 < 3.0
        assert t.gone and t.attempts == 3 and t.error is not None and "3 attempt(s)" in t.error
        t0 = time.perf_counter()
        assert all(t.request(b"again") is None for _ in range(20))
        assert time.perf_counter() - t0 < 0.05 and t.attempts == 3  # nothing sent once gone


def test_late_answers_and_handler_failures_are_error_replies(caplog) -> None:  # type: ignore[no-untyped-def]
    class Broken:
        def handle(self, data: bytes) -> bytes:
            if data == b"boom":
                raise RuntimeError("a bug")
            time.sleep(0.15)
            return encode(LocalizeReply(4, ()))

    caplog.set_level(logging.INFO, logger=LOG.name)
    with ProxyServer(Broken(), "tcp://127.0.0.1:0", deadline_s=0.05) as server:
        assert server.endpoint is not None
        with ZmqTransport(server.endpoint, timeout_s=5.0, retries=0) as t:
            late = decode(t.request(b"slow") or b"")
            assert isinstance(late, ErrorReply) and "deadline of 50 ms" in late.error
            assert late.request_id == 4
            bug = decode(t.request(b"boom") or b"")
            assert isinstance(bug, ErrorReply) and "internal error" in bug.error
    assert (server.stats.late, server.stats.internal, server.stats.requests) == (1, 1, 2)
    lines = [json.loads(r.getMessage()) for r in caplog.records if r.name == LOG.name]
    requests = [ln for ln in lines if ln.get("event") == "request"]
    assert [r["outcome"] for r in requests] == ["late", "internal"]
    for r in requests:
        assert {"peer", "kind", "bytes_in", "bytes_out", "latency_ms", "outcome"} <= set(r)
        assert r["bytes_in"] == 4 and r["latency_ms"] >= 0
    assert lines[0]["event"] == "start" and lines[-1]["event"] == "stop"


def test_several_students_are_served_interleaved() -> None:
    with ProxyServer(Echo(), "tcp://127.0.0.1:0") as server:
        assert server.endpoint is not None
        ep = server.endpoint
        errors: list[str] = []

        def student(i: int) -> None:
            with ZmqTransport(ep, timeout_s=10.0, retries=0) as t:
                for k in range(30):
                    msg = f"{i}:{k}".encode()
                    if t.request(msg) != msg[::-1]:
                        errors.append(f"student {i} request {k}")

        threads = [threading.Thread(target=student, args=(i,)) for i in range(8)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(60)
        assert not errors and server.stats.ok == 8 * 30


# --------------------------------------------------------------------------- CurveZMQ


def test_only_allowed_students_are_answered(tmp_path: Path) -> None:
    keygen(tmp_path / "teacher", "teacher")
    keygen(tmp_path / "allowed", "alice")
    keygen(tmp_path / "others", "eve")
    keygen(tmp_path / "others", "impostor")  # a server key the students do not expect
    server_keys = ServerKeys.load(tmp_path / "teacher/teacher.key_secret", tmp_path / "allowed")
    proxy_reply = encode(LocalizeReply(1, ((1.0, 2.0, 0.5, 1.0),)))

    class Fixed:
        def handle(self, data: bytes) -> bytes:
            return proxy_reply

    query = encode(LocalizeQuery(1, encode_image(np.zeros((8, 8, 3), np.uint8))))
    teacher_pub = tmp_path / "teacher/teacher.key"
    with ProxyServer(Fixed(), "tcp://127.0.0.1:0", keys=server_keys) as server:
        assert server.endpoint is not None
        ep = server.endpoint
        alice = ClientKeys.load(teacher_pub, tmp_path / "allowed/alice.key_secret")
        with ZmqTransport(ep, timeout_s=5.0, retries=0, keys=alice) as t:
            assert t.request(query) == proxy_reply
        refused = [
            ClientKeys.load(teacher_pub, tmp_path / "others/eve.key_secret"),  # not allowed
            ClientKeys.load(
                tmp_path / "others/impostor.key", tmp_path / "allowed/alice.key_secret"
            ),
            None,  # no CurveZMQ at all
        ]
        for keys in refused:
            with ZmqTransport(ep, timeout_s=0.5, retries=0, keys=keys) as t:
                assert t.request(query) is None and t.gone and t.bytes_down == 0
        assert server.stats.requests == 1  # the refused never reached the proxy
    with pytest.raises(ConnavError, match="holds no secret key"):
        ClientKeys.load(teacher_pub, tmp_path / "allowed/alice.key")
    with pytest.raises(ConnavError, match="key file not found"):
        ClientKeys.load(tmp_path / "none.key", tmp_path / "allowed/alice.key_secret")
    with pytest.raises(ConnavError, match="no public keys"):
        ServerKeys.load(tmp_path / "teacher/teacher.key_secret", tmp_path / "teacher" / "..")
    with pytest.raises(ConnavError, match="exists already"):
        keygen(tmp_path / "allowed", "alice")
    assert (tmp_path / "allowed/alice.key_secret").stat().st_mode & 0o077 == 0


@pytest.mark.parametrize(
    ("text", "bind", "fragment"),
    [
        ("127.0.0.1:5555", False, "tcp://HOST:PORT"),
        ("udp://127.0.0.1:5555", False, "tcp://HOST:PORT"),
        ("tcp://127.0.0.1", False, "tcp://HOST:PORT"),
        ("tcp://127.0.0.1:0", False, "port must be 1..65535"),
        ("tcp://127.0.0.1:70000", True, "port must be 1..65535"),
        ("tcp://*:5555", False, "not '*'"),
        ("tcp://bad host:1", False, "tcp://HOST:PORT"),
    ],
)
def test_bad_endpoints_are_refused(text: str, bind: bool, fragment: str) -> None:
    with pytest.raises(ConnavError, match="--teacher") as err:
        parse_endpoint(text, "--teacher", bind=bind)
    assert fragment in str(err.value)


def test_endpoints() -> None:
    assert parse_endpoint("tcp://127.0.0.1:0", bind=True) == "tcp://127.0.0.1:*"
    assert parse_endpoint("tcp://*:5555", bind=True) == "tcp://*:5555"
    assert parse_endpoint(" tcp://teacher.local:6000 ") == "tcp://teacher.local:6000"


# --------------------------------------------------------------------------- command line


def test_proxy_and_teacher_options_refuse_bad_input(tmp_path: Path, house) -> None:  # type: ignore[no-untyped-def]
    assert_error(run("proxy", "serve", "--history", tmp_path / "none", "--bind",
                     "tcp://127.0.0.1:0"), "history folder not found")  # fmt: skip
    assert_error(run("proxy", "serve", "--history", tmp_path, "--bind", "tcp://localhost"),
                 "--bind")  # fmt: skip
    assert_error(run("proxy", "serve", "--history", tmp_path, "--key", tmp_path / "k"),
                 "both --key and --allow")  # fmt: skip
    assert_error(run("proxy", "serve", "--history", tmp_path, "--key", tmp_path / "k.key_secret",
                     "--allow", tmp_path), "key file not found")  # fmt: skip
    assert_error(run("proxy", "serve", "--history", tmp_path, "--deadline-s", 0), "--deadline-s")
    assert_ok(r := run("proxy", "keygen", tmp_path / "keys", "--name", "student"))
    assert Path(json.loads(r.stdout)["public"]).is_file()
    assert_error(run("proxy", "keygen", tmp_path / "keys", "--name", "student"), "exists already")
    assert_error(run("proxy", "keygen", tmp_path / "keys", "--name", "a/b"), "--name")
    scene = tmp_path / "scene"
    house.scene.save(scene)
    base = ("episode", "run", "--scene", scene, "--target", 1, "--scenario", "start",
            "--out", tmp_path / "ep")  # fmt: skip
    assert_error(run(*base, "--method", "proposed", "--teacher", "tcp://127.0.0.1"), "--teacher",
                 absent=(tmp_path / "ep",))  # fmt: skip
    assert_error(run(*base, "--method", "wo_merge", "--teacher", "tcp://127.0.0.1:5"),
                 "--method proposed")  # fmt: skip
    assert_error(run(*base, "--method", "proposed", "--teacher", "tcp://127.0.0.1:5",
                     "--pe", 0.2), "drop --localizer")  # fmt: skip
    assert_error(run(*base, "--method", "proposed", "--teacher", "tcp://127.0.0.1:5",
                     "--teacher-key", tmp_path / "keys/student.key"), "both")  # fmt: skip
    assert_error(run(*base, "--method", "proposed", "--teacher", "tcp://127.0.0.1:5",
                     "--teacher-key", tmp_path / "nope.key", "--client-key",
                     tmp_path / "keys/student.key_secret"), "key file not found")  # fmt: skip
    assert_error(run(*base, "--method", "proposed", "--teacher", "tcp://127.0.0.1:5",
                     "--teacher", "tcp://127.0.0.1:6", "--teacher-key", tmp_path / "a.key"),
                 "one --teacher-key per --teacher (2), got 1", absent=(tmp_path / "ep",))  # fmt: skip
    assert_error(run(*base, "--method", "proposed", "--teacher", "tcp://127.0.0.1:5",
                     "--teacher", "tcp://127.0.0.1:6", "--teacher-choice", "best"),
                 "unknown teacher choice 'best'")  # fmt: skip
    assert_error(run("sweep", "--preset", "paper", "--db", tmp_path / "s.sqlite", "--teacher",
                     "tcp://127.0.0.1:5"), "config field 'teacher'", "learned",
                 absent=(tmp_path / "s.sqlite",))  # fmt: skip
    with pytest.raises(ConnavError, match="config field 'teacher'"):
        validate(SweepConfig(localizer="learned", teacher="tcp://localhost"))
    with pytest.raises(ConnavError, match="config field 'teacher_key'"):
        validate(SweepConfig(teacher_key="x.key"))
    validate(SweepConfig(localizer="learned", teacher="tcp://127.0.0.1:5555"))


# --------------------------------------------------------------------------- connav proxy serve


@pytest.fixture(scope="module")
def history_dir(runner, target, tmp_path_factory) -> Path:  # type: ignore[no-untyped-def]
    h = runner.teacher_history(runner.episode(target, "start", 0), 64)
    folder = tmp_path_factory.mktemp("served") / "hist"
    write_history(folder, h.poses, h.rgb, h.depth_m, h.camera)
    return folder


def _serve(log: Path, *args: Any, wait_s: float = 180.0) -> tuple[subprocess.Popen[bytes], str]:
    """``connav proxy serve`` on 127.0.0.1 and a free port, its log lines into ``log`` (a pipe
    nobody reads would fill and block the server); its endpoint once it serves (the first
    start trains the localiser)."""
    with open(log, "wb") as err:
        proc = subprocess.Popen(
            [str(CONNAV), "proxy", "serve", "--bind", "tcp://127.0.0.1:0", *map(str, args)],
            stdout=subprocess.PIPE,
            stderr=err,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
    assert proc.stdout is not None
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], 1.0)
        if ready:
            line = proc.stdout.readline()
            if line:
                endpoint = json.loads(line)["endpoint"]
                assert endpoint.startswith("tcp://127.0.0.1:")
                return proc, endpoint
        if proc.poll() is not None:
            break
    proc.kill()
    proc.communicate(timeout=30)
    raise AssertionError(f"connav proxy serve did not come up: {log.read_text()[-2000:]}")


def _stop(proc: subprocess.Popen[bytes], log: Path, sig: int = signal.SIGTERM) -> tuple[int, str]:
    proc.send_signal(sig)
    try:
        proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate(timeout=30)
        raise AssertionError("the server did not stop within 30 s of the signal") from None
    return proc.returncode, log.read_text()


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


# The load test's bound on the server's memory growth from a warm-up round to the end.
RSS_GROWTH_BOUND_MB = 30


@pytest.mark.slow
def test_served_history_under_load_then_sigterm(runner, target, history_dir, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """16 students × 50 queries (object-map and localize, alternating) against ``connav proxy
    serve``: every reply right (equal to the first reply to the same query), the server's RSS
    grows by less than RSS_GROWTH_BOUND_MB after a warm-up round; then SIGTERM: exit 0, the
    stop line counts every request as answered."""
    from connav.data.history import load_history

    h = load_history(history_dir)
    # Nine object-map queries to one localize (a learned localize costs ~100 ms, a map ~3).
    codes = [runner.target_code(int(o.id)) for o in runner.scene.targets[:9]]
    queries = [encode(ObjectMapQuery(1, code=c)) for c in codes]
    queries.append(encode(LocalizeQuery(2, encode_image(h.rgb[len(h) // 2]))))
    log = tmp_path / "serve.log"
    proc, endpoint = _serve(log, "--history", history_dir)
    try:
        with ZmqTransport(endpoint, timeout_s=60.0, retries=0) as t:
            expected = [t.request(q) for q in queries]
        assert all(isinstance(decode(e or b""), ObjectMapReply) for e in expected[:-1])
        assert isinstance(decode(expected[-1] or b""), LocalizeReply)
        errors: list[str] = []

        def students(n_clients: int, per_client: int) -> None:
            def one(i: int) -> None:
                with ZmqTransport(endpoint, timeout_s=30.0, retries=0) as t:
                    for k in range(per_client):
                        j = (i + k) % len(queries)
                        reply = t.request(queries[j])
                        if reply != expected[j]:
                            got = t.error if reply is None else decode(reply)
                            errors.append(f"student {i}, query {k}: {got}")

            threads = [threading.Thread(target=one, args=(i,)) for i in range(n_clients)]
            for th in threads:
                th.start()
            for th in threads:
                th.join(120)
            assert not any(th.is_alive() for th in threads), "a student hung"

        students(16, 5)  # warm-up: every peer's buffers, the allocator's pools
        rss0 = _rss_kb(proc.pid)
        t0 = time.perf_counter()
        students(16, 50)
        wall = time.perf_counter() - t0
        rss1 = _rss_kb(proc.pid)
        assert not errors, errors[:5]
        assert (rss1 - rss0) / 1024 < RSS_GROWTH_BOUND_MB, (rss0, rss1)
        print(f"800 queries in {wall:.1f} s; server RSS {rss0 / 1024:.0f} → {rss1 / 1024:.0f} MB")
    except BaseException:
        proc.kill()
        proc.communicate(timeout=30)
        raise
    code, err = _stop(proc, log)
    assert code == 0, err[-2000:]
    stop = json.loads(err.strip().splitlines()[-1])
    n = len(queries) + 16 * 5 + 16 * 50
    assert stop["event"] == "stop" and stop["requests"] == stop["ok"] == n


@pytest.mark.slow
def test_served_history_with_keys_and_sigint(history_dir, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    for folder, name in (("t", "teacher"), ("allow", "robot1"), ("x", "stranger")):
        assert_ok(run("proxy", "keygen", tmp_path / folder, "--name", name))
    log = tmp_path / "serve.log"
    proc, endpoint = _serve(log, "--history", history_dir, "--key", tmp_path / "t/teacher.key_secret",
                            "--allow", tmp_path / "allow")  # fmt: skip
    try:
        query = encode(LocalizeQuery(9, encode_image(np.zeros((64, 64, 3), np.uint8))))
        ok = RemoteTeacher.from_options(endpoint, tmp_path / "t/teacher.key",
                                        tmp_path / "allow/robot1.key_secret", 60.0, 0)  # fmt: skip
        with ok.connect() as t:
            reply = decode(t.request(query) or b"")
            assert isinstance(reply, LocalizeReply | ErrorReply) and reply.request_id == 9
        bad = RemoteTeacher.from_options(endpoint, tmp_path / "t/teacher.key",
                                         tmp_path / "x/stranger.key_secret", 0.5, 0)  # fmt: skip
        with bad.connect() as t:
            assert t.request(query) is None
    except BaseException:
        proc.kill()
        proc.communicate(timeout=30)
        raise
    code, err = _stop(proc, log, signal.SIGINT)
    assert code == 0, err[-2000:]
    stop = json.loads(err.strip().splitlines()[-1])
    assert stop["event"] == "stop" and stop["requests"] == 1


@pytest.mark.slow
def test_a_sweep_asks_its_remote_teacher(runner, target, house, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from connav.eval.runner import load_rows, run_sweep

    scene = tmp_path / "scene"
    house.scene.save(scene)
    proxy = runner.configured_proxy(runner.episode(target, "start", 0), TRANSFER)
    with ProxyServer(proxy, "tcp://127.0.0.1:0") as server:
        assert server.endpoint is not None
        cfg = SweepConfig(
            scenes=(str(scene),),
            scenarios=("start",),
            methods=("proposed",),
            localizer="learned",  # what a served teacher runs (here: the synthetic one)
            targets=(target,),
            agent=AgentConfig(max_steps=10),
            teacher=server.endpoint,
            teacher_timeout_s=30.0,
        )
        run_sweep(cfg, tmp_path / "r.sqlite", progress=False)
    (row,) = load_rows(tmp_path / "r.sqlite")
    assert row["teacher"] == server.endpoint and row["transfer_error"] is None
    assert row["localizer"] == "learned" and row["bytes_down"] > 0
    assert server.stats.requests == server.stats.ok == 1 + row["localizations"]
