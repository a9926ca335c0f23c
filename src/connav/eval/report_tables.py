"""A report's tables as text: the summary (CSV and Markdown), the paired and failure tables
(Markdown), and any of them as an HTML table; their columns are (key, heading, format)."""

from __future__ import annotations

import csv
import html
import io
from collections.abc import Sequence
from typing import Any

PAIRED_COLUMNS = (
    ("scenario", "scenario", "{}"),
    ("config", "configuration", "{}"),
    ("baseline", "against", "{}"),
    ("pairs", "pairs", "{}"),
    ("spl_diff", "mean SPL difference", "{:+.3f}"),
    ("ci_low", "95 % CI low", "{:+.3f}"),
    ("ci_high", "95 % CI high", "{:+.3f}"),
    ("better", "better", "{}"),
    ("worse", "worse", "{}"),
    ("equal", "equal", "{}"),
)


def _markdown(table: Sequence[dict[str, Any]], columns: Sequence[tuple[str, str, str]]) -> str:
    lines = ["| " + " | ".join(h for _, h, _ in columns) + " |"]
    lines.append("|" + "---|" * len(columns))
    for s in table:
        lines.append("| " + " | ".join(_cell(s[k], f) for k, _, f in columns) + " |")
    return "\n".join(lines) + "\n"


def html_table(table: Sequence[dict[str, Any]], columns: Sequence[tuple[str, str, str]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for _, h, _ in columns)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(_cell(s[k], f))}</td>" for k, _, f in columns) + "</tr>"
        for s in table
    )
    return f"<table><tr>{head}</tr>{body}</table>"


FAILURE_COLUMNS = (
    ("scenario", "scenario", "{}"),
    ("config", "configuration", "{}"),
    ("episodes", "episodes", "{}"),
    ("detected", "detected", "{}"),
    ("budget", "budget", "{}"),
    ("explored", "explored", "{}"),
    ("other", "other", "{}"),
    ("entered_goal", "failures that entered the goal region", "{}"),
    ("nearest_m", "failures' median nearest approach [m]", "{:.2f}"),
    ("excluded", "sub-goals given up per failure", "{:.1f}"),
    ("repeated", "sub-goals repeated per failure", "{:.1f}"),
)


def _cell(value: Any, fmt: str) -> str:
    return "–" if value is None else fmt.format(value)


def failure_markdown(table: list[dict[str, Any]]) -> str:
    return _markdown(table, FAILURE_COLUMNS)


def paired_markdown(table: list[dict[str, Any]]) -> str:
    return _markdown(table, PAIRED_COLUMNS)


SUMMARY_COLUMNS = (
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
    w.writerow([k for k, _, _ in SUMMARY_COLUMNS])
    for s in summary:
        w.writerow([repr(s[k]) if isinstance(s[k], float) else s[k] for k, _, _ in SUMMARY_COLUMNS])
    return buf.getvalue()


def summary_markdown(summary: list[dict[str, Any]]) -> str:
    lines = ["| " + " | ".join(h for _, h, _ in SUMMARY_COLUMNS) + " |"]
    lines.append("|" + "---|" * len(SUMMARY_COLUMNS))
    for s in summary:
        lines.append("| " + " | ".join(f.format(s[k]) for k, _, f in SUMMARY_COLUMNS) + " |")
    return "\n".join(lines) + "\n"
