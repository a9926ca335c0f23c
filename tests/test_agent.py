"""The student's loop end to end on a generated house: success, determinism, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from connav.agent import AgentConfig
from connav.cli import app
from connav.errors import ConnavError
from connav.eval.episode import EpisodeRunner
from connav.world.scene import Scene

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def runner(house) -> EpisodeRunner:  # type: ignore[no-untyped-def]
    return EpisodeRunner(house.scene, house.config)


def test_two_same_seed_rollouts_are_identical(runner: EpisodeRunner) -> None:
    target = runner.scene.targets[0].id
    cfg = AgentConfig(max_steps=60)
    a = runner.run(target, "start", "wo_merge", 3, cfg)
    b = runner.run(target, "start", "wo_merge", 3, cfg)
    assert a.metrics == b.metrics
    assert a.trace.positions_world == b.trace.positions_world
    assert a.trace.subgoals_own == b.trace.subgoals_own
    np.testing.assert_array_equal(a.student.object_map.logodds(), b.student.object_map.logodds())


def test_frontier_baseline_is_seeded(runner: EpisodeRunner) -> None:
    target = runner.scene.targets[1].id
    cfg = AgentConfig(max_steps=80)
    a = runner.run(target, "start", "frontier", 5, cfg)
    b = runner.run(target, "start", "frontier", 5, cfg)
    assert a.trace.positions_world == b.trace.positions_world


def test_object_map_views(runner: EpisodeRunner) -> None:
    """The paper's student: look_around: the first view and the turns once around feed the
    object map; every: every action's view does. The obstacle map is built from every action
    either way."""
    target = runner.scene.targets[3].id
    counts = {}
    for views in ("look_around", "every"):
        cfg = AgentConfig(max_steps=60, object_map_views=views, student="paper")
        res = runner.run(target, "start", "wo_merge", 0, cfg)
        res.student.flush_views()
        counts[views] = (res.student.object_map.n_views, res.trace.steps)
    n_spin, steps = counts["look_around"]
    turns_once_around = 8  # 360° / 45°
    assert n_spin % turns_once_around == 1 and turns_once_around < n_spin < steps
    assert counts["every"][0] == counts["every"][1] + 1  # the first view and one per action
    with pytest.raises(ConnavError, match="object_map_views"):
        runner.run(target, "start", "wo_merge", 0, AgentConfig(object_map_views="some"))


def test_shared_view_codes_change_nothing(house) -> None:  # type: ignore[no-untyped-def]
    """With the runner's view caches (renders by pose, codes by pixels, map updates by depth
    image and pose; one torch thread, as a sweep's workers run) an episode gives the record it
    gives without; run again, every render, every view's code and every map update is a
    hit."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cached = EpisodeRunner(house.scene, house.config, view_cache=True)
        plain = EpisodeRunner(house.scene, house.config)
        target = house.scene.targets[4].id
        cfg = AgentConfig(max_steps=50)
        records = [r.run(target, "start", "wo_merge", 1, cfg).record() for r in (cached, plain)]
        calls: list[int] = []
        codes = cached.matcher.view_codes

        def counting(images: np.ndarray) -> np.ndarray:
            calls.append(len(images))
            return codes(images)

        cached.matcher.view_codes = counting  # type: ignore[method-assign]
        renders = cached.sim.render_cache
        assert renders is not None and renders.hits > 0  # the episode's own revisits
        misses = renders.misses
        memo = cached._depth_memo
        assert memo is not None and memo.misses > 0
        memo_misses = memo.misses
        records.append(cached.run(target, "start", "wo_merge", 1, cfg).record())
        assert renders.misses == misses  # the second run rendered nothing
        assert memo.misses == memo_misses and memo.hits > 0  # nor updated a map from scratch
    finally:
        torch.set_num_threads(before)
    for r in records:
        r.pop("wall_s")
    assert records[0] == records[1] == records[2]
    assert calls == []  # the second run computed no code at all
    cached.forget_teachers()
    assert cached._view_codes == {} and len(memo) == 0


def test_hypotheses_reach_the_localiser(runner: EpisodeRunner) -> None:
    """TransferConfig.hypotheses is the number of hypotheses the proxy answers with."""
    from connav.eval.episode import TransferConfig
    from connav.geometry import SE2
    from connav.transfer.messages import LocalizeQuery, decode, encode
    from connav.transfer.proxy import encode_image

    target = runner.scene.targets[0].id
    episode = runner.episode(target, "start_goal", 0)
    for n in (1, 3):
        proxy = runner.configured_proxy(episode, TransferConfig(hypotheses=n))
        view = runner.sim.reset(SE2(*episode.teacher_path[0]))  # a view the teacher had
        reply = decode(proxy.handle(encode(LocalizeQuery(1, encode_image(view.rgb)))))
        assert len(reply.hypotheses) == n  # type: ignore[union-attr]
    with pytest.raises(ConnavError, match="hypotheses"):
        TransferConfig(hypotheses=0)


def test_metrics_are_consistent_with_the_trace(runner: EpisodeRunner) -> None:
    target = runner.scene.targets[2].id
    res = runner.run(target, "start_goal", "wo_merge", 0, AgentConfig(max_steps=200))
    m = res.metrics
    xy = np.asarray(res.trace.positions_world)
    assert m.path_length_m == pytest.approx(float(np.sum(np.hypot(*np.diff(xy, axis=0).T))))
    assert m.steps == res.trace.steps <= 200
    assert 0.0 <= m.spl <= 1.0 and 0.0 <= m.soft_spl <= 1.0
    if m.success:
        assert res.trace.end_reason == "detected" and m.spl > 0
        # The robot is where the detector fired: within detection range of the target.
        c = runner.scene.object(target).centre
        assert np.hypot(xy[-1, 0] - c[0], xy[-1, 1] - c[1]) <= 1.6 + 1.0
    else:
        assert m.spl == 0.0


def test_a_start_facing_the_target_succeeds_at_once(runner: EpisodeRunner) -> None:
    target = runner.scene.targets[3]
    ep = runner.run(target.id, "start", "frontier", 0, AgentConfig(max_steps=1)).episode
    cell = ep.goal_cells[0]
    xy = runner.sim.nav.grid.cell_to_world(cell[None])[0]
    c = target.centre
    from connav.geometry import SE2

    start = SE2(float(xy[0]), float(xy[1]), float(np.arctan2(c[1] - xy[1], c[0] - xy[0])))
    res = runner.run(target.id, "start", "frontier", 0, AgentConfig(max_steps=5), start)
    assert res.metrics.success and res.trace.steps == 0 and res.metrics.spl == 1.0


def test_unknown_method_and_wall_start_are_refused(runner: EpisodeRunner) -> None:
    from connav.geometry import SE2

    target = runner.scene.targets[0].id
    with pytest.raises(ConnavError, match="unknown method"):
        runner.run(target, "start", "teleport", 0)
    with pytest.raises(ConnavError, match="unknown scenario"):
        runner.run(target, "nowhere", "wo_merge", 0)
    room = runner.scene.rooms[0]
    with pytest.raises(ConnavError, match=r"inside a wall|not on free floor"):
        runner.run(target, "start", "wo_merge", 0, student_start=SE2(room.x_min + 0.05, 1.0, 0))


def test_cli_episode_run_writes_metrics_and_picture(tmp_path: Path, house) -> None:  # type: ignore[no-untyped-def]
    scene_dir = tmp_path / "scene"
    house.scene.save(scene_dir)
    out = tmp_path / "ep"
    target = house.scene.targets[4].id
    res = CliRunner().invoke(
        app,
        [
            "episode",
            "run",
            "--scene",
            str(scene_dir),
            "--target",
            str(target),
            "--scenario",
            "start",
            "--method",
            "frontier",
            "--seed",
            "1",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["target_id"] == target and metrics["method"] == "frontier"
    assert set(metrics) >= {
        "success",
        "spl",
        "spl_geodesic",
        "soft_spl",
        "distance_to_goal",
        "path_length_m",
        "steps",
    }
    assert (out / "episode.png").stat().st_size > 10_000


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--target", "99999"], "unknown object id"),
        (["--method", "teleport"], "unknown method"),
        (["--scenario", "elsewhere"], "unknown scenario"),
        (["--start", "0.05,0.05,0"], "outside the house|inside a wall|not on free floor"),
        (["--camera-px", "8"], "AgentConfig.camera_px must be an integer 32..1024"),
    ],
)
def test_cli_episode_run_bad_input(tmp_path: Path, house, args: list[str], message: str) -> None:  # type: ignore[no-untyped-def]
    scene_dir = tmp_path / "scene"
    house.scene.save(scene_dir)
    base = {
        "--target": str(house.scene.targets[0].id),
        "--scenario": "start",
        "--method": "wo_merge",
    }
    for k, v in zip(args[::2], args[1::2]):
        base[k] = v
    flat = [x for kv in base.items() for x in kv]
    out = tmp_path / "ep"
    res = CliRunner().invoke(
        app, ["episode", "run", "--scene", str(scene_dir), "--out", str(out), *flat]
    )
    assert res.exit_code == 1
    import re

    assert re.search(message, res.output), res.output
    assert not out.exists()


def test_scene_fixture_is_a_scene(house) -> None:  # type: ignore[no-untyped-def]
    assert isinstance(house.scene, Scene)


def test_the_robot_footprint_is_free_floor_near_the_grid_edge_too(runner: EpisodeRunner) -> None:
    """Each observation sets the cells under the robot's disc (its radius, cell centres
    within it) to at most -1 log-odds and leaves every other cell alone: at the map's
    centre, across its corner (the part of the disc inside the grid), and off the grid."""
    from connav.geometry import SE2, disk_cells
    from connav.world.sim import Observation

    target = runner.scene.targets[0].id
    student = runner.run(target, "start", "wo_merge", 0, AgentConfig(max_steps=2)).student
    grid, res_m = student.grid, student.grid.resolution_m
    radius_cells = runner.config.robot.radius_m / res_m
    cam = student.world.camera  # the student's own (224 px), not the runner's
    no_return = np.zeros((cam.height_px, cam.width_px))
    rows, cols = np.mgrid[0 : grid.rows, 0 : grid.cols]
    whole = int(disk_cells(radius_cells).sum())
    cases = {(grid.rows // 2, grid.cols // 2): whole, (0, grid.cols - 1): None, (-40, -40): 0}
    for rc, n_under in cases.items():
        xy = grid.cell_to_world(np.array([rc]))[0]
        student.occupancy.logodds[:] = 5.0
        student.trace.poses_own.append((float(xy[0]), float(xy[1]), 0.0))  # no trail to draw
        student.observe(Observation(None, no_return, SE2(float(xy[0]), float(xy[1]), 0.0)))
        under = np.hypot(rows - rc[0], cols - rc[1]) <= radius_cells + 1e-9
        if n_under is None:  # the corner: a part of the disc
            assert 0 < under.sum() < whole
        else:
            assert under.sum() == n_under
        np.testing.assert_array_equal(student.occupancy.logodds[under], -1.0)
        np.testing.assert_array_equal(student.occupancy.logodds[~under], 5.0)
