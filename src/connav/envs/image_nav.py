"""``connav/ImageNav-v0``: one student episode of connav's simulator as a Gymnasium environment.

The episode is the one :class:`connav.eval.episode.EpisodeRunner` runs for the same scene,
target, scenario and episode seed (:func:`connav.data.episodes.make_episode`), and its end
is scored by :func:`connav.eval.metrics.episode_metrics`, so a policy trained here is
measured as connav's own students are. The full spec is :class:`ImageNavEnv`'s docstring.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium
import numpy as np
from gymnasium import spaces

from connav.config import WorldConfig
from connav.data.episodes import SCENARIOS, Episode, make_episode
from connav.errors import ConnavError, is_int
from connav.eval.metrics import episode_metrics
from connav.world.scene import Scene
from connav.world.sim import ACTIONS, IndoorSim, Observation
from connav.world.targets import target_images

#: The action ``i`` of the Discrete space is the simulator's ``ACTIONS[i]``.
ACTION_NAMES: tuple[str, ...] = ACTIONS
DEFAULT_SCENE = "house:0"
DEFAULT_MAX_STEPS = 500  # the project's step budget (AgentConfig.max_steps)
DEFAULT_STEP_REWARD = -0.01
DEFAULT_SUCCESS_REWARD = 1.0
OPTION_KEYS = ("scene", "target", "scenario")
HOUSE_PREFIX = "house:"
# Worlds kept per environment: the default scene and the latest other one (a world of a
# generated house holds its meshes, ray-cast index and grids, tens of MB).
_WORLDS_KEPT = 2

SceneSpec = str | Path | Scene
ObsDict = dict[str, np.ndarray]


@dataclass
class World:
    """One scene ready to run episodes on: its simulator, its targets and cached images."""

    key: str  # how reset's info names the scene
    scene: Scene
    sim: IndoorSim
    targets: tuple[int, ...]  # detectable target ids, in id order
    images: dict[int, np.ndarray] = field(default_factory=dict)  # target id -> target image
    background: np.ndarray | None = None  # the bird's-eye picture, made on the first render


def scene_key(spec: SceneSpec) -> str:
    """How a scene is named in ``info`` and in the world cache."""
    if isinstance(spec, Scene):
        meta = spec.metadata
        label = meta.get("name") or (f"seed {meta['seed']}" if "seed" in meta else "in memory")
        return f"<Scene {label} at {id(spec):#x}>"
    return str(spec)


def check_scene_spec(where: str, spec: object) -> SceneSpec:
    """``spec`` if it can name a scene (``house:SEED``, a scene folder, or a :class:`Scene`),
    else a :class:`ConnavError` naming ``where`` (the option or argument)."""
    if isinstance(spec, Scene):
        return spec
    if not isinstance(spec, str | Path):
        raise ConnavError(
            f"{where}: expected a scene folder or 'house:SEED', got {type(spec).__name__} {spec!r}"
        )
    text = str(spec)
    if text.startswith(HOUSE_PREFIX):
        if not text[len(HOUSE_PREFIX) :].isdigit():
            raise ConnavError(f"{where}: {text!r} must be house:SEED with SEED an integer >= 0")
        return text
    folder = Path(text)
    if not folder.is_dir():
        raise ConnavError(f"{where}: scene folder not found: {text}")
    if not (folder / "scene.json").is_file():
        raise ConnavError(f"{where}: no scene.json in {text}")
    return spec


def check_scenario(where: str, scenario: object) -> str:
    if not isinstance(scenario, str) or scenario not in SCENARIOS:
        raise ConnavError(f"{where}: unknown scenario {scenario!r} (known: {', '.join(SCENARIOS)})")
    return scenario


def check_target(where: str, target: object) -> int | None:
    if target is None:
        return None
    if not is_int(target, numpy=True):
        raise ConnavError(f"{where}: a target id must be an integer, got {target!r}")
    return int(target)


# Generic over dict[str, Any]: what spaces.Dict is a Space of.
class ImageNavEnv(gymnasium.Env[dict[str, Any], np.int64]):
    """Find the object shown in a picture, in a house seen for the first time.

    One episode is one student episode of connav's simulator (:class:`IndoorSim`): the
    robot starts at a free pose 3.2 m from the target, the target is given as an image, and
    the paper's ideal detector ends the episode when the target is in view within 1.6 m.

    **Actions** — ``Discrete(6)``; action ``i`` is :data:`ACTION_NAMES` ``[i]``, the
    simulator's names in its order: ``0 forward``, ``1 backward``, ``2 left``, ``3 right``
    (translations of 0.25 m along the robot's own ±x / ±y axes, no turning; a move into an
    obstacle leaves the robot where it is and ``info["collided"]`` is True), ``4 turn_left``,
    ``5 turn_right`` (45° in place). Defaults from :class:`connav.config.RobotConfig`.

    **Observations** — a ``Dict``:

    * ``rgb``: ``(H, W, 3)`` uint8, the robot's camera (128 × 128, 70° HFOV by default);
    * ``depth``: ``(H, W)`` float32 z-depth [m] of the same camera, ``[0, inf)``; a pixel
      without a return is 0, and NaN never appears (a backend's NaN is written as 0);
    * ``target``: ``(224, 224, 3)`` uint8, the target image (a close-up about 1 m from the
      object, :mod:`connav.world.targets`; the same picture of a target in every episode,
      drawn from ``image_seed`` as connav's own runs draw it);
    * ``pose``: ``(3,)`` float32 ``x [m], y [m], yaw [rad]`` in the robot's own frame (its
      start pose; REP 103, yaw in ``[-pi, pi)``), the odometry a real robot has. The world
      pose is never observed.

    **Reward** — ``step_reward`` (default −0.01) every step, plus ``success_reward`` (default
    +1) on the step the detector fires.

    **Termination** — ``terminated`` when the ideal detector fires
    (:meth:`IndoorSim.target_detected`) after a step: success. ``truncated`` when the step
    budget ``max_steps`` (default 500, turns included) is spent without detection; the
    detector firing on the last step counts as success. Episodes are not wrapped in
    Gymnasium's ``TimeLimit`` (the budget is part of the episode and of its metrics). In the
    rare start the detector already sees from, ``reset``'s ``info["detected"]`` is True and the
    first ``step`` ends the episode as a success of zero steps without moving (connav's own
    students end there too). Stepping after the end raises :class:`ConnavError`.

    **Info** — every step: ``action`` (its name), ``collided``, ``steps``. At the end
    (terminated or truncated) also habitat-lab's keys ``success``, ``spl``, ``soft_spl``,
    ``distance_to_goal`` and the rest of :class:`connav.eval.metrics.EpisodeMetrics`
    (``spl_geodesic``, ``path_length_m``, ``shortest_m``, ``shortest_geodesic_m``), computed by
    :func:`connav.eval.metrics.episode_metrics` from the robot's true path, and
    ``end_reason`` (``"detected"`` or ``"budget"``). ``reset``'s info: ``scene``,
    ``target_id``, ``scenario``, ``episode_seed`` (``connav episode run --seed`` runs the same
    episode) and ``detected``.

    **Reset options** (each for that episode only; a missing key takes the constructor's
    value): ``scene`` — a scene folder or ``"house:SEED"`` (a generated house);
    ``target`` — a target id of that scene (default: drawn among its detectable targets);
    ``scenario`` — ``"start"`` or ``"start_goal"`` (the paper's two; they draw different
    starts). A bad option raises :class:`ConnavError` naming it, and leaves the environment
    as it was.

    **Determinism** — every random choice of an episode (the episode seed, the target when it
    is not given) is drawn from ``self.np_random``; the episode itself (start, goal region)
    follows from its seed. The same ``reset(seed=...)`` and the same actions give the same
    observations, rewards and infos, bit for bit.

    **Rendering** — ``render_mode="rgb_array"``: :meth:`render` returns the bird's-eye picture
    of the episode (world frame, ground truth, for people only; the same shape every frame
    of a scene) from :func:`connav.viz.episode_birdseye_array`.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 4}  # noqa: RUF012

    def __init__(
        self,
        scene: SceneSpec = DEFAULT_SCENE,
        target: int | None = None,
        scenario: str = "start",
        max_steps: int = DEFAULT_MAX_STEPS,
        step_reward: float = DEFAULT_STEP_REWARD,
        success_reward: float = DEFAULT_SUCCESS_REWARD,
        config: WorldConfig | None = None,
        image_seed: int = 0,
        render_mode: str | None = None,
    ) -> None:
        self._scene_spec = check_scene_spec("argument 'scene'", scene)
        self._target = check_target("argument 'target'", target)
        self._scenario = check_scenario("argument 'scenario'", scenario)
        if not is_int(max_steps) or max_steps < 1:
            raise ConnavError(f"argument 'max_steps': must be an integer >= 1, got {max_steps!r}")
        for name, value in (("step_reward", step_reward), ("success_reward", success_reward)):
            if not math.isfinite(float(value)):
                raise ConnavError(f"argument '{name}': must be finite, got {value!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConnavError(
                f"argument 'render_mode': {render_mode!r} is not one of "
                f"{self.metadata['render_modes']} (or None)"
            )
        self.max_steps = max_steps
        self.step_reward = float(step_reward)
        self.success_reward = float(success_reward)
        self.config = config or WorldConfig()
        self.image_seed = int(image_seed)
        self.render_mode = render_mode
        cam, tim = self.config.camera, self.config.target_image
        self.observation_space = spaces.Dict(
            {
                "rgb": spaces.Box(0, 255, (cam.height_px, cam.width_px, 3), np.uint8),
                "depth": spaces.Box(0.0, np.inf, (cam.height_px, cam.width_px), np.float32),
                "target": spaces.Box(0, 255, (tim.height_px, tim.width_px, 3), np.uint8),
                "pose": spaces.Box(
                    np.array([-np.inf, -np.inf, -np.pi], dtype=np.float32),
                    np.array([np.inf, np.inf, np.pi], dtype=np.float32),
                    dtype=np.float32,
                ),
            }
        )
        self.action_space = spaces.Discrete(len(ACTION_NAMES))
        self._worlds: OrderedDict[str, World] = OrderedDict()
        self.world: World | None = None
        self.episode: Episode | None = None
        self._positions: list[tuple[float, float]] = []  # world xy [m], the start first
        self._steps = 0
        self._detected_at_start = False
        self._over = False
        self._last: Observation | None = None

    # ------------------------------------------------------------------ worlds
    @property
    def sim(self) -> IndoorSim:
        """The current scene's simulator (ground truth: for tests and pictures, not policies)."""
        if self.world is None:
            raise ConnavError("the environment has not been reset")
        return self.world.sim

    @property
    def last_observation(self) -> Observation:
        """The simulator's latest observation (own-frame pose, no ground truth)."""
        if self._last is None:
            raise ConnavError("the environment has not been reset")
        return self._last

    def _load_scene(self, spec: SceneSpec) -> Scene:
        if isinstance(spec, Scene):
            return spec
        text = str(spec)
        if text.startswith(HOUSE_PREFIX):
            from connav.world.houses import generate_house

            return generate_house(int(text[len(HOUSE_PREFIX) :]), self.config)
        return Scene.load(text)

    def _new_world(self, key: str, scene: Scene, targets: tuple[int, ...]) -> World:
        """The world of a scene just loaded (a subclass builds more on it)."""
        return World(key, scene, IndoorSim(scene, self.config), targets)

    def _world_of(self, where: str, spec: SceneSpec) -> World:
        key = scene_key(spec)
        world = self._worlds.get(key)
        if world is None:
            try:
                scene = self._load_scene(spec)
            except ConnavError as exc:
                raise ConnavError(f"{where}: {exc}") from exc
            targets = tuple(sorted(o.id for o in scene.targets if o.detectable))
            if not targets:
                raise ConnavError(f"{where}: scene {key} has no detectable target")
            world = self._new_world(key, scene, targets)
            default = scene_key(self._scene_spec)
            while len(self._worlds) >= _WORLDS_KEPT:
                old = next((k for k in self._worlds if k != default), next(iter(self._worlds)))
                del self._worlds[old]
            self._worlds[key] = world
        self._worlds.move_to_end(key)
        return world

    def _target_image(self, world: World, target_id: int) -> np.ndarray:
        if target_id not in world.images:
            obj = world.scene.object(target_id)
            sim = world.sim
            _, images = target_images(
                [obj], sim.nav, sim.renderer, self.image_seed, self.config.target_image
            )
            world.images[target_id] = images[0]
        return world.images[target_id]

    def _make_episode(self, world: World, target_id: int, scenario: str, seed: int) -> Episode:
        sim = world.sim
        return make_episode(
            world.scene, sim.nav, sim.renderer, target_id, scenario, seed, self.config
        )

    def _on_reset(self, world: World, episode: Episode, info: dict[str, Any]) -> None:
        """After the robot is placed: what a subclass adds to an episode (a teacher)."""

    # ------------------------------------------------------------------ the API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsDict, dict[str, Any]]:
        opts = dict(options or {})
        unknown = sorted(set(opts) - set(OPTION_KEYS), key=str)
        if unknown:
            raise ConnavError(
                f"unknown reset option {unknown[0]!r} (known: {', '.join(OPTION_KEYS)})"
            )
        spec = (
            check_scene_spec("reset option 'scene'", opts["scene"])
            if "scene" in opts
            else self._scene_spec
        )
        target = (
            check_target("reset option 'target'", opts["target"])
            if "target" in opts
            else self._target
        )
        scenario = (
            check_scenario("reset option 'scenario'", opts["scenario"])
            if "scenario" in opts
            else self._scenario
        )
        where = "reset option 'scene'" if "scene" in opts else "argument 'scene'"
        world = self._world_of(where, spec)
        if target is not None and target not in world.targets:
            what = "reset option 'target'" if "target" in opts else "argument 'target'"
            raise ConnavError(
                f"{what}: {target} is not a detectable target of scene {world.key} "
                f"({len(world.targets)} targets, ids {world.targets[0]}..{world.targets[-1]})"
            )
        super().reset(seed=seed)
        # Both draws every reset, the seed first: a given target leaves the seed unchanged.
        episode_seed = int(self.np_random.integers(2**31 - 1))
        drawn = world.targets[int(self.np_random.integers(len(world.targets)))]
        target_id = drawn if target is None else target
        episode = self._make_episode(world, target_id, scenario, episode_seed)
        self.world, self.episode = world, episode
        first = world.sim.reset(episode.student_start)
        start = world.sim.true_pose_world()
        self._positions = [(start.x_m, start.y_m)]
        self._steps = 0
        self._over = False
        self._last = first
        self._detected_at_start = world.sim.target_detected(target_id)
        info: dict[str, Any] = {
            "scene": world.key,
            "target_id": target_id,
            "scenario": scenario,
            "episode_seed": episode_seed,
            "detected": self._detected_at_start,
        }
        self._on_reset(world, episode, info)
        return self._obs(first), info

    def step(
        self, action: np.int64 | int | np.ndarray
    ) -> tuple[ObsDict, SupportsFloat, bool, bool, dict[str, Any]]:
        if self.episode is None or self.world is None:
            raise ConnavError("call reset() before step()")
        if self._over:
            raise ConnavError("the episode is over: call reset() to start another")
        if isinstance(action, np.ndarray) and action.shape == ():
            action = action.item()  # a 0-d array, as some libraries pass a Discrete action
        if (
            isinstance(action, bool)
            or not isinstance(action, int | np.integer)
            or not 0 <= int(action) < len(ACTION_NAMES)
        ):
            raise ConnavError(
                f"action {action!r} is not one of 0..{len(ACTION_NAMES) - 1} "
                f"({', '.join(ACTION_NAMES)})"
            )
        sim, target_id = self.world.sim, self.episode.target_id
        name = ACTION_NAMES[int(action)]
        if self._detected_at_start:
            obs, reward, detected = sim.observe(), self.success_reward, True
        else:
            obs = sim.step(name)
            self._steps += 1
            pose = sim.true_pose_world()
            self._positions.append((pose.x_m, pose.y_m))
            detected = sim.target_detected(target_id)
            reward = self.step_reward + (self.success_reward if detected else 0.0)
        self._last = obs
        truncated = not detected and self._steps >= self.max_steps
        info: dict[str, Any] = {
            "action": name,
            "collided": bool(obs.collided),
            "steps": self._steps,
        }
        if detected or truncated:
            self._over = True
            info.update(self.metrics(detected))
            info["end_reason"] = "detected" if detected else "budget"
        return self._obs(obs), reward, detected, truncated, info

    def metrics(self, success: bool) -> dict[str, Any]:
        """The episode's metrics so far (habitat-lab's keys and the rest of
        :class:`EpisodeMetrics`), by the project's own metrics code."""
        if self.episode is None or self.world is None:
            raise ConnavError("the environment has not been reset")
        m = episode_metrics(
            self.world.sim.nav,
            self.episode.goal_cells,
            np.asarray(self._positions, dtype=np.float64),
            success,
            self._steps,
        )
        return m.as_dict()

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        if self.world is None or self.episode is None:
            raise ConnavError("call reset() before render()")
        from connav import viz  # matplotlib (Agg) only when pictures are asked for

        world, sim = self.world, self.world.sim
        if world.background is None:
            world.background = viz.birdseye_image(world.scene, sim.nav, sim.renderer)
        target = world.scene.object(self.episode.target_id)
        pose = sim.true_pose_world()
        title = (
            f"target {target.id} ({target.name}), {self.episode.scenario}: "
            f"step {self._steps}/{self.max_steps}"
        )
        return viz.episode_birdseye_array(
            sim.nav.grid,
            world.background,
            self.episode.goal_cells,
            np.asarray(self._positions),
            pose.as_tuple(),
            np.asarray(target.centre[:2]),
            title,
        )

    def close(self) -> None:
        self._worlds.clear()
        self.world = None
        self.episode = None
        self._last = None
        super().close()

    # ------------------------------------------------------------------ helpers
    def _obs(self, obs: Observation) -> ObsDict:
        assert obs.rgb is not None and self.world is not None and self.episode is not None
        depth = np.asarray(obs.depth_m, dtype=np.float32)
        if not np.all(np.isfinite(depth)):
            depth = np.where(np.isfinite(depth), depth, np.float32(0.0))
        p = obs.pose
        # Fresh arrays every call: a caller may keep and modify what it gets.
        return {
            "rgb": np.array(obs.rgb, dtype=np.uint8),
            "depth": np.array(depth, dtype=np.float32),
            "target": self._target_image(self.world, self.episode.target_id).copy(),
            "pose": np.array([p.x_m, p.y_m, p.yaw_rad], dtype=np.float32),
        }
