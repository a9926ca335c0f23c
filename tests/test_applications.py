"""The student asks in an answer form (``TransferConfig.answer_form``), the stores keep one
form each, and ``connav applications forms`` (the SPL-against-bytes experiment).

Episodes run on house 0 (the ``house`` fixture) with the student started where the teacher
ended its drive, so its first view is one the teacher took and every form gets an answer;
the fixed-text case runs on the tiny room. The command's grid: house 0 saved to a folder,
scenario ``start``, its first 2 targets, every form and ``wo_merge`` (12 episodes, serial).
"""

from __future__ import annotations

import csv
import dataclasses
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from connav.agent import AgentConfig
from connav.errors import ConnavError
from connav.eval.applications import FORMS, forms_sweeps
from connav.eval.episode import EpisodeRunner, TransferConfig
from connav.eval.runner import (
    ResultStore,
    SweepConfig,
    Task,
    load_rows,
    run_sweep,
    sweep_from_dict,
    sweep_to_dict,
)
from connav.geometry import SE2
from connav.search_student import SearchStudent
from connav.transfer.transport import ANSWER_FORMS, TeacherClient
from connav.transfer.verbal import parse
from connav.world.sim import IndoorSim
from test_cli import assert_error, assert_ok, run
from test_proposed import _Recorder
from test_runner import LATER, RECORD, strip

SHORT = AgentConfig(max_steps=40)
TARGET, SCENARIO = 1, "start_goal"


@pytest.fixture(scope="module")
def runner(house) -> EpisodeRunner:  # type: ignore[no-untyped-def]
    return EpisodeRunner(house.scene, house.config)


def _run(runner: EpisodeRunner, form: str | None) -> Any:
    """One short episode of ``proposed``, the student started at the teacher's last pose."""
    ep = runner.episode(TARGET, SCENARIO, 0)
    start = SE2(*ep.teacher_path[-1])
    transfer = TransferConfig() if form is None else TransferConfig(answer_form=form)
    return runner.run(TARGET, SCENARIO, "proposed", 0, SHORT, start, transfer)


def _without_wall(rec: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in rec.items() if k != "wall_s"}


def test_each_form_runs_an_episode_and_merges_the_teachers_map(runner) -> None:  # type: ignore[no-untyped-def]
    out = {f: _run(runner, f) for f in ANSWER_FORMS}
    default = _run(runner, None)
    # sparse is the default, field for field, and its record names no form.
    assert _without_wall(out["sparse"].record()) == _without_wall(default.record())
    assert "answer_form" not in default.record()
    for form, o in out.items():
        rec = o.record()
        assert rec.get("answer_form", "sparse") == form
        assert o.trace.transfer_errors == []
        assert o.student.teacher_aligned, form  # something was merged
        assert max(float(a.max()) for a in o.student.teacher_aligned) > 0.5, form
        assert rec["merged_map_error_m"] is not None and rec["merged_map_error_m"] < 2.5, form
        assert rec["bytes_up"] > 0 and rec["bytes_down"] > 0
    maps = {f: out[f].student.teacher_map for f in ("sparse", "dense", "peaks1", "peaks5")}
    assert all(m is not None and len(m.indices) for m in maps.values())
    sparse, dense = maps["sparse"], maps["dense"]
    assert sparse is not None and dense is not None
    # dense: the whole map, below even odds too, and more bytes than sparse.
    assert len(dense.indices) > len(sparse.indices)
    assert (dense.values < 0.5).sum() > 0
    assert out["dense"].record()["bytes_down"] > out["sparse"].record()["bytes_down"]
    assert maps["peaks1"] is not None and len(maps["peaks1"].indices) == 1
    assert maps["peaks5"] is not None and 1 <= len(maps["peaks5"].indices) <= 5
    # The map forms localise as sparse does; text never asks where it is.
    for form in ("dense", "peaks1", "peaks5"):
        assert out[form].trace.localizations == out["sparse"].trace.localizations >= 1
    text = out["text"]
    assert text.trace.localizations == 0 and text.student.teacher_map is None
    assert text.student.teacher_text is not None and parse(text.student.teacher_text)
    assert text.record()["teacher_text"] == text.student.teacher_text
    assert all("teacher_text" not in o.record() for f, o in out.items() if f != "text")
    assert len(text.student.teacher_aligned) == 1
    # One query up (a code and the first view), one sentence down.
    assert text.record()["bytes_down"] < 200


FIXED_TEXT = "Most likely 2.0 m ahead and 1.0 m to the left of the view you sent (p 0.90)."


def test_the_text_prior_peaks_where_the_words_say(tiny, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from conftest import tiny_proxy

    proxy = tiny_proxy(tiny)  # a real proxy whose words are fixed
    sent: list[np.ndarray] = []

    def describe(code: np.ndarray, view: np.ndarray) -> str:
        sent.append(view)
        return FIXED_TEXT

    monkeypatch.setattr(proxy, "describe", describe)
    sim = IndoorSim(tiny.scene, tiny.config)
    code = proxy.matcher.target_code(proxy.history.rgb[:1])[0]
    cfg = dataclasses.replace(AgentConfig(max_steps=12), method="proposed")

    def student_of(transport: _Recorder) -> SearchStudent:
        return SearchStudent(
            sim,
            code,
            proxy.matcher,
            cfg,
            tiny.config,
            np.random.default_rng(0),
            TeacherClient(transport),  # type: ignore[arg-type]
            answer_form="text",
        )

    transport = _Recorder(proxy)
    student = student_of(transport)
    first = sim.reset(SE2(1.05, 2.05, 0.7))
    student.observe(first)
    student.ask_teacher_map()
    assert len(transport.requests) == 1 and len(sent) == 1
    assert sent[0].shape == first.rgb.shape  # the first view went, as a 128 px image
    # By hand: the own frame is the start pose, so the view sent stands at its origin
    # facing +x; 2.0 m ahead, 1.0 m left is (x, y) = (2.0, 1.0). The student's grid is
    # centred on the start: cell centres at -25.0 + 0.1 i, so (row, col) = (260, 270).
    assert student.grid.resolution_m == pytest.approx(0.1)
    (prior,) = student.teacher_aligned
    rc = np.unravel_index(int(np.argmax(prior)), prior.shape)
    assert (int(rc[0]), int(rc[1])) == (260, 270)
    assert float(prior.max()) == pytest.approx(0.9, abs=1e-6)
    # A short episode asks that one question and nothing more: no localisation for words.
    transport = _Recorder(proxy)
    student = student_of(transport)
    trace = student.run(2, sim.reset(SE2(1.05, 2.05, 0.7)))
    assert trace.steps > 0 and trace.localizations == 0
    assert len(transport.requests) == 1 and student.teacher_text == FIXED_TEXT


@pytest.mark.parametrize("bad", ["peaks", "peaks0", "peaks65", "peaks05", "words", "", "Sparse"])
def test_an_unknown_form_is_refused_naming_the_known(bad: str) -> None:
    for make in (
        lambda: TransferConfig(answer_form=bad),
        lambda: sweep_from_dict({"answer_form": bad}),
    ):
        with pytest.raises(ConnavError) as err:
            make()
        msg = str(err.value)
        assert f"unknown answer_form {bad!r}" in msg
        assert "sparse, dense, peaks1" in msg and "text" in msg
    with pytest.raises(ConnavError, match="config field 'answer_form'"):
        sweep_from_dict({"answer_form": bad})


def test_named_forms_and_peaks_k_are_accepted() -> None:
    for f in (*ANSWER_FORMS, "peaks2", "peaks64"):
        assert TransferConfig(answer_form=f).answer_form == f
    assert set(FORMS) == set(ANSWER_FORMS)


def test_a_sweep_names_its_form_only_when_not_sparse() -> None:
    assert "answer_form" not in sweep_to_dict(SweepConfig())
    assert sweep_to_dict(SweepConfig(answer_form="text"))["answer_form"] == "text"
    assert sweep_from_dict(sweep_to_dict(SweepConfig(answer_form="peaks5"))).answer_form == "peaks5"


def _task(form: str = "sparse", method: str = "proposed") -> Task:
    pe, loc = (0.4, "synthetic") if method == "proposed" else (None, None)
    return Task(
        "s", RECORD["scenario"], RECORD["target_id"], RECORD["seed"], method, pe, loc, None, form
    )


def _row(task: Task) -> dict[str, Any]:
    row = {**RECORD, **LATER, "method": task.method, "p_e": task.p_e, "localizer": task.localizer}
    if task.answer_form != "sparse":
        row["answer_form"] = task.answer_form
    return row


def test_a_database_of_one_form_refuses_another(tmp_path: Path) -> None:
    db = tmp_path / "text.sqlite"
    text_cfg = SweepConfig(answer_form="text")
    store = ResultStore.open(db, text_cfg, "serial", 1, 2)
    t = _task("text")
    store.insert(t, _row(t))
    floor = _task(method="wo_merge")  # a baseline in a text sweep asks in no form
    store.insert(floor, _row(floor))
    # A proposed row of another form is never inserted, nor one that came back otherwise.
    other = _task("sparse")._replace(seed=9)
    with pytest.raises(ConnavError, match=r"answer_form 'text'.*needs a database of its own"):
        store.insert(other, {**_row(other), "seed": 9})
    with pytest.raises(ConnavError, match="came back with answer_form='dense'"):
        store.insert(t._replace(seed=8), {**_row(t), "seed": 8, "answer_form": "dense"})
    store.close()
    assert [r.get("answer_form") for r in load_rows(db)] == ["text", None]
    # A sweep of another form is refused, resumed or not, naming both forms.
    for resume in (False, True):
        with pytest.raises(ConnavError) as err:
            ResultStore.check(db, SweepConfig(), resume)
        assert "answer_form 'text'" in str(err.value) and "asks 'sparse'" in str(err.value)
        assert "database of its own" in str(err.value)
    assert ResultStore.check(db, text_cfg, True) == {_task("text").key(), floor.key()}
    # A database written before the forms (its config names none) is sparse, resumable.
    old = tmp_path / "old.sqlite"
    store = ResultStore.open(old, SweepConfig(), "serial", 1, 1)
    s = _task("sparse")
    store.insert(s, _row(s))
    store.close()
    assert ResultStore.check(old, SweepConfig(), True) == {s.key()}
    with pytest.raises(ConnavError, match="answer_form 'sparse', this sweep asks 'peaks1'"):
        ResultStore.check(old, SweepConfig(answer_form="peaks1"), True)


# --------------------------------------------------------------------------- the command


def _table(md: str) -> dict[tuple[str, str], list[str]]:
    cells = {}
    for line in md.splitlines()[2:]:
        parts = [p.strip() for p in line.strip("|").split("|")]
        cells[(parts[0], parts[1])] = parts[2:]
    return cells


def test_the_forms_command_writes_the_rows_means(house_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "forms"
    args = ["applications", "forms", "--scene", house_dir, "--targets", 2, "--scenarios"]
    res = run(*args, "start", "--out", out, "--executor", "serial", "--no-progress")
    assert_ok(res)
    dbs = {f: out / f"{f}.sqlite" for f in (*FORMS, "wo_merge")}
    assert all(p.is_file() for p in dbs.values()) and (out / "spl_bytes.png").is_file()
    table = _table((out / "forms.md").read_text())
    assert res.stdout == (out / "forms.md").read_text()
    with (out / "forms.csv").open() as fh:
        by_csv = {(r["scenario"], r["config"]): r for r in csv.DictReader(fh)}
    assert set(table) == set(by_csv) == {("start", f) for f in dbs}
    for name, db in dbs.items():
        rows = load_rows(db)
        assert len(rows) == 2 and {r["scenario"] for r in rows} == {"start"}
        assert {r["method"] for r in rows} == {"wo_merge" if name == "wo_merge" else "proposed"}
        forms = {r.get("answer_form", "sparse") for r in rows if r["method"] == "proposed"}
        assert forms <= {name}
        spl = sum(r["spl"] for r in rows) / 2
        success = sum(bool(r["success"]) for r in rows) / 2
        down = sum(r["bytes_down"] for r in rows) / 2
        up = sum(r["bytes_up"] for r in rows) / 2
        episodes, succ, spl_ci, down_txt, up_txt = table[("start", name)]
        assert episodes == "2" and succ == f"{success:.2f}"
        m = re.fullmatch(r"(\S+) \((\S+)–(\S+)\)", spl_ci)
        assert m is not None and m.group(1) == f"{spl:.3f}"
        assert float(m.group(2)) <= spl + 5e-4 and spl - 5e-4 <= float(m.group(3))
        assert (down_txt, up_txt) == (f"{down:,.0f}", f"{up:,.0f}")
        c = by_csv[("start", name)]
        assert float(c["spl"]) == pytest.approx(spl, abs=1e-12)
        assert (float(c["bytes_down"]), float(c["bytes_up"])) == (down, up)
        if name == "wo_merge":
            assert down == up == 0
    # The sweeps ran together, with the rows each would give alone.
    for name in ("text", "sparse"):
        cfg = next(
            c for c, db in forms_sweeps(out, str(house_dir), 2, ["start"]) if db == dbs[name]
        )
        alone = tmp_path / f"alone_{name}.sqlite"
        run_sweep(cfg, alone, "serial", progress=False)
        assert strip(load_rows(alone)) == strip(load_rows(dbs[name]))
    # A rerun resumes: nothing to run, the same table.
    before = (out / "forms.md").read_text()
    assert_ok(run(*args, "start", "--out", out, "--executor", "serial", "--no-progress"))
    assert (out / "forms.md").read_text() == before


@pytest.mark.parametrize(
    ("over", "fragments"),
    [
        (["--targets", "0"], ["'targets'", ">= 1"]),
        (["--targets", "5000"], ["asks for 5000 targets"]),
        (["--forms", "sparse,bogus"], ["unknown answer_form 'bogus'", "known: sparse"]),
        (["--forms", "text,text"], ["'text' is listed twice"]),
        (["--forms", "sparse,,text"], ["--forms must be names"]),
        (["--scenarios", "nowhere"], ["unknown scenario 'nowhere'"]),
        (["--scene", "house:x"], ["house:SEED"]),
        (["--executor", "nope"], ["unknown executor 'nope'"]),
        (["--workers", "0"], ["--workers must be >= 1"]),
    ],
)
def test_bad_forms_options_give_one_error_and_write_nothing(
    house_dir: Path, tmp_path: Path, over: list[str], fragments: list[str]
) -> None:
    out = tmp_path / "never"
    opts = {"--scene": str(house_dir), "--targets": "2", "--scenarios": "start"}
    opts.update({"--executor": "serial", **dict(zip(over[::2], over[1::2]))})
    res = run("applications", "forms", *[x for kv in opts.items() for x in kv], "--out", out)
    assert_error(res, *fragments, absent=(out,))


def test_a_report_names_the_form_of_its_rows() -> None:
    from connav.eval.report import _label_order, config_label

    row = {"method": "proposed", "localizer": "synthetic", "p_e": 0.0}
    assert config_label(row) == "proposed P^E 0"
    assert config_label({**row, "answer_form": "text"}) == "proposed P^E 0 (text)"
    labels = {"wo_merge", "proposed P^E 0.2 (text)", "proposed P^E 0 (text)"}
    assert _label_order(labels) == ["proposed P^E 0 (text)", "proposed P^E 0.2 (text)", "wo_merge"]


def test_the_auction_command_writes_the_table_of_its_rows(house_dir: Path, tmp_path: Path) -> None:
    """Two targets, one scenario, two teachers: three databases; the table is the one the
    rows give (computed again here from the databases), and a rerun resumes."""
    from connav.eval.auction_eval import auction_markdown, auction_table, experiment_rows

    out = tmp_path / "auction"
    args = ["applications", "auction", "--scene", house_dir, "--targets", 2, "--scenarios"]
    res = run(*args, "start_goal", "--teachers", 2, "--out", out, "--executor", "serial",
              "--no-progress")  # fmt: skip
    assert_ok(res)
    rows = experiment_rows(out)
    assert {k: len(v) for k, v in rows.items()} == {"auction": 2, "random": 2, "oracle": 2,
                                                    "wo_merge": 2}  # fmt: skip
    assert all(r["teachers"] == 2 for r in rows["auction"] + rows["random"])
    assert {r["teacher_choice"] for r in rows["random"]} == {"random"}
    md = (out / "auction.md").read_text()
    assert md == res.stdout == auction_markdown(auction_table(rows))
    assert_ok(run(*args, "start_goal", "--teachers", 2, "--out", out, "--executor", "serial",
                  "--no-progress"))  # fmt: skip
    assert (out / "auction.md").read_text() == md


@pytest.mark.parametrize(
    ("over", "fragments"),
    [
        (["--teachers", "1"], ["--teachers must be >= 2"]),
        (["--teachers", "40"], ["'teachers'", "1..16"]),
        (["--scenarios", "nowhere"], ["unknown scenario 'nowhere'"]),
        (["--workers", "0"], ["--workers must be >= 1"]),
    ],
)
def test_bad_auction_options_give_one_error_and_write_nothing(
    house_dir: Path, tmp_path: Path, over: list[str], fragments: list[str]
) -> None:
    out = tmp_path / "never"
    opts = {"--scene": str(house_dir), "--targets": "2", "--scenarios": "start"}
    opts.update({"--executor": "serial", **dict(zip(over[::2], over[1::2]))})
    res = run("applications", "auction", *[x for kv in opts.items() for x in kv], "--out", out)
    assert_error(res, *fragments, absent=(out,))
