"""``connav report``: a results store → the paper's figure, a summary table and an HTML page.

Configurations are labelled ``proposed P^E 0.2`` (synthetic localiser), ``proposed
(learned)``, ``wo_merge`` and ``frontier``. The summary gives, per (scenario,
configuration): episodes, success rate, mean SPL with a percentile-bootstrap 95 % interval
(2,000 resamples of the episodes, seeded, so a report is reproducible byte for byte), mean
SoftSPL, and bytes per episode (up + down, and down alone). All files are written at once
(``summary.csv``, ``summary.md``, ``spl_per_target.png``, ``report.html``) or not at all.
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


def _html(summary: list[dict[str, Any]], png: bytes, meta: dict[str, str]) -> str:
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
        f"<h2>Provenance</h2><ul>{about}</ul><pre>{config}</pre></body></html>"
    )


def write_report(rows: list[dict[str, Any]], out_dir: str | Path, meta: dict[str, str]) -> Path:
    """All the report's files into ``out_dir``; returns the HTML page's path."""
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
            page: _html(summary, png, meta).encode(),
        }
    )
    return page
