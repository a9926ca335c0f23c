"""Applications of the protocol's answer forms: what a student gains per byte the teacher
sends (``connav applications forms``, ``docs/applications.md``).

**The answer-form experiment.** One grid — a scene, its first ``targets`` targets, the
scenarios, episode seed 0 — run as one sweep per answer form (``proposed``, the synthetic
localiser at P^E 0, the default student; ``SweepConfig.answer_form``), each into its own
database ``OUT/FORM.sqlite`` (a store holds one form), plus ``wo_merge`` (no teacher, no
bytes: the floor) into ``OUT/wo_merge.sqlite``. The sweeps run together
(:func:`connav.eval.runner.run_sweeps`: a worker builds a target's teacher side once for
every form), so each database holds exactly the rows ``connav sweep`` of its config would.
Then, per (scenario, form): episodes, success rate, mean SPL with a percentile-bootstrap
95 % interval (``connav.eval.report.bootstrap_ci``, seeded: the same table every time),
mean bytes down and up per episode (every byte of the episode's queries and replies),
written as ``OUT/forms.md`` and ``OUT/forms.csv``, and the figure ``OUT/spl_bytes.png``
(SPL against bytes down, :func:`connav.eval.plots.spl_bytes_figure`) — all at once, after
the sweeps. A rerun resumes the databases (the same config) and writes the table anew.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from connav.data.episodes import SCENARIOS
from connav.errors import ConnavError
from connav.eval.report import bootstrap_ci
from connav.eval.runner import SweepConfig, SweepSummary, load_rows, run_sweeps, validate
from connav.fileio import atomic_write_many
from connav.transfer.transport import parse_answer_form

#: The experiment's answer forms, most bytes first.
FORMS = ("dense", "sparse", "peaks5", "peaks1", "text")
FLOOR = "wo_merge"  # the floor's configuration: no teacher
SUMMARY_FIELDS = (
    "scenario",
    "config",
    "episodes",
    "success",
    "spl",
    "spl_ci_low",
    "spl_ci_high",
    "bytes_down",
    "bytes_up",
)


def forms_sweeps(
    out: str | Path,
    scene: str = "house:0",
    targets: int = 100,
    scenarios: Sequence[str] = SCENARIOS,
    forms: Sequence[str] = FORMS,
) -> list[tuple[SweepConfig, Path]]:
    """The experiment's sweeps and their databases in ``out``: one per form, then the
    floor. Refuses an unknown or repeated form, naming it, and a config the sweeps refuse
    (by field) — before anything is written."""
    if not forms:
        raise ConnavError("no answer forms given (e.g. --forms sparse,text)")
    for i, f in enumerate(forms):
        parse_answer_form(f)
        if f in forms[:i]:
            raise ConnavError(f"answer form {f!r} is listed twice")
    folder = Path(out)
    base = SweepConfig(
        scenes=(scene,),
        scenarios=tuple(scenarios),
        methods=("proposed",),
        p_errors=(0.0,),
        targets=targets,
        scene_cache=str(folder / "scenes"),
    )
    sweeps = [(replace(base, answer_form=f), folder / f"{f}.sqlite") for f in forms]
    sweeps.append((replace(base, methods=(FLOOR,)), folder / f"{FLOOR}.sqlite"))
    for cfg, _ in sweeps:
        validate(cfg)
    return sweeps


def config_of(row: dict[str, Any]) -> str:
    """A row's configuration in the experiment: its answer form, or its method when it had
    no teacher."""
    if row["method"] != "proposed":
        return str(row["method"])
    return str(row.get("answer_form", "sparse"))


def forms_summary(rows: Sequence[dict[str, Any]], seed: int = 0) -> list[dict[str, Any]]:
    """Per (scenario, configuration), scenarios and configurations in the order first met:
    :data:`SUMMARY_FIELDS` (success rate, mean SPL and its bootstrap interval, mean bytes
    down and up per episode)."""
    if not rows:
        raise ConnavError("no episodes to summarise")
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((str(r["scenario"]), config_of(r)), []).append(r)
    scenarios = list(dict.fromkeys(s for s, _ in groups))
    configs = list(dict.fromkeys(c for _, c in groups))
    out: list[dict[str, Any]] = []
    for scenario in scenarios:
        for config in configs:
            rs = groups.get((scenario, config))
            if not rs:
                continue
            spl = np.array([float(r["spl"]) for r in rs])
            lo, hi = bootstrap_ci(spl.tolist(), np.random.default_rng([seed, len(out)]))
            out.append(
                {
                    "scenario": scenario,
                    "config": config,
                    "episodes": len(rs),
                    "success": float(np.mean([bool(r["success"]) for r in rs])),
                    "spl": float(spl.mean()),
                    "spl_ci_low": lo,
                    "spl_ci_high": hi,
                    "bytes_down": float(np.mean([r["bytes_down"] for r in rs])),
                    "bytes_up": float(np.mean([r["bytes_up"] for r in rs])),
                }
            )
    return out


def forms_markdown(summary: Sequence[dict[str, Any]]) -> str:
    """The table: success to 0.01, SPL to 0.001, bytes to the byte (means per episode)."""
    lines = [
        "| scenario | answer form | episodes | success | mean SPL (95 % interval) "
        "| bytes down / episode | bytes up / episode |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in summary:
        lines.append(
            f"| {r['scenario']} | {r['config']} | {r['episodes']} | {r['success']:.2f} "
            f"| {r['spl']:.3f} ({r['spl_ci_low']:.3f}–{r['spl_ci_high']:.3f}) "
            f"| {r['bytes_down']:,.0f} | {r['bytes_up']:,.0f} |"
        )
    return "\n".join(lines) + "\n"


def forms_csv(summary: Sequence[dict[str, Any]]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(SUMMARY_FIELDS), lineterminator="\n")
    writer.writeheader()
    for r in summary:
        writer.writerow({k: r[k] for k in SUMMARY_FIELDS})
    return buf.getvalue()


def run_forms_experiment(
    out: str | Path,
    sweeps: Sequence[tuple[SweepConfig, Path]],
    executor: str = "process",
    workers: int | None = 2,
    progress: bool = True,
) -> tuple[list[dict[str, Any]], list[SweepSummary]]:
    """Run the experiment's ``sweeps`` (:func:`forms_sweeps`) together and write the table
    and the figure into ``out`` (see the module docstring): the summary rows and each
    sweep's summary. Everything is checked before anything is written; a rerun of the same
    sweeps resumes."""
    from connav.eval.plots import spl_bytes_figure
    from connav.viz import figure_png

    done = run_sweeps(sweeps, executor, workers, resume=True, progress=progress)
    rows = [r for _, db in sweeps for r in load_rows(db)]
    summary = forms_summary(rows)
    folder = Path(out)
    atomic_write_many(
        {
            folder / "forms.md": forms_markdown(summary).encode(),
            folder / "forms.csv": forms_csv(summary).encode(),
            folder / "spl_bytes.png": figure_png(spl_bytes_figure(summary, FLOOR)),
        }
    )
    return summary, done
