"""The simulator: one small :class:`Simulator` interface, and the built-in ray-cast backend.

``IndoorSim`` — spec
--------------------
* **State**: the robot's pose in the world (hidden from the agent) and its start pose, which
  is the origin of the robot's own map frame.
* **Actions** (:data:`ACTIONS`): ``forward``, ``backward``, ``left``, ``right`` translate by
  ``step_m`` along the robot's own ±x / ±y axes (REP 103: x forward, y left) without turning;
  ``turn_left`` / ``turn_right`` turn in place by ``turn_deg``. A translation whose straight
  segment leaves the traversable cells is refused: the robot stays put and the step reports
  ``collided``.
* **Observation** (:class:`Observation`): RGB ``(H, W, 3)`` uint8, depth ``(H, W)`` float32
  z-depth [m] (0 = no return), and the pose in the robot's own frame (its start pose).
  ``step(action, rgb=False, depth_stride=s)`` observes depth only, through every ``s``-th
  row and column (the other pixels NaN): what an obstacle map needs, at a fraction of the
  rays. A backend may always return full observations.
* **Detection** (:meth:`IndoorSim.target_detected`): the paper's ideal detector — some ray of
  a fan over the detector's horizontal FOV (40°) and the camera's vertical FOV hits the target
  no farther than ``range_m`` (1.6 m, horizontal distance).
* **Ground truth** is reachable only through methods whose names say so
  (``true_pose_world``); the agent never calls them.

Another backend (habitat-sim, for users who have it) implements the same interface.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from PIL import Image

from connav.config import CameraConfig, WorldConfig
from connav.errors import ConnavError
from connav.geometry import SE2
from connav.world.navgrid import NavGrid
from connav.world.render import Renderer
from connav.world.scene import Scene

ACTIONS = ("forward", "backward", "left", "right", "turn_left", "turn_right")
_TRANSLATIONS = {
    "forward": (1.0, 0.0),
    "backward": (-1.0, 0.0),
    "left": (0.0, 1.0),
    "right": (0.0, -1.0),
}


@dataclass(frozen=True)
class Observation:
    rgb: np.ndarray | None  # (H, W, 3) uint8; None when only depth was asked for
    depth_m: np.ndarray  # (H, W) float32; NaN at pixels not measured (depth_stride)
    pose: SE2  # in the robot's own frame (its start pose)
    collided: bool = False


class Simulator(abc.ABC):
    """What the agent may use of a world."""

    @abc.abstractmethod
    def reset(self, start_world: SE2) -> Observation:
        """Place the robot; its own frame is anchored here."""

    @abc.abstractmethod
    def step(self, action: str, *, rgb: bool = True, depth_stride: int = 1) -> Observation:
        """Apply one action of :data:`ACTIONS` and observe (depth only, every
        ``depth_stride``-th row and column, when ``rgb`` is False)."""

    @abc.abstractmethod
    def observe(self) -> Observation:
        """Observe without moving."""

    @abc.abstractmethod
    def target_detected(self, target_id: int) -> bool:
        """The ideal detector: is ``target_id`` in view, within range, now?"""


class RenderCache:
    """Renders by exact pose, for episodes that retrace each other (a sweep's group: one start,
    and the methods' and P^E's episodes share their first moves; ~70 % of a group's renders
    repeat). Exact: a pose equal bit for bit renders the same pixels. The arrays are read-only
    (shared by every episode that gets them); at most ``max_views`` are kept, the least
    recently used dropped."""

    def __init__(self, max_views: int = 1500) -> None:
        self.max_views = max_views
        self._views: OrderedDict[tuple[Any, ...], tuple[np.ndarray | None, np.ndarray]] = (
            OrderedDict()
        )
        self.hits = 0
        self.misses = 0

    def get(
        self, key: tuple[Any, ...], make: Callable[[], tuple[np.ndarray | None, np.ndarray]]
    ) -> tuple[np.ndarray | None, np.ndarray]:
        got = self._views.get(key)
        if got is not None:
            self._views.move_to_end(key)
            self.hits += 1
            return got
        self.misses += 1
        got = make()
        for a in got:
            if a is not None:
                a.flags.writeable = False
        self._views[key] = got
        if len(self._views) > self.max_views:
            self._views.popitem(last=False)
        return got

    def clear(self) -> None:
        self._views.clear()


class IndoorSim(Simulator):
    """The built-in backend over a :class:`Scene`: Embree camera, 0.1 m navigation grid."""

    def __init__(
        self,
        scene: Scene,
        config: WorldConfig | None = None,
        renderer: Renderer | None = None,
        nav: NavGrid | None = None,
    ) -> None:
        self.scene = scene
        self.config = config or WorldConfig()
        self.renderer = renderer or Renderer(scene)
        self.nav = nav or NavGrid.from_scene(scene, self.config.robot, self.config.map.resolution_m)
        self._pose_world: SE2 | None = None
        self._start_world: SE2 | None = None
        self._detector_dirs = detector_fan(self.config).astype(np.float32)
        # Ground truth of the latest rendered views, for evaluation devices only.
        self.keep_recent = 16
        self.recent_views: list[tuple[np.ndarray, SE2]] = []
        self._footprints: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.render_cache: RenderCache | None = None  # see RenderCache (a sweep sets one)

    def use_camera(self, camera: CameraConfig) -> CameraConfig:
        """Render with ``camera`` from now on (a student's own camera side, say); returns the
        camera used until now, to restore it."""
        before = self.config.camera
        if camera != before:
            self.config = dataclasses.replace(self.config, camera=camera)
            self._detector_dirs = detector_fan(self.config).astype(np.float32)
        return before

    # ------------------------------------------------------------------ ground truth
    def true_pose_world(self) -> SE2:
        if self._pose_world is None:
            raise ConnavError("the simulator has not been reset")
        return self._pose_world

    # ------------------------------------------------------------------ interface
    def reset(self, start_world: SE2) -> Observation:
        self.nav.check_pose(start_world)
        self._pose_world = start_world
        self._start_world = start_world
        return self.observe()

    def step(self, action: str, *, rgb: bool = True, depth_stride: int = 1) -> Observation:
        pose = self.true_pose_world()
        robot = self.config.robot
        if action in _TRANSLATIONS:
            fx, fy = _TRANSLATIONS[action]
            moved = pose @ SE2(fx * robot.step_m, fy * robot.step_m, 0.0)
            if not self.nav.segment_clear(pose.xy, moved.xy):
                return self._observation(True, rgb, depth_stride)
            self._pose_world = moved
        elif action in ("turn_left", "turn_right"):
            sign = 1.0 if action == "turn_left" else -1.0
            self._pose_world = pose @ SE2(0.0, 0.0, sign * math.radians(robot.turn_deg))
        else:
            raise ConnavError(f"unknown action {action!r} (known: {', '.join(ACTIONS)})")
        return self._observation(False, rgb, depth_stride)

    def observe(self) -> Observation:
        return self._observation(False, True, 1)

    def target_detected(self, target_id: int) -> bool:
        pose = self.true_pose_world()
        # A hit on the target lies on one of its faces: when their footprint is out of range,
        # no ray can fire the detector (most steps), and the fan need not be cast.
        lo, hi = self._footprint(target_id)
        gap = np.maximum(np.maximum(lo - pose.xy, pose.xy - hi), 0.0)
        if float(np.hypot(*gap)) > self.config.detector.range_m + 1e-3:
            return False
        cam = self.config.camera
        eye = np.array([pose.x_m, pose.y_m, cam.height_m], dtype=np.float32)
        c, s = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32)
        dirs = self._detector_dirs @ rot.T
        hits = self.renderer.cast(np.broadcast_to(eye, dirs.shape), dirs)
        horizontal = hits.distance_m * np.hypot(dirs[:, 0], dirs[:, 1])
        obj = np.where(hits.hit, self.renderer.face_object[np.maximum(hits.face, 0)], -1)
        return bool(np.any((obj == target_id) & (horizontal <= self.config.detector.range_m)))

    # ------------------------------------------------------------------ helpers
    def _footprint(self, object_id: int) -> tuple[np.ndarray, np.ndarray]:
        """The xy box [m] of the object's faces (world frame; empty object: an inverted box)."""
        box = self._footprints.get(object_id)
        if box is None:
            tri = self.renderer.triangles[self.renderer.face_object == object_id]
            xy = tri[..., :2].reshape(-1, 2).astype(np.float64)
            box = (
                (xy.min(axis=0), xy.max(axis=0))
                if len(xy)
                else (np.full(2, np.inf), np.full(2, -np.inf))
            )
            self._footprints[object_id] = box
        return box

    def pose_in_own_frame(self) -> SE2:
        assert self._start_world is not None
        return self._start_world.inverse() @ self.true_pose_world()

    def _observation(self, collided: bool, rgb: bool, depth_stride: int) -> Observation:
        pose, cam = self.true_pose_world(), self.config.camera
        if self.render_cache is None:
            colour, depth = self._render(pose, rgb, depth_stride)
        else:
            key = (pose.x_m, pose.y_m, pose.yaw_rad, rgb, 1 if rgb else depth_stride, cam)
            colour, depth = self.render_cache.get(
                key, lambda: self._render(pose, rgb, depth_stride)
            )
        obs = Observation(colour, depth, self.pose_in_own_frame(), collided)
        if colour is not None:
            self.recent_views.append((colour, pose))
            del self.recent_views[: -self.keep_recent]
        return obs

    def _render(
        self, pose: SE2, rgb: bool, depth_stride: int
    ) -> tuple[np.ndarray | None, np.ndarray]:
        if not rgb:
            return None, self.renderer.depth(pose, self.config.camera, depth_stride)
        view = self.renderer.render(pose, self.config.camera)
        return view.rgb, view.depth_m

    def true_pose_of_view(self, rgb: np.ndarray) -> SE2 | None:
        """Ground truth for evaluation devices (the synthetic localiser): the true world pose
        of the recent rendered view that ``rgb`` is (closest by mean absolute difference; a
        smaller image is compared with each view scaled to its size, area-averaged as the
        wire's codec scales); None if no recent view is close. Close is judged on the two
        images' 16 × 16 block means (within :data:`TRUTH_BLOCK_TOLERANCE`), which a lossy
        codec keeps: its pixel errors average 8-18 grey levels in a textured view at JPEG 90
        or WebP 75, the block means' 0.4-3.5."""
        if not self.recent_views:
            return None
        query = np.asarray(rgb)
        if query.ndim != 3 or query.dtype != np.uint8:
            return None
        q = query.astype(np.int16)
        size = (q.shape[1], q.shape[0])
        cands = [(_scaled(v, size), p) for v, p in self.recent_views]
        cands = [(v, p) for v, p in cands if v.shape == q.shape]
        if not cands:
            return None
        diff = [float(np.abs(v.astype(np.int16) - q).mean()) for v, _ in cands]
        k = int(np.argmin(diff))
        blocks = _scaled(cands[k][0], (16, 16)).astype(np.int16) - _scaled(query, (16, 16))
        return cands[k][1] if float(np.abs(blocks).mean()) <= TRUTH_BLOCK_TOLERANCE else None


#: Grey levels [0-255] by which a query's 16 × 16 block means may differ from the rendered
#: view's for :meth:`IndoorSim.true_pose_of_view` to take it as that view.
TRUTH_BLOCK_TOLERANCE = 8.0


def _scaled(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``rgb`` scaled to ``size`` (width, height) by area averaging; as it is if already so."""
    if (rgb.shape[1], rgb.shape[0]) == size:
        return rgb
    return np.asarray(Image.fromarray(rgb).resize(size, Image.Resampling.BOX))


def detector_fan(config: WorldConfig, step_deg: float = 1.0) -> np.ndarray:
    """Unit ray directions ``(K, 3)`` in the robot frame, every ``step_deg`` over the detector's
    horizontal FOV and the camera's vertical FOV (about the camera's pitch)."""
    cam, det = config.camera, config.detector
    half_h = det.fov_deg / 2
    vfov = math.degrees(
        2 * math.atan(math.tan(math.radians(cam.hfov_deg) / 2) * cam.height_px / cam.width_px)
    )
    az = np.radians(np.arange(-half_h, half_h + 1e-9, step_deg))
    el = math.radians(cam.pitch_deg) + np.radians(np.arange(-vfov / 2, vfov / 2 + 1e-9, step_deg))
    a, e = np.meshgrid(az, el)
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)
    return d.reshape(-1, 3)
