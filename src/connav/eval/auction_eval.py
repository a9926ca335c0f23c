"""The auction experiment's table: a student with several teachers choosing by auction,
against a random choice, the right teacher (its own, ``oracle``) and no teacher
(``wo_merge``), paired by episode.

Each condition is a list of episode rows (a sweep's store: ``connav.eval.sweep.store``);
the episodes are matched by (scenario, target, seed) and only the episodes every condition
has are compared. Per scenario and condition: the episodes, success, mean SPL with its
percentile-bootstrap 95 % interval, the mean paired SPL differences to ``oracle`` and (for the
auction) to ``random`` with their intervals, how often the own teacher was taken (``chosen_own``: the auction's hit rate), and
the mean bytes up and down per episode.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from connav.errors import ConnavError
from connav.eval.report import bootstrap_ci
from connav.eval.sweep.config import SweepConfig
from connav.eval.sweep.store import load_rows
from connav.fileio import atomic_write_many

CONDITIONS = ("auction", "random", "oracle", "wo_merge")
COLUMNS = (
    "scenario",
    "condition",
    "episodes",
    "success",
    "spl",
    "spl_ci",
    "spl_minus_oracle",
    "diff_ci",
    "auction_minus_random",
    "own_teacher",
    "no_teacher",
    "kb_up",
    "kb_down",
)


def _key(r: Mapping[str, Any]) -> tuple[str, int, int]:
    return (str(r["scenario"]), int(r["target_id"]), int(r["seed"]))


def auction_table(
    rows: Mapping[str, Sequence[Mapping[str, Any]]], seed: int = 0
) -> list[dict[str, Any]]:
    """One summary per (scenario, condition) of ``rows`` (condition → episode rows; it must
    hold ``oracle``), in scenario then :data:`CONDITIONS` order."""
    if "oracle" not in rows:
        raise ConnavError("the auction table needs the 'oracle' rows (the own teacher)")
    unknown = sorted(set(rows) - set(CONDITIONS))
    if unknown:
        raise ConnavError(f"unknown conditions {unknown} (known: {', '.join(CONDITIONS)})")
    by = {c: {_key(r): r for r in rs} for c, rs in rows.items()}
    common = set.intersection(*(set(m) for m in by.values()))
    if not common:
        raise ConnavError("the conditions share no episode (scenario, target, seed)")
    out: list[dict[str, Any]] = []
    for scenario in sorted({k[0] for k in common}):
        keys = sorted(k for k in common if k[0] == scenario)
        oracle = np.array([float(by["oracle"][k]["spl"]) for k in keys])
        rand = np.array([float(by["random"][k]["spl"]) for k in keys]) if "random" in by else None
        for cond in (c for c in CONDITIONS if c in by):
            rs = [by[cond][k] for k in keys]
            spl = np.array([float(r["spl"]) for r in rs])
            rng = np.random.default_rng([seed, len(out)])
            lo, hi = bootstrap_ci(spl.tolist(), rng)
            dlo, dhi = bootstrap_ci((spl - oracle).tolist(), rng)
            vs_random = None
            if cond == "auction" and rand is not None:
                d = spl - rand
                vs_random = (float(d.mean()), *bootstrap_ci(d.tolist(), rng))
            chosen = [r.get("chosen_own") for r in rs if "chosen_own" in r]
            out.append(
                {
                    "scenario": scenario,
                    "condition": cond,
                    "episodes": len(rs),
                    "success": float(np.mean([bool(r["success"]) for r in rs])),
                    "spl": float(spl.mean()),
                    "spl_ci": (lo, hi),
                    "spl_minus_oracle": float((spl - oracle).mean()),
                    "diff_ci": (dlo, dhi),
                    "auction_minus_random": vs_random,
                    "own_teacher": (
                        float(np.mean([c is True for c in chosen])) if chosen else None
                    ),
                    "no_teacher": (float(np.mean([c is None for c in chosen])) if chosen else None),
                    "kb_up": float(np.mean([r["bytes_up"] for r in rs])) / 1000,
                    "kb_down": float(np.mean([r["bytes_down"] for r in rs])) / 1000,
                }
            )
    return out


def auction_markdown(table: Sequence[Mapping[str, Any]]) -> str:
    """The table as markdown (intervals in parentheses, shares in per cent)."""

    def pct(v: float | None) -> str:
        return "—" if v is None else f"{100 * v:.0f} %"

    lines = [
        "| scenario | condition | episodes | success | mean SPL (95 % CI) "
        "| SPL − oracle (95 % CI) | auction − random (95 % CI) | own teacher taken "
        "| none taken | KB up | KB down |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for t in table:
        lo, hi = t["spl_ci"]
        dlo, dhi = t["diff_ci"]
        vr = t["auction_minus_random"]
        vs = "—" if vr is None else f"{vr[0]:+.3f} ({vr[1]:+.3f}…{vr[2]:+.3f})"
        lines.append(
            f"| {t['scenario']} | {t['condition']} | {t['episodes']} | {t['success']:.2f} "
            f"| {t['spl']:.3f} ({lo:.3f}–{hi:.3f}) "
            f"| {t['spl_minus_oracle']:+.3f} ({dlo:+.3f}…{dhi:+.3f}) | {vs} "
            f"| {pct(t['own_teacher'])} | {pct(t['no_teacher'])} "
            f"| {t['kb_up']:.1f} | {t['kb_down']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def experiment_configs(
    scene: str,
    targets: int,
    teachers: int,
    scenarios: tuple[str, ...],
    scene_cache: str = "out/scenes",
) -> dict[str, SweepConfig]:
    """The sweeps of the experiment, by database name: ``auction`` and ``random`` (``proposed``
    with ``teachers`` teachers at P^E 0) and ``single`` (``proposed`` with its own teacher
    alone, the oracle, and ``wo_merge``), all with the default student and synthetic
    localiser."""
    if teachers < 2:
        raise ConnavError(f"--teachers must be >= 2 for an auction, got {teachers}")
    base = SweepConfig(
        scenes=(scene,),
        scenarios=scenarios,
        methods=("proposed",),
        p_errors=(0.0,),
        targets=targets,
        scene_cache=scene_cache,
    )
    return {
        "auction": dataclasses.replace(base, teachers=teachers, teacher_choice="auction"),
        "random": dataclasses.replace(base, teachers=teachers, teacher_choice="random"),
        "single": dataclasses.replace(base, methods=("proposed", "wo_merge")),
    }


def experiment_rows(out: Path) -> dict[str, list[dict[str, Any]]]:
    """The conditions' rows from the experiment's databases in ``out``."""
    single = load_rows(out / "single.sqlite")
    return {
        "auction": load_rows(out / "auction.sqlite"),
        "random": load_rows(out / "random.sqlite"),
        "oracle": [r for r in single if r["method"] == "proposed"],
        "wo_merge": [r for r in single if r["method"] == "wo_merge"],
    }


def run_auction_experiment(
    out: Path,
    configs: Mapping[str, SweepConfig],
    executor: str = "process",
    workers: int | None = 2,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run the experiment's sweeps (:func:`experiment_configs`) into ``out/NAME.sqlite``, one
    after the other (their episodes share task keys, so each is a database of its own; a
    rerun resumes each), then write ``out/auction.md`` and return the table."""
    from connav.eval.runner import run_sweep

    out.mkdir(parents=True, exist_ok=True)
    for name, cfg in configs.items():
        run_sweep(cfg, out / f"{name}.sqlite", executor, workers, resume=True, progress=progress)
    table = auction_table(experiment_rows(out))
    atomic_write_many({out / "auction.md": auction_markdown(table).encode()})
    return table
