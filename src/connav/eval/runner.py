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

import dataclasses
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from connav.errors import ConnavError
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
    _first_difference,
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
    group_of,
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
    "run_sweeps",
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
    return run_sweeps([(cfg, db)], executor, workers, address, resume, progress)[0]


# What the sweeps that run_sweeps runs together may differ in (the rest is the shared grid).
_OWN_FIELDS = ("methods", "p_errors", "answer_form")


def run_sweeps(
    sweeps: Sequence[tuple[SweepConfig, str | Path]],
    executor: str = "serial",
    workers: int | None = None,
    address: str | None = None,
    resume: bool = False,
    progress: bool = True,
) -> list[SweepSummary]:
    """Several sweeps of one grid run together, each into its own database, as
    :func:`run_sweep` runs each (the same checks first, the same rows): sweeps that differ
    only in ``methods``, ``p_errors`` and ``answer_form`` — e.g. one per answer form, since
    a store holds one form — so one worker runs every sweep's episodes of a (scene,
    scenario, target, seed) in one go and its teacher side is built once for all of them.
    An episode that several sweeps share (the same task: e.g. ``wo_merge`` in each) runs
    once and its row goes to each of their databases. Every config and database is checked
    before anything is written; one summary per sweep, in order."""
    t0 = time.perf_counter()
    if not sweeps:
        raise ConnavError("no sweeps to run")
    check_executor(executor, workers, address)
    base = sweeps[0][0]
    paths = [Path(db) for _, db in sweeps]
    for i, (cfg, _) in enumerate(sweeps[1:], start=2):
        same = dataclasses.replace(cfg, **{f: getattr(base, f) for f in _OWN_FIELDS})
        if same != base:
            diff = _first_difference(sweep_to_dict(same), sweep_to_dict(base))
            raise ConnavError(
                f"sweep {i} differs from sweep 1 in field '{diff}'; sweeps run together may "
                f"differ only in {', '.join(_OWN_FIELDS)}"
            )
    for i, path in enumerate(paths):
        if any(path.resolve() == q.resolve() for q in paths[:i]):
            raise ConnavError(f"--db {path} is given to two sweeps")
    resolved = [resolve(cfg) for cfg, _ in sweeps]
    plans = resolved[0][0]
    dones = [ResultStore.check(p, cfg, resume) for (cfg, _), p in zip(sweeps, paths)]
    todos = [[t for t in tasks if t.key() not in done] for (_, tasks), done in zip(resolved, dones)]
    owners: dict[Task, list[int]] = {}  # each task once, with the sweeps whose it is
    by_group: dict[tuple[str, str, int, int], list[Task]] = {}
    for i, todo in enumerate(todos):
        for t in todo:
            if t not in owners:
                owners[t] = []
                by_group.setdefault(group_of(t), []).append(t)
            owners[t].append(i)
    groups = list(by_group.values())
    n_workers = 1 if executor == "serial" else workers or os.cpu_count() or 1
    # Everything is checked: from here on files are written.
    for plan in plans:
        if plan.generated:
            plan.scene.save(plan.folder)
            plan.scene = Scene.load(plan.folder)  # what every executor runs on
            plan.generated = False
    stores: list[ResultStore] = []
    try:
        for (cfg, _), path, todo in zip(sweeps, paths, todos):
            stores.append(ResultStore.open(path, cfg, executor, n_workers, len(todo)))
    except BaseException:
        for store in stores:
            store.close()
        raise
    from tqdm import tqdm

    skipped = sum(len(tasks) - len(todo) for (_, tasks), todo in zip(resolved, todos))
    bar = tqdm(
        total=len(owners) + skipped,
        initial=skipped,
        unit="ep",
        desc="sweep",
        file=sys.stderr,
        disable=not progress,
        dynamic_ncols=True,
        smoothing=0.05,
    )
    ran = [0] * len(sweeps)

    def on_row(task: Task, row: dict[str, Any]) -> None:
        for i in owners[task]:
            stores[i].insert(task, row)
            ran[i] += 1
        bar.update(1)

    try:
        run_groups(executor, groups, plans, settings_of(base), workers, address, on_row)
    finally:
        bar.close()
        for store in stores:
            store.close()
    wall = time.perf_counter() - t0
    return [
        SweepSummary(
            path, len(tasks), len(tasks) - len(todo), n, wall, sum(len(q.undetectable) for q in pl)
        )
        for path, (pl, tasks), todo, n in zip(paths, resolved, todos, ran)
    ]
