"""One episode end to end: the episode of a target and scenario, the student's run, metrics.

``EpisodeRunner`` holds what every episode of one scene shares (the simulator, the backbone,
the target images), so a batch of episodes builds them once.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from connav.agent import AgentConfig, EpisodeTrace, Student
from connav.config import WorldConfig
from connav.data.episodes import SCENARIOS, Episode, make_episode
from connav.errors import ConnavError
from connav.eval.metrics import EpisodeMetrics, episode_metrics
from connav.geometry import SE2
from connav.perception.backbones import DEFAULT_BACKBONE, make_backbone
from connav.perception.cellhead import CellMatcher
from connav.world.scene import Scene
from connav.world.sim import IndoorSim
from connav.world.targets import target_images

METHODS = ("wo_merge", "frontier")


@dataclass
class EpisodeOutcome:
    episode: Episode
    method: str
    metrics: EpisodeMetrics
    trace: EpisodeTrace
    student: Student
    wall_s: float

    def record(self) -> dict[str, Any]:
        return {
            "target_id": self.episode.target_id,
            "scenario": self.episode.scenario,
            "method": self.method,
            "seed": self.episode.seed,
            **self.metrics.as_dict(),
            "end_reason": self.trace.end_reason,
            "wall_s": round(self.wall_s, 3),
        }


class EpisodeRunner:
    """Runs episodes on one scene."""

    def __init__(self, scene: Scene, config: WorldConfig | None = None, image_seed: int = 0):
        self.scene = scene
        self.config = config or WorldConfig()
        self.sim = IndoorSim(scene, self.config)
        self.matcher = CellMatcher(make_backbone(DEFAULT_BACKBONE))
        self.image_seed = image_seed
        self._codes: dict[int, np.ndarray] = {}

    def target_code(self, target_id: int) -> np.ndarray:
        """The cell head's code of the target image (what a student would send a proxy)."""
        if target_id not in self._codes:
            obj = self.scene.object(target_id)
            _, images = target_images(
                [obj], self.sim.nav, self.sim.renderer, self.image_seed, self.config.target_image
            )
            self._codes[target_id] = self.matcher.target_code(images)[0]
        return self._codes[target_id]

    def run(
        self,
        target_id: int,
        scenario: str,
        method: str,
        seed: int,
        agent: AgentConfig | None = None,
        student_start: SE2 | None = None,
    ) -> EpisodeOutcome:
        """One episode; ``student_start`` (world frame) overrides the generated start."""
        if method not in METHODS:
            raise ConnavError(f"unknown method {method!r} (known: {', '.join(METHODS)})")
        if scenario not in SCENARIOS:
            raise ConnavError(f"unknown scenario {scenario!r} (known: {', '.join(SCENARIOS)})")
        t0 = time.perf_counter()
        episode = make_episode(
            self.scene, self.sim.nav, self.sim.renderer, target_id, scenario, seed, self.config
        )
        if student_start is not None:
            self.sim.nav.check_pose(student_start)
            episode = dataclasses.replace(episode, student_start=student_start)
        acfg = dataclasses.replace(agent or AgentConfig(), method=method)
        rng = np.random.default_rng([seed, target_id, 7])
        student = Student(
            self.sim, self.target_code(target_id), self.matcher, acfg, self.config, rng
        )
        first = self.sim.reset(episode.student_start)
        trace = student.run(target_id, first)
        metrics = episode_metrics(
            self.sim.nav,
            episode.goal_cells,
            np.asarray(trace.positions_world),
            trace.success,
            trace.steps,
        )
        return EpisodeOutcome(episode, method, metrics, trace, student, time.perf_counter() - t0)
