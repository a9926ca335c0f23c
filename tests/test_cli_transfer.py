"""The transfer-side commands: history record/check, head train/eval argument errors, and
``episode run --method proposed``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from connav.cli import parse_seeds
from connav.errors import ConnavError
from test_cli import assert_error, assert_ok, run


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("house0") / "scene"
    assert_ok(run("scene", "generate", "--seed", 0, "--out", out))
    return out


def test_history_record_and_check(scene_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "hist"
    r = run("history", "record", "--scene", scene_dir, "--target", 0, "--out", out,
            "--camera-px", 64)  # fmt: skip
    assert_ok(r)
    assert (out / "history.csv").is_file() and (out / "camera.json").is_file()
    r = run("history", "check", out)
    assert_ok(r)
    summary = json.loads(r.stdout)
    assert summary["camera_px"] == [64, 64] and summary["depth"] and summary["views"] > 5
    assert_error(run("history", "record", "--scene", scene_dir, "--target", 0, "--out", out),
                 "exists already")  # fmt: skip
    assert_error(run("history", "record", "--scene", scene_dir, "--out", tmp_path / "x"),
                 "--target", absent=(tmp_path / "x",))  # fmt: skip
    assert_error(run("history", "record", "--scene", scene_dir, "--target", 9999,
                     "--out", tmp_path / "y"), "9999", absent=(tmp_path / "y",))  # fmt: skip
    # The learned localiser trains once, is saved next to the history and is reused.
    r = run("history", "localizer", out)
    assert_ok(r)
    first = json.loads(r.stdout)
    assert first["places"] >= 1 and first["train_views"] == summary["views"]
    saved = list((out / ".connav").glob("placenet-*.pt"))
    assert len(saved) == 1
    stamp = saved[0].stat().st_mtime_ns
    assert_ok(r2 := run("history", "localizer", out))
    assert json.loads(r2.stdout) == first and saved[0].stat().st_mtime_ns == stamp
    (out / "history.csv").write_text("t,x,y,yaw,action,image\n0,0,0,nan,,images/000000.png\n")
    assert_error(run("history", "check", out), "row 2", "finite")


def test_head_commands_refuse_bad_arguments(tmp_path: Path) -> None:
    assert_error(run("head", "train", "--out", tmp_path / "h.pt", "--seeds", "5-1"), "seeds")
    assert_error(run("head", "train", "--out", tmp_path / "h.txt"), ".pt")
    assert_error(run("head", "train", "--out", tmp_path / "h.pt", "--closeups", "-1"), "--closeups")
    out = tmp_path / "h.pt"
    assert_error(run("head", "train", "--out", out, "--closeup-blocks", "2,3"), "needs --closeups")
    for bad, fragment in (("2,x", "whole numbers"), ("2", "one pool"), ("0,3", "one pool")):
        args = ("--closeups", "2", "--closeup-blocks", bad)
        assert_error(run("head", "train", "--out", out, *args), fragment)
    assert_error(run("head", "train", "--out", out, "--members", "0"), "members")
    assert not list(tmp_path.iterdir())  # nothing rendered, nothing written
    assert_error(run("head", "eval", "--trajectory", "maze"), "unknown trajectory")
    assert_error(run("head", "eval", "--weights", tmp_path / "none.pt"), "not found")


def test_parse_seeds() -> None:
    assert parse_seeds("1000-1003") == [1000, 1001, 1002, 1003]
    assert parse_seeds("3,5, 7") == [3, 5, 7]
    assert parse_seeds("1-2,9") == [1, 2, 9]
    for bad in ("", "a-b", "3-1", "1,,x"):
        with pytest.raises(ConnavError, match="seeds"):
            parse_seeds(bad)


@pytest.mark.slow
def test_episode_run_proposed(scene_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "ep"
    r = run("episode", "run", "--scene", scene_dir, "--target", 0, "--scenario", "start_goal",
            "--method", "proposed", "--pe", 0.2, "--out", out)  # fmt: skip
    assert_ok(r)
    rec = json.loads((out / "metrics.json").read_text())
    assert rec["method"] == "proposed" and rec["p_e"] == 0.2 and rec["bytes_down"] > 0
    assert_error(run("episode", "run", "--scene", scene_dir, "--target", 0, "--scenario", "start",
                     "--method", "proposed", "--pe", 2, "--out", tmp_path / "z"),
                 "P^E", absent=(tmp_path / "z",))  # fmt: skip
    assert_error(run("episode", "run", "--scene", scene_dir, "--target", 0, "--scenario", "start",
                     "--method", "proposed", "--localizer", "gps", "--out", tmp_path / "g"),
                 "unknown localizer", absent=(tmp_path / "g",))  # fmt: skip


def test_localizer_eval_refuses_bad_query_encodings(scene_dir: Path) -> None:
    for bad, words in (
        ("128", "must be PX:QUALITY"),
        ("12:50", "an image side must be 16"),
        ("128:75:gif", "unknown image format 'gif'"),
        ("a:b", "must be PX:QUALITY"),
    ):
        assert_error(run("localizer-eval", "--scene", scene_dir, "--query-encoding", bad), words)


@pytest.mark.slow
def test_episode_run_learned_localizer(scene_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "ep"
    r = run("episode", "run", "--scene", scene_dir, "--target", 0, "--scenario", "start_goal",
            "--method", "proposed", "--localizer", "learned", "--out", out)  # fmt: skip
    assert_ok(r)
    rec = json.loads((out / "metrics.json").read_text())
    assert rec["localizer"] == "learned" and rec["p_e"] is None and rec["localizations"] >= 1
    assert_error(run("localizer-eval", "--scene", scene_dir, "--setting", "best"),
                 "unknown --setting")  # fmt: skip


@pytest.mark.slow
def test_readme_proxy_example_runs(scene_dir: Path, tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """The README's Python example, as printed, on a recorded history and a target image."""
    import re

    import numpy as np

    from connav.config import WorldConfig
    from connav.fileio import write_png
    from connav.world.navgrid import NavGrid
    from connav.world.render import Renderer
    from connav.world.scene import Scene
    from connav.world.targets import target_images

    readme = (Path(__file__).parents[1] / "README.md").read_text()
    block = re.search(r"readme-proxy-example.*?```python\n(.*?)```", readme, re.S)
    assert block is not None
    assert_ok(run("history", "record", "--scene", scene_dir, "--target", 0,
                  "--out", tmp_path / "hist7", "--camera-px", 96))  # fmt: skip
    scene, cfg = Scene.load(scene_dir), WorldConfig()
    renderer = Renderer(scene)
    nav = NavGrid.from_scene(scene, cfg.robot, cfg.map.resolution_m)
    _, images = target_images([scene.object(0)], nav, renderer, 0, cfg.target_image)
    write_png(tmp_path / "target.png", np.asarray(images[0], dtype=np.uint8))
    monkeypatch.chdir(tmp_path)
    exec(compile(block.group(1), "README.md", "exec"), {})
    assert (tmp_path / "teacher_map.png").stat().st_size > 1000
    assert list((tmp_path / "hist7" / ".connav").glob("codes-*.npy"))


def test_head_train_defaults_to_the_default_head_s_recipe(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without options ``head train`` trains what the shipped default head was trained with
    (robot views only); ``--closeups 2`` the ``closeups`` head's recipe, and with
    ``--closeup-blocks 2,3`` the ``blocks`` head's; ``--members 3`` the ``ensemble``'s."""
    import connav.eval.head_training as head_training

    seen: list[object] = []
    members: list[object] = []

    def fake(*args: object, **kwargs: object) -> dict[str, float]:
        seen.append(kwargs["closeups"])
        members.append(kwargs["members"])
        return {"samples_s": 0.0, "training_s": 0.0}

    monkeypatch.setattr(head_training, "train_and_record", fake)
    assert_ok(run("head", "train", "--out", tmp_path / "h.pt"))
    assert_ok(run("head", "train", "--out", tmp_path / "h.pt", "--closeups", 2))
    blocks = ("--closeups", 2, "--closeup-blocks", "2,3")
    assert_ok(run("head", "train", "--out", tmp_path / "h.pt", *blocks))
    assert_ok(run("head", "train", "--out", tmp_path / "h.pt", "--members", 3))
    assert seen[0] is None and seen[3] is None
    assert members == [1, 1, 1, 3]  # the ensemble: three heads of the default recipe
    assert getattr(seen[1], "per_target", None) == 2 and getattr(seen[1], "pools", None) == ()
    # The blocks head's recipe: the same close-ups, learnt at 2 x 2 (128 px) and 3 x 3 cells.
    assert getattr(seen[2], "per_target", None) == 2 and getattr(seen[2], "pools", None) == (2, 3)
