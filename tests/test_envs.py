"""The Gymnasium environments (connav.envs): the API checker, determinism, options, the end
of an episode scored by the project's metrics, rendering, and the teacher side channel."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from conftest import World, tiny_scene
from connav.agent import AgentConfig
from connav.config import WorldConfig
from connav.data.episodes import make_episode
from connav.envs import ACTION_NAMES, IMAGE_NAV_ID, IMAGE_NAV_TEACHER_ID, ImageNavEnv
from connav.envs.image_nav_teacher import ImageNavTeacherEnv, TeacherWorld
from connav.errors import ConnavError
from connav.eval.bench import gym_benchmark
from connav.eval.episode import EpisodeRunner
from connav.eval.metrics import episode_metrics
from connav.geometry import SE2
from connav.world.sim import ACTIONS, IndoorSim

HABITAT_KEYS = ("success", "spl", "soft_spl", "distance_to_goal")
TINY_TARGET = 2  # the red pillar, the tiny room's only target


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny room as a scene folder (what ``scene`` options name)."""
    folder = tmp_path_factory.mktemp("envs") / "tiny"
    tiny_scene().save(folder)
    return folder


def make(tiny_dir: Path, **kwargs: Any) -> gymnasium.Env[Any, Any]:
    return gymnasium.make(IMAGE_NAV_ID, scene=str(tiny_dir), **kwargs)


def rollout(
    env: gymnasium.Env[Any, Any], seed: int, action_seed: int, n: int
) -> tuple[list[dict[str, np.ndarray]], list[float], list[dict[str, Any]], list[int]]:
    """Observations, rewards and infos (reset's first) of up to ``n`` random actions."""
    obs, info = env.reset(seed=seed)
    observations, rewards, infos, actions = [obs], [], [info], []
    rng = np.random.default_rng(action_seed)
    for _ in range(n):
        a = int(rng.integers(len(ACTION_NAMES)))
        obs, reward, terminated, truncated, info = env.step(a)
        observations.append(obs)
        rewards.append(float(reward))
        infos.append({**info, "terminated": terminated, "truncated": truncated})
        actions.append(a)
        if terminated or truncated:
            break
    return observations, rewards, infos, actions


def replay_metrics(
    scene_dir: Path, info: dict[str, Any], actions: list[int], config: WorldConfig
) -> tuple[dict[str, Any], bool]:
    """The project's metrics of ``actions`` from the episode ``info`` names, run on a
    simulator of its own (shares nothing with the environment); and whether it ended in a
    detection."""
    from connav.world.scene import Scene

    sim = IndoorSim(Scene.load(scene_dir), config)
    target = info["target_id"]
    ep = make_episode(
        sim.scene, sim.nav, sim.renderer, target, info["scenario"], info["episode_seed"], config
    )
    sim.reset(ep.student_start)
    positions = [sim.true_pose_world().xy]
    detected = False
    for a in actions:
        sim.step(ACTIONS[a])
        positions.append(sim.true_pose_world().xy)
        detected = sim.target_detected(target)
        if detected:
            break
    m = episode_metrics(sim.nav, ep.goal_cells, np.array(positions), detected, len(positions) - 1)
    return m.as_dict(), detected


def assert_same_pose(a: SE2, b: SE2, tol: float = 1e-3) -> None:
    d = b.inverse() @ a
    assert abs(d.x_m) < tol and abs(d.y_m) < tol and abs(d.yaw_rad) < tol, (a, b)


# ---------------------------------------------------------------- registration and API


def test_importing_registers_both_ids() -> None:
    assert IMAGE_NAV_ID in gymnasium.registry
    assert IMAGE_NAV_TEACHER_ID in gymnasium.registry
    assert gymnasium.spec(IMAGE_NAV_ID).max_episode_steps is None  # the env's own budget


def test_spaces_and_action_order(tiny_dir: Path) -> None:
    env = make(tiny_dir)
    assert ACTION_NAMES == ("forward", "backward", "left", "right", "turn_left", "turn_right")
    assert env.action_space == gymnasium.spaces.Discrete(6)
    space = env.observation_space
    assert isinstance(space, gymnasium.spaces.Dict)
    cfg = WorldConfig()
    assert space["rgb"].shape == (cfg.camera.height_px, cfg.camera.width_px, 3)
    assert space["depth"].shape == (cfg.camera.height_px, cfg.camera.width_px)
    assert space["target"].shape == (cfg.target_image.height_px, cfg.target_image.width_px, 3)
    assert space["pose"].shape == (3,)
    obs, info = env.reset(seed=0)
    assert obs in space
    assert obs["rgb"].dtype == np.uint8 and obs["depth"].dtype == np.float32
    assert not np.isnan(obs["depth"]).any()
    np.testing.assert_allclose(obs["pose"], np.zeros(3), atol=1e-9)  # own frame: the start
    assert info["target_id"] == TINY_TARGET and info["scenario"] == "start"
    assert info["detected"] is False
    obs, reward, terminated, truncated, info = env.step(4)  # turn_left
    assert info["action"] == "turn_left" and info["steps"] == 1
    assert reward == pytest.approx(-0.01) and not terminated and not truncated
    assert obs["pose"][2] == pytest.approx(np.pi / 4)
    assert not any(k in info for k in HABITAT_KEYS)  # metrics only at the end
    env.close()


def test_check_env_passes_on_the_tiny_room(tiny_dir: Path) -> None:
    env = make(tiny_dir, render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    # The one warning expected: depth and own-frame x, y are unbounded, and say so.
    others = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert others == []
    env.close()


def test_gym_benchmark_runs(tiny_dir: Path) -> None:
    from connav.world.scene import Scene

    r = gym_benchmark(Scene.load(tiny_dir), repeats=1, steps=10)
    assert r.name == "gymnasium env: 10 random-action steps" and r.repeats == 1
    assert r.min_ms > 0


# ---------------------------------------------------------------- determinism


def test_same_seed_same_rollout_bit_for_bit(tiny_dir: Path) -> None:
    a = rollout(make(tiny_dir), seed=3, action_seed=11, n=40)
    b = rollout(make(tiny_dir), seed=3, action_seed=11, n=40)
    assert len(a[0]) == len(b[0]) > 1
    for oa, ob in zip(a[0], b[0]):
        assert oa.keys() == ob.keys()
        for k in oa:
            assert oa[k].tobytes() == ob[k].tobytes(), k
    assert a[1] == b[1]
    assert a[2] == b[2]


def test_other_seeds_give_other_episodes(tiny_dir: Path) -> None:
    env = make(tiny_dir)
    firsts = [env.reset(seed=s) for s in (0, 1, 2)]
    assert len({info["episode_seed"] for _, info in firsts}) == 3
    rgbs = {obs["rgb"].tobytes() for obs, _ in firsts}
    assert len(rgbs) > 1  # other starts, other views
    a = rollout(env, seed=0, action_seed=11, n=20)
    b = rollout(env, seed=1, action_seed=11, n=20)
    assert any(x["rgb"].tobytes() != y["rgb"].tobytes() for x, y in zip(a[0], b[0]))


def test_an_unseeded_reset_continues_the_seeded_stream(tiny_dir: Path) -> None:
    env = make(tiny_dir)
    env.reset(seed=5)
    _, second = env.reset()
    env.reset(seed=5)
    _, again = env.reset()
    assert second == again


# ---------------------------------------------------------------- options and arguments


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"scene": "/no/such/folder"}, r"reset option 'scene': scene folder not found"),
        ({"scene": "house:x"}, r"reset option 'scene': 'house:x' must be house:SEED"),
        ({"scene": 3}, r"reset option 'scene': expected a scene folder"),
        ({"target": 1}, r"reset option 'target': 1 is not a detectable target"),
        ({"target": 99}, r"reset option 'target': 99 is not a detectable target"),
        ({"target": "2"}, r"reset option 'target': a target id must be an integer"),
        ({"scenario": "goal"}, r"reset option 'scenario': unknown scenario 'goal'"),
        ({"colour": "red"}, r"unknown reset option 'colour' \(known: scene, target, scenario\)"),
    ],
)
def test_a_bad_option_is_refused_naming_it(
    tiny_dir: Path, options: dict[str, Any], message: str
) -> None:
    env = make(tiny_dir)
    env.reset(seed=0)
    env.step(0)
    with pytest.raises(ConnavError, match=message):
        env.reset(seed=1, options=options)
    # The refused reset left the running episode as it was.
    _, _, _, _, info = env.step(4)
    assert info["steps"] == 2


def test_good_options_are_taken_for_one_episode(tiny_dir: Path) -> None:
    env = make(tiny_dir)
    _, info = env.reset(seed=0, options={"scenario": "start_goal", "target": TINY_TARGET})
    assert info["scenario"] == "start_goal" and info["target_id"] == TINY_TARGET
    _, info = env.reset(seed=0)
    assert info["scenario"] == "start"  # back to the constructor's
    _, info = env.reset(seed=0, options={"scene": str(tiny_dir)})
    assert info["scene"] == str(tiny_dir)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"max_steps": 0}, r"argument 'max_steps'"),
        ({"scenario": "nowhere"}, r"argument 'scenario': unknown scenario"),
        ({"render_mode": "human"}, r"argument 'render_mode'"),
        ({"scene": "house:-1"}, r"argument 'scene': 'house:-1' must be house:SEED"),
        ({"step_reward": float("nan")}, r"argument 'step_reward'"),
    ],
)
def test_bad_arguments_are_refused(tiny_dir: Path, kwargs: dict[str, Any], message: str) -> None:
    args: dict[str, Any] = {"scene": str(tiny_dir), **kwargs}
    with pytest.raises(ConnavError, match=message):
        ImageNavEnv(**args)


def test_bad_actions_and_steps_out_of_turn(tiny_dir: Path) -> None:
    env = ImageNavEnv(scene=str(tiny_dir), max_steps=1)
    with pytest.raises(ConnavError, match=r"reset\(\) before step"):
        env.step(0)
    env.reset(seed=0)
    for bad in (6, -1, True, 1.0):
        with pytest.raises(ConnavError, match=r"is not one of 0\.\.5"):
            env.step(bad)  # type: ignore[arg-type]
    env.step(np.array(4))  # a 0-d array is an action too
    with pytest.raises(ConnavError, match="the episode is over"):
        env.step(4)


# ---------------------------------------------------------------- the end of an episode


def test_the_budget_truncates_with_the_projects_metrics(tiny_dir: Path) -> None:
    env = make(tiny_dir, max_steps=30)
    _, rewards, infos, actions = rollout(env, seed=2, action_seed=4, n=100)
    last = infos[-1]
    expected, detected = replay_metrics(tiny_dir, infos[0], actions, WorldConfig())
    assert last["terminated"] == detected
    assert last["truncated"] == (not detected and len(actions) == 30)
    assert last["end_reason"] == ("detected" if detected else "budget")
    for k in HABITAT_KEYS:
        assert k in last
    assert {k: last[k] for k in expected} == expected
    assert rewards == pytest.approx([-0.01] * (len(actions) - 1) + [-0.01 + detected])


def test_a_students_run_replayed_in_the_env_scores_as_the_runner_does(tiny_dir: Path) -> None:
    """connav's own student drives the env's episode; its actions, replayed in the env, give
    the runner's metrics, success and step count exactly."""
    from connav.world.scene import Scene

    env = make(tiny_dir)
    _, info = env.reset(seed=7)
    runner = EpisodeRunner(Scene.load(tiny_dir))  # the very scene the env loaded
    actions: list[str] = []
    step = runner.sim.step

    def recording(action: str, **kwargs: Any) -> Any:
        actions.append(action)
        return step(action, **kwargs)

    runner.sim.step = recording  # type: ignore[method-assign]
    out = runner.run(TINY_TARGET, "start", "wo_merge", info["episode_seed"], AgentConfig())
    assert out.trace.end_reason == "detected" and out.trace.steps == len(actions) > 0
    for a in actions[:-1]:
        _, _, terminated, truncated, _ = env.step(ACTION_NAMES.index(a))
        assert not (terminated or truncated)
    _, _, terminated, truncated, end = env.step(ACTION_NAMES.index(actions[-1]))
    assert terminated and not truncated and end["end_reason"] == "detected"
    assert {k: end[k] for k in out.metrics.as_dict()} == out.metrics.as_dict()


def test_render_gives_one_shape_for_every_frame(tiny_dir: Path) -> None:
    env = make(tiny_dir, render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    env.step(4)
    env.step(0)
    second = env.render()
    assert isinstance(first, np.ndarray) and isinstance(second, np.ndarray)
    assert first.dtype == np.uint8 and first.ndim == 3 and first.shape[2] == 3
    assert first.shape == second.shape and not np.array_equal(first, second)
    plain = make(tiny_dir)
    plain.reset(seed=0)
    assert plain.render() is None  # no render_mode, no picture


# ---------------------------------------------------------------- the teacher side channel


def test_the_teacher_env_answers_on_the_tiny_room(tiny_dir: Path) -> None:
    env = gymnasium.make(IMAGE_NAV_TEACHER_ID, scene=str(tiny_dir), scenario="start_goal")
    teacher_env = env.unwrapped
    assert isinstance(teacher_env, ImageNavTeacherEnv) and teacher_env.teacher is None
    _, info = env.reset(seed=0)
    assert info["teacher_views"] > 0
    channel = teacher_env.teacher
    assert channel is not None
    first = channel.object_map()
    assert first is not None and channel.bytes_up > 0 and channel.errors == []
    reply = channel.localize()
    assert reply is not None
    # Asking is no step: the robot has not moved and the episode goes on from step 0.
    _, _, _, _, step_info = env.step(4)
    assert step_info["steps"] == 1
    env.reset(seed=0)
    assert teacher_env.teacher is not None and teacher_env.teacher is not channel
    again = teacher_env.teacher.object_map()
    assert again is not None
    np.testing.assert_array_equal(first.indices, again.indices)
    np.testing.assert_array_equal(first.values, again.values)


def test_the_teacher_side_channel_on_a_house(house: World) -> None:
    """On generated house 0 (start_goal, P^E 0): the decoded map is the proxy's own answer
    (to the wire's 1/255), its best cell lies near the target, and the localiser's top
    hypothesis is the view's true pose in the teacher's frame."""
    target = house.scene.targets[0].id
    env = ImageNavTeacherEnv(scene=house.scene, target=target, scenario="start_goal")
    env.reset(seed=0)
    channel, episode = env.teacher, env.episode
    assert channel is not None and episode is not None
    answer = channel.object_map()
    assert answer is not None and len(answer.indices) > 0
    assert isinstance(env.world, TeacherWorld) and env.world.runner is not None
    runner = env.world.runner
    direct = runner.proxy(episode, env.transfer, env.cell_head).object_map(channel.target_code)
    np.testing.assert_array_equal(answer.indices, direct.indices)
    np.testing.assert_allclose(answer.values, direct.values, atol=0.5 / 255 + 1e-6)
    best = int(answer.indices[int(np.argmax(answer.values))])
    cell = np.array([divmod(best, answer.grid.cols)])
    teacher_start = SE2(*episode.teacher_path[0])
    best_world = teacher_start.apply(answer.grid.cell_to_world(cell))[0]
    error_m = float(np.hypot(*(best_world - house.scene.object(target).centre[:2])))
    assert error_m < 1.5, error_m
    # Turn until the view is a place the teacher knows (its last views stand at this start).
    reply = None
    for _ in range(8):
        reply = channel.localize()
        assert reply is not None
        if not reply.novel:
            break
        env.step(4)
    assert reply is not None and not reply.novel
    truth = teacher_start.inverse() @ env.sim.true_pose_world()
    assert_same_pose(SE2(*reply.hypotheses[0][:3]), truth)
    # Its transform takes the teacher's frame to the student's: the true one.
    assert_same_pose(channel.transforms(reply)[0], episode.student_start.inverse() @ teacher_start)
    env.close()
