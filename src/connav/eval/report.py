"""``connav report``: a results store → the paper's figure, a summary table and an HTML page.

Configurations are labelled ``proposed P^E 0.2`` (synthetic localiser), ``proposed
(learned)``, ``wo_merge`` and ``frontier``. The summary gives, per (scenario,
configuration): episodes, success rate, mean SPL with a percentile-bootstrap 95 % interval
(2,000 resamples of the episodes, seeded, so a report is reproducible byte for byte), mean
SoftSPL, and bytes per episode (up + down, and down alone). All files are written at once
(``summary.csv``, ``summary.md``, ``spl_per_target.png``, ``episode_K.png``,
``report.html``) or not at all. A report draws a few episodes (:func:`pick_episodes`),
re-run from the store's config.
"""

from __future__ import annotations

import base64
import csv
import html
import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from connav.errors import ConnavError
from connav.fileio import atomic_write_many

BOOTSTRAP_RESAMPLES = 2000


def config_label(row: dict[str, Any]) -> str:
    """The configuration an episode row belongs to."""
    if row["method"] != "proposed":
        return str(row["method"])
    if row.get("localizer") == "learned":
        return "proposed (learned)"
    return f"proposed P^E {float(row['p_e']):g}"


def _label_order(labels: set[str]) -> list[str]:
    def key(lab: str) -> tuple[int, float, str]:
        if lab.startswith("proposed P^E "):
            return (0, float(lab.split()[-1]), lab)
        if lab.startswith("proposed"):
            return (1, 0.0, lab)
        return (2, 0.0 if lab == "wo_merge" else 1.0, lab)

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


def summarise_rows(rows: list[dict[str, Any]], seed: int = 0) -> list[dict[str, Any]]:
    """One summary per (scenario, configuration), in scenario then configuration order."""
    if not rows:
        raise ConnavError("the results store holds no episodes")
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["scenario"], config_label(r)), []).append(r)
    order = _label_order({lab for _, lab in groups})
    out: list[dict[str, Any]] = []
    for scenario in sorted({s for s, _ in groups}):
        for lab in order:
            rs = groups.get((scenario, lab))
            if not rs:
                continue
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
                    "bytes_per_episode": float(
                        np.mean([r["bytes_up"] + r["bytes_down"] for r in rs])
                    ),
                    "bytes_down_per_episode": float(np.mean([r["bytes_down"] for r in rs])),
                }
            )
    return out


def spl_curves(rows: list[dict[str, Any]]) -> dict[str, dict[str, list[float]]]:
    """``[scenario][configuration]`` → the SPL of each of its episodes (target order)."""
    curves: dict[str, dict[str, list[float]]] = {}
    for r in sorted(rows, key=lambda r: (r["scenario"], r["target_id"], r["seed"])):
        curves.setdefault(r["scenario"], {}).setdefault(config_label(r), []).append(float(r["spl"]))
    return dict(sorted(curves.items()))


_COLUMNS = (
    ("scenario", "scenario", "{}"),
    ("config", "configuration", "{}"),
    ("episodes", "episodes", "{}"),
    ("success", "success", "{:.2f}"),
    ("spl", "mean SPL", "{:.3f}"),
    ("spl_ci_low", "SPL 95 % CI low", "{:.3f}"),
    ("spl_ci_high", "SPL 95 % CI high", "{:.3f}"),
    ("soft_spl", "mean SoftSPL", "{:.3f}"),
    ("bytes_per_episode", "bytes / episode", "{:,.0f}"),
    ("bytes_down_per_episode", "bytes down / episode", "{:,.0f}"),
)


def summary_csv(summary: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([k for k, _, _ in _COLUMNS])
    for s in summary:
        w.writerow([repr(s[k]) if isinstance(s[k], float) else s[k] for k, _, _ in _COLUMNS])
    return buf.getvalue()


def summary_markdown(summary: list[dict[str, Any]]) -> str:
    lines = ["| " + " | ".join(h for _, h, _ in _COLUMNS) + " |"]
    lines.append("|" + "---|" * len(_COLUMNS))
    for s in summary:
        lines.append("| " + " | ".join(f.format(s[k]) for k, _, f in _COLUMNS) + " |")
    return "\n".join(lines) + "\n"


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
        base = {(r["target_id"], r["seed"]): r for r in rs if config_label(r) == "wo_merge"}
        both = sorted(set(mine) & set(base)) if first != "wo_merge" else []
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
) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for _, h, _ in _COLUMNS)
    body = "".join(
        "<tr>"
        + "".join(f"<td>{html.escape(f.format(s[k]))}</td>" for k, _, f in _COLUMNS)
        + "</tr>"
        for s in summary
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
        f"{episodes}<h2>Provenance</h2><ul>{about}</ul><pre>{config}</pre></body></html>"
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
    plans, _ = resolve(cfg)
    worker = episode_worker(cfg, {p.key: p.scene for p in plans})
    out = []
    for r in picked:
        task = Task(
            r["scene"], r["scenario"], r["target_id"], r["seed"], r["method"], r["p_e"],
            r["localizer"],
        )  # fmt: skip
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
            out / "spl_per_target.png": png,
            **{out / f"episode_{k}.png": p for k, (_, p) in enumerate(pictures)},
            page: _html(summary, png, meta, pictures).encode(),
        }
    )
    return page


def write_report_from_db(db: str | Path, out_dir: str | Path, pictures: bool = True) -> Path:
    """:func:`write_report` of a results database, with its episode pictures (re-run)."""
    from connav.eval.runner import load_meta, load_rows

    rows, meta = load_rows(db), load_meta(db)
    shots = episode_pictures(rows, meta) if pictures else []
    return write_report(rows, out_dir, meta, shots)
