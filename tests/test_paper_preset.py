"""The paper's student stays exactly as it was: ``--preset paper`` rows equal the published
paper sweep (``docs/results_paper_house0.jsonl.gz``) on a sample of its episodes."""

from __future__ import annotations

import dataclasses
import gzip
import json
from pathlib import Path

import pytest

from connav.eval.runner import load_rows, preset, run_sweep

DOCS = Path(__file__).resolve().parents[1] / "docs"
# Every column the published rows hold, but the ones that depend on the machine or the run.
_VOLATILE = {"wall_s", "run"}


def _published() -> dict[tuple[object, ...], dict[str, object]]:
    with gzip.open(DOCS / "results_paper_house0.jsonl.gz", "rt", encoding="utf-8") as f:
        rows = [json.loads(line) for line in f]
    return {(r["scenario"], r["method"], r["p_e"], r["target_id"]): r for r in rows}


@pytest.mark.slow
def test_paper_preset_reproduces_published_rows(tmp_path: Path) -> None:
    # Two targets whose 16 episodes are short, all eight configurations of both scenarios.
    cfg = dataclasses.replace(
        preset("paper"), targets=(10, 56), scene_cache=str(tmp_path / "scenes")
    )
    assert cfg.agent.student == "paper"
    run_sweep(cfg, tmp_path / "paper.sqlite", executor="serial")
    published = _published()
    rows = load_rows(tmp_path / "paper.sqlite")
    assert len(rows) == 2 * 2 * 8
    for row in rows:
        key = (row["scenario"], row["method"], row["p_e"], row["target_id"])
        want = published[key]
        for name, value in want.items():
            if name in _VOLATILE:
                continue
            got = row[name]
            assert got == value, (key, name, got, value)


def test_default_sweep_is_the_search_student() -> None:
    from connav.eval.runner import SweepConfig

    assert SweepConfig().agent.student == "search"
    paper = preset("paper")
    assert dataclasses.replace(paper, agent=SweepConfig().agent) == SweepConfig()
