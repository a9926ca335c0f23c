"""The student's camera side: the default student reads 224 px views, the paper's student the
128 px its rows were run with; the runner renders each episode at its student's side and
gives the simulator its own camera back; the obstacle map samples a larger camera's depth
more sparsely, at the same angle; the localisation queries stay 128 px on the wire."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from connav.agent import AgentConfig, LocalizeConfig, Student
from connav.config import WorldConfig
from connav.errors import ConnavError
from connav.eval.episode import EpisodeRunner
from connav.geometry import SE2, GridSpec
from connav.mapping.occupancy import OccupancyConfig, OccupancyMap, default_stride_px
from connav.transfer.images import decode_image
from connav.world.sim import IndoorSim


def test_each_student_has_its_camera_side() -> None:
    assert AgentConfig().camera_side_px == 224
    assert AgentConfig(student="paper").camera_side_px == 128
    assert AgentConfig(camera_px=160).camera_side_px == 160
    assert AgentConfig(student="paper", camera_px=224).camera_side_px == 224


@pytest.mark.parametrize("bad", [0, 31, 1025, 1.5, True, "224"])
def test_a_bad_camera_side_is_refused_by_name(bad: object) -> None:
    with pytest.raises(ConnavError, match=r"AgentConfig\.camera_px"):
        AgentConfig(camera_px=bad)  # type: ignore[arg-type]


def test_the_occupancy_stride_keeps_the_angle_between_samples() -> None:
    # every 2nd pixel of 128 (the stride the maps always had), 3.5 -> 4 of 224, 1 of 64
    px = {128: 2, 224: 4, 64: 1, 32: 1, 256: 4}
    for side, stride in px.items():
        assert default_stride_px(WorldConfig().with_camera_px(side).camera) == stride


def test_the_default_stride_is_the_explicit_one(tiny) -> None:  # type: ignore[no-untyped-def]
    """A 224 px view fused with the default stride is the map of pixel_stride=4, cell for
    cell, and differs from pixel_stride=2 (the stride is used, not just named)."""
    world = tiny.config.with_camera_px(224)
    view = tiny.renderer.render(SE2(6.05, 1.05, np.pi), world.camera)
    grid = GridSpec(0.0, 0.0, 0.1, 60, 100)
    maps = {}
    for name, cfg in (
        ("default", None),
        ("4", OccupancyConfig(pixel_stride=4)),
        ("2", OccupancyConfig(pixel_stride=2)),
    ):
        m = OccupancyMap(grid, world.camera, cfg)
        m.update(view.depth_m, SE2(6.05, 1.05, np.pi))
        maps[name] = m.logodds
    assert np.array_equal(maps["default"], maps["4"])
    assert not np.array_equal(maps["default"], maps["2"])


def test_the_runner_renders_the_students_side_and_restores_its_own(tiny) -> None:  # type: ignore[no-untyped-def]
    runner = EpisodeRunner(tiny.scene, tiny.config)
    own = runner.sim.config.camera
    target = tiny.scene.targets[0].id
    start = SE2(6.05, 1.05, 0.0)
    for agent, side in (
        (AgentConfig(max_steps=3), 224),
        (AgentConfig(student="paper", max_steps=3), 128),
    ):
        out = runner.run(target, "start", "wo_merge", 0, agent, student_start=start)
        assert out.student.world.camera.width_px == side
        assert out.student.occupancy.camera.width_px == side
        assert out.student.object_map.camera.width_px == side
        assert runner.sim.recent_views[-1][0].shape == (side, side, 3)
        assert runner.sim.config.camera == own  # given back after the episode
    # The rest of the camera (field of view, height, pitch) is the world's.
    cam = out.student.world.camera
    assert dataclasses.replace(cam, width_px=own.width_px, height_px=own.height_px) == own


def test_a_student_refuses_a_camera_the_simulator_does_not_render(tiny) -> None:  # type: ignore[no-untyped-def]
    sim = IndoorSim(tiny.scene, tiny.config, tiny.renderer)
    world = tiny.config.with_camera_px(224)
    runner = EpisodeRunner(tiny.scene, tiny.config)
    code = runner.target_code(tiny.scene.targets[0].id)
    with pytest.raises(ConnavError, match="not the simulator's"):
        Student(sim, code, runner.matcher, AgentConfig(), world, np.random.default_rng(0))
    before = sim.use_camera(world.camera)
    assert before == tiny.config.camera
    Student(sim, code, runner.matcher, AgentConfig(), world, np.random.default_rng(0))
    assert sim.reset(SE2(6.05, 1.05, 0.0)).depth_m.shape == (224, 224)


def test_a_224_px_view_goes_on_the_wire_at_128_px(tiny) -> None:  # type: ignore[no-untyped-def]
    view = tiny.renderer.render(SE2(6.05, 1.05, np.pi), tiny.config.with_camera_px(224).camera)
    sent = LocalizeConfig().image.encode(view.rgb)
    assert decode_image(sent).shape == (128, 128, 3)
