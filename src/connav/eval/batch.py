"""``connav episode batch``: a sweep of one scene and one seed, written as JSON lines.

The same code as ``connav sweep`` (:mod:`connav.eval.runner`): the grid is a
:class:`~connav.eval.sweep.config.SweepConfig`, validated, expanded and run by the sweep's
executors (serial with one worker, else a process pool), so its rows are the rows a sweep of
that config stores. Two things differ, kept for the scripts that read it: the rows come in a
fixed order (target, scenario, method, P^E) into ``OUT`` as JSON lines, and finished rows go
to ``OUT.partial`` as they arrive, from which a rerun of the same batch resumes.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from connav.eval.sweep.config import SweepConfig
from connav.eval.sweep.executors import run_groups, settings_of
from connav.eval.sweep.tasks import Task, group_tasks, resolve
from connav.fileio import atomic_write_many


def _task_of(scene: str, r: dict[str, Any]) -> Task:
    """The sweep task that gave row ``r`` (a row carries its whole key)."""
    return Task(
        scene,
        r["scenario"],
        r["target_id"],
        r["seed"],
        r["method"],
        r.get("p_e"),
        r.get("localizer"),
    )


def batch_config(
    scene_dir: Path,
    target_ids: list[int],
    scenarios: list[str],
    methods: list[str],
    seed: int,
    p_errors: list[float] | None = None,
    localizer: str = "synthetic",
    anchor: str = "view",
) -> SweepConfig:
    """The sweep of a batch: one scene, one seed, these targets (``p_errors`` default
    ``[0.0]``; ``anchor`` applies to the synthetic localiser only)."""
    return SweepConfig(
        scenes=(str(scene_dir),),
        scenarios=tuple(scenarios),
        methods=tuple(methods),
        p_errors=tuple(p_errors) if p_errors is not None else (0.0,),
        localizer=localizer,
        anchor=anchor if localizer == "synthetic" else "view",
        targets=tuple(target_ids),
        seeds=(seed,),
    )


def run_batch(
    scene_dir: Path,
    target_ids: list[int],
    scenarios: list[str],
    methods: list[str],
    seed: int,
    out: Path,
    workers: int | None = None,
    p_errors: list[float] | None = None,
    localizer: str = "synthetic",
    anchor: str = "view",
) -> list[dict[str, Any]]:
    """Every (target, scenario, method) episode; ``proposed`` with the ``synthetic``
    localiser runs once per P^E of ``p_errors`` (default ``[0.0]``), with ``learned`` once."""
    cfg = batch_config(scene_dir, target_ids, scenarios, methods, seed, p_errors, localizer, anchor)
    plans, tasks = resolve(cfg)
    # The batch's order: by target first (stable, so scenario, method and P^E follow).
    position = {t: i for i, t in enumerate(target_ids)}
    tasks.sort(key=lambda t: position[t.target])
    n = workers or os.cpu_count() or 1
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".partial")  # rows so far: a rerun resumes from them
    wanted = set(tasks)
    done: dict[Task, dict[str, Any]] = {}
    if partial.exists():
        for line in partial.read_text().splitlines():
            try:
                r = json.loads(line)
                task = _task_of(str(scene_dir), r)
            except (json.JSONDecodeError, KeyError, TypeError):
                continue  # a line cut short by a kill: run that episode again
            if task in wanted:
                done[task] = r
    todo = [t for t in tasks if t not in done]
    with partial.open("w") as fh:
        for r in done.values():
            fh.write(json.dumps(r, sort_keys=True) + "\n")
        fh.flush()

        def on_row(task: Task, row: dict[str, Any]) -> None:
            done[task] = row
            fh.write(json.dumps(row, sort_keys=True) + "\n")
            fh.flush()

        groups = group_tasks(todo)
        executor = "serial" if n == 1 or len(groups) <= 1 else "process"
        run_groups(executor, groups, plans, settings_of(cfg), n, None, on_row)
    rows = [done[t] for t in tasks]
    text = "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows)
    atomic_write_many({out: text.encode()})
    partial.unlink()
    return rows


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Success rate, mean SPL and bytes per (scenario, method, localizer, P^E)."""
    groups: dict[tuple[str, str, str, float], list[dict[str, Any]]] = {}
    for r in rows:
        pe = r.get("p_e")
        key = (r["scenario"], r["method"], r.get("localizer") or "", -1.0 if pe is None else pe)
        groups.setdefault(key, []).append(r)
    out = []
    for (scenario, method, loc, pe), rs in sorted(groups.items()):
        out.append(
            {
                "scenario": scenario,
                "method": method,
                "localizer": loc or None,
                "p_e": None if pe < 0 else pe,
                "episodes": len(rs),
                "success": sum(r["success"] for r in rs) / len(rs),
                "spl": sum(r["spl"] for r in rs) / len(rs),
                "spl_geodesic": sum(r["spl_geodesic"] for r in rs) / len(rs),
                "soft_spl": sum(r["soft_spl"] for r in rs) / len(rs),
                "mean_wall_s": sum(r["wall_s"] for r in rs) / len(rs),
                "bytes_per_episode": sum(r.get("bytes_up", 0) + r.get("bytes_down", 0) for r in rs)
                / len(rs),
                "bytes_down_per_episode": sum(r.get("bytes_down", 0) for r in rs) / len(rs),
            }
        )
    return out
