"""``connav/ImageNavTeacher-v0``: ``connav/ImageNav-v0`` with the teacher's proxy on the side.

The episode, spaces, reward and ends are :class:`~connav.envs.image_nav.ImageNavEnv`'s. What
is added is the method ``proposed``'s teacher, built as :class:`connav.eval.episode.
EpisodeRunner` builds it for the same episode (the teacher drives the scenario's path, its
history is recorded at 224 px, a :class:`StudentProxy` with the shipped cell head serves it,
the localiser is ``transfer``'s), and reached through the real in-process transport: a
:class:`TeacherClient` over an :class:`InProcessTransport`, so every query and reply is
encoded, validated and counted in bytes as in an episode of connav's own student.

Asking the teacher is not an action: ``env.unwrapped.teacher`` (a :class:`TeacherChannel`)
takes no step, moves nothing, and changes no observation, reward or end.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from connav.config import WorldConfig
from connav.data.episodes import Episode
from connav.envs.image_nav import (
    DEFAULT_MAX_STEPS,
    DEFAULT_SCENE,
    DEFAULT_STEP_REWARD,
    DEFAULT_SUCCESS_REWARD,
    ImageNavEnv,
    SceneSpec,
    World,
)
from connav.errors import ConnavError
from connav.eval.episode import EpisodeRunner, TransferConfig
from connav.geometry import SE2
from connav.mapping.codec import SparseMap
from connav.mapping.merge import student_from_teacher
from connav.perception.cellhead import DEFAULT_HEAD, SHIPPED_HEADS
from connav.transfer.images import ImageEncoding
from connav.transfer.messages import LocalizeReply
from connav.transfer.transport import InProcessTransport, TeacherClient
from connav.world.scene import Scene


@dataclass
class TeacherWorld(World):
    runner: EpisodeRunner | None = None  # its simulator is the world's


class TeacherChannel:
    """The student's end of the link to the teacher's proxy, for one episode.

    * :meth:`object_map` — sends the target's code (what a student sends: the cell head's
      code of the target image, 128 numbers) and returns the proxy's answer decoded: a
      :class:`SparseMap` of target likelihood on 0.1 m cells **in the teacher's frame**
      (its start pose), or None when the reply was refused or malformed (see ``errors``).
    * :meth:`localize` — sends a view (default: the latest observation's ``rgb``) and
      returns the proxy's :class:`LocalizeReply`: up to five hypotheses ``(x, y, yaw, score)``,
      the pose of that view in the teacher's frame, best first, or none (``novel``).
      :meth:`transforms` turns them into teacher → student-frame transforms.
    * ``bytes_up`` / ``bytes_down``: what the link carried, as an episode's record counts it.
    """

    def __init__(self, client: TeacherClient, target_code: np.ndarray, env: ImageNavEnv) -> None:
        self.client = client
        self.target_code = np.asarray(target_code)
        self._env = env
        self._last_view_pose: SE2 | None = None

    @property
    def errors(self) -> list[str]:
        return self.client.errors

    @property
    def bytes_up(self) -> int:
        return self.client.bytes_up

    @property
    def bytes_down(self) -> int:
        return self.client.bytes_down

    def object_map(self) -> SparseMap | None:
        return self.client.object_map(self.target_code)

    def localize(
        self, view_rgb: np.ndarray | None = None, encoding: ImageEncoding | None = None
    ) -> LocalizeReply | None:
        """Where ``view_rgb`` (default: the latest observation's camera image) stands on the
        teacher's map, sent in ``encoding`` (default JPEG 90, the camera's size). The
        synthetic localiser answers from the true pose of the simulator's recent views (the
        last 16): an older or foreign image is ``novel``."""
        if view_rgb is None:
            obs = self._env.last_observation
            assert obs.rgb is not None
            view_rgb, self._last_view_pose = obs.rgb, obs.pose
        else:
            self._last_view_pose = None
        return self.client.localize(np.asarray(view_rgb, dtype=np.uint8), encoding)

    def transforms(self, reply: LocalizeReply, view_pose_own: SE2 | None = None) -> list[SE2]:
        """Per hypothesis, the transform taking teacher-frame points to the student's own
        frame (``connav.mapping.merge.student_from_teacher``), given the student's own pose of
        the view asked about (default: the pose of the last :meth:`localize` of the current
        view)."""
        pose = view_pose_own or self._last_view_pose
        if pose is None:
            raise ConnavError("transforms: pass view_pose_own (the view's pose in your frame)")
        return [student_from_teacher(SE2(x, y, yaw), pose) for x, y, yaw, _ in reply.hypotheses]


class ImageNavTeacherEnv(ImageNavEnv):
    """:class:`ImageNavEnv` (same spec: actions, observations, reward, ends, info, options)
    with the teacher of method ``proposed`` as a side channel, ``env.unwrapped.teacher``
    (a :class:`TeacherChannel`, None before the first reset).

    ``transfer`` configures the teacher as for ``connav episode run --method proposed``
    (default ``TransferConfig()``: the synthetic localiser with P^E 0, which reads the
    simulator's ground truth as the paper's does; ``TransferConfig(localizer="learned")``
    trains the place classifier on the teacher's history, minutes per episode on a CPU).
    ``cell_head`` names the shipped cell head of the target code and of the proxy's map.
    Each reset builds the episode's teacher (records its history, codes its views: seconds
    for a generated house); the proxy of the previous episode is dropped. ``reset``'s info
    adds ``teacher_views`` (the history's length).
    """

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
        transfer: TransferConfig | None = None,
        cell_head: str = DEFAULT_HEAD,
    ) -> None:
        super().__init__(
            scene,
            target,
            scenario,
            max_steps,
            step_reward,
            success_reward,
            config,
            image_seed,
            render_mode,
        )
        if transfer is not None and not isinstance(transfer, TransferConfig):
            raise ConnavError(f"argument 'transfer': expected a TransferConfig, got {transfer!r}")
        if cell_head not in SHIPPED_HEADS:
            raise ConnavError(
                f"argument 'cell_head': unknown {cell_head!r} (known: {', '.join(SHIPPED_HEADS)})"
            )
        self.transfer = transfer or TransferConfig()
        self.cell_head = cell_head
        self.teacher: TeacherChannel | None = None
        self._episode_key: tuple[str, int, str, int] | None = None

    def _new_world(self, key: str, scene: Scene, targets: tuple[int, ...]) -> World:
        runner = EpisodeRunner(scene, self.config, image_seed=self.image_seed)
        return TeacherWorld(key, scene, runner.sim, targets, runner=runner)

    def _runner(self, world: World) -> EpisodeRunner:
        assert isinstance(world, TeacherWorld) and world.runner is not None
        return world.runner

    def _make_episode(self, world: World, target_id: int, scenario: str, seed: int) -> Episode:
        runner = self._runner(world)
        key = (world.key, target_id, scenario, seed)
        if key != self._episode_key:
            # One teacher at a time: a proxy holds its history and codes (~20 MB); the same
            # episode again keeps its teacher (the localiser is made afresh each reset).
            runner.forget_teachers()
            self._episode_key = key
        return runner.episode(target_id, scenario, seed)

    def _on_reset(self, world: World, episode: Episode, info: dict[str, Any]) -> None:
        runner = self._runner(world)
        proxy = runner.configured_proxy(episode, self.transfer, self.cell_head)
        client = TeacherClient(InProcessTransport(proxy))
        code = runner.target_code(episode.target_id, self.cell_head)
        self.teacher = TeacherChannel(client, code, self)
        info["teacher_views"] = len(proxy.history)

    def close(self) -> None:
        self.teacher = None
        super().close()
