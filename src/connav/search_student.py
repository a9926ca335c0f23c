"""The detector-aware student: plans where to look from, not where the map ends.

Spec (``AgentConfig(student="search")``, the default; the paper's student is
:class:`connav.agent.Student`, ``student="paper"``):

* **Knowledge**, in the robot's own frame: the obstacle map (where it can go), the object map
  (where the target probably is: its own views through the CNN, merged with the teacher's map
  under the localiser's hypotheses for ``proposed``, max → primary, sum → secondary) and the
  detector coverage (:class:`~connav.mapping.coverage.DetectorCoverage`: where the target
  certainly is not). No 1 m "visited" disc: only swept cells are cleared.
* **Actions**: the simulator's four 0.25 m moves and 45° turns. The robot moves only along its
  map's axes, so it always stands on one move lattice (``start + 0.25 m · (i, j)``), and with
  ``face_moves`` it turns to face each move first, so its detector looks where it goes.
* **Loop**: a first look once around (as the paper's student), localisation (``proposed``);
  then :class:`~connav.planning.viewpoints.ViewpointPlanner` (``frontier``: the random
  variant) picks a viewpoint — a lattice node and a heading — and its lattice route; the robot
  drives it, re-checking each move on the latest map, and turns to the heading there (the views
  of the arrival and of those turns go to the object map and, for ``proposed``, to the
  localiser while ``AgentConfig.localize`` says it needs one: not once an alignment is
  confirmed by a second answer, not from where the teacher was not). Control returns to the planner when the viewpoint is reached, when a move is
  blocked or refused, or when the route has already swept what the viewpoint would.
* **Getting there**: a route is a path of the robot's own moves on its current map, so what
  is chosen can be driven; a viewpoint that cannot be reached ``max_failures`` times is given up
  ("unreachable"); cells a reached viewpoint claimed but did not sweep count a failure each,
  and are given up at ``max_failures`` ("unswept"); a viewpoint chosen again with no new
  coverage since is given up at once ("repeated", the shuttling guard).
* **Termination**: the ideal detector fires (``detected``), the step budget ends
  (``budget``), or no viewpoint would check anything (``explored``).
"""

from __future__ import annotations

import math
import time

import numpy as np

from connav.agent import AgentConfig, EpisodeTrace, Student
from connav.config import WorldConfig
from connav.geometry import SE2, wrap_angle
from connav.mapping.coverage import DetectorCoverage
from connav.mapping.memo import DepthMemo
from connav.mapping.merge import merge_channels, student_from_teacher
from connav.perception.cellhead import CellMatcher
from connav.planning.local_planner import MOVES, segment_clear
from connav.planning.viewpoints import (
    RandomViewpointPlanner,
    SearchInput,
    Viewpoint,
    ViewpointPlanner,
    cone_table,
)
from connav.transfer.images import ImageEncoding
from connav.transfer.transport import TeacherClient
from connav.world.sim import IndoorSim, Observation

RANK_DISCOUNT = 1e-3
# A move in the map's axes → the heading that faces it [rad].
_FACING = {(1, 0): 0.0, (0, 1): math.pi / 2, (-1, 0): math.pi, (0, -1): -math.pi / 2}
# The robot-frame translation (x forward, y left) → its name.
_MOVE_NAMES = {xy: name for name, xy in MOVES.items()}


def ranked_copies(aligned: list[np.ndarray]) -> list[np.ndarray]:
    """The aligned copies of the teacher's map, each discounted by ``RANK_DISCOUNT`` per rank
    of its hypothesis: in the paper's max over them, equal peaks of five copies go to the
    localiser's better hypotheses first, and a clearly higher cell still wins."""
    return [a * np.float32(1.0 - RANK_DISCOUNT * k) for k, a in enumerate(aligned)]


class SearchStudent(Student):
    """The default student (see the module docstring)."""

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
        super().__init__(
            sim,
            target_code,
            matcher,
            config,
            world,
            rng,
            teacher,
            code_cache,
            answer_form,
            depth_memo,
        )
        self.rgb_views = 0  # views rendered so far (the localiser reads the latest of them)
        det = self.world.detector
        self.coverage = DetectorCoverage(
            self.grid,
            self.world.camera,
            det,
            floor_z_m=self.occupancy.config.obstacle_min_z_m,
            memo=depth_memo,
        )
        cls = RandomViewpointPlanner if self.config.method == "frontier" else ViewpointPlanner
        self.search_planner = cls(det.range_m, det.fov_deg, self.config.search)
        self.excluded = np.zeros(self.grid.shape, dtype=bool)
        self._cell_failures = np.zeros(self.grid.rows * self.grid.cols, dtype=np.int16)
        self._node_failures: dict[tuple[int, int], int] = {}
        self._chosen: dict[tuple[int, int, int], int] = {}
        self.blocked_moves: set[tuple[int, int, int, int]] = set()
        self._aligned_at: np.ndarray | None = None  # own (x, y) [m] of the last alignment
        self._novel_poses: list[tuple[float, float, float]] = []  # views answered "novel"
        # confirm_within_m: the latest answer's transform, whether the alignment is confirmed,
        # and whether an answer has contradicted one (then two must agree to be merged).
        self._last_answer: SE2 | None = None
        self._confirmed = False
        self._doubted = False
        self._confirm_asks = 0  # queries sent while an alignment waited for its confirmation

    # ------------------------------------------------------------------ sensing
    def observe(self, obs: Observation) -> None:
        super().observe(obs)
        self.coverage.update(obs.depth_m, obs.pose)
        if obs.rgb is not None:
            self.rgb_views += 1

    def primary(self) -> np.ndarray:
        """The merged primary channel (no visited disc: coverage clears cells instead)."""
        if self.config.method == "frontier":
            return np.full(self.grid.shape, self.config.search.prior, dtype=np.float32)
        # The CNN runs on batches of views (≈ 3× cheaper per view than one at a time): the
        # arrival views wait until a few are pending.
        if len(self._pending) >= self.config.search.cnn_batch or self.object_map.n_views == 0:
            self.flush_views()
        p, _ = merge_channels(self.object_map.probability(), ranked_copies(self.teacher_aligned))
        return p

    def secondary(self) -> np.ndarray:
        _, s = merge_channels(np.zeros(self.grid.shape, dtype=np.float32), self.teacher_aligned)
        return s

    def search_input(self) -> SearchInput:
        occ = self.occupancy
        return SearchInput(
            grid=self.grid,
            traversable=self.traversable(),
            occupied=occ.occupied,
            free=occ.free,
            swept=self.coverage.swept,
            primary=self.primary(),
            secondary=self.secondary(),
            excluded=self.excluded,
            robot_xy=np.array(self.trace.poses_own[-1][:2]),
            robot_yaw_rad=self.trace.poses_own[-1][2],
            blocked_moves=frozenset(self.blocked_moves),
            step_m=self.world.robot.step_m,
            anchor_xy=self._anchor(),
        )

    def _anchor(self) -> tuple[float, float] | None:
        """Where views of the prior alone look first (``SearchConfig.anchor``): with
        "teacher", the best cell of the aligned teacher maps above the prior that the detector
        has not swept, excluded ones too (evidence that no view the robot can reach would
        check, behind a wall say, is where to explore towards); else, or when there is none,
        None (the start)."""
        cfg = self.config.search
        if cfg.anchor == "start" or not self.teacher_aligned:
            return None
        # Ranked as the primary channel is: the copies' equal peaks go to the best hypothesis
        # (a plain max picks whichever copy's plateau comes first in row order).
        teacher = np.max(np.stack(ranked_copies(self.teacher_aligned)), axis=0)
        open_ = np.where(self.coverage.swept, np.float32(0.0), teacher)
        k = int(np.argmax(open_))
        if not open_.reshape(-1)[k] > cfg.prior + 1e-6:
            return None
        xy = self.grid.cell_to_world(np.array([divmod(k, self.grid.cols)]))[0]
        return (float(xy[0]), float(xy[1]))

    def _view_encoding(self) -> ImageEncoding:
        """A view goes as the localisation queries send it (``AgentConfig.localize.image``)."""
        return self.config.localize.image

    # ------------------------------------------------------------------ acting
    def _on_bump(self, obs: Observation, action: str) -> None:
        """A refused move is a fact about that move, not an obstacle: the lattice drops it
        (an obstacle stamped ahead would be inflated and could close a doorway)."""
        fx, fy = MOVES[action]
        step = self.world.robot.step_m
        to = obs.pose @ SE2(fx * step, fy * step, 0.0)
        a = (int(round(obs.pose.x_m / step)), int(round(obs.pose.y_m / step)))
        b = (int(round(to.x_m / step)), int(round(to.y_m / step)))
        self.blocked_moves.add((*a, *b))
        self.blocked_moves.add((*b, *a))

    def _turns(self, heading_rad: float) -> list[str]:
        """The fewest 45° turns from the current heading to ``heading_rad``."""
        yaw = self.trace.poses_own[-1][2]
        n = int(
            round(float(wrap_angle(heading_rad - yaw)) / math.radians(self.world.robot.turn_deg))
        )
        return ["turn_left" if n > 0 else "turn_right"] * abs(n)

    def _move_name(self, d: tuple[int, int]) -> str:
        """The translation that moves along map axis ``d`` from the current (axis) heading."""
        yaw = self.trace.poses_own[-1][2]
        c, s = math.cos(yaw), math.sin(yaw)
        local = (round(c * d[0] + s * d[1]), round(-s * d[0] + c * d[1]))
        return _MOVE_NAMES[(float(local[0]), float(local[1]))]

    def _move_heading(self, d: tuple[int, int], to_xy: np.ndarray) -> float:
        """The heading to take before the move ``d``: facing it when the detector's cone ahead
        of the move's end would check something (``face_moves`` "useful") or always
        ("always"); else the axis heading nearest the current one (translations sideways or
        backwards see nothing new but cost no turns)."""
        yaw = float(self.trace.poses_own[-1][2])
        axis = round(yaw / (math.pi / 2)) * (math.pi / 2)
        mode = self.config.search.face_moves
        if mode == "always" or (mode == "useful" and self._cone_unchecked(to_xy, _FACING[d])):
            return _FACING[d]
        return axis

    def _cone_unchecked(self, xy: np.ndarray, heading_rad: float) -> bool:
        """Whether the detector's cone from ``xy`` along ``heading_rad`` holds at least
        ``min_new_cells`` unchecked cells that are not free floor (occlusion ignored)."""
        cfg = self.config.search
        det = self.world.detector
        table, weight = cone_table(
            det.range_m, det.fov_deg, self.grid.resolution_m, cfg.headings, cfg.rays
        )
        h = int(round(heading_rad / (2 * math.pi / cfg.headings))) % cfg.headings
        rc = self.grid.world_to_cell(np.asarray(xy)[None])[0]
        cells = rc + table[h].reshape(-1, 2)
        ok = self.grid.in_bounds(cells)
        cells, w = cells[ok], weight[h].reshape(-1)[ok]
        open_ = ~(self.coverage.swept | self.occupancy.free | self.excluded)
        return float(w[open_[cells[:, 0], cells[:, 1]]].sum()) >= cfg.min_new_cells

    def _drive(self, vp: Viewpoint, target_id: int) -> tuple[bool, str]:
        """Follow ``vp.route``; returns (episode over, how the drive ended: "reached",
        "blocked", "collided" or "swept")."""
        step = self.world.robot.step_m
        route = vp.route
        for k in range(1, len(route)):
            here = np.array(self.trace.poses_own[-1][:2])
            nxt = route[k]
            d = (int(round((nxt[0] - here[0]) / step)), int(round((nxt[1] - here[1]) / step)))
            if d not in _FACING:
                return False, "blocked"  # not on the route any more (cannot happen on the lattice)
            if not segment_clear(self.grid, here, nxt, self.traversable()):
                return False, "blocked"
            for turn in self._turns(self._move_heading(d, nxt)):
                if self._act(turn, target_id):
                    return True, "over"
            last = k == len(route) - 1
            if self._act(self._move_name(d), target_id, looking=last):
                return True, "over"
            if self.collided:
                return False, "collided"
            if not last and len(vp.claimed) and self.coverage.swept.reshape(-1)[vp.claimed].all():
                return False, "swept"
        return False, "reached"

    def _localize_look(self, views: list[tuple[np.ndarray, Observation]], limit: int) -> None:
        """Localisation after a look-around, by ``AgentConfig.localize``: not again once
        aligned (until the robot stands ``again_after_m`` from where it was; with
        ``confirm_within_m``, not before the alignment is confirmed or ``confirm_tries``
        queries have waited for it), at most ``limit`` of the look-around's views in the
        order they were seen, none from where an answer was ``novel`` already."""
        cfg = self.config.localize
        here = np.array(self.trace.poses_own[-1][:2])
        far = cfg.again_after_m
        settled = self._aligned_at is not None and (
            cfg.confirm_within_m is None
            or self._confirmed
            or self._confirm_asks >= cfg.confirm_tries
        )
        if settled and far is not None and np.hypot(*(here - self._aligned_at)) < far:
            return
        if self.teacher is None or self.teacher_map is None:
            return
        for rgb, view in views[:limit]:
            if cfg.skip_novel_m is not None and self._near_novel(view.pose, cfg.skip_novel_m):
                continue
            if cfg.confirm_within_m is not None and self.teacher_aligned and not self._confirmed:
                self._confirm_asks += 1
            reply = self.ask_where(rgb, cfg.image)
            if reply is None:
                return  # the teacher is gone or refused: stop asking now
            if not reply.novel:
                if cfg.confirm_within_m is None:
                    self.align_to(reply.hypotheses, view.pose)
                    self._aligned_at = here
                elif self._settle(reply.hypotheses, view.pose, cfg.confirm_within_m):
                    self._aligned_at = here
                return
            self._novel_poses.append(view.pose.as_tuple())

    def _settle(
        self,
        hypotheses: tuple[tuple[float, float, float, float], ...],
        view_pose: SE2,
        within_m: float,
    ) -> bool:
        """One answer under ``confirm_within_m``; True when the map is aligned after it. The
        first answer is merged at once; the next confirms it when both put the teacher map's
        peak within ``within_m`` and 45° of each other, else the alignment is dropped and
        only two answers in a row that agree are merged from then on (one wrong answer, a
        random place, otherwise sends the student to a wrong copy of the peak for long)."""
        x, y, yaw, _ = hypotheses[0]
        where = student_from_teacher(SE2(x, y, yaw), view_pose)
        last, self._last_answer = self._last_answer, where
        agree = last is not None and self._same_place(last, where, within_m)
        if self._confirmed:
            if agree:  # the paper's rule again once far: the newer answer, same place
                self.align_to(hypotheses, view_pose)
            else:
                self._last_answer = last  # one answer against two: kept
            return True
        if self.teacher_aligned:  # merged, waiting for its confirmation
            if agree:
                self._confirmed = True
                return True
            self.teacher_aligned = []
            self._aligned_at = None
            self._doubted = True
            return False
        if agree or not self._doubted:
            self.align_to(hypotheses, view_pose)
            self._confirmed = agree
            return True
        return False

    def _same_place(self, a: SE2, b: SE2, within_m: float) -> bool:
        """Whether transforms ``a`` and ``b`` (teacher → student frame) put the teacher map's
        peak within ``within_m`` and 45° of each other."""
        assert self.teacher_map is not None
        m = self.teacher_map
        k = int(np.argmax(m.values)) if len(m.values) else None
        if k is None:
            peak = np.zeros((1, 2))
        else:
            peak = m.grid.cell_to_world(np.array(divmod(int(m.indices[k]), m.grid.cols))[None])
        gap = float(np.hypot(*(a.apply(peak)[0] - b.apply(peak)[0])))
        turn = abs(float(wrap_angle(a.yaw_rad - b.yaw_rad)))
        return gap <= within_m and turn <= math.pi / 4

    def _near_novel(self, pose: SE2, radius_m: float) -> bool:
        """Whether a view answered ``novel`` stood within ``radius_m`` and 22.5° of ``pose``."""
        if not self._novel_poses:
            return False
        p = np.asarray(self._novel_poses)
        near = np.hypot(p[:, 0] - pose.x_m, p[:, 1] - pose.y_m) <= radius_m
        turned = np.abs(np.asarray(wrap_angle(p[:, 2] - pose.yaw_rad))) < math.pi / 8
        return bool(np.any(near & turned))

    def _give_up_cells(self, cells: np.ndarray, reason: str) -> None:
        if len(cells):
            self.excluded.reshape(-1)[cells] = True
            self.trace.exclusions.append(reason)

    def run(self, target_id: int, first: Observation) -> EpisodeTrace:
        """Drive until the detector fires or the budget ends (see the module docstring)."""
        self.observe(first)
        if self.sim.target_detected(target_id):
            self.trace.success, self.trace.end_reason = True, "detected"
            return self.trace
        self.ask_teacher_map()
        if self.config.initial_spin and self._spin(target_id):
            return self.trace
        self._localize_look(self._views, self.config.localize.views)
        cfg = self.config.search
        step = self.world.robot.step_m
        while True:
            inp = self.search_input()
            t_plan = time.perf_counter()
            vp = self.search_planner.choose(inp, self.rng)
            self.trace.plan_ms.append(1e3 * (time.perf_counter() - t_plan))
            if vp is None:
                self.trace.end_reason = "explored"
                return self.trace
            self.trace.subgoals_own.append((float(vp.xy[0]), float(vp.xy[1])))
            node = (int(round(vp.xy[0] / step)), int(round(vp.xy[1] / step)))
            heading = int(round(vp.heading_rad / (2 * math.pi / cfg.headings))) % cfg.headings
            swept_now = int(np.count_nonzero(self.coverage.swept))
            if self._chosen.get((*node, heading)) == swept_now:
                # Chosen again and nothing was checked since: what it claims is not there.
                self.trace.repeated_subgoals += 1
                self._give_up_cells(vp.claimed, "repeated")
                continue
            self._chosen[(*node, heading)] = swept_now
            views_before = self.rgb_views
            over, how = self._drive(vp, target_id)
            if over:
                return self.trace
            if how in ("blocked", "collided"):
                if np.allclose(self.trace.poses_own[-1][:2], vp.route[0]):  # no progress
                    fails = self._node_failures.get(node, 0) + 1
                    self._node_failures[node] = fails
                    if fails >= cfg.max_failures:
                        self._give_up_cells(vp.claimed, "unreachable")
                continue
            if how == "swept":
                continue
            turns = self._turns(vp.heading_rad)
            for k, turn in enumerate(turns):
                # The view at the heading goes to the CNN; the turns there see depth only.
                if self._act(turn, target_id, looking=k == len(turns) - 1):
                    return self.trace
            made = min(self.rgb_views - views_before, len(self._views))
            if made > 0:
                self._localize_look(self._views[-made:], self.config.localize.subgoal_views)
            left = vp.claimed[~self.coverage.swept.reshape(-1)[vp.claimed]]
            if len(left):
                self._cell_failures[left] += 1
                dead = left[self._cell_failures[left] >= cfg.max_failures]
                self._give_up_cells(dead, "unswept")
