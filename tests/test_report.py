"""The report: labels, bootstrap interval, summary numbers, the figure's curves, the files, and
``connav report`` on a real sweep's store."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from connav.errors import ConnavError
from connav.eval.plots import spl_per_target_figure
from connav.eval.report import (
    bootstrap_ci,
    config_label,
    pick_episodes,
    spl_curves,
    summarise_rows,
    write_report,
)


def row(scenario: str, method: str, target: int, spl: float, **kw: Any) -> dict[str, Any]:
    r = {
        "scenario": scenario,
        "method": method,
        "target_id": target,
        "seed": 0,
        "p_e": None,
        "localizer": None,
        "spl": spl,
        "soft_spl": spl / 2,
        "success": spl > 0,
        "bytes_up": 0,
        "bytes_down": 0,
    }
    r.update(kw)
    return r


ROWS = [
    row("start", "wo_merge", 0, 0.5),
    row("start", "wo_merge", 1, 0.0),
    row("start", "frontier", 0, 0.25),
    row("start", "frontier", 1, 0.75),
    row("start", "proposed", 0, 1.0, p_e=0.2, localizer="synthetic", bytes_up=300, bytes_down=100),
    row("start", "proposed", 1, 0.6, p_e=0.2, localizer="synthetic", bytes_up=500, bytes_down=300),
    row("start", "proposed", 0, 0.1, p_e=0.0, localizer="synthetic"),
    row("start_goal", "proposed", 0, 0.9, localizer="learned"),
]


def test_labels() -> None:
    assert config_label(ROWS[0]) == "wo_merge"
    assert config_label(ROWS[4]) == "proposed P^E 0.2"
    assert config_label(ROWS[6]) == "proposed P^E 0"
    assert config_label(ROWS[7]) == "proposed (learned)"


def test_bootstrap_interval() -> None:
    rng = np.random.default_rng(0)
    assert bootstrap_ci([0.4] * 10, rng) == (0.4, 0.4)
    # 100 values, half 0 and half 1: the mean's standard error is 0.05, so the 95 %
    # interval is about 0.5 ± 1.96 × 0.05.
    lo, hi = bootstrap_ci([0.0, 1.0] * 50, np.random.default_rng(1))
    assert lo == pytest.approx(0.5 - 0.098, abs=0.02) and hi == pytest.approx(0.5 + 0.098, abs=0.02)
    # Seeded: the same interval again.
    assert bootstrap_ci([0.0, 1.0] * 50, np.random.default_rng(1)) == (lo, hi)
    with pytest.raises(ConnavError):
        bootstrap_ci([], rng)


def test_summary_numbers_by_hand() -> None:
    s = summarise_rows(ROWS)
    assert [(x["scenario"], x["config"]) for x in s] == [
        ("start", "proposed P^E 0"),
        ("start", "proposed P^E 0.2"),
        ("start", "wo_merge"),
        ("start", "frontier"),
        ("start_goal", "proposed (learned)"),
    ]
    p02 = s[1]
    assert p02["episodes"] == 2 and p02["success"] == 1.0
    assert p02["spl"] == pytest.approx(0.8) and p02["soft_spl"] == pytest.approx(0.4)
    assert p02["bytes_per_episode"] == 600 and p02["bytes_down_per_episode"] == 200
    assert 0.6 <= p02["spl_ci_low"] <= 0.8 <= p02["spl_ci_high"] <= 1.0
    assert s[2]["success"] == 0.5 and s[2]["spl"] == pytest.approx(0.25)
    assert s == summarise_rows(ROWS)  # reproducible
    with pytest.raises(ConnavError, match="no episodes"):
        summarise_rows([])


def test_figure_curves_sort_each_configuration_on_its_own() -> None:
    curves = spl_curves(ROWS)
    assert curves["start"]["frontier"] == [0.25, 0.75]
    fig = spl_per_target_figure(curves, ["proposed P^E 0.2", "wo_merge", "frontier"])
    ax = fig.axes[0]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    assert set(lines) == {"proposed P^E 0.2", "wo_merge", "frontier"}
    assert list(lines["frontier"].get_ydata()) == [0.75, 0.25]
    assert list(lines["proposed P^E 0.2"].get_xdata()) == [1, 2]
    assert len(fig.axes) == 2 and fig.axes[1].get_title() == "scenario start_goal"


def test_pick_episodes_by_hand() -> None:
    """start: the first configuration is proposed P^E 0 (targets 0 only): it beats wo_merge
    by 0.1 - 0.5 there; start_goal has no wo_merge: its successes at the lowest and median
    SPL (one success: drawn once)."""
    picked = pick_episodes(ROWS)
    assert [(r["scenario"], config_label(r), r["target_id"]) for r in picked] == [
        ("start", "proposed P^E 0", 0),
        ("start", "wo_merge", 0),
        ("start_goal", "proposed (learned)", 0),
    ]
    extra = [row("start_goal", "wo_merge", t, s) for t, s in ((0, 0.2), (1, 0.4))]
    extra += [row("start_goal", "proposed", 1, 0.3, localizer="learned")]
    picked = pick_episodes(ROWS + extra)
    # start_goal: learned beats wo_merge by 0.7 on target 0, loses by 0.1 on target 1.
    assert [(config_label(r), r["target_id"]) for r in picked[2:]] == [
        ("proposed (learned)", 0),
        ("wo_merge", 0),
    ]


def test_write_report_files(tmp_path: Path) -> None:
    page = write_report(ROWS, tmp_path / "rep", {"code_version": "abc123", "config": "x: 1"})
    out = tmp_path / "rep"
    assert page == out / "report.html"
    with Image.open(out / "spl_per_target.png") as im:
        assert im.size[0] > 400
    text = page.read_text()
    assert "data:image/png;base64," in text and "abc123" in text and "proposed P^E 0.2" in text
    back = list(csv.DictReader(io.StringIO((out / "summary.csv").read_text())))
    assert len(back) == 5 and math.isclose(float(back[1]["spl"]), 0.8)
    assert (out / "summary.md").read_text().count("\n") == 2 + 5


@pytest.mark.slow
def test_report_command_on_a_real_sweep(house, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from connav.agent import AgentConfig
    from connav.eval.runner import SweepConfig, load_rows, run_sweep
    from test_cli import assert_error, assert_ok, run

    house.scene.save(tmp_path / "scene")
    cfg = SweepConfig(
        scenes=(str(tmp_path / "scene"),),
        scenarios=("start",),
        methods=("frontier", "proposed", "wo_merge"),
        p_errors=(0.0,),
        targets=2,
        agent=AgentConfig(max_steps=20),
    )
    db = tmp_path / "r.sqlite"
    run_sweep(cfg, db, progress=False)
    r = run("report", "--db", db, "--out", tmp_path / "out")
    assert_ok(r)
    assert (tmp_path / "out" / "report.html").is_file()
    text = (tmp_path / "out" / "summary.csv").read_text()
    assert "proposed P^E 0" in text and "frontier" in text
    # One scenario: proposed and wo_merge on one target, re-run with the store's metrics.
    page = (tmp_path / "out" / "report.html").read_text()
    assert len(list((tmp_path / "out").glob("episode_*.png"))) == page.count("<figure>") == 2
    assert "proposed P^E 0: SPL" in page and "wo_merge: SPL" in page
    assert "code changed" not in page
    assert len(load_rows(db)) == 6
    assert_error(run("report", "--db", tmp_path / "none.sqlite", "--out", tmp_path / "o2"),
                 "none.sqlite", absent=(tmp_path / "o2",))  # fmt: skip


@pytest.mark.slow
def test_demo_writes_the_report(tmp_path: Path) -> None:
    """`connav demo` (what `make demo` runs), shrunk to one target: the house pictures, the
    store of its 10 episodes and the report; a rerun resumes and runs nothing."""
    from connav.eval.runner import load_rows
    from test_cli import assert_ok, run

    out = tmp_path / "demo"
    r = run("demo", "--out", out, "--targets", 1, "--workers", 2)
    assert_ok(r)
    for name in ("map.png", "targets.png", "report.html", "spl_per_target.png", "summary.csv"):
        assert (out / name).is_file(), name
    rows = load_rows(out / "results.sqlite")
    assert len(rows) == 2 * 5  # 2 scenarios × (proposed at 3 P^E + wo_merge + frontier)
    assert "proposed P^E 0.5" in (out / "report.html").read_text()
    again = run("demo", "--out", out, "--targets", 1, "--workers", 2)
    assert_ok(again)
    assert "0 episodes run (10 already there)" in again.stdout


def test_reproduce_refuses_a_bad_executor_before_running(tmp_path: Path) -> None:
    from test_cli import assert_error, run

    out = tmp_path / "rep"
    assert_error(run("reproduce", "--out", out, "--executor", "gpu"), "unknown executor",
                 absent=(out,))  # fmt: skip


def test_paper_students_rows_get_their_own_labels_and_panels() -> None:
    from connav.eval.report import PAPER_PREFIX

    paper = [dict(r, student="paper") for r in ROWS[:4]]
    assert config_label(paper[0]) == PAPER_PREFIX + "wo_merge"
    curves = spl_curves(ROWS[:4] + paper)
    assert list(curves) == ["start", "start (paper's student)"]
    assert curves["start (paper's student)"] == curves["start"]  # same rows, own panel
    labels = [s["config"] for s in summarise_rows(ROWS[:4] + paper)]
    assert labels == ["wo_merge", "frontier", "paper: wo_merge", "paper: frontier"]


def test_paired_summary_by_hand() -> None:
    from connav.eval.report import paired_summary

    table = {(p["config"], p["baseline"]): p for p in paired_summary(ROWS)}
    # proposed P^E 0.2 on targets 0 and 1: 1.0 and 0.6 against wo_merge's 0.5 and 0.0.
    p = table[("proposed P^E 0.2", "wo_merge")]
    assert p["pairs"] == 2 and p["spl_diff"] == pytest.approx((0.5 + 0.6) / 2)
    assert (p["better"], p["worse"], p["equal"]) == (2, 0, 0)
    assert p["ci_low"] == pytest.approx(0.5) and p["ci_high"] == pytest.approx(0.6)
    # ... and against frontier's 0.25 and 0.75: +0.75 and -0.15.
    f = table[("proposed P^E 0.2", "frontier")]
    assert f["spl_diff"] == pytest.approx(0.3) and (f["better"], f["worse"]) == (1, 1)
    # P^E 0 has target 0 only: one pair each; learned has no baseline in start_goal.
    assert table[("proposed P^E 0", "wo_merge")]["pairs"] == 1
    assert not any(k[0] == "proposed (learned)" for k in table)


def test_failure_summary_by_hand() -> None:
    from connav.eval.report import failure_markdown, failure_summary

    rows = [
        row("start", "wo_merge", 0, 0.5, end_reason="detected"),
        row("start", "wo_merge", 1, 0.0, end_reason="budget", entered_goal=True,
            nearest_target_m=0.4, subgoals_excluded=3, subgoals_repeated=1),
        row("start", "wo_merge", 2, 0.0, end_reason="explored", entered_goal=False,
            nearest_target_m=2.0, subgoals_excluded=1, subgoals_repeated=0),
        row("start", "frontier", 0, 0.0, end_reason="budget"),  # an older store's row
    ]  # fmt: skip
    wo, fr = failure_summary(rows)
    assert (wo["detected"], wo["budget"], wo["explored"], wo["failures"]) == (1, 1, 1, 2)
    assert wo["entered_goal"] == 1 and wo["nearest_m"] == pytest.approx(1.2)
    assert wo["excluded"] == pytest.approx(2.0) and wo["repeated"] == pytest.approx(0.5)
    assert fr["failures"] == 1 and fr["entered_goal"] is None and fr["nearest_m"] is None
    text = failure_markdown([wo, fr])
    assert "| start | frontier | 1 | 0 | 1 | 0 | 0 | – | – | – | – |" in text
