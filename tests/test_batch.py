"""``run_batch``: same rows whatever the worker count; a rerun resumes from the partial rows."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from connav.eval.batch import run_batch, summarise

pytestmark = pytest.mark.slow


def _strip(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in ("wall_s", "same_as_p_e")} for r in rows]


def test_workers_and_resume_give_the_same_rows(house, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    scene = tmp_path / "scene"
    house.scene.save(scene)
    ids = [o.id for o in house.scene.targets[:2]]
    one = run_batch(scene, ids, ["start"], ["frontier"], 0, tmp_path / "a.jsonl", workers=1)
    assert [(r["target_id"], r["method"], r["p_e"]) for r in one] == [
        (ids[0], "frontier", None),
        (ids[1], "frontier", None),
    ]
    # A killed run leaves its finished rows in OUT.partial (and maybe a cut line): the rerun
    # runs only the rest, here with two workers.
    out = tmp_path / "b.jsonl"
    partial = out.with_name(out.name + ".partial")
    partial.write_text(json.dumps(one[0], sort_keys=True) + "\n" + '{"target_id": 3, "sc')
    two = run_batch(scene, ids, ["start"], ["frontier"], 0, out, workers=2)
    assert two[0] == one[0]  # taken from the partial file, wall time and all
    assert _strip(two) == _strip(one)
    assert not partial.exists()
    assert [json.loads(line) for line in out.read_text().splitlines()] == two
    s = summarise(two)
    assert len(s) == 1 and s[0]["episodes"] == 2 and s[0]["localizer"] is None
    assert s[0]["success"] == sum(r["success"] for r in two) / 2
