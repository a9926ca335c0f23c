"""Sweeps (``connav.eval.runner`` and ``connav sweep``): config validation before anything is
written, grid expansion, the SQLite store and its round trip, a SIGKILLed sweep resumed, and
the same rows from the serial, process and Ray executors.

The episode grid of the slow cases is ``GRID``: house 0 (saved to a folder), scenario
``start``, its first 2 targets, ``frontier``, ``wo_merge`` and ``proposed`` at P^E 0 and 1,
30 steps: 8 episodes in 2 groups (one per target), ~12 s serially here.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import sqlite3
import subprocess
import sys
import time
from contextlib import closing
from pathlib import Path
from typing import Any

import pytest
import yaml

from connav.agent import AgentConfig
from connav.errors import ConnavError
from connav.eval.runner import (
    NO_LOCALIZER,
    NO_P_E,
    ResultStore,
    SweepConfig,
    Task,
    expand_tasks,
    group_tasks,
    load_meta,
    load_rows,
    preset,
    resolve,
    run_sweep,
    sweep_from_dict,
)
from test_cli import assert_error, assert_ok, run

N_GRID = 8  # 2 targets × (frontier + wo_merge + proposed at 2 P^E)

# The fields of EpisodeOutcome.record(): the store has a column for each (see the slow
# reference test, which checks them against real rows).
RECORD = {
    "target_id": 7,
    "scenario": "start_goal",
    "method": "proposed",
    "seed": 3,
    "success": True,
    "spl": 0.625,
    "spl_geodesic": 0.5,
    "soft_spl": 0.75,
    "distance_to_goal": 0.0,
    "path_length_m": 6.4,
    "steps": 77,
    "shortest_m": 4.0,
    "shortest_geodesic_m": 3.2,
    "end_reason": "detected",
    "wall_s": 1.234,
    "localizer": "synthetic",
    "anchor": "view",
    "p_e": 0.4,
    "bytes_up": 12345,
    "bytes_down": 678,
    "localizations": 5,
    "novel_answers": 1,
    "transfer_failed": False,
    "teacher_map_error_m": 0.3,
    "merged_map_error_m": None,
    "first_top_error_m": 1.5,
}
# Fields record() gained after the store's schema: they travel in `extra`, as designed.
LATER = {
    "student": "search",
    "entered_goal": True,
    "nearest_target_m": 0.4,
    "subgoals": 6,
    "subgoals_excluded": 1,
    "subgoals_repeated": 0,
}


def grid(scene: Path, **over: Any) -> dict[str, Any]:
    d: dict[str, Any] = {
        "scenes": [str(scene)],
        "scenarios": ["start"],
        "methods": ["frontier", "wo_merge", "proposed"],
        "p_errors": [0.0, 1.0],
        "targets": 2,
        "seeds": [0],
        "agent": {"max_steps": 30},
    }
    d.update(over)
    return d


def write_yaml(path: Path, data: dict[str, Any]) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


def strip(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows without what may differ between runs: wall time, the writing run, and whether a
    P^E episode was copied from another P^E's run (a resumed sweep runs what it did not see
    run; the rows are the same either way)."""
    skip = ("wall_s", "run", "same_as_p_e")
    return [{k: v for k, v in r.items() if k not in skip} for r in rows]


def keys(rows: list[dict[str, Any]]) -> list[tuple[Any, ...]]:
    return [(r["scene"], r["scenario"], r["method"], r["p_e"], r["target_id"]) for r in rows]


def count(db: Path) -> int:
    """Rows committed so far (0 while the file or its tables do not exist)."""
    if not db.exists():
        return 0  # connecting would create the file
    try:
        with closing(sqlite3.connect(db, timeout=5.0)) as c:
            return int(c.execute("SELECT COUNT(*) FROM episodes").fetchone()[0])
    except sqlite3.OperationalError:
        return 0


@pytest.fixture(scope="module")
def reference(house_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``GRID`` run serially, uninterrupted, in this process."""
    db = tmp_path_factory.mktemp("ref") / "ref.sqlite"
    res = run_sweep(sweep_from_dict(grid(house_dir)), db, "serial", progress=False)
    assert (res.tasks, res.skipped, res.ran) == (N_GRID, 0, N_GRID)
    return db


# --------------------------------------------------------------------------- validation

BROKEN = [
    ({"methods": ["frontier", "teleport"]}, ["'methods[1]'", "unknown method 'teleport'"]),
    ({"methods": []}, ["'methods'", "empty"]),
    ({"methods": ["frontier", "frontier"]}, ["'methods'", "twice"]),
    ({"scenarios": ["anywhere"]}, ["'scenarios[0]'", "unknown scenario"]),
    ({"localizer": "magic"}, ["'localizer'", "unknown localizer 'magic'"]),
    ({"anchor": "pole"}, ["'anchor'"]),
    ({"p_errors": [0.5, 1.5]}, ["'p_errors[1]'", "[0, 1]"]),
    ({"p_errors": [-0.1]}, ["'p_errors[0]'", "[0, 1]"]),
    ({"p_errors": []}, ["'p_errors'", "empty"]),
    ({"p_errors": "lots"}, ["'p_errors'", "list"]),
    ({"scenes": []}, ["'scenes'", "empty"]),
    ({"scenes": ["house:x"]}, ["'scenes'", "house:SEED"]),
    ({"targets": 0}, ["'targets'", ">= 1"]),
    ({"targets": 1000}, ["'targets'", "asks for 1000 targets"]),
    ({"targets": [0, 99999]}, ["'targets'", "99999 is not a target"]),
    ({"targets": [0, 0]}, ["'targets'", "twice"]),
    ({"targets": []}, ["'targets'", "empty"]),
    ({"targets": "some"}, ["'targets'", "'all'"]),
    ({"targets": [0, "a"]}, ["'targets[1]'", "integer"]),
    ({"seeds": []}, ["'seeds'", "empty"]),
    ({"seeds": [-1]}, ["'seeds[0]'", ">= 0"]),
    ({"agent": {"max_steps": 0}}, ["'agent.max_steps'", ">= 1"]),
    ({"agent": {"max_stepz": 3}}, ["'agent.max_stepz'", "unknown config field"]),
    ({"agent": {"method": "frontier"}}, ["'agent.method'"]),
    ({"agent": {"object_map": {"fusion": "mean"}}}, ["object-map fusion 'mean'", "sum, max"]),
    ({"colour": "red"}, ["'colour'", "unknown config field"]),
    ({"teacher_camera_px": 8}, ["'teacher_camera_px'"]),
    ({"hypotheses": 0}, ["'hypotheses'"]),
    ({"hypotheses": "five"}, ["hypotheses"]),
]


@pytest.mark.parametrize(("override", "fragments"), BROKEN, ids=[str(b[0]) for b in BROKEN])
def test_broken_config_is_refused_naming_the_field(
    house_dir: Path, tmp_path: Path, override: dict[str, Any], fragments: list[str]
) -> None:
    cfg = write_yaml(tmp_path / "sweep.yaml", grid(house_dir, **override))
    db = tmp_path / "out" / "results.sqlite"
    assert_error(run("sweep", cfg, "--db", db), *fragments, absent=(db, db.parent))


def test_missing_scene_folder_is_refused(tmp_path: Path) -> None:
    missing = tmp_path / "no_such_scene"
    cfg = write_yaml(tmp_path / "sweep.yaml", grid(missing))
    db = tmp_path / "results.sqlite"
    assert_error(run("sweep", cfg, "--db", db), "'scenes[0]'", "not found", absent=(db,))
    empty = tmp_path / "empty"
    empty.mkdir()
    cfg = write_yaml(tmp_path / "sweep.yaml", grid(empty))
    assert_error(run("sweep", cfg, "--db", db), "'scenes[0]'", "scene.json", absent=(db,))


def test_bad_command_lines_are_refused(
    house_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = write_yaml(tmp_path / "sweep.yaml", grid(house_dir))
    db = tmp_path / "results.sqlite"
    assert_error(run("sweep", cfg), "--db", absent=(db,))
    assert_error(run("sweep", "--db", db), "CONFIG.yaml", absent=(db,))
    assert_error(run("sweep", cfg, "--preset", "paper", "--db", db), "either", absent=(db,))
    assert_error(run("sweep", "--preset", "huge", "--db", db), "unknown preset", absent=(db,))
    assert_error(run("sweep", tmp_path / "nope.yaml", "--db", db), "not found", absent=(db,))
    assert_error(run("sweep", cfg, "--db", db, "--executor", "warp"), "executor", absent=(db,))
    assert_error(run("sweep", cfg, "--db", db, "--workers", "3"), "--workers", absent=(db,))
    assert_error(
        run("sweep", cfg, "--db", db, "--executor", "process", "--address", "x:1"),
        "--address",
        absent=(db,),
    )
    assert_error(run("sweep", cfg, "--db", tmp_path), "not a file")
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    assert_error(
        run("sweep", cfg, "--db", db, "--executor", "ray"),
        "pip install 'connav[ray]'",
        absent=(db,),
    )


def test_foreign_files_are_refused_and_left_alone(house_dir: Path, tmp_path: Path) -> None:
    cfg = write_yaml(tmp_path / "sweep.yaml", grid(house_dir))
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"not a database at all, just some bytes" * 100)
    other = tmp_path / "other.sqlite"
    with closing(sqlite3.connect(other)) as c:
        c.execute("CREATE TABLE t (x INTEGER)")
        c.commit()
    for db in (junk, other):
        before = db.read_bytes()
        assert_error(run("sweep", cfg, "--db", db), "not a connav results database")
        assert db.read_bytes() == before


# --------------------------------------------------------------------------- grid


def test_paper_preset_is_the_papers_1600_episodes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = preset("paper")
    assert cfg.agent.student == "paper" and preset("search") == SweepConfig()
    assert dataclasses.replace(cfg, agent=SweepConfig().agent) == SweepConfig()
    assert cfg.scenes == ("house:0",) and cfg.targets == 100 and cfg.seeds == (0,)
    monkeypatch.chdir(tmp_path)  # the house cache is relative: check nothing is written
    plans, tasks = resolve(cfg)
    assert list(tmp_path.iterdir()) == []
    assert [p.generated for p in plans] == [True]
    ids = sorted(o.id for o in plans[0].scene.targets)[:100]
    assert len(tasks) == 1600 == 2 * 100 * (6 + 1 + 1)
    assert len(set(t.key() for t in tasks)) == 1600
    groups = group_tasks(tasks)
    assert len(groups) == 200 and all(len(g) == 8 for g in groups)
    assert [(t.method, t.p_e, t.localizer) for t in groups[0]] == [
        *[("proposed", pe, "synthetic") for pe in (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)],
        ("wo_merge", None, None),
        ("frontier", None, None),
    ]
    assert {t.target for t in tasks} == set(ids)
    assert [t.scenario for t in tasks[:: len(tasks) // 2]] == ["start", "start_goal"]
    with pytest.raises(ConnavError, match="unknown preset"):
        preset("tiny")


def test_grid_expansion_small_config() -> None:
    ids = {"a": [4, 9, 2], "b": [5]}
    cfg = SweepConfig(
        scenes=("a", "b"),
        scenarios=("start", "start_goal"),
        methods=("wo_merge", "proposed", "frontier"),
        p_errors=(0.0, 0.5),
        seeds=(0, 1),
    )
    tasks = expand_tasks(cfg, ids)
    # (3 + 1 targets) × 2 scenarios × 2 seeds × (1 + 2 + 1 configs)
    assert len(tasks) == 4 * 2 * 2 * 4 == 64
    assert tasks[:5] == [
        Task("a", "start", 4, 0, "wo_merge", None, None),
        Task("a", "start", 4, 0, "proposed", 0.0, "synthetic"),
        Task("a", "start", 4, 0, "proposed", 0.5, "synthetic"),
        Task("a", "start", 4, 0, "frontier", None, None),
        Task("a", "start", 4, 1, "wo_merge", None, None),
    ]
    assert tasks[-1] == Task("b", "start_goal", 5, 1, "frontier", None, None)
    assert len(group_tasks(tasks)) == 4 * 2 * 2
    assert tasks[0].key() == ("a", "start", "wo_merge", NO_P_E, NO_LOCALIZER, 4, 0)
    learned = expand_tasks(dataclasses.replace(cfg, localizer="learned"), ids)
    assert len(learned) == 4 * 2 * 2 * 3 == 48
    assert {(t.p_e, t.localizer) for t in learned if t.method == "proposed"} == {(None, "learned")}


def test_yaml_targets_forms(tmp_path: Path) -> None:
    base = {"scenes": ["house:1"]}
    assert sweep_from_dict({**base, "targets": "all"}).targets == "all"
    assert sweep_from_dict({**base, "targets": 5}).targets == 5
    assert sweep_from_dict({**base, "targets": [3, 1]}).targets == (3, 1)
    cfg = sweep_from_dict({**base, "agent": {"max_steps": 12}, "p_errors": [0, 1]})
    assert cfg.agent == AgentConfig(max_steps=12) and cfg.p_errors == (0.0, 1.0)


# --------------------------------------------------------------------------- store


def test_store_round_trip_of_every_column(tmp_path: Path) -> None:
    db = tmp_path / "deep" / "results.sqlite"
    cfg = SweepConfig(scenes=("house:3",), targets=(7,), seeds=(3,))
    assert ResultStore.check(db, cfg, resume=False) == set()
    assert not db.exists()  # checking writes nothing
    store = ResultStore.open(db, cfg, "serial", 1, 2)
    proposed = {**RECORD, "new_metric": [1, 2]}  # a field record() may gain later → extra
    base = {
        **RECORD,
        "method": "frontier",
        "p_e": None,
        "localizer": None,
        "anchor": None,
        "bytes_up": 0,
        "bytes_down": 0,
        "success": False,
        "teacher_map_error_m": None,
        "first_top_error_m": None,
        "transfer_failed": True,
    }
    t_prop = Task("house:3", "start_goal", 7, 3, "proposed", 0.4, "synthetic")
    t_base = Task("house:3", "start_goal", 7, 3, "frontier", None, None)
    store.insert(t_prop, proposed)
    store.insert(t_base, base)
    with pytest.raises(ConnavError, match="already"):
        store.insert(t_base, base)  # never replaced, never duplicated
    with pytest.raises(ConnavError, match="came back with"):
        store.insert(t_base._replace(seed=4), base)
    store.close()
    rows = load_rows(db)
    want = [
        {"scene": "house:3", **base, "run": 1},  # key order: frontier < proposed
        {"scene": "house:3", **proposed, "run": 1},
    ]
    assert rows == want
    assert [type(r["success"]) for r in rows] == [bool, bool]
    with closing(sqlite3.connect(db)) as c:
        raw = c.execute("SELECT method, p_e, localizer, extra FROM episodes ORDER BY method")
        assert raw.fetchall() == [
            ("frontier", -1.0, "", None),
            ("proposed", 0.4, "synthetic", '{"new_metric": [1, 2]}'),
        ]
        assert c.execute("SELECT executor, workers, tasks_todo FROM runs").fetchall() == [
            ("serial", 1, 2)
        ]
    meta = load_meta(db)
    assert sweep_from_dict(yaml.safe_load(meta["config"])) == cfg
    assert meta["code_version"] and meta["format"] == "connav-sweep"
    # The rule: a non-empty store needs --resume, and then the same config.
    with pytest.raises(ConnavError, match="already holds 2 episodes"):
        ResultStore.check(db, cfg, resume=False)
    assert len(ResultStore.check(db, cfg, resume=True)) == 2
    other = SweepConfig(
        scenes=("house:3",), targets=(7,), seeds=(3,), agent=AgentConfig(max_steps=9)
    )
    with pytest.raises(ConnavError, match=r"field 'agent\.max_steps' differs"):
        ResultStore.check(db, other, resume=True)
    with pytest.raises(ConnavError, match="not found"):
        load_rows(tmp_path / "none.sqlite")


# --------------------------------------------------------------------------- episodes


@pytest.mark.slow
def test_reference_rows_fill_every_column(reference: Path, house_dir: Path) -> None:
    rows = load_rows(reference)
    assert len(rows) == N_GRID
    for r in rows:
        # Every column of the schema is filled, and only the later fields are in `extra`:
        # the named ones, and for a P^E episode copied from another P^E's run, that P^E.
        assert set(r) - {"same_as_p_e"} == {*RECORD, *LATER, "scene", "run"}
        assert r["scene"] == str(house_dir) and r["run"] == 1
        if "same_as_p_e" in r:
            assert (r["method"], r["p_e"], r["same_as_p_e"]) == ("proposed", 1.0, 0.0)
    assert {(r["method"], r["p_e"], r["localizer"]) for r in rows} == {
        ("frontier", None, None),
        ("wo_merge", None, None),
        ("proposed", 0.0, "synthetic"),
        ("proposed", 1.0, "synthetic"),
    }
    assert all(r["bytes_up"] > 0 for r in rows if r["method"] == "proposed")
    assert all(r["steps"] <= 30 for r in rows)


@pytest.mark.slow
def test_sigkilled_sweep_resumes_to_the_uninterrupted_rows(
    reference: Path, house_dir: Path, tmp_path: Path
) -> None:
    cfg = write_yaml(tmp_path / "grid.yaml", grid(house_dir))
    db = tmp_path / "killed.sqlite"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "connav.cli", "sweep", str(cfg), "--db", str(db)]
    proc = subprocess.Popen(
        [*cmd, "--no-progress"],
        env=env,
        cwd=tmp_path,
        start_new_session=True,  # its own process group: the kill takes it all
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 300
        while count(db) < 1:
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, "no row committed in 300 s"
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    killed = count(db)
    assert 1 <= killed < N_GRID
    # Without --resume the store is refused and left as it was.
    assert_error(run("sweep", cfg, "--db", db), "already holds", "--resume")
    assert count(db) == killed
    out = subprocess.run(
        [*cmd, "--resume"], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600
    )
    assert out.returncode == 0, out.stderr
    assert f"{N_GRID}/{N_GRID}" in out.stderr  # the progress bar, from the rows already there
    assert f"{N_GRID - killed} episodes run, {killed} already in" in out.stderr
    rows, ref = load_rows(db), load_rows(reference)
    assert keys(rows) == keys(ref) and len(set(keys(rows))) == N_GRID
    assert strip(rows) == strip(ref)
    assert {r["run"] for r in rows} == {1, 2}
    # A resume of a finished sweep runs nothing.
    assert_ok(res := run("sweep", cfg, "--db", db, "--resume", "--no-progress"))
    assert f"0 episodes run, {N_GRID} already in" in res.stderr
    assert count(db) == N_GRID


def _workers_of(pid: int) -> list[int]:
    """The spawned worker processes whose parent is ``pid`` (from /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (d / "cmdline").read_bytes()
        except (OSError, IndexError, ValueError):
            continue
        if ppid == pid and b"spawn_main" in cmdline:
            out.append(int(d.name))
    return out


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_workers_end_with_a_killed_sweep(house_dir: Path, tmp_path: Path) -> None:
    """SIGKILL of the sweep's own process (not its group): its worker processes end too."""
    cfg = write_yaml(tmp_path / "grid.yaml", grid(house_dir))
    cmd = [sys.executable, "-m", "connav.cli", "sweep", str(cfg), "--db", str(tmp_path / "o.db")]
    proc = subprocess.Popen(
        [*cmd, "--executor", "process", "--workers", "2", "--no-progress"],
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        cwd=tmp_path,
        start_new_session=True,  # the clean-up below can take the group
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120
        while len(workers := _workers_of(proc.pid)) < 2:
            assert proc.poll() is None and time.monotonic() < deadline, "no workers in 120 s"
            time.sleep(0.05)
        time.sleep(2.0)  # past their start-up: the workers are running episodes
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
        deadline = time.monotonic() + 30
        while any(_running(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(_running(w) for w in workers)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()


@pytest.mark.slow
def test_process_executor_gives_the_serial_rows(
    reference: Path, house_dir: Path, tmp_path: Path
) -> None:
    db = tmp_path / "process.sqlite"
    res = run_sweep(sweep_from_dict(grid(house_dir)), db, "process", workers=2, progress=False)
    assert res.ran == N_GRID
    assert strip(load_rows(db)) == strip(load_rows(reference))
    with closing(sqlite3.connect(db)) as c:
        assert c.execute("SELECT executor, workers FROM runs").fetchall() == [("process", 2)]


@pytest.mark.slow
def test_ray_executor_gives_the_serial_rows(
    reference: Path, house_dir: Path, tmp_path: Path
) -> None:
    ray = pytest.importorskip("ray")
    db = tmp_path / "ray.sqlite"
    try:
        res = run_sweep(sweep_from_dict(grid(house_dir)), db, "ray", workers=2, progress=False)
    finally:
        ray.shutdown()  # run_sweep shuts down the local cluster it started; make sure
    assert res.ran == N_GRID
    assert strip(load_rows(db)) == strip(load_rows(reference))


@pytest.mark.slow
def test_generated_house_is_cached_once(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    cfg = sweep_from_dict(
        {
            "scenes": ["house:0"],
            "scenarios": ["start"],
            "methods": ["frontier"],
            "targets": [0],
            "agent": {"max_steps": 5},
            "scene_cache": str(cache),
        }
    )
    db = tmp_path / "r.sqlite"
    assert run_sweep(cfg, db, progress=False).ran == 1
    (folder,) = cache.iterdir()
    assert folder.name.startswith("house_0_g") and (folder / "scene.json").is_file()
    stamp = (folder / "scene.glb").stat().st_mtime_ns
    plans, _ = resolve(cfg)
    assert not plans[0].generated and plans[0].folder == folder
    assert run_sweep(cfg, db, resume=True, progress=False).skipped == 1
    assert (folder / "scene.glb").stat().st_mtime_ns == stamp
    (row,) = load_rows(db)
    assert row["scene"] == "house:0" and row["steps"] <= 5


def test_an_episode_error_stops_the_sweep_keeping_the_rows_before(
    house_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from connav.eval import runner

    cfg = sweep_from_dict(grid(house_dir, methods=["frontier"], agent={"max_steps": 5}))
    real = runner._Worker.run
    calls: list[Task] = []

    def flaky(self: runner._Worker, task: Task) -> dict[str, Any]:
        calls.append(task)
        if len(calls) == 2:
            raise RuntimeError("simulated crash")
        return real(self, task)

    monkeypatch.setattr(runner._Worker, "run", flaky)
    db = tmp_path / "r.sqlite"
    with pytest.raises(ConnavError, match="failed: RuntimeError: simulated crash"):
        run_sweep(cfg, db, progress=False)
    assert [r["target_id"] for r in load_rows(db)] == [calls[0].target]
    monkeypatch.setattr(runner._Worker, "run", real)
    res = run_sweep(cfg, db, resume=True, progress=False)
    assert (res.skipped, res.ran) == (1, 1)


@pytest.mark.slow
def test_a_failing_worker_process_gives_one_clear_error(
    house_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from connav.eval import runner

    real = runner.resolve
    broken = tmp_path / "gone"

    def resolve_then_lose_the_folder(cfg: SweepConfig) -> Any:
        plans, tasks = real(cfg)
        plans[0].folder = broken  # the workers load the scene from here: it is not there
        return plans, tasks

    monkeypatch.setattr(runner, "resolve", resolve_then_lose_the_folder)
    cfg = sweep_from_dict(grid(house_dir, methods=["frontier"], agent={"max_steps": 5}))
    db = tmp_path / "r.sqlite"
    with pytest.raises(ConnavError, match=r"failed: ConnavError: scene folder not found: .*gone"):
        run_sweep(cfg, db, "process", workers=2, progress=False)
    assert load_rows(db) == []


def test_a_sweep_skips_the_targets_marked_undetectable_and_says_how_many(
    house_dir: Path, tmp_path: Path
) -> None:
    import json
    import shutil

    folder = tmp_path / "marked"
    shutil.copytree(house_dir, folder)
    meta = json.loads((folder / "scene.json").read_text())
    ids = sorted(o["id"] for o in meta["objects"] if o.get("is_target", True))[:2]
    for o in meta["objects"]:
        if o["id"] == ids[0]:
            o["detectable"] = False  # as connav scene import marks it
    (folder / "scene.json").write_text(json.dumps(meta))
    spec = grid(folder, methods=["frontier"], agent={"max_steps": 5})
    plans, tasks = resolve(sweep_from_dict(spec))
    assert plans[0].undetectable == [ids[0]] and [t.target for t in tasks] == [ids[1]]
    db = tmp_path / "r.sqlite"
    res = run("sweep", write_yaml(tmp_path / "s.yaml", spec), "--db", db, "--no-progress")
    assert_ok(res)
    assert [r["target_id"] for r in load_rows(db)] == [ids[1]]
    assert "sweep: skipped 1 targets that no traversable cell can detect" in res.stderr
    # Its alias for one scene says the same (here: the marked target alone, so no episode).
    rows = tmp_path / "rows.jsonl"
    res = run("episode", "batch", "--scene", folder, "--out", rows, "--targets", ids[0],
              "--methods", "frontier", "--scenarios", "start")  # fmt: skip
    assert_ok(res)
    assert res.stdout == "" and rows.read_text() == ""
    assert "batch: skipped 1 targets that no traversable cell can detect" in res.stderr
