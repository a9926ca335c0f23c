"""One episode end to end: the episode of a target and scenario, the student's run, metrics.

``EpisodeRunner`` holds what every episode of one scene shares (the simulator, the backbone,
the target images), so a batch of episodes builds them once.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from connav.agent import AgentConfig, EpisodeTrace, Student
from connav.config import WorldConfig
from connav.data.episodes import SCENARIOS, Episode, make_episode
from connav.data.history import History, record_history
from connav.errors import ConnavError, is_int
from connav.eval.metrics import EpisodeMetrics, episode_metrics
from connav.geometry import SE2, GridSpec
from connav.mapping.memo import DepthMemo
from connav.mapping.merge import merge_channels
from connav.mapping.object_map import TEACHER_MAP_CONFIGS
from connav.mapping.ros_maps import probability_to_ros, ros_map_files
from connav.perception.backbones import DEFAULT_BACKBONE, make_backbone
from connav.perception.cellhead import DEFAULT_HEAD, CellMatcher, load_cell_head
from connav.search_student import SearchStudent
from connav.transfer.auction import run_auction
from connav.transfer.localizers import (
    ANCHORS,
    LearnedLocalizer,
    PlaceClasses,
    SyntheticLocalizer,
    learned_localizer,
)
from connav.transfer.network import RemoteTeacher, ZmqTransport
from connav.transfer.proxy import StudentProxy
from connav.transfer.transport import InProcessTransport, TeacherClient, parse_answer_form
from connav.world.scene import Scene
from connav.world.sim import IndoorSim, Observation, RenderCache
from connav.world.targets import target_images

METHODS = ("wo_merge", "frontier", "proposed")
LOCALIZERS = ("synthetic", "learned")
TEACHER_CHOICES = ("auction", "random")
MAX_TEACHERS = 16


@dataclass(frozen=True)
class TransferConfig:
    """How ``proposed`` talks to its teacher: the localiser, its error rate P^E, the
    teacher's camera (its history is recorded at ``teacher_camera_px``), how many cells the
    proxy sends, how many of the localiser's hypotheses come back to be merged (the
    paper's top N = 5), and the form the teacher's map is asked in (``answer_form``, one of
    ``connav.transfer.transport.ANSWER_FORMS``: ``sparse`` is the version-1 query,
    ``docs/applications.md`` the others)."""

    localizer: str = "synthetic"
    p_error: float = 0.0
    anchor: str = "view"  # synthetic: the pose of a right answer (see transfer.localizers)
    teacher_camera_px: int = 224
    top_k: int = 256
    hypotheses: int = 5
    # Several teachers: the episode's own and ``teachers - 1`` others whose histories are
    # elsewhere in the house (the drives of other targets' episodes); the student takes one by
    # ``choice``: "auction" (bids, connav.transfer.auction) or "random".
    teachers: int = 1
    choice: str = "auction"
    auction_deadline_s: float = 2.0
    answer_form: str = "sparse"  # how the teacher's map comes (transport.ANSWER_FORMS)

    def __post_init__(self) -> None:
        parse_answer_form(self.answer_form)  # refuses an unknown form, naming the known
        if not is_int(self.teachers):
            raise ConnavError(f"teachers must be an integer, got {self.teachers!r}")
        if not 1 <= self.teachers <= MAX_TEACHERS:
            raise ConnavError(f"teachers must be in 1..{MAX_TEACHERS}, got {self.teachers}")
        if self.choice not in TEACHER_CHOICES:
            raise ConnavError(
                f"unknown teacher choice {self.choice!r} (known: {', '.join(TEACHER_CHOICES)})"
            )
        if not (self.auction_deadline_s > 0 and np.isfinite(self.auction_deadline_s)):
            raise ConnavError(f"auction_deadline_s must be > 0, got {self.auction_deadline_s}")
        if not is_int(self.hypotheses):
            raise ConnavError(f"hypotheses must be an integer >= 1, got {self.hypotheses!r}")
        if self.hypotheses < 1:
            raise ConnavError(f"hypotheses must be >= 1, got {self.hypotheses}")
        if self.localizer not in LOCALIZERS:
            raise ConnavError(
                f"unknown localizer {self.localizer!r} (known: {', '.join(LOCALIZERS)})"
            )
        if self.anchor not in ANCHORS:
            raise ConnavError(f"unknown anchor {self.anchor!r} (known: {', '.join(ANCHORS)})")
        if not (0.0 <= self.p_error <= 1.0):
            raise ConnavError(f"p_error (P^E) must be in [0, 1], got {self.p_error}")


@dataclass
class EpisodeOutcome:
    episode: Episode
    method: str
    metrics: EpisodeMetrics
    trace: EpisodeTrace
    student: Student
    wall_s: float
    p_error: float | None = None
    localizer: str | None = None
    anchor: str | None = None
    bytes_up: int = 0
    bytes_down: int = 0
    # Ground truth, for the figures only: the distance [m] from the best cell of the teacher's
    # map (its frame) and of the merged teacher channels (the student's frame, last alignment)
    # to the target; None when there was no map or no alignment.
    teacher_map_error_m: float | None = None
    merged_map_error_m: float | None = None
    # The same for the top hypothesis alone at the first alignment (the max over five
    # hypotheses ties between their equal peaks, so its best cell is any one of them).
    first_top_error_m: float | None = None
    teacher: str | None = None  # the remote teacher's endpoint; None in process
    student_kind: str = "search"  # AgentConfig.student
    # Why a search ended, from ground truth (for the failure taxonomy): did the path ever
    # stand on a cell from which the target is detectable, and how close [m] did the robot's
    # centre come to the target's footprint.
    entered_goal: bool = False
    nearest_target_m: float | None = None
    # Several teachers (TransferConfig.teachers > 1): how many, how the student chose, and
    # whether it took the episode's own teacher (None: no teacher was taken).
    teachers: int = 1
    teacher_choice: str | None = None
    chosen_own: bool | None = None
    answer_form: str = "sparse"  # TransferConfig.answer_form of a proposed episode
    teacher_text: str | None = None  # form text: the teacher's answer in words
    # EpisodeRunner(reuse_p_e=True): the P^E whose episode this one is, action for action
    # (every synthetic answer fell the same way), copied rather than run again; its wall_s
    # is that run's. None: this episode was run.
    same_as_p_e: float | None = None

    def record(self) -> dict[str, Any]:
        rec: dict[str, Any] = {
            "target_id": self.episode.target_id,
            "scenario": self.episode.scenario,
            "method": self.method,
            "seed": self.episode.seed,
            **self.metrics.as_dict(),
            "end_reason": self.trace.end_reason,
            "wall_s": round(self.wall_s, 3),
            "localizer": self.localizer,
            "anchor": self.anchor,
            "p_e": self.p_error,
            "bytes_up": self.bytes_up,
            "bytes_down": self.bytes_down,
            "localizations": self.trace.localizations,
            "novel_answers": self.trace.novel_answers,
            "transfer_failed": bool(self.trace.transfer_errors),
            "teacher_map_error_m": _round(self.teacher_map_error_m),
            "merged_map_error_m": _round(self.merged_map_error_m),
            "first_top_error_m": _round(self.first_top_error_m),
        }
        rec.update(
            {
                "student": self.student_kind,
                "entered_goal": self.entered_goal,
                "nearest_target_m": _round(self.nearest_target_m),
                "subgoals": len(self.trace.subgoals_own),
                "subgoals_excluded": len(self.trace.exclusions),
                "subgoals_repeated": self.trace.repeated_subgoals,
            }
        )
        if self.teachers > 1:  # only then: the rows of one teacher keep their columns
            rec["teachers"] = self.teachers
            rec["teacher_choice"] = self.teacher_choice
            rec["chosen_own"] = self.chosen_own
        if self.teacher is not None:  # only then: in-process rows keep their columns
            errors = self.trace.transfer_errors
            rec["teacher"] = self.teacher
            rec["transfer_error"] = errors[0][:300] if errors else None
        if self.answer_form != "sparse":  # only then: the rows of sparse keep their fields
            rec["answer_form"] = self.answer_form
        if self.answer_form == "text":
            rec["teacher_text"] = self.teacher_text
        if self.same_as_p_e is not None:  # only then: a row that was run keeps its fields
            rec["same_as_p_e"] = self.same_as_p_e
        return rec


def same_answers(draws: Sequence[float], p_a: float, p_b: float) -> bool:
    """Whether the synthetic localiser answers at P^E ``p_b`` exactly as it did at ``p_a``
    the queries whose uniform draws were ``draws`` (the same stream at every P^E): an answer
    fails iff its draw is below P^E, so none may lie in ``[min, max)`` of the two."""
    lo, hi = min(p_a, p_b), max(p_a, p_b)
    return not any(lo <= u < hi for u in draws)


class EpisodeRunner:
    """Runs episodes on one scene."""

    def __init__(
        self,
        scene: Scene,
        config: WorldConfig | None = None,
        image_seed: int = 0,
        view_cache: bool = False,
        reuse_p_e: bool = False,
    ):
        """``view_cache``: students share the renders of identical poses and the CNN's codes
        of identical views (a sweep's episodes of one target retrace each other's first
        steps); exact with one torch thread, as a sweep's workers run.

        ``reuse_p_e``: an in-process ``proposed`` episode with the synthetic localiser and one
        teacher is not run again at another P^E when an earlier run of the same episode (same
        target, scenario, seed, start, agent and transfer settings but P^E) would get every
        answer the same there (:func:`same_answers`): the student's stream and the
        localiser's do not depend on P^E, so it would act the same, action for action. Its
        outcome is returned with the new P^E and ``same_as_p_e`` naming the run's; kept until
        :meth:`forget_teachers`."""
        self.scene = scene
        self.config = config or WorldConfig()
        self.sim = IndoorSim(scene, self.config)
        self._backbone = make_backbone(DEFAULT_BACKBONE)
        self._matchers: dict[str, CellMatcher] = {}
        self.matcher = self.matcher_for(DEFAULT_HEAD)
        self.image_seed = image_seed
        self._codes: dict[tuple[str, int], np.ndarray] = {}
        self._proxies: dict[tuple[int, str, int, int, str], StudentProxy] = {}
        self._episodes: dict[tuple[int, str, int], Episode] = {}
        # Per cell head: the CNN's codes of views already seen, by a hash of their pixels.
        self._view_codes: dict[str, dict[bytes, np.ndarray]] | None = {} if view_cache else None
        # ... and the map updates of the depth images the render cache hands out again.
        self._depth_memo = DepthMemo() if view_cache else None
        if view_cache:
            self.sim.render_cache = RenderCache()
        self.reuse_p_e = reuse_p_e
        # (what the episode is but P^E, the localiser's draws, the outcome) of runs to reuse.
        self._p_e_runs: list[tuple[tuple[Any, ...], list[float], EpisodeOutcome]] = []

    def matcher_for(self, head: str) -> CellMatcher:
        """The backbone with the shipped cell head ``head`` (one backbone for all heads)."""
        if head not in self._matchers:
            self._matchers[head] = CellMatcher(self._backbone, load_cell_head(name=head))
        return self._matchers[head]

    def teacher_history(self, episode: Episode, camera_px: int) -> History:
        """The teacher's history of an episode, in its own frame (its start pose)."""
        cam = dataclasses.replace(self.config.camera, width_px=camera_px, height_px=camera_px)
        return record_history(self.sim.renderer, episode.teacher_path, cam)

    def proxy(
        self, episode: Episode, transfer: TransferConfig, head: str = DEFAULT_HEAD
    ) -> StudentProxy:
        """The proxy over the episode's teacher history (built once per episode, camera and
        cell head; the head's teacher-map settings, ``TEACHER_MAP_CONFIGS``)."""
        key = (episode.target_id, episode.scenario, episode.seed, transfer.teacher_camera_px, head)
        if key in self._proxies:  # the most recently used last (forget_teachers keeps those)
            self._proxies[key] = self._proxies.pop(key)
        else:
            history = self.teacher_history(episode, transfer.teacher_camera_px)
            self._proxies[key] = StudentProxy(
                history,
                self.matcher_for(head),
                top_k=transfer.top_k,
                map_config=TEACHER_MAP_CONFIGS[head],
            )
        return self._proxies[key]

    def configured_proxy(
        self, episode: Episode, transfer: TransferConfig, head: str = DEFAULT_HEAD
    ) -> StudentProxy:
        """The proxy of an episode with the localiser ``transfer`` asks for, as :meth:`run`
        talks to it in process (a fresh synthetic localiser, its random stream seeded by the
        episode; the learned one trained once per proxy). Serve it with
        ``connav.transfer.network.ProxyServer`` to run the same episode over the network."""
        proxy = self.proxy(episode, transfer, head)
        if transfer.localizer == "learned":
            # Trained on the teacher's history once per proxy (the teacher's side).
            if not isinstance(proxy.localizer, LearnedLocalizer):
                proxy.localizer = learned_localizer(proxy.history)
            proxy.localizer.top_n = transfer.hypotheses
            return proxy
        teacher_start_inv = SE2(*episode.teacher_path[0]).inverse()

        def truth(image: np.ndarray | None) -> SE2 | None:
            # Ground truth, as the paper's synthetic localiser: the true pose of the
            # queried view in the teacher's frame.
            world = None if image is None else self.sim.true_pose_of_view(image)
            return None if world is None else teacher_start_inv @ world

        proxy.localizer = SyntheticLocalizer(
            PlaceClasses(proxy.history.poses),
            transfer.p_error,
            truth,
            np.random.default_rng([episode.seed, episode.target_id, 11]),
            top_n=transfer.hypotheses,
            anchor=transfer.anchor,
        )
        return proxy

    def episode(
        self, target_id: int, scenario: str, seed: int, student_start: SE2 | None = None
    ) -> Episode:
        """The episode :meth:`run` runs (``student_start``, world frame, overrides its start)."""
        if scenario not in SCENARIOS:
            raise ConnavError(f"unknown scenario {scenario!r} (known: {', '.join(SCENARIOS)})")
        key = (target_id, scenario, seed)
        if key not in self._episodes:
            # The same for every method and P^E of a sweep's group (~0.15 s to make).
            self._episodes[key] = make_episode(
                self.scene, self.sim.nav, self.sim.renderer, target_id, scenario, seed, self.config
            )
        episode = self._episodes[key]
        if student_start is not None:
            self.sim.nav.check_pose(student_start)
            episode = dataclasses.replace(episode, student_start=student_start)
        return episode

    def forget_teachers(self, keep: int = 0) -> None:
        """Drop the cached proxies (teacher histories, their codes and localisers), episodes
        and view codes: a sweep calls this when it moves on to the next (scenario, target), or
        memory grows by ~20 MB per episode. ``keep``: the proxies used last that stay (and
        every episode), for students with several teachers, whose teachers come back in other
        groups (~12 MB each at 224 px)."""
        for key in list(self._proxies)[: max(len(self._proxies) - keep, 0)]:
            del self._proxies[key]
        if not keep:
            self._episodes.clear()
        self._p_e_runs.clear()
        if self._depth_memo is not None:
            self._depth_memo.clear()
        if self._view_codes is not None:
            self._view_codes.clear()
        if self.sim.render_cache is not None:
            self.sim.render_cache.clear()

    def target_code(self, target_id: int, head: str = DEFAULT_HEAD) -> np.ndarray:
        """The cell head's code of the target image (what a student would send a proxy)."""
        key = (head, target_id)
        if key not in self._codes:
            obj = self.scene.object(target_id)
            _, images = target_images(
                [obj], self.sim.nav, self.sim.renderer, self.image_seed, self.config.target_image
            )
            self._codes[key] = self.matcher_for(head).target_code(images)[0]
        return self._codes[key]

    def run(
        self,
        target_id: int,
        scenario: str,
        method: str,
        seed: int,
        agent: AgentConfig | None = None,
        student_start: SE2 | None = None,
        transfer: TransferConfig | None = None,
        teacher: RemoteTeacher | Sequence[RemoteTeacher] | None = None,
    ) -> EpisodeOutcome:
        """One episode; ``student_start`` (world frame) overrides the generated start;
        ``transfer`` configures ``proposed`` (default ``TransferConfig()``: synthetic, P^E 0).
        With ``teacher``, ``proposed`` asks that remote proxy instead of building one here
        (``transfer`` then only states, for the record, which localiser the teacher runs); a
        teacher that stops answering leaves the student alone, ``transfer_failed`` in the
        record. Several remote teachers: the student takes one by ``transfer.choice`` (its
        ``teachers`` count applies in process only)."""
        if method not in METHODS:
            raise ConnavError(f"unknown method {method!r} (known: {', '.join(METHODS)})")
        if scenario not in SCENARIOS:
            raise ConnavError(f"unknown scenario {scenario!r} (known: {', '.join(SCENARIOS)})")
        t0 = time.perf_counter()
        episode = self.episode(target_id, scenario, seed, student_start)
        acfg = dataclasses.replace(agent or AgentConfig(), method=method)
        tcfg = transfer or TransferConfig()
        reuse_key: tuple[Any, ...] | None = None
        if (
            self.reuse_p_e
            and method == "proposed"
            and teacher is None
            and tcfg.localizer == "synthetic"
            and tcfg.teachers == 1
        ):
            start = episode.student_start.as_tuple()
            reuse_key = (
                target_id,
                scenario,
                seed,
                start,
                acfg,
                dataclasses.replace(tcfg, p_error=0),
            )
            for key, draws, done in self._p_e_runs:
                assert done.p_error is not None  # a synthetic run's
                if key == reuse_key and same_answers(draws, done.p_error, tcfg.p_error):
                    # Only runs are kept, so ``done`` was run at its own P^E.
                    return dataclasses.replace(done, p_error=tcfg.p_error, same_as_p_e=done.p_error)
        rng = np.random.default_rng([seed, target_id, 7])
        remotes: list[ZmqTransport] = []
        endpoints: list[RemoteTeacher] = []
        clients: list[TeacherClient] = []
        in_process: list[StudentProxy] = []
        drives: list[np.ndarray | None] = []  # each teacher's drive (world): its map's frame
        own = 0  # the episode's own teacher among them
        if method == "proposed":
            if teacher is None:
                eps, own = self.teacher_episodes(episode, tcfg.teachers)
                for ep in eps:
                    proxy = self.configured_proxy(ep, tcfg, acfg.cell_head)
                    in_process.append(proxy)
                    clients.append(TeacherClient(InProcessTransport(proxy)))
                    drives.append(ep.teacher_path)
            else:
                endpoints = [teacher] if isinstance(teacher, RemoteTeacher) else list(teacher)
                if not endpoints:
                    raise ConnavError("no remote teacher given")
                remotes = [t.connect() for t in endpoints]
                clients = [TeacherClient(r) for r in remotes]
                # One remote teacher is the episode's own (its drive gives the record's map
                # error); of several, which one is not known here.
                drives = [episode.teacher_path] if len(clients) == 1 else [None] * len(clients)
                own = -1
            # The teacher's side (recording, structuring its history) is done before the
            # student sets out and shared by every episode on it: not the episode's time.
            t0 = time.perf_counter()
        code = self.target_code(target_id, acfg.cell_head)
        # The student's camera side (AgentConfig.camera_px); the runner's camera is restored
        # after the episode (a teacher's history, an environment's views use it).
        world = self.config.with_camera_px(acfg.camera_side_px)
        camera_before = self.sim.use_camera(world.camera)
        try:
            first = self.sim.reset(episode.student_start)
            chosen: int | None = 0 if clients else None
            if len(clients) > 1:
                chosen = self._choose_teacher(clients, tcfg, code, first, acfg, [seed, target_id])
            client = None if chosen is None else clients[chosen]
            cls = SearchStudent if acfg.student == "search" else Student
            student = cls(
                self.sim,
                code,
                self.matcher_for(acfg.cell_head),
                acfg,
                world,
                rng,
                client,
                None
                if self._view_codes is None
                else self._view_codes.setdefault(acfg.cell_head, {}),
                tcfg.answer_form,
                self._depth_memo,
            )
            trace = student.run(target_id, first)
        finally:
            self.sim.use_camera(camera_before)
            for r in remotes:
                r.close()
        metrics = episode_metrics(
            self.sim.nav,
            episode.goal_cells,
            np.asarray(trace.positions_world),
            trace.success,
            trace.steps,
        )
        wall = time.perf_counter() - t0
        centre = self.scene.object(target_id).centre[:2]
        t_err = m_err = f_err = None
        drive = None if chosen is None else drives[chosen]
        if (
            drive is not None
            and student.teacher_map is not None
            and len(student.teacher_map.indices)
        ):
            best = _best_xy(student.teacher_map.dense(), student.teacher_map.grid)
            t_err = float(np.hypot(*(SE2(*drive[0]).apply(best) - centre)))
        if student.teacher_aligned:
            merged = np.maximum.reduce(student.teacher_aligned)
            if merged.max() > 0:
                best = _best_xy(merged, student.grid)
                m_err = float(np.hypot(*(episode.student_start.apply(best) - centre)))
        top0 = student.first_top_aligned
        if top0 is not None and top0.max() > 0:
            best = _best_xy(top0, student.grid)
            f_err = float(np.hypot(*(episode.student_start.apply(best) - centre)))
        # The remote teacher asked: the chosen one, else the first.
        endpoint = endpoints[chosen or 0].endpoint if endpoints else None
        entered, nearest = _approach(self.sim, self.scene, target_id, episode, trace)
        outcome = EpisodeOutcome(
            episode,
            method,
            metrics,
            trace,
            student,
            wall,
            tcfg.p_error if method == "proposed" and tcfg.localizer == "synthetic" else None,
            tcfg.localizer if method == "proposed" else None,
            tcfg.anchor if method == "proposed" and tcfg.localizer == "synthetic" else None,
            sum(c.bytes_up for c in clients),  # every teacher's: the bids count too
            sum(c.bytes_down for c in clients),
            t_err,
            m_err,
            f_err,
            endpoint,
            acfg.student,
            entered,
            nearest,
            len(clients) if clients else 1,
            tcfg.choice if len(clients) > 1 else None,
            None if chosen is None or len(clients) < 2 or own < 0 else chosen == own,
            tcfg.answer_form if method == "proposed" else "sparse",
            student.teacher_text,
        )
        if reuse_key is not None:
            localizer = in_process[0].localizer
            assert isinstance(localizer, SyntheticLocalizer)
            self._p_e_runs.append((reuse_key, list(localizer.draws), outcome))
        return outcome

    def teacher_episodes(self, episode: Episode, n: int) -> tuple[list[Episode], int]:
        """The episodes whose teachers a student with ``n`` teachers may ask, and where its
        own is among them: its own and ``n - 1`` others of the same scenario and seed whose
        targets are other targets of the scene (so their drives are elsewhere in the house),
        drawn from the episode's seed and target; in a shuffled order, so that no rule
        favours the own teacher by its place in the list."""
        if n == 1:
            return [episode], 0
        rng = np.random.default_rng([episode.seed, episode.target_id, 13])
        others = [o.id for o in self.scene.targets if o.id != episode.target_id]
        if len(others) < n - 1:
            raise ConnavError(
                f"{n} teachers need {n} targets in the scene, it has {len(others) + 1}"
            )
        picked = rng.choice(len(others), n - 1, replace=False)
        eps = [episode] + [
            self.episode(others[int(k)], episode.scenario, episode.seed) for k in picked
        ]
        order = rng.permutation(n)
        return [eps[int(k)] for k in order], int(np.flatnonzero(order == 0)[0])

    def _choose_teacher(
        self,
        clients: list[TeacherClient],
        tcfg: TransferConfig,
        code: np.ndarray,
        first: Observation,
        acfg: AgentConfig,
        key: list[int],
    ) -> int | None:
        """The teacher the student takes: by auction on bids with its first view, or at
        random (its own stream, so the episode's other draws do not move)."""
        if tcfg.choice == "random":
            return int(np.random.default_rng([*key, 17]).integers(len(clients)))
        result = run_auction(clients, code, first.rgb, acfg.localize.image, tcfg.auction_deadline_s)
        return result.winner


def student_ros_maps(student: Student, folder: Path) -> dict[Path, bytes]:
    """The student's maps at the end of its episode as ``map_server`` YAML + PGM files in
    ``folder`` (its own frame, the start pose): ``obstacle_map`` (trinary) and
    ``object_map`` (``scale``, 100·P(target); its own views max-merged with the teacher's
    aligned maps, as it plans on), for :func:`connav.fileio.atomic_write_many`."""
    student.flush_views()
    occ = student.occupancy
    files = ros_map_files(folder / "obstacle_map.yaml", *occ.to_ros("obstacle_map.pgm"))
    prob, _ = merge_channels(student.object_map.probability(), student.teacher_aligned)
    meta, img = probability_to_ros(prob, student.grid, "object_map.pgm")
    files.update(ros_map_files(folder / "object_map.yaml", meta, img))
    return files


def _approach(
    sim: IndoorSim, scene: Scene, target_id: int, episode: Episode, trace: EpisodeTrace
) -> tuple[bool, float | None]:
    """Whether the path stood on a goal cell, and its nearest approach [m] to the target's
    footprint (its xy box), from the simulator's ground truth."""
    pos = np.asarray(trace.positions_world, dtype=np.float64).reshape(-1, 2)
    if len(pos) == 0:
        return False, None
    grid = sim.nav.grid
    cells = grid.world_to_cell(pos)
    goal = np.zeros(grid.shape, dtype=bool)
    goal[episode.goal_cells[:, 0], episode.goal_cells[:, 1]] = True
    ok = grid.in_bounds(cells)
    entered = bool(goal[cells[ok, 0], cells[ok, 1]].any())
    obj = scene.object(target_id)
    lo, hi = np.asarray(obj.bbox_min[:2]), np.asarray(obj.bbox_max[:2])
    gap = np.maximum(np.maximum(lo - pos, pos - hi), 0.0)
    return entered, float(np.hypot(gap[:, 0], gap[:, 1]).min())


def _best_xy(values: np.ndarray, grid: GridSpec) -> np.ndarray:
    rc = np.unravel_index(int(np.argmax(values)), values.shape)
    return grid.cell_to_world(np.array([rc]))[0]


def _round(v: float | None) -> float | None:
    return None if v is None else round(v, 3)
