"""Many episodes of one scene, on a process pool, into a JSON-lines file.

A first step towards the sweeps of the experiment issue: every worker loads the scene once;
rows come back in a fixed order (target, scenario, method), whatever the number of workers.
Finished rows go to ``OUT.partial`` as they arrive; a rerun of the same batch skips them.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from connav.fileio import atomic_write_many

_RUNNER: Any = None


def _init(scene_dir: str) -> None:
    global _RUNNER
    import torch

    from connav.eval.episode import EpisodeRunner
    from connav.world.scene import Scene

    torch.set_num_threads(1)  # one core per worker process
    _RUNNER = EpisodeRunner(Scene.load(scene_dir))


# (target, scenario, method, seed, P^E, localizer, anchor); the last three are None but for
# proposed (P^E and anchor: with the synthetic localiser only).
Task = tuple[int, str, str, int, float | None, str | None, str | None]


def _one(task: Task) -> dict[str, Any]:
    from connav.eval.episode import TransferConfig

    target, scenario, method, seed, p_e, localizer, anchor = task
    transfer = None
    if localizer is not None:
        transfer = TransferConfig(localizer=localizer, p_error=p_e or 0.0, anchor=anchor or "view")
    return _RUNNER.run(target, scenario, method, seed, transfer=transfer).record()


def _key(r: dict[str, Any]) -> Task:
    return (
        r["target_id"],
        r["scenario"],
        r["method"],
        r["seed"],
        r.get("p_e"),
        r.get("localizer"),
        r.get("anchor"),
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
    pes: list[float | None] = list(p_errors) if p_errors is not None else [0.0]
    variants: list[tuple[float | None, str | None, str | None]] = (
        [(pe, "synthetic", anchor) for pe in pes]
        if localizer == "synthetic"
        else [(None, localizer, None)]
    )
    tasks: list[Task] = [
        (t, s, m, seed, pe, loc, anc)
        for t in target_ids
        for s in scenarios
        for m in methods
        for pe, loc, anc in (variants if m == "proposed" else [(None, None, None)])
    ]
    n = workers or os.cpu_count() or 1
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".partial")  # rows so far: a rerun resumes from them
    done: dict[Task, dict[str, Any]] = {}
    if partial.exists():
        for line in partial.read_text().splitlines():
            try:
                r = json.loads(line)
                done[_key(r)] = r
            except (json.JSONDecodeError, KeyError, TypeError):
                continue  # a line cut short by a kill: run that episode again
    todo = [t for t in tasks if t not in done]
    with partial.open("w") as fh:
        for r in done.values():
            fh.write(json.dumps(r, sort_keys=True) + "\n")
        fh.flush()
        pool = None
        if n == 1 or len(todo) <= 1:
            if todo:
                _init(str(scene_dir))
            results: Any = map(_one, todo)
        else:
            pool = ProcessPoolExecutor(n, initializer=_init, initargs=(str(scene_dir),))
            results = pool.map(_one, todo, chunksize=1)
        try:
            for task, row in zip(todo, results):
                done[task] = row
                fh.write(json.dumps(row, sort_keys=True) + "\n")
                fh.flush()
        finally:
            if pool is not None:
                pool.shutdown(cancel_futures=True)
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
