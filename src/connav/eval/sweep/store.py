"""A sweep's SQLite results store: its schema, the resume rule, one transaction per
episode, and reading the rows back (:func:`load_rows`, :func:`load_meta`).

* **Schema.** Table ``episodes``, primary key (scene, scenario, method, p_e, localizer,
  target, seed). SQLite treats NULLs as distinct in a key, so the key columns never hold
  NULL: ``p_e = -1`` means "no P^E" (baselines, ``learned``) and ``localizer = ''`` means
  "no localiser" (baselines); :func:`load_rows` turns both back into ``None``. One column
  per field of ``EpisodeOutcome.record()`` (``target_id`` is ``target``); fields that a
  later ``record()`` adds go, as JSON, to ``extra``. ``run`` names the row of table
  ``runs`` (start time, code version, executor) that wrote it. Table ``meta`` holds
  ``config`` (the sweep's YAML), ``code_version`` (``git describe --always --dirty`` of the
  source tree when the package is a tracked git checkout, else ``connav VERSION``),
  ``package_version``, ``created_utc`` and ``schema_version``.
* **Commits.** The parent process alone writes: each finished episode is one ``INSERT``
  in its own transaction, as it arrives (completion order; the key makes order irrelevant).
  A duplicate key is an error, never a replacement.
* **Resume rule.** Without ``resume`` a database that already holds episodes is refused
  whatever its config (so a finished sweep is never extended or mixed by accident); with
  ``resume`` its stored config must equal this one (else refused, naming the first field
  that differs) and the tasks whose key is there are skipped. A database without episodes
  (new, or killed before its first) is (re)initialised with this config either way.
* **One answer form a database.** The key holds no answer form (``SweepConfig.answer_form``):
  a database that holds episodes of one form refuses a sweep of another, resumed or not,
  naming both forms, and an episode row of another form than its config's is never
  inserted. A stored config that names no form is ``sparse`` (every sweep before the forms).
"""

from __future__ import annotations

import importlib.metadata
import json
import sqlite3
import subprocess
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import yaml

from connav.errors import ConnavError
from connav.eval.sweep.config import SweepConfig, dump_sweep_config, sweep_to_dict
from connav.eval.sweep.tasks import NO_P_E, Task

SCHEMA_VERSION = 1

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
    here = Path(__file__).resolve().parents[1]  # connav/eval, as before the split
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

    def __init__(
        self, db: Path, conn: sqlite3.Connection, run: int, answer_form: str = "sparse"
    ) -> None:
        self.db = db
        self.conn = conn
        self.run = run
        self.answer_form = answer_form  # of every proposed row here (SweepConfig.answer_form)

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
            stored = yaml.safe_load(meta.get("config", "")) or {}
            form = stored.get("answer_form", "sparse") if isinstance(stored, dict) else None
            if form != cfg.answer_form:
                raise ConnavError(
                    f"{db} holds {n} episodes of answer_form {form!r}, this sweep asks "
                    f"{cfg.answer_form!r}; the store's key holds no form, so each form needs "
                    "a database of its own: choose another --db"
                )
            if not resume:
                raise ConnavError(
                    f"{db} already holds {n} episodes; pass --resume to continue that sweep, "
                    "or choose another --db"
                )
            if isinstance(stored, dict):  # a field an earlier version did not write: its default
                stored = {**sweep_to_dict(SweepConfig()), **stored}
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
        return cls(db, conn, cur.lastrowid, cfg.answer_form)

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
        form = row.get("answer_form", "sparse")  # a record names only another form
        if form != task.answer_form:
            raise ConnavError(f"episode {task} came back with answer_form={form!r}")
        if task.method == "proposed" and form != self.answer_form:
            raise ConnavError(
                f"{self.db} holds the episodes of answer_form {self.answer_form!r}; episode "
                f"{task.key()} of answer_form {form!r} needs a database of its own"
            )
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
