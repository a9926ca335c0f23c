"""``connav bench``: the performance budget, measured (median, min, max over repeats).

Each case builds what it needs once, then times only the operation itself.
"""

from __future__ import annotations

import shutil
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from connav.config import CameraConfig, WorldConfig


@dataclass(frozen=True)
class BenchResult:
    name: str
    repeats: int
    median_ms: float
    min_ms: float
    max_ms: float
    note: str = ""


def time_it(fn: Callable[[], object], repeats: int, warmup: int = 1) -> list[float]:
    """Wall times [ms] of ``repeats`` calls after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1000.0)
    return out


def _result(name: str, times: list[float], note: str = "") -> BenchResult:
    return BenchResult(name, len(times), statistics.median(times), min(times), max(times), note)


def machine_reference(repeats: int, label: str = "") -> BenchResult:
    """A fixed workload that no code of the project runs: a pure-Python loop (the
    interpreter), element-wise float64 arithmetic on 10^6 values (numpy), a float32
    matrix-vector product over 25 MB (memory bandwidth), all on one thread, and a 512 x 512
    float32 matrix product on two BLAS threads (whether the second core is free). Each part
    is timed ``repeats`` times on its own; the row's times are the parts' sums, repeat by
    repeat, and the note gives each part's median. :func:`run_benchmarks` times it first and
    last: the machine's own speed in that hour, so that two runs' rows compare only as far as
    their reference rows agree."""
    import threadpoolctl

    rng = np.random.default_rng(0)
    values = rng.standard_normal(1_000_000)
    matrix = rng.standard_normal((49_000, 128)).astype(np.float32)
    vector = rng.standard_normal(128).astype(np.float32)
    square = rng.standard_normal((512, 512)).astype(np.float32)

    def loop() -> object:
        return sum(i * i for i in range(50_000))

    def arithmetic() -> object:
        return float(np.sum(values * 1.5 + 2.0))

    def matvec() -> object:
        return matrix @ vector

    def gemm() -> object:
        return square @ square

    # Each part under its BLAS thread limit, entered once per part: threadpoolctl's switch
    # costs ~0.6 ms here, 40 % of the product's time.
    work = {
        "loop": (loop, 1),
        "numpy": (arithmetic, 1),
        "matvec": (matvec, 1),
        "gemm 2 threads": (gemm, 2),
    }
    parts: dict[str, list[float]] = {}
    for name, (fn, threads) in work.items():
        with threadpoolctl.threadpool_limits(threads):
            parts[name] = time_it(fn, repeats)
    total = [sum(times) for times in zip(*parts.values(), strict=True)]
    note = ", ".join(f"{k} {statistics.median(v):.2f}" for k, v in parts.items())
    return _result(f"machine reference{label}", total, f"medians ms: {note}")


def run_benchmarks(seed: int = 0, repeats: int = 20, quick: bool = False) -> list[BenchResult]:
    from connav.perception.backbones import make_backbone
    from connav.world.houses import generate_house
    from connav.world.navgrid import NavGrid
    from connav.world.render import Renderer

    cfg = WorldConfig()
    results: list[BenchResult] = [machine_reference(repeats, ", at the start")]
    gen_repeats = 2 if quick else 5
    holder: dict[str, object] = {}

    tmp = Path(tempfile.mkdtemp(prefix="connav-bench-"))

    def gen() -> None:
        scene = generate_house(seed, cfg)
        scene.save(tmp)  # what `connav scene generate` does
        holder["scene"] = scene

    try:
        gen_times = time_it(gen, gen_repeats, 0)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    results.append(_result("scene generation + save (house, 100+ targets)", gen_times))
    scene = holder["scene"]
    from connav.world.scene import Scene

    assert isinstance(scene, Scene)
    renderer = Renderer(scene)
    nav = NavGrid.from_scene(scene, cfg.robot, cfg.map.resolution_m)
    rng = np.random.default_rng(seed)
    poses = [nav.sample_free_pose(rng) for _ in range(repeats)]
    it = iter(poses * 4)

    def render(cam: CameraConfig) -> Callable[[], object]:
        return lambda: renderer.render(next(it), cam)

    results.append(
        _result(
            "render one 128x128 RGB-D view",
            time_it(render(CameraConfig()), repeats),
            f"{renderer.n_faces} triangles",
        )
    )
    results.append(
        _result(
            "render one 224x224 RGB-D view",
            time_it(render(CameraConfig(width_px=224, height_px=224)), repeats),
        )
    )
    src = poses[0].xy[None]
    n_cells = int(nav.traversable.sum())
    for conn in ("4", "any"):
        nav.distance_field(src, conn)  # builds the move graph once, as every user does

        def field(c: str = conn) -> object:
            return nav.distance_field(src, c)

        results.append(
            _result(
                f"all-cells geodesics ({conn}-connected)",
                time_it(field, repeats),
                f"{nav.grid.rows}x{nav.grid.cols} grid, {n_cells} free cells",
            )
        )
    backbone = make_backbone("efficientnet_lite0")
    for px in (128, 224):
        views = np.stack(
            [renderer.render(p, CameraConfig(width_px=px, height_px=px)).rgb for p in poses[:32]]
        )

        def embed(v: np.ndarray = views) -> object:
            return backbone.embed(v)

        times = time_it(embed, 3 if quick else 5)
        per_view = [t / len(views) for t in times]
        results.append(
            _result(
                f"embed one view {px}x{px} (efficientnet_lite0, batch {backbone.batch_size})",
                per_view,
            )
        )
    results.extend(_navigation_benchmarks(scene, quick))
    results.append(gym_benchmark(scene, 3 if quick else 5))
    results.extend(_proxy_benchmarks(scene, quick))
    results.extend(_sweep_benchmarks(scene, quick))
    results.append(machine_reference(repeats, ", at the end"))
    return results


GYM_STEPS = 100


def gym_benchmark(scene: object, repeats: int, steps: int = GYM_STEPS) -> BenchResult:
    """``connav/ImageNav-v0`` on ``scene``: ``steps`` random actions (a seeded Generator), the
    steps alone timed (each step renders RGB-D and runs the detector); the resets, and one
    after an episode that ends early, are off the clock. One untimed run first."""
    from connav.envs.image_nav import ACTION_NAMES, ImageNavEnv
    from connav.world.scene import Scene

    assert isinstance(scene, Scene)
    env = ImageNavEnv(scene=scene)
    rng = np.random.default_rng(0)
    n_actions = len(ACTION_NAMES)
    times: list[float] = []
    ends = 0
    try:
        for k in range(repeats + 1):
            env.reset(seed=k)
            total_s = 0.0
            for a in rng.integers(n_actions, size=steps):
                t0 = time.perf_counter()
                _, _, terminated, truncated, _ = env.step(int(a))
                total_s += time.perf_counter() - t0
                if terminated or truncated:
                    ends += k > 0
                    env.reset()
            if k > 0:
                times.append(total_s * 1000.0)
    finally:
        env.close()
    return _result(
        f"gymnasium env: {steps} random-action steps",
        times,
        f"connav/ImageNav-v0, resets off the clock; {ends} episode(s) ended early",
    )


def _sweep_benchmarks(scene: object, quick: bool) -> list[BenchResult]:
    """The same sweep (scenario start, 16 targets, ``proposed`` at P^E 0 and 1,
    ``wo_merge`` and ``frontier``: 64 episodes, the paper's settings) with the serial and the
    process executor (2 workers), each timed once from a fresh database: the process pool's
    speed-up. A sweep too small hides it behind the workers' start-up (~5 s each)."""
    import os

    from connav.agent import AgentConfig
    from connav.eval.runner import SweepConfig, run_sweep
    from connav.world.scene import Scene

    assert isinstance(scene, Scene)
    tmp = Path(tempfile.mkdtemp(prefix="connav-bench-sweep-"))
    try:
        scene.save(tmp / "scene")
        ids = [o.id for o in scene.targets][: 2 if quick else 16]
        cfg = SweepConfig(
            scenes=(str(tmp / "scene"),),
            scenarios=("start",),
            methods=("proposed", "wo_merge", "frontier"),
            p_errors=(0.0, 1.0),
            targets=tuple(ids),
            agent=AgentConfig(max_steps=100) if quick else AgentConfig(),
        )
        out = []
        times: dict[str, float] = {}
        for executor, workers in (("serial", None), ("process", 2)):
            t0 = time.perf_counter()
            run_sweep(cfg, tmp / f"{executor}.sqlite", executor, workers, progress=False)
            times[executor] = (time.perf_counter() - t0) * 1000.0
            out.append(
                _result(
                    f"sweep of {4 * len(ids)} episodes, {executor} executor",
                    [times[executor]],
                    f"{workers or 1} worker(s), {os.cpu_count()} cores"
                    + (
                        f"; {times['serial'] / times['process']:.2f}x the serial speed"
                        if executor == "process"
                        else ""
                    ),
                )
            )
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _proxy_benchmarks(scene: object, quick: bool) -> list[BenchResult]:
    """The proxy's object-map answer on a long history (a tour's first 1,000 views at 224 px,
    codes cached), and its reply size."""
    import dataclasses

    from connav.data.history import record_history
    from connav.data.tour import teacher_tour
    from connav.eval.episode import EpisodeRunner
    from connav.transfer.messages import ObjectMapQuery, encode
    from connav.transfer.proxy import StudentProxy
    from connav.world.scene import Scene

    assert isinstance(scene, Scene)
    runner = EpisodeRunner(scene)
    poses = teacher_tour(runner.sim.nav, 0)[:1000]
    cam = dataclasses.replace(runner.config.camera, width_px=224, height_px=224)
    history = record_history(runner.sim.renderer, poses, cam)
    proxy = StudentProxy(history, runner.matcher)
    targets = [o.id for o in scene.targets][:20]
    codes = [runner.target_code(t) for t in targets]
    it = iter(codes * 10)
    times = time_it(lambda: proxy.object_map(next(it)), len(codes))
    sizes = [len(proxy.handle(encode(ObjectMapQuery(1, code=c)))) for c in codes]
    dense = proxy.grid.rows * proxy.grid.cols * 4
    return [
        _result(
            f"proxy object-map answer ({len(poses)}-view history, codes cached)",
            times,
            f"reply median {int(np.median(sizes))} B (min {min(sizes)}, max {max(sizes)}) "
            f"for 20 targets; dense float32 map {dense // 1024} KB",
        ),
        *_answer_cost_by_length(proxy, codes, (100, 300, 3000) if quick else HISTORY_LENGTHS),
        *network_benchmarks(proxy, codes, history.rgb[:: max(1, len(history) // 20)], quick),
    ]


#: History lengths of the answer's cost curve; beyond the tour's 1,000 views the tour repeats.
HISTORY_LENGTHS = (100, 300, 3000, 10_000)


def _answer_cost_by_length(
    proxy: object, codes: list[np.ndarray], lengths: tuple[int, ...]
) -> list[BenchResult]:
    """The object-map answer (:class:`~connav.transfer.proxy.MapAnswers`, as the proxy
    answers) over the first ``n`` views of the proxy's history; longer than the history, the
    history driven again (its views repeated in order: as many map entries as new views)."""
    from connav.mapping.object_map import StackedViews
    from connav.transfer.proxy import MapAnswers, StudentProxy

    assert isinstance(proxy, StudentProxy)
    geometries = proxy.geometries()
    out = []
    for n in lengths:
        index = np.arange(n) % len(geometries)
        views = StackedViews(proxy.grid, proxy.map_config, [geometries[i] for i in index])
        answers = MapAnswers(proxy.matcher, proxy.codes[index], views, proxy.top_k)
        queue = iter(codes * 10)

        def answer(a: MapAnswers = answers, q: Iterator[np.ndarray] = queue) -> object:
            return a.query(next(q))

        note = "history repeated" if n > len(geometries) else "first views of the history"
        out.append(
            _result(
                f"proxy object-map answer ({n}-view history)",
                time_it(answer, len(codes)),
                f"{note}; {len(views.block_range)} views",
            )
        )
        del views, answers
    return out


NETWORK_CLIENTS = (1, 4, 16)


def network_benchmarks(
    proxy: object, codes: list[np.ndarray], views: np.ndarray, quick: bool
) -> list[BenchResult]:
    """Request latency (p50 as the median, p99 in the note) and throughput of object-map and
    localize queries to ``proxy`` served on 127.0.0.1 (``ProxyServer`` in a thread of this
    process), from 1, 4 and 16 concurrent students (threads of one spawned process, so the
    students do not share the server's interpreter). Each case sends a bounded number of
    requests (quick: 60, else 400), split between its students. The localize queries use a
    synthetic localiser (no CNN): the transport and serving cost; a learned localiser's own
    time comes on top."""
    import multiprocessing as mp

    from connav.transfer.images import encode_image
    from connav.transfer.localizers import PlaceClasses, SyntheticLocalizer
    from connav.transfer.messages import LocalizeQuery, ObjectMapQuery, encode
    from connav.transfer.network import ProxyServer
    from connav.transfer.proxy import StudentProxy

    assert isinstance(proxy, StudentProxy)
    saved = proxy.localizer
    fixed = proxy.history.pose(0)
    proxy.localizer = SyntheticLocalizer(
        PlaceClasses(proxy.history.poses), 0.0, lambda _img: fixed, np.random.default_rng(0)
    )
    payloads = {
        "object-map": [encode(ObjectMapQuery(1, code=c)) for c in codes],
        "localize": [encode(LocalizeQuery(1, encode_image(v))) for v in views],
    }
    total = 60 if quick else 400
    out = []
    ctx = mp.get_context("spawn")  # a clean child: no torch, no forked sockets
    try:
        with ProxyServer(proxy, "tcp://127.0.0.1:0") as server:
            assert server.endpoint is not None
            for kind, reqs in payloads.items():
                for n in NETWORK_CLIENTS:
                    per_client = max(5, total // n)
                    parent, child = ctx.Pipe()
                    worker = ctx.Process(
                        target=_bench_students, args=(server.endpoint, reqs, n, per_client, child)
                    )
                    worker.start()
                    if not parent.poll(600):
                        worker.kill()
                        raise RuntimeError("the benchmark's students did not finish in 600 s")
                    lat_ms, wall_s, failed = parent.recv()
                    worker.join(30)
                    p99 = float(np.percentile(lat_ms, 99))
                    r = _result(
                        f"network {kind} query, {n} concurrent student(s)",
                        lat_ms,
                        f"p99 {p99:.2f} ms; {len(lat_ms) / wall_s:.0f} requests/s; "
                        f"{failed} failed; loopback",
                    )
                    out.append(r)
    finally:
        proxy.localizer = saved
    return out


def _bench_students(
    endpoint: str, requests: list[bytes], n: int, per_client: int, conn: object
) -> None:
    """``n`` students (threads), each sending ``per_client`` requests in turn; sends back the
    latencies [ms], the wall time [s] and the count of requests without a reply."""
    import threading

    from connav.transfer.network import ZmqTransport

    lat: list[float] = []
    failed = [0]
    lock = threading.Lock()
    start = threading.Barrier(n + 1)

    def student(i: int) -> None:
        with ZmqTransport(endpoint, timeout_s=30.0, retries=0) as t:
            t.request(requests[i % len(requests)])  # connected before the clock starts
            start.wait()
            mine = []
            for k in range(per_client):
                t0 = time.perf_counter()
                reply = t.request(requests[(i + k) % len(requests)])
                mine.append((time.perf_counter() - t0) * 1000.0)
                if reply is None:
                    failed[0] += 1
            with lock:
                lat.extend(mine)

    threads = [threading.Thread(target=student, args=(i,)) for i in range(n)]
    for th in threads:
        th.start()
    start.wait()
    t0 = time.perf_counter()
    for th in threads:
        th.join()
    wall = time.perf_counter() - t0
    conn.send((lat, wall, failed[0]))  # type: ignore[attr-defined]


def _navigation_benchmarks(scene: object, quick: bool) -> list[BenchResult]:
    """Object-map update, one global-planning step and whole episodes on ``scene``."""
    from connav.agent import AgentConfig
    from connav.eval.episode import EpisodeRunner
    from connav.world.scene import Scene

    assert isinstance(scene, Scene)
    runner = EpisodeRunner(scene)
    targets = [o.id for o in scene.targets][: 3 if quick else 8]
    from connav.search_student import SearchStudent

    # Student maps from real runs, to plan on: the paper's planner and the search's.
    paper = AgentConfig(student="paper", max_steps=120)
    probe = runner.run(targets[0], "start", "wo_merge", 0, paper)
    student = probe.student
    pose = student.trace.poses_own[-1]
    inp = student.planner_input(np.array(pose[:2]))
    rng = np.random.default_rng(0)
    out = [
        _result(
            "one global-planning step (info_gain, paper's student)",
            time_it(lambda: student.planner.choose(inp, rng), 10 if quick else 30),
            f"{int(inp.free.sum())} known free cells on a {inp.grid.rows}x{inp.grid.cols} map",
        )
    ]
    searcher = runner.run(targets[0], "start", "wo_merge", 0, AgentConfig(max_steps=120)).student
    assert isinstance(searcher, SearchStudent)
    s_inp = searcher.search_input()
    out.append(
        _result(
            "one global-planning step (viewpoints, search student)",
            time_it(lambda: searcher.search_planner.choose(s_inp, rng), 10 if quick else 30),
            f"{int(s_inp.free.sum())} known free cells, {int(s_inp.swept.sum())} swept",
        )
    )
    sim = runner.sim
    view = sim.observe()
    assert view.rgb is not None  # observe() always renders colour
    m = runner.matcher
    sims = m.scores(runner.target_code(targets[0]), m.view_codes(view.rgb))[0]

    def update() -> None:
        student.object_map.add_view(view.depth_m, view.pose, sims)
        student.object_map.logodds()

    out.append(
        _result(
            "object-map update per view (bearing, head) + read",
            time_it(update, 10 if quick else 30),
            f"map of {student.object_map.n_views} views",
        )
    )
    plan_ms: list[float] = []
    for kind in ("search", "paper"):
        agent = AgentConfig(student=kind)
        for method in ("wo_merge", "frontier", "proposed"):
            for scenario in ("start", "start_goal"):
                # proposed: the teacher's side (recording, structuring) is excluded from wall_s.
                runs = [runner.run(t, scenario, method, 0, agent) for t in targets]
                if kind == "search":
                    plan_ms += [ms for r in runs for ms in r.trace.plan_ms]
                times = [r.wall_s * 1000.0 for r in runs]
                who = "" if kind == "search" else ", paper's student"
                out.append(_result(f"one episode end to end ({method}, {scenario}{who})", times))
            runner.forget_teachers()
    out.insert(
        2,
        _result(
            "planning steps of the search student's episodes above",
            plan_ms,
            f"{len(plan_ms)} steps; the slowest is the max",
        ),
    )
    return out


def format_table(results: list[BenchResult]) -> str:
    head = (
        f"| {'operation':<52} | {'n':>3} | {'median ms':>9} | {'min ms':>8} | {'max ms':>8} | note"
    )
    lines = [head, "|" + "-" * 54 + "|-----|-----------|----------|----------|-----"]
    for r in results:
        lines.append(
            f"| {r.name:<52} | {r.repeats:>3} | {r.median_ms:>9.2f} | {r.min_ms:>8.2f} | "
            f"{r.max_ms:>8.2f} | {r.note}"
        )
    return "\n".join(lines)
