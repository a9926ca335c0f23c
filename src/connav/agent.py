"""The student's control loop.

Methods (:data:`METHODS`):

* ``wo_merge`` — the paper's information-gain planner on the student's own object map;
* ``frontier`` — a random frontier sub-goal (seeded), no object map;
* ``proposed`` — ``wo_merge`` plus the teacher's object map (asked for once, at the start)
  aligned under the localisation hypotheses (asked for at the start and at every reached
  sub-goal; the latest answer that is not ``novel`` is the one merged): max → primary, sum →
  secondary. A teacher that does not answer leaves the student on its own (``wo_merge``),
  and the trace records it. The map comes in the student's ``answer_form``
  (``connav.transfer.transport.ANSWER_FORMS``): a map form (``sparse``, the default,
  ``dense``, ``peaksK``) is aligned as above; ``text`` sends the student's first view with
  the question, and the words of the reply (``connav.transfer.verbal``) become a prior map
  in the student's own frame, relative to where it took that view, merged at once as one
  aligned map: no localisation query at all.

Loop: observe → update the obstacle map (depth, every action) and the student's object map
(RGB through the CNN, the views of each look-around by default; cells within
``visited_radius_m`` of a visited pose are target-free) → the global planner picks a frontier
sub-goal → the local planner drives there with four moves, and the robot looks once around at
the sub-goal → … until the ideal detector fires (success) or the step budget ends (failure).
At the start the robot turns once around in place to see where it stands. The agent sees only
its observations (images, depth, its pose in its own frame) and the target image; the
simulator's ground truth stays in the simulator.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from connav.config import WorldConfig
from connav.errors import ConnavError, is_int
from connav.geometry import SE2, GridSpec, disk_cells
from connav.mapping.codec import SparseMap
from connav.mapping.memo import DepthMemo
from connav.mapping.merge import align, merge_channels, student_from_teacher
from connav.mapping.object_map import ObjectMap, ObjectMapConfig
from connav.mapping.occupancy import OccupancyMap
from connav.perception.cellhead import DEFAULT_HEAD, SHIPPED_HEADS, CellMatcher
from connav.planning.global_planner import PlannerInput, Subgoal, make_planner
from connav.planning.local_planner import LocalPlanner
from connav.planning.viewpoints import SearchConfig
from connav.transfer import verbal
from connav.transfer.images import ImageEncoding
from connav.transfer.messages import LocalizeReply
from connav.transfer.transport import TeacherClient, parse_answer_form
from connav.world.sim import IndoorSim, Observation

METHODS = ("wo_merge", "frontier", "proposed")
OBJECT_MAP_VIEWS = ("look_around", "every")
# "search": the detector-aware student (connav.search_student), the default; "paper": the
# paper's student exactly as written (this module's Student), kept as the paper preset.
STUDENTS = ("search", "paper")
# Each student's camera side [px] when ``AgentConfig.camera_px`` is None. The default student
# reads 224 px views: a target 3 m away spans a few of the CNN's 7 x 7 cells there, against
# less than one of its 4 x 4 at 128 px (docs/navigation.md). The paper's student keeps the
# 128 px its published rows were run with.
STUDENT_CAMERA_PX = {"search": 224, "paper": 128}
MIN_CAMERA_PX, MAX_CAMERA_PX = 32, 1024
_PLANNER_OF = {"wo_merge": "info_gain", "frontier": "random_frontier", "proposed": "info_gain"}


@dataclass(frozen=True)
class LocalizeConfig:
    """When the default student (``student="search"``) asks where it stands on the teacher's
    map, and what it sends (``docs/transfer.md`` has the measurements behind the defaults).
    The paper's student keeps the paper's rule whatever these say: at the start and at every
    reached sub-goal, each view of the look-around in turn until one is not ``novel``, each
    sent as the camera's image at JPEG quality 90.

    ``views`` / ``subgoal_views``: at most this many views of the first look-around (the
    turn once around at the start) / of one at a sub-goal (its arrival view, then the turns
    to the viewpoint's heading) are sent, in the order seen, until an answer is not
    ``novel``.
    ``skip_novel_m``: a view within this distance [m] and 22.5° of one already answered
    ``novel`` is not sent (the teacher was not there; ``None``: every view is sent).
    ``again_after_m``: once aligned, the student asks again only when it stands farther than
    this [m] from where it was aligned (``None``: at every look-around, the paper's rule).
    ``image``: how a view is sent (format, quality, size).
    ``confirm_within_m``: an alignment is merged at once and confirmed by the next answer
    that puts the teacher map's peak within this distance [m] and 45° of where the
    alignment put it; until then the student asks at every look-around. An answer that
    disagrees drops the alignment, and from then on only two answers in a row that agree
    are merged (``None``: every answer is merged, no confirmation).
    ``confirm_tries``: at most this many queries are sent for a confirmation; then the
    alignment stands as it is until ``again_after_m``.
    """

    views: int = 8
    subgoal_views: int = 1
    skip_novel_m: float | None = 0.5
    again_after_m: float | None = 5.0
    confirm_within_m: float | None = 1.0
    confirm_tries: int = 2
    # 128 px on the wire whatever the camera's side (a 224 px view would send ~3x the bytes).
    image: ImageEncoding = field(default_factory=lambda: ImageEncoding(75, 128, "webp"))

    def __post_init__(self) -> None:
        for name in ("views", "subgoal_views", "confirm_tries"):
            v = getattr(self, name)
            if not is_int(v) or v < 1:
                raise ConnavError(f"LocalizeConfig.{name} must be an integer >= 1, got {v!r}")
        for name in ("skip_novel_m", "again_after_m", "confirm_within_m"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ConnavError(f"LocalizeConfig.{name} must be >= 0 [m] or None, got {v}")


#: Every view, every look-around, the camera's image at quality 90, every answer merged: what
#: the paper's student sends (and the default student sent before it was frugal), for
#: comparisons (16: all the latest views a student keeps).
LOCALIZE_EVERY_VIEW = LocalizeConfig(
    views=16,
    subgoal_views=16,
    skip_novel_m=None,
    again_after_m=None,
    image=ImageEncoding(),
    confirm_within_m=None,
)


@dataclass(frozen=True)
class AgentConfig:
    method: str = "wo_merge"
    student: str = "search"  # see STUDENTS
    max_steps: int = 500  # actions, turns included
    map_half_size_m: float = 25.0  # the student's map spans ±this around its start
    visited_radius_m: float = 1.0
    initial_spin: bool = True
    look_around_at_subgoals: bool = True  # turn once around at each reached sub-goal
    object_map: ObjectMapConfig = field(default_factory=ObjectMapConfig)
    # Which views feed the object map (through the CNN): "look_around" — the first view and
    # the views of the turns once around (at the start, at sub-goals); "every" — every action's
    # view. Between look-arounds the robot observes depth only (obstacle map, detector).
    object_map_views: str = "look_around"
    search: SearchConfig = field(default_factory=SearchConfig)  # the "search" student only
    localize: LocalizeConfig = field(default_factory=LocalizeConfig)  # the "search" student only
    # The shipped cell head (``connav.perception.cellhead.SHIPPED_HEADS``) of the student's
    # object map, of the target code it sends, and so of the teacher's answers.
    cell_head: str = DEFAULT_HEAD
    # The side of the student camera's square images [px]: what its CNN reads and what its
    # maps take the depth of (the world's camera gives the rest: field of view, height,
    # pitch). None: its student's own (STUDENT_CAMERA_PX).
    camera_px: int | None = None

    def __post_init__(self) -> None:
        if self.student not in STUDENTS:
            raise ConnavError(f"unknown student {self.student!r} (known: {', '.join(STUDENTS)})")
        px = self.camera_px
        if px is not None and (
            isinstance(px, bool)
            or not isinstance(px, int)
            or not MIN_CAMERA_PX <= px <= MAX_CAMERA_PX
        ):
            raise ConnavError(
                f"AgentConfig.camera_px must be an integer {MIN_CAMERA_PX}..{MAX_CAMERA_PX} "
                f"[px] or None, got {px!r}"
            )
        if self.cell_head not in SHIPPED_HEADS:
            raise ConnavError(
                f"unknown cell_head {self.cell_head!r} (known: {', '.join(SHIPPED_HEADS)})"
            )

    @property
    def camera_side_px(self) -> int:
        """The student camera's side [px]: ``camera_px``, or its student's own."""
        return STUDENT_CAMERA_PX[self.student] if self.camera_px is None else self.camera_px


@dataclass
class EpisodeTrace:
    """What happened, for metrics and pictures. World positions come from the simulator."""

    success: bool = False
    steps: int = 0
    positions_world: list[tuple[float, float]] = field(default_factory=list)
    poses_own: list[tuple[float, float, float]] = field(default_factory=list)
    subgoals_own: list[tuple[float, float]] = field(default_factory=list)
    end_reason: str = ""
    localizations: int = 0
    novel_answers: int = 0
    transfer_errors: list[str] = field(default_factory=list)
    # Why sub-goals were dropped: "unreachable" (no progress towards it), "unswept" (its
    # cells stayed unchecked from there), "repeated" (chosen again with no new coverage).
    exclusions: list[str] = field(default_factory=list)
    repeated_subgoals: int = 0
    plan_ms: list[float] = field(default_factory=list)  # each global-planning step [ms]


class Student:
    """One student robot: its maps, planners, and what it knows of its target."""

    def __init__(
        self,
        sim: IndoorSim,
        target_code: np.ndarray,
        matcher: CellMatcher,
        config: AgentConfig,
        world: WorldConfig,
        rng: np.random.Generator,
        teacher: TeacherClient | None = None,
        code_cache: dict[bytes, np.ndarray] | None = None,
        answer_form: str = "sparse",
        depth_memo: DepthMemo | None = None,
    ) -> None:
        """``code_cache``: the CNN's codes of views already seen, by a hash of their pixels,
        shared with other students of the same house (exact with one torch thread: a view's
        code does not depend on the batch it is computed in, tested). ``answer_form``: the
        form the teacher is asked to answer in (see the module docstring). ``depth_memo``:
        map updates of depth images seen before at the same pose, shared likewise (exact,
        :mod:`connav.mapping.memo`)."""
        self._form = parse_answer_form(answer_form)  # refuses an unknown form, naming the known
        self.answer_form = answer_form
        if config.method not in _PLANNER_OF:
            raise ConnavError(f"unknown method {config.method!r} (known: {', '.join(METHODS)})")
        if config.object_map_views not in OBJECT_MAP_VIEWS:
            raise ConnavError(
                f"unknown object_map_views {config.object_map_views!r} "
                f"(known: {', '.join(OBJECT_MAP_VIEWS)})"
            )
        if sim.config.camera != world.camera:
            # The maps read the views with ``world``'s camera: it must be the one rendering.
            raise ConnavError(
                f"the student's camera ({world.camera.width_px} px) is not the simulator's "
                f"({sim.config.camera.width_px} px): set it with IndoorSim.use_camera"
            )
        self.sim = sim
        self.target_code = target_code
        self.matcher = matcher
        self.config = config
        self.world = world
        self.rng = rng
        half = config.map_half_size_m
        res = world.map.resolution_m
        # An odd count centred on the start: the robot starts at a cell's centre, so the
        # inflated obstacle map quantises distances to walls as the world's grid does.
        n = 2 * int(round(half / res)) + 1
        self.grid = GridSpec(-half - res / 2, -half - res / 2, res, n, n)
        self.occupancy = OccupancyMap(self.grid, world.camera, memo=depth_memo)
        self.object_map = ObjectMap(self.grid, world.camera, config.object_map)
        self.planner = make_planner(_PLANNER_OF[config.method])
        self.visited = np.zeros(self.grid.shape, dtype=bool)
        # Cells the robot's centre has passed through: its body fitted there, whatever the
        # inflated map says later (an obstacle seen 0.2 m away blocks the robot's own cell).
        self.trail = np.zeros(self.grid.shape, dtype=bool)
        self._visited_disk = self._disk(config.visited_radius_m)
        self._body_disk = self._disk(world.robot.radius_m)
        self.trace = EpisodeTrace()
        self.excluded_xy: list[tuple[float, float]] = []  # sub-goals that could not be reached
        self.collided = False
        # Views waiting for the object map: only the global planner reads it, so the views
        # between two planning steps go through the CNN in one batch (≈ 3× cheaper per view).
        self._pending: list[tuple[np.ndarray, Observation]] = []  # (its RGB, the view)
        self.teacher = teacher if config.method == "proposed" else None
        self.code_cache = code_cache
        self.teacher_map: SparseMap | None = None  # a map form's answer, teacher frame
        self.teacher_text: str | None = None  # the answer in words (form text)
        self.teacher_aligned: list[np.ndarray] = []
        # The top hypothesis' aligned map at the first alignment (kept for the figures).
        self.first_top_aligned: np.ndarray | None = None
        self._views: list[tuple[np.ndarray, Observation]] = []

    def _disk(self, radius_m: float) -> np.ndarray:
        return disk_cells(radius_m / self.grid.resolution_m)

    def _stamp(self, mask: np.ndarray, disk: np.ndarray, rc: np.ndarray) -> None:
        """Set ``disk``'s cells in ``mask``, the disk centred on cell ``rc``."""
        window = self._window(disk, rc)
        if window is not None:
            rows, cols, part = window
            mask[rows, cols] |= part

    def _window(self, disk: np.ndarray, rc: np.ndarray) -> tuple[slice, slice, np.ndarray] | None:
        """The grid window of ``disk`` centred on cell ``rc`` and the disk's part inside the
        grid (None when none is): what a disk touches, without a grid-sized mask."""
        n = disk.shape[0] // 2
        r0, c0 = int(rc[0]) - n, int(rc[1]) - n
        rs, cs = max(0, r0), max(0, c0)
        re, ce = min(self.grid.rows, r0 + disk.shape[0]), min(self.grid.cols, c0 + disk.shape[1])
        if rs >= re or cs >= ce:
            return None
        return slice(rs, re), slice(cs, ce), disk[rs - r0 : re - r0, cs - c0 : ce - c0]

    # ------------------------------------------------------------------ sensing
    def observe(self, obs: Observation) -> None:
        self.occupancy.update(obs.depth_m, obs.pose)
        # The robot stands here: its footprint is free floor.
        here = self.grid.world_to_cell(obs.pose.xy[None])[0]
        window = self._window(self._body_disk, here)
        if window is not None:
            rows, cols, part = window
            body = self.occupancy.logodds[rows, cols]  # a view: written in place
            body[part] = np.minimum(body[part], -1.0)
        self._stamp(self.visited, self._visited_disk, here)
        prev = np.array(self.trace.poses_own[-1][:2]) if self.trace.poses_own else obs.pose.xy
        n = max(2, int(math.ceil(np.hypot(*(obs.pose.xy - prev)) / (self.grid.resolution_m / 4))))
        seg = prev + np.linspace(0.0, 1.0, n)[:, None] * (obs.pose.xy - prev)
        rc = self.grid.world_to_cell(seg)
        rc = rc[self.grid.in_bounds(rc)]
        self.trail[rc[:, 0], rc[:, 1]] = True
        if obs.rgb is not None:
            if self.teacher is not None:
                # The latest views, for localisation queries (proposed only).
                self._views = [*self._views[-15:], (obs.rgb, obs)]
            if self.config.method != "frontier":
                self._pending.append((obs.rgb, obs))
        self.trace.poses_own.append(obs.pose.as_tuple())
        world = self.sim.true_pose_world()
        self.trace.positions_world.append((world.x_m, world.y_m))

    def flush_views(self) -> None:
        """Put the pending views into the object map (one CNN batch)."""
        if not self._pending:
            return
        codes = self._view_codes([rgb for rgb, _ in self._pending])
        sims = self.matcher.scores(self.target_code, codes)
        for (_, o), s in zip(self._pending, sims):
            self.object_map.add_view(o.depth_m, o.pose, s)
        self._pending = []

    def _view_codes(self, images: list[np.ndarray]) -> np.ndarray:
        cache = self.code_cache
        if cache is None:
            return self.matcher.view_codes(np.stack(images))
        keys = [hashlib.blake2b(im.tobytes(), digest_size=16).digest() for im in images]
        todo = {k: im for k, im in zip(keys, images) if k not in cache}
        if todo:
            for k, code in zip(todo, self.matcher.view_codes(np.stack(list(todo.values())))):
                cache[k] = code
        return np.stack([cache[k] for k in keys])

    def primary(self) -> np.ndarray:
        """The primary channel the planner scores: object-map probability, 0 where visited."""
        if self.config.method == "frontier":
            return np.zeros(self.grid.shape, dtype=np.float32)
        self.flush_views()
        p = self.object_map.probability()
        p, _ = merge_channels(p, self.teacher_aligned)
        p[self.visited] = 0.0
        return p

    def secondary(self) -> np.ndarray:
        """The secondary channel: the sum of the aligned teacher maps, 0 where visited."""
        _, s = merge_channels(np.zeros(self.grid.shape, dtype=np.float32), self.teacher_aligned)
        s[self.visited] = 0.0
        return s

    # ------------------------------------------------------------------ transfer
    def ask_teacher_map(self) -> None:
        """Ask the teacher for its map of the target, in :attr:`answer_form`: a map form is
        kept (:attr:`teacher_map`) to be aligned under the localisation hypotheses; the words
        of form ``text`` become a prior merged at once (:meth:`_ask_teacher_words`)."""
        if self.teacher is None:
            return
        form, k = self._form
        if form == "text":
            self._ask_teacher_words()
        else:
            self.teacher_map = self.teacher.object_map(self.target_code, form, k)
        self._note_errors()

    def _ask_teacher_words(self) -> None:
        """Form ``text``: send the first view (the one the first look-around would be
        localised with first) with the question, read the reply's guesses
        (``verbal.parse``) and place them relative to that view's own-frame pose
        (``verbal.prior``): one map already in the student's frame, merged as the only
        aligned teacher map. No map is kept to align, so no localisation query follows."""
        assert self.teacher is not None
        if not self._views:
            return
        rgb, view = self._views[0]
        text = self.teacher.describe(self.target_code, rgb, self._view_encoding())
        if text is None:
            return
        self.teacher_text = text
        guesses = verbal.parse(text)
        if guesses:
            prior = verbal.prior(guesses, view.pose, self.grid)
            self.teacher_aligned = [prior]
            self.first_top_aligned = prior

    def _view_encoding(self) -> ImageEncoding | None:
        """How this student sends a view (None: the camera's image, JPEG quality 90)."""
        return None

    def localize(
        self, views: list[tuple[np.ndarray, Observation]], encoding: ImageEncoding | None = None
    ) -> bool:
        """Ask where a view stands on the teacher's map, trying ``views`` (the look-around
        just made) in turn until an answer is not ``novel``; align the teacher's map under each
        hypothesis of that answer. All answers ``novel`` keeps the previous alignment. True
        when this call aligned the map. Each view is sent in ``encoding`` (default: the
        camera's image as a JPEG of quality 90)."""
        if self.teacher is None or self.teacher_map is None:
            return False
        for rgb, view in views:
            reply = self.ask_where(rgb, encoding)
            if reply is None:
                return False  # the teacher is gone or broken: do not keep asking now
            if reply.novel:
                continue
            self.align_to(reply.hypotheses, view.pose)
            return True
        return False

    def ask_where(self, rgb: np.ndarray, encoding: ImageEncoding | None) -> LocalizeReply | None:
        """One localisation query of the teacher, counted in the trace (and its ``novel``
        answers); None when no answer came (the teacher is gone or refused)."""
        assert self.teacher is not None
        reply = self.teacher.localize(rgb, encoding)
        self._note_errors()
        if reply is not None:
            self.trace.localizations += 1
            self.trace.novel_answers += reply.novel
        return reply

    def align_to(self, hypotheses: Sequence[Sequence[float]], view_pose: SE2) -> None:
        """Align the teacher's map under each hypothesis ``(x, y, yaw, score)`` (the pose in
        the teacher's frame of the view the student took at ``view_pose``), replacing any
        earlier alignment."""
        assert self.teacher_map is not None
        dense = self.teacher_map.dense()
        self.teacher_aligned = [
            align(
                dense,
                self.teacher_map.grid,
                student_from_teacher(SE2(x, y, yaw), view_pose),
                self.grid,
            )
            for x, y, yaw, _score in hypotheses
        ]
        if self.first_top_aligned is None and self.teacher_aligned:
            self.first_top_aligned = self.teacher_aligned[0]

    def _note_errors(self) -> None:
        if self.teacher is not None and self.teacher.errors:
            self.trace.transfer_errors.extend(self.teacher.errors)
            self.teacher.errors.clear()

    def traversable(self) -> np.ndarray:
        occ = self.occupancy
        # occ.traversable is free cells only already.
        return occ.traversable(self.world.robot.radius_m) | self.trail

    def planner_input(self, pose_xy: np.ndarray) -> PlannerInput:
        rc = self.grid.world_to_cell(pose_xy[None])[0]
        visited_xy = np.array([p[:2] for p in self.trace.poses_own] + self.excluded_xy)
        return PlannerInput(
            grid=self.grid,
            traversable=self.traversable(),
            free=self.occupancy.free,
            unknown=self.occupancy.unknown,
            robot_rc=(int(rc[0]), int(rc[1])),
            visited_xy=visited_xy,
            primary=self.primary(),
            secondary=self.secondary(),
        )

    # ------------------------------------------------------------------ acting
    def _wants_rgb(self, looking: bool) -> bool:
        """Whether this action's view goes to the CNN (object map, localisation queries)."""
        if self.config.method == "frontier":
            return False
        return looking or self.config.object_map_views == "every"

    def _act(self, action: str, target_id: int, looking: bool = False) -> bool:
        """One action; True when the episode is over (success or budget). ``looking``: the
        action is a turn of a look-around."""
        rgb = self._wants_rgb(looking)
        stride = 1 if rgb else self.occupancy.stride_px
        obs = self.sim.step(action, rgb=rgb, depth_stride=stride)
        self.trace.steps += 1
        self.collided = obs.collided
        if obs.collided:
            self._on_bump(obs, action)
        self.observe(obs)
        if self.sim.target_detected(target_id):
            self.trace.success = True
            self.trace.end_reason = "detected"
            return True
        if self.trace.steps >= self.config.max_steps:
            self.trace.end_reason = "budget"
            return True
        return False

    def _on_bump(self, obs: Observation, action: str) -> None:
        """A move the simulator refused: whatever the map thought, the cell ahead (along the
        heading, whichever way the move went) is blocked."""
        ahead = obs.pose @ SE2(self.world.robot.step_m, 0.0, 0.0)
        rc = self.grid.world_to_cell(ahead.xy[None])[0]
        if self.grid.in_bounds(rc[None])[0]:
            self.occupancy.logodds[rc[0], rc[1]] = self.occupancy.config.clamp_logodds

    def _look_around(self, target_id: int) -> bool:
        """Turn once around (if configured) and localise on the views; True when over."""
        before = self.trace.steps
        if self.config.look_around_at_subgoals and self._spin(target_id):
            return True
        made = self.trace.steps - before
        self.localize(self._views[-made:] if made else self._views[-1:])
        return False

    def _spin(self, target_id: int) -> bool:
        """Turn once around in place, observing; True when the episode is over. A full turn,
        so the heading stays on the grid's axes."""
        turns = int(round(2 * math.pi / math.radians(self.world.robot.turn_deg)))
        return any(self._act("turn_left", target_id, looking=True) for _ in range(turns))

    def run(self, target_id: int, first: Observation) -> EpisodeTrace:
        """Drive until the detector fires or the budget ends. ``target_id`` is used only by
        the ideal detector, as in the paper."""
        self.observe(first)
        if self.sim.target_detected(target_id):
            self.trace.success, self.trace.end_reason = True, "detected"
            return self.trace
        self.ask_teacher_map()
        if self.config.initial_spin and self._spin(target_id):
            return self.trace
        self.localize(self._views)
        turn_rad = math.radians(self.world.robot.turn_deg)
        while True:
            pose = self.trace.poses_own[-1]
            pose_xy = np.array(pose[:2])
            inp = self.planner_input(pose_xy)
            t_plan = time.perf_counter()
            subgoal: Subgoal | None = self.planner.choose(inp, self.rng)
            self.trace.plan_ms.append(1e3 * (time.perf_counter() - t_plan))
            if subgoal is None:
                self.trace.end_reason = "explored"
                return self.trace
            sxy = self.grid.cell_to_world(np.array([subgoal.cell]))[0]
            self.trace.subgoals_own.append((float(sxy[0]), float(sxy[1])))
            local = LocalPlanner(
                self.grid, self.traversable(), subgoal.cell, self.world.robot.step_m, turn_rad
            )
            moved = False
            while True:
                here = SE2(*self.trace.poses_own[-1])
                step = local.next_step(here, self.traversable())
                if step.done == "reached" and self._look_around(target_id):
                    return self.trace
                if step.done is not None:
                    break
                for action in step.actions:
                    if self._act(action, target_id):
                        return self.trace
                    if self.collided:
                        break
                if self.collided:
                    break
                moved = True
            if not moved:
                # No progress towards this sub-goal: never choose it again.
                self.excluded_xy.append((float(sxy[0]), float(sxy[1])))
                self.trace.exclusions.append("unreachable")
