"""Episodes of the paper's two scenarios, generated per target from a seed.

* ``start`` — the teacher starts where the target is inside its field of view (3.2 m, 40°;
  random yaw within that) and drives to a random goal. The student starts at a random free
  pose 3.2 m from the target.
* ``start_goal`` — the teacher starts where the target is in view, as above, and drives to the
  student's start: its goal is the student's start, its start the student's goal region.

The student's start is a traversable cell whose centre is 3.2 ± 0.1 m from the target's centre
(straight-line, as the paper says), from which the target is not yet detected, with a yaw that
is a multiple of 90° so that its own four moves run along the world grid (then the shortest path
under its motion model is the 4-connected geodesic). The teacher's trajectory is the any-angle
shortest path between its start and goal with a pose every ``step_m`` (heading along the path;
the first pose keeps the start yaw), as a real robot's history would be. Everything flows from
``SeedSequence([seed, target_id, scenario])``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from connav.config import WorldConfig
from connav.errors import ConnavError
from connav.geometry import SE2
from connav.world.navgrid import NavGrid, move_lattice, move_passes
from connav.world.render import Renderer
from connav.world.scene import Scene
from connav.world.sim import detector_fan

SCENARIOS = ("start", "start_goal")
_SCENARIO_CODE = {"start": 0, "start_goal": 1}


@dataclass(frozen=True)
class Episode:
    scenario: str
    target_id: int
    seed: int
    student_start: SE2  # world frame (ground truth; the agent never reads it)
    teacher_start: SE2
    teacher_goal: SE2
    teacher_path: np.ndarray  # (K, 3) world x, y, yaw of the teacher's views
    goal_cells: np.ndarray  # (G, 2) cells from which the target is detectable

    def to_json(self) -> dict[str, object]:
        return {
            "scenario": self.scenario,
            "target_id": self.target_id,
            "seed": self.seed,
            "student_start": list(self.student_start.as_tuple()),
            "teacher_start": list(self.teacher_start.as_tuple()),
            "teacher_goal": list(self.teacher_goal.as_tuple()),
            "teacher_views": len(self.teacher_path),
        }


def detectable_cells(
    nav: NavGrid, renderer: Renderer, target_xyz: np.ndarray, target_id: int, config: WorldConfig
) -> np.ndarray:
    """Traversable cells from which the ideal detector fires when the robot faces the target
    (some ray of the 40° fan at camera height hits it within 1.6 m, horizontally)."""
    det, cam = config.detector, config.camera
    # A hit lies on the target's faces, so no farther (horizontally) from ``target_xyz`` than
    # their farthest vertex: only cells within the range of that reach can detect it (a
    # fixed allowance for the object's size missed the far cells of large objects).
    verts = renderer.triangles[renderer.face_object == target_id].reshape(-1, 3)
    reach = float(np.hypot(*(verts[:, :2] - target_xyz[:2]).T).max()) if len(verts) else 0.0
    gx, gy = nav.grid.cell_centres()
    d = np.hypot(gx - target_xyz[0], gy - target_xyz[1])
    cand = np.argwhere(nav.traversable & (d <= det.range_m + reach + 0.01))
    if len(cand) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    xy = nav.grid.cell_to_world(cand)
    yaw = np.arctan2(target_xyz[1] - xy[:, 1], target_xyz[0] - xy[:, 0])
    fan = detector_fan(config, step_deg=2.0)  # robot frame
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    dirs = np.stack(
        [
            c * fan[None, :, 0] - s * fan[None, :, 1],
            s * fan[None, :, 0] + c * fan[None, :, 1],
            np.broadcast_to(fan[None, :, 2], c.shape[:1] + fan.shape[:1]),
        ],
        axis=-1,
    ).reshape(-1, 3)
    eye = np.concatenate([xy, np.full((len(xy), 1), cam.height_m)], axis=1)
    origins = np.repeat(eye, len(fan), axis=0)
    hits = renderer.cast(origins, dirs)
    obj = np.where(hits.hit, renderer.face_object[np.maximum(hits.face, 0)], -1)
    horizontal = hits.distance_m * np.hypot(dirs[:, 0], dirs[:, 1])
    ok = ((obj == target_id) & (horizontal <= det.range_m)).reshape(len(xy), -1).any(axis=1)
    return cand[ok]


def detectable_counts(scene: Scene, config: WorldConfig | None = None) -> dict[int, int]:
    """Per target id, how many traversable cells can detect it (:func:`detectable_cells`);
    0: no episode can be made for it (``connav scene import`` marks such targets)."""
    cfg = config or WorldConfig()
    renderer = Renderer(scene)
    nav = NavGrid.from_scene(scene, cfg.robot, cfg.map.resolution_m)
    return {o.id: len(detectable_cells(nav, renderer, o.centre, o.id, cfg)) for o in scene.targets}


def any_angle_path(nav: NavGrid, start_xy: np.ndarray, goal_xy: np.ndarray) -> np.ndarray:
    """``(K, 2)`` world points of the any-angle shortest path from start to goal, one per cell
    move (steepest descent of the goal's any-angle distance field)."""
    field = nav.distance_field(goal_xy[None], "any")
    cell = nav.grid.world_to_cell(start_xy[None])[0]
    if not np.isfinite(field[cell[0], cell[1]]):
        raise ConnavError("no path between the teacher's start and goal")
    offs = np.array(
        [
            (dr, dc)
            for dr in range(-2, 3)
            for dc in range(-2, 3)
            if (dr, dc) != (0, 0) and math.gcd(abs(dr), abs(dc)) == 1
        ]
    )
    passes = [move_passes(int(dr), int(dc)) for dr, dc in offs]

    def allowed(at: np.ndarray) -> np.ndarray:
        """Moves from ``at`` that cut no corner: the cells they pass through are free."""
        ok = np.ones(len(offs), dtype=bool)
        for k, cells in enumerate(passes):
            for pr, pc in cells:
                r, c = at[0] + pr, at[1] + pc
                inside = 0 <= r < nav.grid.rows and 0 <= c < nav.grid.cols
                ok[k] &= bool(inside and nav.traversable[r, c])
        return ok

    path = [cell]
    goal_cell = nav.grid.world_to_cell(goal_xy[None])[0]
    for _ in range(nav.grid.rows * nav.grid.cols):
        if np.array_equal(path[-1], goal_cell):
            break
        nb = path[-1] + offs
        ok = nav.grid.in_bounds(nb) & allowed(path[-1])
        nb = nb[ok]
        # The move on a shortest path: the neighbour's distance plus the move's length is
        # the current cell's distance, so the smallest such sum is the Dijkstra's own step.
        vals = field[nb[:, 0], nb[:, 1]] + nav.grid.resolution_m * np.hypot(*(nb - path[-1]).T)
        k = int(np.argmin(vals))
        if not np.isfinite(vals[k]) or field[nb[k][0], nb[k][1]] >= field[path[-1][0], path[-1][1]]:
            break
        path.append(nb[k])
    return nav.grid.cell_to_world(np.array(path))


def resample_path(points_xy: np.ndarray, step_m: float, start_yaw: float) -> np.ndarray:
    """``(K, 3)`` poses every ``step_m`` along a polyline, heading along it."""
    seg = np.diff(points_xy, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    s = np.concatenate([[0.0], np.cumsum(length)])
    if s[-1] <= 0:
        return np.array([[points_xy[0, 0], points_xy[0, 1], start_yaw]])
    t = np.arange(0.0, s[-1] + 1e-9, step_m)
    x = np.interp(t, s, points_xy[:, 0])
    y = np.interp(t, s, points_xy[:, 1])
    ahead = np.minimum(t + step_m, s[-1])
    xa, ya = np.interp(ahead, s, points_xy[:, 0]), np.interp(ahead, s, points_xy[:, 1])
    yaw = np.arctan2(ya - y, xa - x)
    yaw[0] = start_yaw
    if len(yaw) > 1:
        yaw[-1] = yaw[-2]
    return np.stack([x, y, yaw], axis=1)


def _teacher_start(
    nav: NavGrid,
    renderer: Renderer,
    target_xyz: np.ndarray,
    target_id: int,
    rng: np.random.Generator,
    config: WorldConfig,
) -> SE2:
    """A traversable pose 1–3.2 m from the target whose camera sees it inside ±20°."""
    gx, gy = nav.grid.cell_centres()
    d = np.hypot(gx - target_xyz[0], gy - target_xyz[1])
    cand = np.argwhere(nav.traversable & (d >= 1.0) & (d <= config.detector.observe_radius_m))
    if len(cand) == 0:
        raise ConnavError(f"target {target_id}: no free cell within 3.2 m")
    order = rng.permutation(len(cand))
    half = math.radians(config.detector.fov_deg) / 2
    for i in order[:200]:
        xy = nav.grid.cell_to_world(cand[i][None])[0]
        bearing = math.atan2(target_xyz[1] - xy[1], target_xyz[0] - xy[0])
        eye = np.array([xy[0], xy[1], config.camera.height_m])
        v = target_xyz - eye
        hits = renderer.cast(eye[None], (v / np.linalg.norm(v))[None])
        if hits.hit[0] and renderer.face_object[hits.face[0]] == target_id:
            return SE2(float(xy[0]), float(xy[1]), bearing + float(rng.uniform(-half, half)))
    raise ConnavError(f"target {target_id}: no teacher start sees it")


def lattice_steps(
    nav: NavGrid, start_xy: np.ndarray, step_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Where the robot's own moves take it: the lattice ``start + step_m · (i, j)`` (its four
    moves along the world axes, as its yaw stays on the 90° grid), with an edge between two
    neighbouring nodes when the segment between them is clear, as the simulator checks a move.

    Returns ``(xy, hops)``: ``(K, 2)`` node positions [m] and the fewest moves from the start
    to each (``-1`` when no sequence of moves reaches it). A 4-connected geodesic on the 0.1 m
    grid can pass where these 0.25 m moves cannot (a start in a pocket narrower than a move).
    """
    lo = np.array([nav.grid.origin_x_m, nav.grid.origin_y_m])
    hi = lo + np.array([nav.grid.cols, nav.grid.rows]) * nav.grid.resolution_m

    def passable(points: np.ndarray) -> np.ndarray:
        return nav.is_traversable(points.reshape(-1, 2)).reshape(points.shape[:-1])

    # Moves are clear when points every <= 2 cm along them are traversable (the simulator).
    lattice = move_lattice(start_xy, 0.0, step_m, lo, hi, passable, 0.02)
    hops = lattice.hops
    return lattice.xy.reshape(-1, 2), np.where(np.isfinite(hops), hops, -1).astype(np.int64)


def lattice_distance_m(
    nav: NavGrid, start_xy: np.ndarray, goal_mask: np.ndarray, step_m: float
) -> float:
    """The shortest path [m] of the robot's own moves from ``start_xy`` to a node in a cell of
    ``goal_mask``; ``inf`` when its moves cannot get there."""
    xy, hops = lattice_steps(nav, start_xy, step_m)
    cells = nav.grid.world_to_cell(xy)
    inside = nav.grid.in_bounds(cells)
    at_goal = np.zeros(len(xy), dtype=bool)
    at_goal[inside] = goal_mask[cells[inside, 0], cells[inside, 1]]
    reach = hops[at_goal & (hops >= 0)]
    return float(reach.min() * step_m) if len(reach) else math.inf


def make_episode(
    scene: Scene,
    nav: NavGrid,
    renderer: Renderer,
    target_id: int,
    scenario: str,
    seed: int,
    config: WorldConfig | None = None,
) -> Episode:
    """The episode of ``(target_id, scenario, seed)``."""
    cfg = config or WorldConfig()
    if scenario not in SCENARIOS:
        raise ConnavError(f"unknown scenario {scenario!r} (known: {', '.join(SCENARIOS)})")
    target = scene.object(target_id)
    if not target.is_target:
        raise ConnavError(f"object {target_id} ({target.name}) is not a target")
    rng = np.random.default_rng([seed, target_id, _SCENARIO_CODE[scenario]])
    centre = target.centre
    goal_cells = detectable_cells(nav, renderer, centre, target_id, cfg)
    if len(goal_cells) == 0:
        raise ConnavError(f"target {target_id}: no traversable cell can detect it")
    to_goal = nav.distance_field_cells(goal_cells, "4")
    gx, gy = nav.grid.cell_centres()
    d = np.hypot(gx - centre[0], gy - centre[1])
    goal_mask = np.zeros(nav.grid.shape, dtype=bool)
    goal_mask[goal_cells[:, 0], goal_cells[:, 1]] = True
    ring = nav.traversable & (np.abs(d - 3.2) <= 0.1) & np.isfinite(to_goal) & ~goal_mask
    cand = np.argwhere(ring)
    if len(cand) == 0:
        raise ConnavError(f"target {target_id}: no free start 3.2 m from it reaches it")
    # The student's own 0.25 m moves must be able to reach the goal region (a start in a pocket
    # narrower than a move passes the 0.1 m geodesic test): draw again until they can. A start
    # that passes on the first draw is the one earlier versions drew.
    for _attempt in range(50):
        cell = cand[int(rng.integers(len(cand)))]
        sxy = nav.grid.cell_to_world(cell[None])[0]
        if math.isfinite(lattice_distance_m(nav, sxy, goal_mask, cfg.robot.step_m)):
            break
    else:
        raise ConnavError(f"target {target_id}: the robot's moves reach it from no start drawn")
    student = SE2(float(sxy[0]), float(sxy[1]), float(rng.integers(4)) * math.pi / 2)
    t_start = _teacher_start(nav, renderer, centre, target_id, rng, cfg)
    if scenario == "start_goal":
        t_goal = student
    else:
        far = np.argwhere(nav.traversable & (nav.distance_field(t_start.xy[None], "any") >= 5.0))
        if len(far) == 0:
            far = np.argwhere(nav.traversable)
        gcell = far[int(rng.integers(len(far)))]
        gxy = nav.grid.cell_to_world(gcell[None])[0]
        t_goal = SE2(float(gxy[0]), float(gxy[1]), 0.0)
    points = any_angle_path(nav, t_start.xy, t_goal.xy)
    path = resample_path(points, cfg.robot.step_m, t_start.yaw_rad)
    return Episode(scenario, target_id, seed, student, t_start, t_goal, path, goal_cells)
