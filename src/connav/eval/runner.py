"""Sweeps: the experiment's grid of episodes, run serially, on a process pool or on Ray, into a
SQLite results store.

A sweep is a grid ``scenes × scenarios × targets × seeds × methods (× P^E)``; ``proposed``
with the ``synthetic`` localiser runs once per P^E of ``p_errors``, with ``learned`` once
(P^E is then whatever the learned localiser does, and the row has no P^E). ``SweepConfig()``
is the paper's experiment grid (``preset("search")``): house 0, both scenarios, its first 100
targets, ``proposed`` at P^E ∈ {0, 0.2, 0.4, 0.6, 0.8, 1.0}, ``wo_merge`` and ``frontier``,
seed 0: 2 × 100 × 8 = 1,600 episodes, run by the default (detector-aware) student;
``preset("paper")`` is the same grid with the paper's student.

Decisions:

* **Scenes.** Each entry of ``scenes`` is a scene folder (``scene.glb`` + ``scene.json``,
  relative paths from the current directory) or ``house:SEED``, a procedural house that is
  generated once into ``scene_cache/house_SEED_gV`` (V = the generator's version, so a new
  generator never reuses an old file) and loaded from there after. The entry, as written,
  is the row's ``scene``. Every executor loads the scene from its folder (a generated house
  is saved and loaded back before the first episode): the GLB stores float32 vertices, so an
  in-memory house would render a hair differently from a loaded one.
* **Order and grouping.** Tasks come in a fixed order: scene, scenario, target, seed, then
  the methods as listed and P^E as listed. The tasks of one (scene, scenario, target, seed)
  form a *group* that one worker runs in order: its teacher history, the history's
  embeddings and the proxy's structures are built once and shared by every P^E of
  ``proposed`` (``EpisodeRunner`` caches them per episode), and dropped when the worker
  moves to the next group (a 224² history is ~100 MB: keeping them all would not fit).
* **Identical rows.** Every executor runs the same groups with the same code, one torch
  thread each (a different thread count may change float sums), and each row depends on
  its task alone: rows are identical whatever the executor, but for ``wall_s`` and ``run``.
* **Results store.** Table ``episodes``, primary key (scene, scenario, method, p_e,
  localizer, target, seed). SQLite treats NULLs as distinct in a key, so the key columns
  never hold NULL: ``p_e = -1`` means "no P^E" (baselines, ``learned``) and
  ``localizer = ''`` means "no localiser" (baselines); :func:`load_rows` turns both back
  into ``None``. One column per field of ``EpisodeOutcome.record()`` (``target_id`` is
  ``target``); fields that a later ``record()`` adds go, as JSON, to ``extra``. ``run``
  names the row of table ``runs`` (start time, code version, executor) that wrote it.
  Table ``meta`` holds ``config`` (the sweep's YAML), ``code_version`` (``git describe
  --always --dirty`` of the source tree when the package is a tracked git checkout, else
  ``connav VERSION``), ``package_version``, ``created_utc`` and ``schema_version``.
* **Commits.** The parent process alone writes: each finished episode is one ``INSERT``
  in its own transaction, as it arrives (completion order; the key makes order irrelevant).
  A duplicate key is an error, never a replacement.
* **Resume rule.** Without ``resume`` a database that already holds episodes is refused
  whatever its config (so a finished sweep is never extended or mixed by accident); with
  ``resume`` its stored config must equal this one (else refused, naming the first field
  that differs) and the tasks whose key is there are skipped. A database without episodes
  (new, or killed before its first) is (re)initialised with this config either way.
* **A remote teacher.** With ``teacher`` (``tcp://HOST:PORT`` of ``connav proxy serve``,
  with ``teacher_key`` and ``client_key`` for CurveZMQ) every ``proposed`` episode asks that
  proxy instead of one built from the episode's own teacher drive; such a proxy runs its
  learned localiser, so ``localizer`` must be ``learned``. Its rows carry ``teacher`` and
  ``transfer_error`` (in ``extra``). See ``docs/network.md``.
* **Validation first.** Every field is checked, the scenes are loaded and the targets
  resolved, and the database's rule is applied, before anything is written: a refused
  config leaves no database, no scene cache, and runs no episode.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import math
import multiprocessing as mp
import os
import queue as queue_mod
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, NamedTuple

import yaml

from connav.agent import AgentConfig
from connav.config import from_dict, load_yaml_mapping, to_dict
from connav.data.episodes import SCENARIOS
from connav.errors import ConnavError
from connav.eval.episode import LOCALIZERS, METHODS, TransferConfig
from connav.transfer.localizers import ANCHORS
from connav.transfer.network import DEFAULT_RETRIES, DEFAULT_TIMEOUT_S, RemoteTeacher
from connav.world.scene import Scene

EXECUTORS = ("serial", "process", "ray")
PRESETS = ("paper", "search")
NO_P_E = -1.0  # key sentinel: the row has no P^E
NO_LOCALIZER = ""  # key sentinel: the row has no localiser
SCHEMA_VERSION = 1
_HOUSE_PREFIX = "house:"


# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class SweepConfig:
    """A sweep's grid; the defaults are the paper's experiment (see the module docstring).

    ``targets``: ``"all"`` (every target of each scene), ``N`` (each scene's first N target
    ids, in id order) or a list of target ids (each must be a target of every scene).
    ``p_errors`` apply to ``proposed`` with the ``synthetic`` localiser only; ``anchor`` is
    that localiser's pose of a right answer. ``agent`` overrides the student's settings
    (e.g. ``max_steps``); its ``method`` comes from ``methods`` and may not be set.
    ``teacher_camera_px``: the side of the teacher's views [px]. ``hypotheses``: how many of
    the localiser's hypotheses ``proposed`` merges (the paper's top N = 5). ``teacher``: a
    remote proxy (``tcp://HOST:PORT``) that every ``proposed`` episode asks instead, with its
    CurveZMQ keys (``teacher_key``: its public ``NAME.key``; ``client_key``: the students'
    ``NAME.key_secret``) and the student's wait for one reply and retries.
    """

    scenes: tuple[str, ...] = ("house:0",)
    scenarios: tuple[str, ...] = ("start", "start_goal")
    methods: tuple[str, ...] = ("proposed", "wo_merge", "frontier")
    p_errors: tuple[float, ...] = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
    localizer: str = "synthetic"
    anchor: str = "view"
    targets: int | tuple[int, ...] | str = 100
    seeds: tuple[int, ...] = (0,)
    agent: AgentConfig = field(default_factory=AgentConfig)
    teacher_camera_px: int = 224
    hypotheses: int = 5
    scene_cache: str = "out/scenes"
    teacher: str | None = None
    teacher_key: str | None = None
    client_key: str | None = None
    teacher_timeout_s: float = DEFAULT_TIMEOUT_S
    teacher_retries: int = DEFAULT_RETRIES


def preset(name: str) -> SweepConfig:
    """A named sweep: ``paper`` = the paper's 1,600 episodes with the paper's student, exactly
    as written; ``search`` = the same grid with the default, detector-aware student
    (``SweepConfig()``)."""
    if name == "paper":
        # The first cell head (features only), as when the published rows were run.
        return SweepConfig(agent=AgentConfig(student="paper", cell_head="features"))
    if name == "search":
        return SweepConfig()
    raise ConnavError(f"unknown preset {name!r} (known: {', '.join(PRESETS)})")


def _field_error(name: str, message: str) -> ConnavError:
    return ConnavError(f"config field '{name}': {message}")


def _coerce_targets(value: Any) -> int | tuple[int, ...] | str:
    if isinstance(value, str):
        return value
    if isinstance(value, bool):
        raise _field_error("targets", f"must be 'all', a count or a list of ids, got {value!r}")
    if isinstance(value, int):
        return value
    if isinstance(value, list | tuple):
        for i, v in enumerate(value):
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConnavError(f"config field 'targets[{i}]' must be an integer, got {v!r}")
        return tuple(value)
    raise _field_error("targets", f"must be 'all', a count or a list of ids, got {value!r}")


def sweep_from_dict(data: dict[str, Any]) -> SweepConfig:
    """A validated ``SweepConfig`` from a nested dict (unknown or bad fields refused by
    name, by the project's config loader plus :func:`validate`)."""
    rest = dict(data)
    agent = rest.get("agent")
    if isinstance(agent, dict) and "method" in agent:
        raise ConnavError("config field 'agent.method' is set by 'methods'; remove it")
    has_targets = "targets" in rest
    targets = _coerce_targets(rest.pop("targets", None)) if has_targets else None
    cfg = from_dict(SweepConfig, rest)
    if targets is not None:
        cfg = dataclasses.replace(cfg, targets=targets)
    validate(cfg)
    return cfg


def sweep_to_dict(cfg: SweepConfig) -> dict[str, Any]:
    """A plain dict that :func:`sweep_from_dict` reads back (``agent.method`` left out)."""
    d = to_dict(cfg)
    d["agent"].pop("method", None)
    return d


def dump_sweep_config(cfg: SweepConfig) -> str:
    """The config as YAML, a valid sweep config file."""
    return yaml.safe_dump(sweep_to_dict(cfg), sort_keys=False)


def load_sweep_config(path: str | Path) -> SweepConfig:
    """A validated ``SweepConfig`` from a YAML file (the errors of ``config.load_config``)."""
    return sweep_from_dict(load_yaml_mapping(path))


def _check_names(name: str, values: tuple[str, ...], known: tuple[str, ...], what: str) -> None:
    if not values:
        raise _field_error(name, f"is empty (known: {', '.join(known)})")
    for i, v in enumerate(values):
        if v not in known:
            raise ConnavError(
                f"config field '{name}[{i}]': unknown {what} {v!r} (known: {', '.join(known)})"
            )
    _check_unique(name, values)


def _check_unique(name: str, values: tuple[Any, ...]) -> None:
    seen: set[Any] = set()
    for v in values:
        if v in seen:
            raise _field_error(name, f"{v!r} is listed twice")
        seen.add(v)


def _house_seed(spec: str) -> int | None:
    """The seed of a ``house:SEED`` entry; None for a folder."""
    if not spec.startswith(_HOUSE_PREFIX):
        return None
    text = spec[len(_HOUSE_PREFIX) :]
    if not text.isdigit():
        raise ConnavError(f"config field 'scenes': {spec!r} must be house:SEED with SEED >= 0")
    return int(text)


def validate(cfg: SweepConfig) -> None:
    """Refuse a broken config, naming the field; needs no scene (see :func:`resolve`)."""
    if not cfg.scenes:
        raise _field_error("scenes", "is empty")
    for i, spec in enumerate(cfg.scenes):
        if not spec:
            raise ConnavError(f"config field 'scenes[{i}]' is an empty string")
        if _house_seed(spec) is None:
            folder = Path(spec)
            if not folder.is_dir():
                raise ConnavError(f"config field 'scenes[{i}]': scene folder not found: {spec}")
            if not (folder / "scene.json").is_file():
                raise ConnavError(f"config field 'scenes[{i}]': no scene.json in {spec}")
    _check_unique("scenes", cfg.scenes)
    _check_names("scenarios", cfg.scenarios, SCENARIOS, "scenario")
    _check_names("methods", cfg.methods, METHODS, "method")
    if cfg.localizer not in LOCALIZERS:
        raise _field_error(
            "localizer", f"unknown localizer {cfg.localizer!r} (known: {', '.join(LOCALIZERS)})"
        )
    if cfg.anchor not in ANCHORS:
        raise _field_error("anchor", f"unknown anchor {cfg.anchor!r} (known: {', '.join(ANCHORS)})")
    for i, pe in enumerate(cfg.p_errors):
        if not (math.isfinite(pe) and 0.0 <= pe <= 1.0):
            raise ConnavError(f"config field 'p_errors[{i}]': P^E must be in [0, 1], got {pe}")
    _check_unique("p_errors", cfg.p_errors)
    if "proposed" in cfg.methods and cfg.localizer == "synthetic" and not cfg.p_errors:
        raise _field_error(
            "p_errors", "is empty, and proposed with the synthetic localizer needs one"
        )
    t = cfg.targets
    if isinstance(t, str):
        if t != "all":
            raise _field_error("targets", f"must be 'all', a count or a list of ids, got {t!r}")
    elif isinstance(t, int):
        if t < 1:
            raise _field_error("targets", f"a count of targets must be >= 1, got {t}")
    else:
        if not t:
            raise _field_error("targets", "is an empty list")
        for i, v in enumerate(t):
            if v < 0:
                raise ConnavError(f"config field 'targets[{i}]': ids are >= 0, got {v}")
        _check_unique("targets", t)
    if not cfg.seeds:
        raise _field_error("seeds", "is empty")
    for i, s in enumerate(cfg.seeds):
        if s < 0:
            raise ConnavError(f"config field 'seeds[{i}]': seeds are >= 0, got {s}")
    _check_unique("seeds", cfg.seeds)
    if cfg.agent.max_steps < 1:
        raise _field_error("agent.max_steps", f"must be >= 1, got {cfg.agent.max_steps}")
    if cfg.teacher_camera_px < 32:
        raise _field_error("teacher_camera_px", f"must be >= 32, got {cfg.teacher_camera_px}")
    if cfg.hypotheses < 1:
        raise _field_error("hypotheses", f"must be >= 1, got {cfg.hypotheses}")
    if not cfg.scene_cache:
        raise _field_error("scene_cache", "is an empty string")
    remote_teacher(cfg)


def remote_teacher(cfg: SweepConfig) -> RemoteTeacher | None:
    """The sweep's remote teacher, checked (endpoint, key files), or None."""
    if cfg.teacher is None:
        for name in ("teacher_key", "client_key"):
            if getattr(cfg, name) is not None:
                raise _field_error(name, "applies with 'teacher'")
        return None
    if "proposed" in cfg.methods and cfg.localizer != "learned":
        raise _field_error(
            "teacher", "a remote teacher runs its own (learned) localiser: set localizer: learned"
        )
    if not (math.isfinite(cfg.teacher_timeout_s) and cfg.teacher_timeout_s > 0):
        raise _field_error("teacher_timeout_s", f"must be > 0, got {cfg.teacher_timeout_s}")
    if cfg.teacher_retries < 0:
        raise _field_error("teacher_retries", f"must be >= 0, got {cfg.teacher_retries}")
    return RemoteTeacher.from_options(
        cfg.teacher,
        cfg.teacher_key,
        cfg.client_key,
        cfg.teacher_timeout_s,
        cfg.teacher_retries,
        names=("config field 'teacher'", "config field 'teacher_key'", "config field 'client_key'"),
    )


# --------------------------------------------------------------------------- grid


class Task(NamedTuple):
    """One episode of a sweep; ``p_e`` and ``localizer`` are None where they do not apply."""

    scene: str
    scenario: str
    target: int
    seed: int
    method: str
    p_e: float | None
    localizer: str | None

    def key(self) -> tuple[str, str, str, float, str, int, int]:
        """The store's primary key, with the sentinels for None."""
        return (
            self.scene,
            self.scenario,
            self.method,
            NO_P_E if self.p_e is None else self.p_e,
            NO_LOCALIZER if self.localizer is None else self.localizer,
            self.target,
            self.seed,
        )


def expand_tasks(cfg: SweepConfig, target_ids: dict[str, list[int]]) -> list[Task]:
    """Every task of the grid in the fixed order (scene, scenario, target, seed, method,
    P^E); ``target_ids`` are each scene's resolved targets (see :func:`resolve`)."""
    variants: list[tuple[float | None, str | None]] = (
        [(pe, "synthetic") for pe in cfg.p_errors]
        if cfg.localizer == "synthetic"
        else [(None, cfg.localizer)]
    )
    return [
        Task(scene, scenario, target, seed, method, pe, loc)
        for scene in cfg.scenes
        for scenario in cfg.scenarios
        for target in target_ids[scene]
        for seed in cfg.seeds
        for method in cfg.methods
        for pe, loc in (variants if method == "proposed" else [(None, None)])
    ]


def group_tasks(tasks: list[Task]) -> list[list[Task]]:
    """Consecutive tasks of one (scene, scenario, target, seed), in order: a worker runs a
    group in one go so that its teacher side is built once."""
    groups: list[list[Task]] = []
    for t in tasks:
        if groups and _group_of(groups[-1][0]) == _group_of(t):
            groups[-1].append(t)
        else:
            groups.append([t])
    return groups


def _group_of(t: Task) -> tuple[str, str, int, int]:
    return (t.scene, t.scenario, t.target, t.seed)


@dataclass
class ScenePlan:
    """A scene of a sweep: its key (the config's entry), its folder, and the scene once
    loaded (or generated, not yet saved when ``generated``)."""

    key: str
    folder: Path
    scene: Scene
    generated: bool = False


def _cache_folder(cfg: SweepConfig, seed: int) -> Path:
    from connav.world.houses import GENERATOR_VERSION

    return Path(cfg.scene_cache) / f"house_{seed}_g{GENERATOR_VERSION}"


def resolve(cfg: SweepConfig) -> tuple[list[ScenePlan], list[Task]]:
    """Load (or generate in memory) every scene, resolve the targets and expand the grid;
    writes nothing. A bad target or an unreadable scene is refused naming the field."""
    from connav.world.houses import generate_house

    validate(cfg)
    plans: list[ScenePlan] = []
    ids: dict[str, list[int]] = {}
    for i, spec in enumerate(cfg.scenes):
        seed = _house_seed(spec)
        try:
            if seed is None:
                plan = ScenePlan(spec, Path(spec), Scene.load(spec))
            else:
                folder = _cache_folder(cfg, seed)
                if (folder / "scene.json").is_file():
                    plan = ScenePlan(spec, folder, Scene.load(folder))
                else:
                    plan = ScenePlan(spec, folder, generate_house(seed), generated=True)
        except ConnavError as exc:
            raise ConnavError(f"config field 'scenes[{i}]': {exc}") from exc
        plans.append(plan)
        targets = sorted(o.id for o in plan.scene.targets)
        t = cfg.targets
        if isinstance(t, str):
            ids[spec] = targets
        elif isinstance(t, int):
            if t > len(targets):
                raise _field_error(
                    "targets", f"asks for {t} targets, scene {spec!r} has {len(targets)}"
                )
            ids[spec] = targets[:t]
        else:
            known = set(targets)
            for v in t:
                if v not in known:
                    raise _field_error("targets", f"{v} is not a target id of scene {spec!r}")
            ids[spec] = list(t)
    return plans, expand_tasks(cfg, ids)


# --------------------------------------------------------------------------- store

_KEY_COLUMNS = ("scene", "scenario", "method", "p_e", "localizer", "target", "seed")
# record() field → (column type, how to read it back); the key fields are handled apart.
_VALUE_COLUMNS: dict[str, tuple[str, type]] = {
    "success": ("INTEGER", bool),
    "spl": ("REAL", float),
    "spl_geodesic": ("REAL", float),
    "soft_spl": ("REAL", float),
    "distance_to_goal": ("REAL", float),
    "path_length_m": ("REAL", float),
    "steps": ("INTEGER", int),
    "shortest_m": ("REAL", float),
    "shortest_geodesic_m": ("REAL", float),
    "end_reason": ("TEXT", str),
    "wall_s": ("REAL", float),
    "anchor": ("TEXT", str),
    "bytes_up": ("INTEGER", int),
    "bytes_down": ("INTEGER", int),
    "localizations": ("INTEGER", int),
    "novel_answers": ("INTEGER", int),
    "transfer_failed": ("INTEGER", bool),
    "teacher_map_error_m": ("REAL", float),
    "merged_map_error_m": ("REAL", float),
    "first_top_error_m": ("REAL", float),
}
_RECORD_KEYS = {"target_id", "scenario", "method", "seed", "p_e", "localizer"}
_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    run INTEGER PRIMARY KEY AUTOINCREMENT,
    started_utc TEXT NOT NULL,
    code_version TEXT NOT NULL,
    executor TEXT NOT NULL,
    workers INTEGER NOT NULL,
    tasks_todo INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS episodes (
    scene TEXT NOT NULL,
    scenario TEXT NOT NULL,
    method TEXT NOT NULL,
    p_e REAL NOT NULL,
    localizer TEXT NOT NULL,
    target INTEGER NOT NULL,
    seed INTEGER NOT NULL,
    {", ".join(f"{c} {t}" for c, (t, _) in _VALUE_COLUMNS.items())},
    extra TEXT,
    run INTEGER NOT NULL REFERENCES runs(run),
    PRIMARY KEY ({", ".join(_KEY_COLUMNS)})
);
"""


def code_version() -> str:
    """``git describe --always --dirty`` of the source tree when this package is a tracked
    file of a git checkout (an editable install), else ``connav VERSION``."""
    here = Path(__file__).resolve().parent
    try:
        # An installed copy inside some other repository (a venv in a checkout) is not it.
        tracked = subprocess.run(
            ["git", "ls-files", "--error-unmatch", "__init__.py"],
            cwd=here,
            capture_output=True,
            timeout=10,
        )
        if tracked.returncode == 0:
            out = subprocess.run(
                ["git", "describe", "--always", "--dirty"],
                cwd=here,
                capture_output=True,
                text=True,
                timeout=10,
            )
            if out.returncode == 0 and out.stdout.strip():
                return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return f"connav {_package_version()}"


def _package_version() -> str:
    try:
        return importlib.metadata.version("connav")
    except importlib.metadata.PackageNotFoundError:
        from connav import __version__

        return __version__


def _connect(db: Path) -> sqlite3.Connection:
    conn = sqlite3.connect(db, timeout=30.0, isolation_level=None)  # explicit transactions
    conn.execute("PRAGMA foreign_keys = ON")
    return conn


def _tables(conn: sqlite3.Connection) -> set[str]:
    return {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}


def _read_meta(conn: sqlite3.Connection, db: Path) -> dict[str, str]:
    tables = _tables(conn)
    if not tables:
        return {}
    if not {"meta", "runs", "episodes"} <= tables:
        raise ConnavError(f"{db} is not a connav results database (tables: {sorted(tables)})")
    meta = dict(conn.execute("SELECT key, value FROM meta").fetchall())
    if meta.get("format") != "connav-sweep":
        raise ConnavError(f"{db} is not a connav results database (no format in its meta)")
    if meta.get("schema_version") != str(SCHEMA_VERSION):
        raise ConnavError(
            f"{db} has schema version {meta.get('schema_version')}, this connav writes "
            f"{SCHEMA_VERSION}; choose another --db"
        )
    return meta


def _first_difference(a: dict[str, Any], b: dict[str, Any]) -> str | None:
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            if isinstance(a.get(k), dict) and isinstance(b.get(k), dict):
                sub = _first_difference(a[k], b[k])
                return f"{k}.{sub}" if sub else k
            return k
    return None


class ResultStore:
    """The results database of one sweep (see the module docstring for the rules)."""

    def __init__(self, db: Path, conn: sqlite3.Connection, run: int) -> None:
        self.db = db
        self.conn = conn
        self.run = run

    @staticmethod
    def check(db: Path, cfg: SweepConfig, resume: bool) -> set[tuple[Any, ...]]:
        """Apply the resume rule without writing anything; the keys already stored."""
        if db.exists() and not db.is_file():
            raise ConnavError(f"--db {db} is not a file")
        if not db.exists():
            return set()
        try:
            # Read-write but only read: a read-only handle could not roll back the journal
            # that a sweep killed inside a commit leaves.
            conn = sqlite3.connect(db, timeout=30.0)
        except sqlite3.Error as exc:
            raise ConnavError(f"cannot open {db}: {exc}") from exc
        try:
            meta = _read_meta(conn, db)
            if not meta:
                return set()
            n = conn.execute("SELECT COUNT(*) FROM episodes").fetchone()[0]
            if n == 0:
                return set()
            if not resume:
                raise ConnavError(
                    f"{db} already holds {n} episodes; pass --resume to continue that sweep, "
                    "or choose another --db"
                )
            stored = yaml.safe_load(meta.get("config", "")) or {}
            diff = _first_difference(stored, sweep_to_dict(cfg))
            if diff is not None:
                raise ConnavError(
                    f"{db} holds a sweep of another config (field '{diff}' differs); "
                    "--resume needs the same config, or choose another --db"
                )
            return {
                tuple(r) for r in conn.execute(f"SELECT {', '.join(_KEY_COLUMNS)} FROM episodes")
            }
        except sqlite3.DatabaseError as exc:
            raise ConnavError(f"{db} is not a connav results database: {exc}") from exc
        finally:
            conn.close()

    @classmethod
    def open(
        cls, db: Path, cfg: SweepConfig, executor: str, workers: int, todo: int
    ) -> ResultStore:
        """Create or open the database (after :meth:`check`) and record this run."""
        db.parent.mkdir(parents=True, exist_ok=True)
        conn = _connect(db)
        try:
            now = datetime.now(UTC).isoformat(timespec="seconds")
            version = code_version()
            conn.execute("BEGIN IMMEDIATE")
            for stmt in _SCHEMA.split(";"):
                if stmt.strip():
                    conn.execute(stmt)
            (n,) = conn.execute("SELECT COUNT(*) FROM episodes").fetchone()
            if n == 0:  # a new (or still empty) store takes this config
                meta = {
                    "format": "connav-sweep",
                    "schema_version": str(SCHEMA_VERSION),
                    "config": dump_sweep_config(cfg),
                    "code_version": version,
                    "package_version": _package_version(),
                    "created_utc": now,
                }
                conn.execute("DELETE FROM meta")
                conn.executemany("INSERT INTO meta (key, value) VALUES (?, ?)", meta.items())
            cur = conn.execute(
                "INSERT INTO runs (started_utc, code_version, executor, workers, tasks_todo) "
                "VALUES (?, ?, ?, ?, ?)",
                (now, version, executor, workers, todo),
            )
            conn.execute("COMMIT")
        except sqlite3.Error as exc:
            conn.close()
            raise ConnavError(f"cannot write {db}: {exc}") from exc
        except BaseException:
            conn.close()
            raise
        assert cur.lastrowid is not None
        return cls(db, conn, cur.lastrowid)

    def insert(self, task: Task, row: dict[str, Any]) -> None:
        """One episode in its own transaction."""
        for name, want in (
            ("target_id", task.target),
            ("scenario", task.scenario),
            ("method", task.method),
            ("seed", task.seed),
            ("p_e", task.p_e),
            ("localizer", task.localizer),
        ):
            if row.get(name) != want:  # the worker ran another episode than asked: a bug
                raise ConnavError(f"episode {task} came back with {name}={row.get(name)!r}")
        extra = {k: v for k, v in row.items() if k not in _VALUE_COLUMNS and k not in _RECORD_KEYS}
        cols = [*_KEY_COLUMNS, *_VALUE_COLUMNS, "extra", "run"]
        values = [
            *task.key(),
            *(row.get(c) for c in _VALUE_COLUMNS),
            json.dumps(extra, sort_keys=True) if extra else None,
            self.run,
        ]
        sql = f"INSERT INTO episodes ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})"
        try:
            self.conn.execute("BEGIN IMMEDIATE")
            self.conn.execute(sql, values)
            self.conn.execute("COMMIT")
        except sqlite3.IntegrityError as exc:
            self.conn.execute("ROLLBACK")
            raise ConnavError(
                f"episode {task.key()} is in {self.db} already (is another sweep writing it?)"
            ) from exc
        except sqlite3.Error as exc:
            if self.conn.in_transaction:
                self.conn.execute("ROLLBACK")
            raise ConnavError(f"cannot write {self.db}: {exc}") from exc

    def close(self) -> None:
        self.conn.close()


def _open_existing(db: str | Path) -> tuple[Path, sqlite3.Connection, dict[str, str]]:
    p = Path(db)
    if not p.is_file():
        raise ConnavError(f"results database not found: {p}")
    conn = sqlite3.connect(p, timeout=30.0)  # only reads (see ResultStore.check)
    try:
        meta = _read_meta(conn, p)
    except sqlite3.DatabaseError as exc:
        conn.close()
        raise ConnavError(f"{p} is not a connav results database: {exc}") from exc
    except BaseException:
        conn.close()
        raise
    if not meta:
        conn.close()
        raise ConnavError(f"{p} is not a connav results database (it is empty)")
    return p, conn, meta


def load_meta(db: str | Path) -> dict[str, str]:
    """The ``meta`` table of a results database (``config`` is YAML text)."""
    _, conn, meta = _open_existing(db)
    conn.close()
    return meta


def load_rows(db: str | Path) -> list[dict[str, Any]]:
    """Every episode of a results database, in key order, shaped as
    ``EpisodeOutcome.record()`` (``target_id``, None for the key sentinels, booleans, the
    ``extra`` fields) plus ``scene`` and ``run``."""
    _, conn, _ = _open_existing(db)
    try:
        conn.row_factory = sqlite3.Row
        rows = conn.execute(f"SELECT * FROM episodes ORDER BY {', '.join(_KEY_COLUMNS)}").fetchall()
    finally:
        conn.close()
    out = []
    for r in rows:
        d: dict[str, Any] = {
            "scene": r["scene"],
            "target_id": r["target"],
            "scenario": r["scenario"],
            "method": r["method"],
            "seed": r["seed"],
            "p_e": None if r["p_e"] == NO_P_E else r["p_e"],
            "localizer": r["localizer"] or None,
        }
        for c, (_, kind) in _VALUE_COLUMNS.items():
            v = r[c]
            d[c] = None if v is None else kind(v)
        if r["extra"]:
            d.update(json.loads(r["extra"]))
        d["run"] = r["run"]
        out.append(d)
    return out


# --------------------------------------------------------------------------- workers


@dataclass(frozen=True)
class _Settings:
    """What every episode of a sweep shares besides its task."""

    agent: AgentConfig
    anchor: str
    teacher_camera_px: int
    teacher: RemoteTeacher | None = None
    hypotheses: int = 5


def _settings(cfg: SweepConfig) -> _Settings:
    return _Settings(
        cfg.agent, cfg.anchor, cfg.teacher_camera_px, remote_teacher(cfg), cfg.hypotheses
    )


class _Worker:
    """One worker's episode runners, one per scene, built on first use. ``scenes`` maps a
    scene key to a ``Scene``, a folder (str) or a Ray object reference of a ``Scene``."""

    def __init__(self, scenes: dict[str, Any], settings: _Settings) -> None:
        self.scenes = scenes
        self.settings = settings
        self.runners: dict[str, Any] = {}
        self.group: tuple[str, str, int, int] | None = None

    def runner(self, key: str) -> Any:
        """The :class:`~connav.eval.episode.EpisodeRunner` of scene ``key``."""
        from connav.eval.episode import EpisodeRunner

        if key not in self.runners:
            src = self.scenes[key]
            if isinstance(src, Scene):
                scene = src
            elif isinstance(src, str):
                scene = Scene.load(src)
            else:
                import ray

                scene = ray.get(src)
            self.runners[key] = EpisodeRunner(scene, view_cache=True)
        return self.runners[key]

    def run(self, task: Task) -> dict[str, Any]:
        row: dict[str, Any] = self.outcome(task).record()
        return row

    def outcome(self, task: Task) -> Any:
        """The :class:`~connav.eval.episode.EpisodeOutcome` of one task."""
        group = _group_of(task)
        if self.group is not None and group != self.group and self.group[0] in self.runners:
            # The previous group's teacher side is not needed again (groups are contiguous).
            self.runners[self.group[0]].forget_teachers()
        self.group = group
        runner = self.runner(task.scene)
        transfer = None
        if task.localizer is not None:
            transfer = TransferConfig(
                localizer=task.localizer,
                p_error=task.p_e or 0.0,
                anchor=self.settings.anchor,
                teacher_camera_px=self.settings.teacher_camera_px,
                hypotheses=self.settings.hypotheses,
            )
        return runner.run(
            task.target,
            task.scenario,
            task.method,
            task.seed,
            agent=self.settings.agent,
            transfer=transfer,
            teacher=self.settings.teacher,
        )


def episode_worker(cfg: SweepConfig, scenes: dict[str, Any]) -> _Worker:
    """A worker that runs the tasks of ``cfg`` in this process (``scenes``: key → Scene or
    folder), e.g. to re-run an episode of a store for its picture."""
    return _Worker(scenes, _settings(cfg))


@contextmanager
def _one_torch_thread() -> Iterator[None]:
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)  # the workers' setting: same float sums, same rows
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _fail_message(task: Task, exc: BaseException) -> str:
    cause = getattr(exc, "cause", None) or exc  # a Ray task error wraps the worker's
    text = " ".join(str(cause).split()) or type(cause).__name__
    return f"episode {task.key()} failed: {type(cause).__name__}: {text}"


OnRow = Callable[[Task, dict[str, Any]], None]


def _run_serial(
    groups: list[list[Task]], scenes: dict[str, Any], settings: _Settings, on_row: OnRow
) -> None:
    worker = _Worker(scenes, settings)
    with _one_torch_thread():
        for group in groups:
            for task in group:
                try:
                    row = worker.run(task)
                except Exception as exc:
                    raise ConnavError(_fail_message(task, exc)) from exc
                on_row(task, row)


_PROC_WORKER: _Worker | None = None
_PROC_QUEUE: Any = None


def _die_with_parent(parent_pid: int) -> None:
    """End this worker when the sweep's process ends, even by SIGKILL (Linux's
    ``PR_SET_PDEATHSIG``), instead of running on alone; elsewhere a worker ends when it next
    finds its pipe closed."""
    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
    if os.getppid() != parent_pid:  # the parent died before the call
        os._exit(1)


def _proc_init(q: Any, folders: dict[str, str], settings: _Settings, parent_pid: int) -> None:
    global _PROC_WORKER, _PROC_QUEUE
    import torch

    _die_with_parent(parent_pid)

    torch.set_num_threads(1)  # one core per worker process
    _PROC_QUEUE = q
    _PROC_WORKER = _Worker(dict(folders), settings)


def _proc_group(index: int, group: list[Task]) -> None:
    # Rows go back one by one on the queue, so the parent commits each as it finishes;
    # "done" follows a group's rows on the same queue (one feeder per process keeps order).
    assert _PROC_WORKER is not None
    for task in group:
        try:
            row = _PROC_WORKER.run(task)
        except Exception as exc:
            _PROC_QUEUE.put(("error", index, task, _fail_message(task, exc)))
            return
        _PROC_QUEUE.put(("row", index, task, row))
    _PROC_QUEUE.put(("done", index, None, None))


def _run_process(
    groups: list[list[Task]],
    folders: dict[str, str],
    settings: _Settings,
    workers: int,
    on_row: OnRow,
) -> None:
    from concurrent.futures import ProcessPoolExecutor

    # spawn: a worker starts clean (no forked embree/torch thread pools of the parent).
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    pool = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=ctx,
        initializer=_proc_init,
        initargs=(q, folders, settings, os.getpid()),
    )
    error: str | None = None
    clean = False  # no exception on the way out: the rows still to come may be committed
    futures = [pool.submit(_proc_group, i, g) for i, g in enumerate(groups)]
    try:
        pending = len(groups)
        while pending and error is None:
            try:
                kind, _, task, payload = q.get(timeout=0.5)
            except queue_mod.Empty:
                for f in futures:
                    if f.done() and f.exception() is not None:
                        raise ConnavError(
                            f"a worker process died ({f.exception()}); out of memory, or a "
                            "script that calls run_sweep without an "
                            "`if __name__ == '__main__':` guard?"
                        ) from None
                continue
            if kind == "row":
                on_row(task, payload)
            elif kind == "done":
                pending -= 1
            else:
                error = payload
        clean = True
    finally:
        for f in futures:
            f.cancel()  # the groups not started (shutdown(wait=False) would forget the workers)
        # Read on while the running groups finish: a worker cannot exit with rows still in
        # its pipe, and after an episode's error the others' rows are worth keeping.
        while True:
            try:
                kind, _, task, payload = q.get(timeout=0.2)
            except queue_mod.Empty:
                if all(f.done() for f in futures):
                    break
                continue
            if kind == "row" and clean:
                on_row(task, payload)
        pool.shutdown(wait=True)
        q.close()
    if error is not None:
        raise ConnavError(error)


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConnavError("the ray executor needs Ray: pip install 'connav[ray]'") from None
    return ray


class _RayWorker(_Worker):
    """A Ray actor's state: ``_Worker`` with one torch thread."""

    def __init__(self, scenes: dict[str, Any], settings: _Settings) -> None:
        import torch

        torch.set_num_threads(1)
        super().__init__(scenes, settings)


def _run_ray(
    groups: list[list[Task]],
    scenes: dict[str, Scene],
    settings: _Settings,
    workers: int | None,
    address: str | None,
    on_row: OnRow,
) -> None:
    ray = _import_ray()
    started = not ray.is_initialized()
    if started:
        try:
            if address:
                ray.init(address=address, logging_level="WARNING")
            else:
                ray.init(
                    num_cpus=workers or os.cpu_count() or 1,
                    include_dashboard=False,
                    logging_level="WARNING",
                    # A local cluster serves this machine only: keep its sockets on loopback.
                    _node_ip_address="127.0.0.1",
                )
        except Exception as exc:
            raise ConnavError(f"cannot start or reach Ray: {' '.join(str(exc).split())}") from exc
    actors: list[Any] = []
    try:
        n = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        n = max(1, min(n, len(groups)))
        # The scenes travel through the object store: a cluster's nodes need no shared disk.
        refs = {k: ray.put(s) for k, s in scenes.items()}
        actor_cls = ray.remote(num_cpus=1)(_RayWorker)
        actors = [actor_cls.remote(refs, settings) for _ in range(n)]
        todo = iter(groups)
        in_flight: dict[Any, tuple[int, Task]] = {}
        outstanding = [0] * n

        def feed(a: int) -> None:
            # Calls from one caller run in order on an actor: a group stays together.
            group = next(todo, None)
            if group is None:
                return
            for task in group:
                in_flight[actors[a].run.remote(task)] = (a, task)
            outstanding[a] += len(group)

        for a in range(n):
            feed(a)
        while in_flight:
            ready, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in ready:
                a, task = in_flight.pop(ref)
                try:
                    row = ray.get(ref)
                except Exception as exc:
                    raise ConnavError(_fail_message(task, exc)) from exc
                on_row(task, row)
                outstanding[a] -= 1
                if outstanding[a] == 0:
                    feed(a)
    finally:
        for actor in actors:
            ray.kill(actor)
        if started:
            ray.shutdown()


# --------------------------------------------------------------------------- sweep


@dataclass(frozen=True)
class SweepSummary:
    """What a sweep did: ``tasks`` in its grid, ``skipped`` (already in the database),
    ``ran`` now, in ``wall_s`` [s]."""

    db: Path
    tasks: int
    skipped: int
    ran: int
    wall_s: float


def run_sweep(
    cfg: SweepConfig,
    db: str | Path,
    executor: str = "serial",
    workers: int | None = None,
    address: str | None = None,
    resume: bool = False,
    progress: bool = True,
) -> SweepSummary:
    """Run every task of ``cfg`` not yet in ``db`` with ``executor``; each finished episode
    is committed on its own. ``workers``: processes (``process``, default all cores) or
    actors (``ray``, default the cluster's CPUs); ``address``: a Ray cluster to join
    (default: start a local one with ``workers`` CPUs, shut down at the end).

    ``process`` starts its workers with ``spawn`` (clean interpreters, no forked thread
    pools), so a script that calls this needs the usual ``if __name__ == "__main__":``
    guard. Ray workers must import the same connav (a cluster: installed on every node);
    the scenes reach them through Ray's object store. Raises ``ConnavError`` for a refused
    config or database (nothing written) and for a failed episode (the rows committed
    before it stay; ``resume=True`` goes on from them)."""
    t0 = time.perf_counter()
    dbp = Path(db)
    if executor not in EXECUTORS:
        raise ConnavError(f"unknown executor {executor!r} (known: {', '.join(EXECUTORS)})")
    if workers is not None and workers < 1:
        raise ConnavError(f"--workers must be >= 1, got {workers}")
    if executor == "serial" and workers not in (None, 1):
        raise ConnavError("--workers applies to the process and ray executors")
    if address is not None and executor != "ray":
        raise ConnavError("--address applies to the ray executor")
    if executor == "ray":
        _import_ray()
    plans, tasks = resolve(cfg)
    done = ResultStore.check(dbp, cfg, resume)
    todo = [t for t in tasks if t.key() not in done]
    skipped = len(tasks) - len(todo)
    groups = group_tasks(todo)
    n_workers = 1 if executor == "serial" else workers or os.cpu_count() or 1
    # Everything is checked: from here on files are written.
    for p in plans:
        if p.generated:
            p.scene.save(p.folder)
            p.scene = Scene.load(p.folder)  # what every executor runs on
            p.generated = False
    store = ResultStore.open(dbp, cfg, executor, n_workers, len(todo))
    from tqdm import tqdm

    bar = tqdm(
        total=len(tasks),
        initial=skipped,
        unit="ep",
        desc="sweep",
        file=sys.stderr,
        disable=not progress,
        dynamic_ncols=True,
        smoothing=0.05,
    )
    ran = 0

    def on_row(task: Task, row: dict[str, Any]) -> None:
        nonlocal ran
        store.insert(task, row)
        ran += 1
        bar.update(1)

    settings = _settings(cfg)
    try:
        if groups:
            if executor == "serial":
                _run_serial(groups, {p.key: p.scene for p in plans}, settings, on_row)
            elif executor == "process":
                n = max(1, min(n_workers, len(groups)))
                folders = {p.key: str(p.folder) for p in plans}
                _run_process(groups, folders, settings, n, on_row)
            else:
                _run_ray(
                    groups, {p.key: p.scene for p in plans}, settings, workers, address, on_row
                )
    finally:
        bar.close()
        store.close()
    return SweepSummary(dbp, len(tasks), skipped, ran, time.perf_counter() - t0)
