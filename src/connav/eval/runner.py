"""Sweeps: the experiment's grid of episodes, run serially, on a process pool or on Ray, into a
SQLite results store.

A sweep is a grid ``scenes × scenarios × targets × seeds × methods (× P^E)``; ``proposed``
with the ``synthetic`` localiser runs once per P^E of ``p_errors``, with ``learned`` once
(P^E is then whatever the learned localiser does, and the row has no P^E). ``SweepConfig()``
is the paper's experiment grid (``preset("search")``): house 0, both scenarios, its first 100
targets, ``proposed`` at P^E ∈ {0, 0.2, 0.4, 0.6, 0.8, 1.0}, ``wo_merge`` and ``frontier``,
seed 0: 2 × 100 × 8 = 1,600 episodes, run by the default (detector-aware) student;
``preset("paper")`` is the same grid with the paper's student.

The parts live in :mod:`connav.eval.sweep`, one module per concern, with each part's
decisions in its docstring: ``config`` (the grid, presets, validation, a remote teacher),
``tasks`` (scenes, task order and groups), ``store`` (the SQLite results file, commits,
the resume rule) and ``executors`` (workers, identical rows whatever the executor). This
module runs a sweep (:func:`run_sweep`) and re-exports the public names, so
``from connav.eval.runner import run_sweep, load_rows, SweepConfig, preset`` keeps working.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from connav.eval.sweep.config import (
    PRESETS,
    SweepConfig,
    dump_sweep_config,
    load_sweep_config,
    preset,
    remote_teacher,
    sweep_from_dict,
    sweep_to_dict,
    validate,
)
from connav.eval.sweep.executors import (
    EXECUTORS,
    OnRow,
    _Worker,
    check_executor,
    episode_worker,
    run_groups,
    settings_of,
)
from connav.eval.sweep.store import (
    SCHEMA_VERSION,
    ResultStore,
    code_version,
    load_meta,
    load_rows,
)
from connav.eval.sweep.tasks import (
    NO_LOCALIZER,
    NO_P_E,
    ScenePlan,
    Task,
    expand_tasks,
    group_tasks,
    resolve,
)
from connav.world.scene import Scene

__all__ = [
    "EXECUTORS",
    "NO_LOCALIZER",
    "NO_P_E",
    "PRESETS",
    "SCHEMA_VERSION",
    "OnRow",
    "ResultStore",
    "ScenePlan",
    "SweepConfig",
    "SweepSummary",
    "Task",
    "_Worker",
    "code_version",
    "dump_sweep_config",
    "episode_worker",
    "expand_tasks",
    "group_tasks",
    "load_meta",
    "load_rows",
    "load_sweep_config",
    "preset",
    "remote_teacher",
    "resolve",
    "run_sweep",
    "sweep_from_dict",
    "sweep_to_dict",
    "validate",
]


@dataclass(frozen=True)
class SweepSummary:
    """What a sweep did: ``tasks`` in its grid, ``skipped`` (already in the database),
    ``ran`` now, in ``wall_s`` [s]; ``undetectable``: the grid's targets left out because
    no traversable cell can detect them (marked by ``connav scene import``)."""

    db: Path
    tasks: int
    skipped: int
    ran: int
    wall_s: float
    undetectable: int = 0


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
    check_executor(executor, workers, address)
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

    try:
        run_groups(executor, groups, plans, settings_of(cfg), workers, address, on_row)
    finally:
        bar.close()
        store.close()
    lost = sum(len(p.undetectable) for p in plans)
    return SweepSummary(dbp, len(tasks), skipped, ran, time.perf_counter() - t0, lost)
