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


def _one(task: tuple[int, str, str, int]) -> dict[str, Any]:
    target, scenario, method, seed = task
    return _RUNNER.run(target, scenario, method, seed).record()


def run_batch(
    scene_dir: Path,
    target_ids: list[int],
    scenarios: list[str],
    methods: list[str],
    seed: int,
    out: Path,
    workers: int | None = None,
) -> list[dict[str, Any]]:
    tasks = [(t, s, m, seed) for t in target_ids for s in scenarios for m in methods]
    n = workers or os.cpu_count() or 1
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".partial")  # rows so far: a rerun resumes from them
    done: dict[tuple[int, str, str, int], dict[str, Any]] = {}
    if partial.exists():
        for line in partial.read_text().splitlines():
            try:
                r = json.loads(line)
                done[(r["target_id"], r["scenario"], r["method"], r["seed"])] = r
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
    """Success rate and mean SPL per (scenario, method)."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["method"]), []).append(r)
    out = []
    for (scenario, method), rs in sorted(groups.items()):
        out.append(
            {
                "scenario": scenario,
                "method": method,
                "episodes": len(rs),
                "success": sum(r["success"] for r in rs) / len(rs),
                "spl": sum(r["spl"] for r in rs) / len(rs),
                "spl_geodesic": sum(r["spl_geodesic"] for r in rs) / len(rs),
                "soft_spl": sum(r["soft_spl"] for r in rs) / len(rs),
                "mean_wall_s": sum(r["wall_s"] for r in rs) / len(rs),
            }
        )
    return out
