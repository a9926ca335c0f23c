"""``connav report``: a results store → the paper's figure, a summary table and an HTML page.

Configurations are labelled ``proposed P^E 0.2`` (synthetic localiser), ``proposed
(learned)``, ``wo_merge`` and ``frontier`` (``proposed`` of another answer form than sparse
ends with it: ``proposed P^E 0 (text)``), prefixed ``paper: `` for the paper's student (rows
whose ``student`` is ``paper``), whose curves get panels of their own. The summary gives, per (scenario,
configuration): episodes, success rate, mean SPL with a percentile-bootstrap 95 % interval
(2,000 resamples of the episodes, seeded, so a report is reproducible byte for byte), mean
SoftSPL, and bytes per episode (up + down, and down alone); :func:`paired_summary` sets each
``proposed`` configuration against the baselines target by target, and
:func:`failure_summary` says how the episodes ended. All files are written at once
(``summary.csv``, ``summary.md``, ``failures.md``, ``paired.md``, ``spl_per_target.png``,
``episode_K.png``,
``report.html``) or not at all. A report draws a few episodes (:func:`pick_episodes`),
re-run from the store's config.
"""

from __future__ import annotations

import base64
import html
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from connav.errors import ConnavError
from connav.eval.report_tables import (
    FAILURE_COLUMNS,
    PAIRED_COLUMNS,
    SUMMARY_COLUMNS,
    failure_markdown,
    html_table,
    paired_markdown,
    summary_csv,
    summary_markdown,
)
from connav.fileio import atomic_write_many

BOOTSTRAP_RESAMPLES = 2000


PAPER_PREFIX = "paper: "  # the configurations of the paper's student (AgentConfig.student)


def config_label(row: dict[str, Any]) -> str:
    """The configuration an episode row belongs to; rows of the paper's student (their
    ``student`` field says so) are prefixed ``paper: ``."""
    prefix = PAPER_PREFIX if row.get("student") == "paper" else ""
    if row["method"] != "proposed":
        return prefix + str(row["method"])
    # A form other than sparse (docs/applications.md) is named: "proposed P^E 0 (text)".
    form = f" ({row['answer_form']})" if row.get("answer_form") else ""
    if row.get("localizer") == "learned":
        return prefix + "proposed (learned)" + form
    return prefix + f"proposed P^E {float(row['p_e']):g}" + form


def _label_order(labels: set[str]) -> list[str]:
    def key(lab: str) -> tuple[int, int, float, str]:
        paper = int(lab.startswith(PAPER_PREFIX))
        base = lab.removeprefix(PAPER_PREFIX)
        if base.startswith("proposed P^E "):
            return (paper, 0, float(base.split()[2]), lab)
        if base.startswith("proposed"):
            return (paper, 1, 0.0, lab)
        return (paper, 2, 0.0 if base == "wo_merge" else 1.0, lab)

    return sorted(labels, key=key)


def bootstrap_ci(
    values: Sequence[float], rng: np.random.Generator, resamples: int = BOOTSTRAP_RESAMPLES
) -> tuple[float, float]:
    """Percentile-bootstrap 95 % interval of the mean of ``values``."""
    v = np.asarray(values, dtype=float)
    if len(v) == 0:
        raise ConnavError("no values to bootstrap")
    means = v[rng.integers(0, len(v), size=(resamples, len(v)))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


def _grouped(rows: list[dict[str, Any]]) -> list[tuple[str, str, list[dict[str, Any]]]]:
    """``(scenario, configuration, its rows)`` in scenario then configuration order."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["scenario"], config_label(r)), []).append(r)
    order = _label_order({lab for _, lab in groups})
    return [
        (scenario, lab, groups[(scenario, lab)])
        for scenario in sorted({s for s, _ in groups})
        for lab in order
        if (scenario, lab) in groups
    ]


def summarise_rows(rows: list[dict[str, Any]], seed: int = 0) -> list[dict[str, Any]]:
    """One summary per (scenario, configuration), in scenario then configuration order."""
    if not rows:
        raise ConnavError("the results store holds no episodes")
    out: list[dict[str, Any]] = []
    for scenario, lab, rs in _grouped(rows):
        rng = np.random.default_rng([seed, len(out)])
        spl = [float(r["spl"]) for r in rs]
        lo, hi = bootstrap_ci(spl, rng)
        out.append(
            {
                "scenario": scenario,
                "config": lab,
                "episodes": len(rs),
                "success": float(np.mean([bool(r["success"]) for r in rs])),
                "spl": float(np.mean(spl)),
                "spl_ci_low": lo,
                "spl_ci_high": hi,
                "soft_spl": float(np.mean([float(r["soft_spl"]) for r in rs])),
                "bytes_per_episode": float(np.mean([r["bytes_up"] + r["bytes_down"] for r in rs])),
                "bytes_down_per_episode": float(np.mean([r["bytes_down"] for r in rs])),
            }
        )
    return out


def spl_curves(rows: list[dict[str, Any]]) -> dict[str, dict[str, list[float]]]:
    """``[scenario][configuration]`` → the SPL of each of its episodes (target order)."""
    curves: dict[str, dict[str, list[float]]] = {}
    for r in sorted(rows, key=lambda r: (r["scenario"], r["target_id"], r["seed"])):
        # The paper's student gets panels of its own, beside the default student's.
        label = config_label(r)
        panel = r["scenario"]
        if label.startswith(PAPER_PREFIX):
            panel, label = f"{panel} (paper's student)", label.removeprefix(PAPER_PREFIX)
        curves.setdefault(panel, {}).setdefault(label, []).append(float(r["spl"]))
    return dict(sorted(curves.items()))


END_REASONS = ("detected", "budget", "explored")


def failure_summary(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """How the episodes of each (scenario, configuration) ended: the count per end reason
    and, over the failures, how many ever stood where the detector could fire (the goal
    region), their median nearest approach to the target [m], and the sub-goals they gave up
    and chose again (per failure). Rows without those fields (older stores) count as None."""
    out: list[dict[str, Any]] = []
    for scenario, lab, rs in _grouped(rows):
        fails = [r for r in rs if not r["success"]]
        entered = [r["entered_goal"] for r in fails if r.get("entered_goal") is not None]
        near = [r["nearest_target_m"] for r in fails if r.get("nearest_target_m") is not None]
        excl = [r["subgoals_excluded"] for r in fails if r.get("subgoals_excluded") is not None]
        rep = [r["subgoals_repeated"] for r in fails if r.get("subgoals_repeated") is not None]
        ends = [r.get("end_reason", "") for r in rs]
        out.append(
            {
                "scenario": scenario,
                "config": lab,
                "episodes": len(rs),
                **{e: ends.count(e) for e in END_REASONS},
                "other": sum(e not in END_REASONS for e in ends),
                "failures": len(fails),
                "entered_goal": sum(entered) if entered else None,
                "nearest_m": float(np.median(near)) if near else None,
                "excluded": float(np.mean(excl)) if excl else None,
                "repeated": float(np.mean(rep)) if rep else None,
            }
        )
    return out


def paired_summary(rows: list[dict[str, Any]], seed: int = 0) -> list[dict[str, Any]]:
    """Each ``proposed`` configuration against each baseline of the same student, paired by
    (scenario, target, seed): the mean SPL difference with a percentile-bootstrap 95 %
    interval over the pairs, and how many pairs are better, worse or equal."""
    by: dict[tuple[str, str], dict[tuple[Any, Any], float]] = {}
    for r in rows:
        by.setdefault((r["scenario"], config_label(r)), {})[(r["target_id"], r["seed"])] = float(
            r["spl"]
        )
    out: list[dict[str, Any]] = []
    labels = _label_order({lab for _, lab in by})
    for scenario in sorted({s for s, _ in by}):
        for lab in labels:
            if not lab.removeprefix(PAPER_PREFIX).startswith("proposed"):
                continue
            prefix = PAPER_PREFIX if lab.startswith(PAPER_PREFIX) else ""
            for base in (prefix + "wo_merge", prefix + "frontier"):
                mine, theirs = by.get((scenario, lab)), by.get((scenario, base))
                if not mine or not theirs:
                    continue
                keys = sorted(set(mine) & set(theirs))
                if not keys:
                    continue
                d = np.array([mine[k] - theirs[k] for k in keys])
                lo, hi = bootstrap_ci(d.tolist(), np.random.default_rng([seed, len(out)]))
                out.append(
                    {
                        "scenario": scenario,
                        "config": lab,
                        "baseline": base,
                        "pairs": len(keys),
                        "spl_diff": float(d.mean()),
                        "ci_low": lo,
                        "ci_high": hi,
                        "better": int((d > 0).sum()),
                        "worse": int((d < 0).sum()),
                        "equal": int((d == 0).sum()),
                    }
                )
    return out


def pick_episodes(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The episodes a report draws, two per scenario: the target where the first
    configuration (``proposed`` at the lowest P^E, when there) beat ``wo_merge`` by the most
    SPL, in both configurations; without ``wo_merge``, its successes at the lowest and median
    SPL. Ties go to the lower target id."""
    picked: list[dict[str, Any]] = []
    for scenario in sorted({r["scenario"] for r in rows}):
        rs = [r for r in rows if r["scenario"] == scenario]
        first = _label_order({config_label(r) for r in rs})[0]
        mine = {(r["target_id"], r["seed"]): r for r in rs if config_label(r) == first}
        base_label = (PAPER_PREFIX if first.startswith(PAPER_PREFIX) else "") + "wo_merge"
        base = {(r["target_id"], r["seed"]): r for r in rs if config_label(r) == base_label}
        both = sorted(set(mine) & set(base)) if first != base_label else []
        if both:
            k = max(both, key=lambda k: (mine[k]["spl"] - base[k]["spl"], -k[0], -k[1]))
            picked += [mine[k], base[k]]
            continue
        wins = sorted(
            (r for r in mine.values() if r["success"]), key=lambda r: (r["spl"], r["target_id"])
        )
        picked += [wins[0], wins[len(wins) // 2]][: len(wins)] if wins else []
    return picked


def _html(
    summary: list[dict[str, Any]],
    png: bytes,
    meta: dict[str, str],
    pictures: Sequence[tuple[str, bytes]] = (),
    failures: Sequence[dict[str, Any]] = (),
    paired: Sequence[dict[str, Any]] = (),
) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for _, h, _ in SUMMARY_COLUMNS)
    body = "".join(
        "<tr>"
        + "".join(f"<td>{html.escape(f.format(s[k]))}</td>" for k, _, f in SUMMARY_COLUMNS)
        + "</tr>"
        for s in summary
    )
    ftable = (
        "<h2>How episodes ended</h2><p>End reasons per configuration; over the failures, "
        "how many ever stood where the detector could fire, how near they came to the "
        "target, and the sub-goals they gave up or chose again.</p>"
        + html_table(failures, FAILURE_COLUMNS)
        if failures
        else ""
    )
    ptable = (
        "<h2>Paired by target</h2><p>Each <i>proposed</i> configuration against the baselines "
        "of the same student: the mean SPL difference over the same episodes, with a "
        "percentile-bootstrap 95 % interval.</p>" + html_table(paired, PAIRED_COLUMNS)
        if paired
        else ""
    )
    img = base64.b64encode(png).decode()
    about = "".join(
        f"<li><b>{html.escape(k)}</b>: {html.escape(v)}</li>"
        for k, v in meta.items()
        if k in ("code_version", "created_utc", "package_version")
    )
    config = html.escape(meta.get("config", ""))
    shots = "".join(
        f"<figure><img alt='episode' src='data:image/png;base64,{base64.b64encode(p).decode()}'"
        f" style='width:100%'><figcaption>{html.escape(c)}</figcaption></figure>"
        for c, p in pictures
    )
    episodes = (
        "<h2>Episodes</h2><p>Re-run from the store's config and drawn in the student's own "
        f"frame: its obstacle map, path and sub-goals; the object map its planner read.</p>{shots}"
        if pictures
        else ""
    )
    return (
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>connav report</title>"
        "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto}"
        "table{border-collapse:collapse}td,th{border:1px solid #bbb;padding:3px 8px;"
        "text-align:right}</style></head><body>"
        "<h1>connav: continual object navigation, results</h1>"
        "<h2>SPL per target</h2><p>One curve per configuration; each curve sorts its own "
        "targets by SPL, as the paper's figure does.</p>"
        f"<img alt='SPL per target' src='data:image/png;base64,{img}' style='width:100%'>"
        f"<h2>Summary</h2><table><tr>{head}</tr>{body}</table>"
        "<p>Mean SPL with a percentile-bootstrap 95 % interval over the episodes.</p>"
        f"{ptable}{ftable}{episodes}<h2>Provenance</h2><ul>{about}</ul><pre>{config}</pre></body></html>"
    )


def episode_pictures(rows: list[dict[str, Any]], meta: dict[str, str]) -> list[tuple[str, bytes]]:
    """``(caption, PNG)`` of each episode of :func:`pick_episodes`, re-run from the store's
    config (episodes are deterministic: the caption says whether the metrics came out as
    stored — they differ when the code changed since the sweep)."""
    import yaml

    from connav.eval.plots import episode_outcome_figure
    from connav.eval.runner import Task, episode_worker, resolve, sweep_from_dict
    from connav.viz import figure_png

    picked = pick_episodes(rows)
    if not picked:
        return []
    cfg = sweep_from_dict(yaml.safe_load(meta["config"]))
    plans, tasks = resolve(cfg)
    by_key = {t.key(): t for t in tasks}
    worker = episode_worker(cfg, {p.key: p.scene for p in plans})
    out = []
    for r in picked:
        task = Task(
            r["scene"], r["scenario"], r["target_id"], r["seed"], r["method"], r["p_e"],
            r["localizer"],
        )  # fmt: skip
        task = by_key.get(task.key(), task)  # an episodes file's task carries its start
        outcome = worker.outcome(task)
        again = outcome.record()
        same = all(again[k] == r[k] for k in ("success", "spl", "steps", "end_reason"))
        caption = (
            f"{r['scenario']} · target {r['target_id']} · {config_label(r)}: SPL "
            f"{r['spl']:.2f}, {r['steps']} actions, {r['end_reason']}"
            + ("" if same else f" (the re-run gave SPL {again['spl']:.2f}: code changed?)")
        )
        centre = worker.runner(r["scene"]).scene.object(r["target_id"]).centre[:2]
        out.append((caption, figure_png(episode_outcome_figure(outcome, centre))))
    return out


def write_report(
    rows: list[dict[str, Any]],
    out_dir: str | Path,
    meta: dict[str, str],
    pictures: Sequence[tuple[str, bytes]] = (),
) -> Path:
    """All the report's files into ``out_dir`` (``pictures``: ``(caption, PNG)`` of a few
    episodes, also written as ``episode_K.png``); returns the HTML page's path."""
    from connav.eval.plots import spl_per_target_figure
    from connav.viz import figure_png

    summary = summarise_rows(rows)
    failures = failure_summary(rows)
    paired = paired_summary(rows)
    curves = spl_curves(rows)
    order = _label_order({lab for c in curves.values() for lab in c})
    png = figure_png(spl_per_target_figure(curves, order))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    page = out / "report.html"
    atomic_write_many(
        {
            out / "summary.csv": summary_csv(summary).encode(),
            out / "summary.md": summary_markdown(summary).encode(),
            out / "failures.md": failure_markdown(failures).encode(),
            out / "paired.md": paired_markdown(paired).encode(),
            out / "spl_per_target.png": png,
            **{out / f"episode_{k}.png": p for k, (_, p) in enumerate(pictures)},
            page: _html(summary, png, meta, pictures, failures, paired).encode(),
        }
    )
    return page


def write_report_from_db(
    db: str | Path, out_dir: str | Path, pictures: bool = True, beside: Sequence[str | Path] = ()
) -> Path:
    """:func:`write_report` of a results database, with its episode pictures (re-run);
    ``beside``: more databases whose rows are reported side by side (the paper's student's
    configurations get their own labels and panels); the pictures come from ``db``."""
    from connav.eval.runner import load_meta, load_rows

    rows, meta = load_rows(db), load_meta(db)
    shots = episode_pictures(rows, meta) if pictures else []
    for other in beside:
        rows = rows + load_rows(other)
    return write_report(rows, out_dir, meta, shots)
