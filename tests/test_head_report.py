"""``connav head report``: its tables and its refusals (the figures themselves take minutes
per house and are measured in ``docs/object_map.md``)."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from connav.cli import app
from connav.errors import ConnavError
from connav.eval.head_report import check_measures, markdown_tables


def test_tables_by_hand() -> None:
    rows = [
        {
            "house": 0,
            "measure": "episodes",
            "scenario": "start",
            "n": 100,
            "auc": 0.9934,
            "within_1m": 0.84,
            "median_error_m": 0.341,
            "within_1m_erased": 0.02,
            "claims_erased": 0.3,
            "within_1m_erased_argmax": 0.15,
        },
        {
            "house": 0,
            "measure": "tour",
            "scenario": "",
            "n": 88,
            "auc": 0.98,
            "within_1m": 0.9,
            "median_error_m": 0.3,
            "within_1m_erased": 0.0,
            "claims_erased": 0.0,
            "within_1m_erased_argmax": 0.0,
        },
        {
            "house": 1,
            "measure": "retrieval",
            "similarity": "head",
            "gallery_px": 128,
            "n": 104,
            "top1": 0.875,
            "top5": 0.99,
            "erased_top1": 0.0192,
        },
        {
            "house": 1,
            "measure": "retrieval",
            "similarity": "head",
            "pool": 3,
            "gallery_px": 224,
            "n": 104,
            "top1": 0.9615,
            "top5": 1.0,
            "erased_top1": 0.0,
        },
        {
            "house": 1,
            "measure": "retrieval",
            "similarity": "cosine",
            "pool": 1,
            "gallery_px": 224,
            "n": 104,
            "top1": 0.8,
            "top5": 0.97,
            "erased_top1": 0.02,
        },
    ]
    lines = markdown_tables(rows).splitlines()
    assert lines[2] == "| 0 | episodes | start | 100 | 0.993 | 0.84 | 0.34 | 0.02 | 0.30 | 0.15 |"
    assert lines[3] == "| 0 | tour | – | 88 | 0.980 | 0.90 | 0.30 | 0.00 | 0.00 | 0.00 |"
    assert lines[4] == ""
    assert lines[7] == "| 1 | head | cells | 128 | 104 | 0.875 | 0.990 | 0.019 |"
    assert lines[8] == "| 1 | head | blocks of 3 x 3 | 224 | 104 | 0.962 | 1.000 | 0.000 |"
    assert lines[9] == "| 1 | cosine | image | 224 | 104 | 0.800 | 0.970 | 0.020 |"
    assert len(lines) == 10


def test_measures_are_checked() -> None:
    assert check_measures(["tour", "retrieval"]) == ("tour", "retrieval")
    with pytest.raises(ConnavError, match="tours"):
        check_measures(["tours"])
    with pytest.raises(ConnavError, match="none"):
        check_measures([])


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--measures", "maps"], "maps"),
        (["--measures", ","], "none"),
        (["--out", "{tmp}/table.txt"], ".md"),
        (["--houses", "0-x"], "seeds"),
        (["--targets", "-1"], "--targets"),
    ],
)
def test_bad_options_are_one_error_line(args: list[str], fragment: str, tmp_path: Path) -> None:
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    res = CliRunner().invoke(app, ["head", "report", *args])
    assert res.exit_code != 0
    assert fragment in res.output and res.output.count("\n") == 1
    assert not list(tmp_path.iterdir())  # nothing written
