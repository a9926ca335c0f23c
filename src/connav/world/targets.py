"""Target images: the close-up photo of a target that the student is given.

A target image is taken about 1 m from the object's centre, facing it, from a camera held
higher than the robot's camera and pitched to look at the object's centre, so no robot
trajectory ever takes the same view. The bearing is drawn (seeded) among those whose eye
stands on free floor with a clear line of sight to the object; for an object against a wall
it stays within ±40° of the way the object faces.

``viewpoint_round`` gives the same kind of close-up taken ``60–120°`` further round the object,
for the distinguishability check (retrieval of each target image among all targets).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from connav.config import TargetImageConfig
from connav.errors import ConnavError
from connav.geometry import wrap_angle
from connav.world.navgrid import NavGrid
from connav.world.render import Renderer
from connav.world.scene import SceneObject


@dataclass(frozen=True)
class CloseUp:
    """A camera placed to photograph one object."""

    object_id: int
    bearing_rad: float  # direction from the object's centre to the eye (world)
    eye: tuple[float, float, float]  # [m]
    yaw_rad: float
    pitch_rad: float


def _eye(obj: SceneObject, bearing_rad: float, cfg: TargetImageConfig) -> CloseUp:
    c = obj.centre
    ex = c[0] + cfg.distance_m * math.cos(bearing_rad)
    ey = c[1] + cfg.distance_m * math.sin(bearing_rad)
    ez = float(np.clip(c[2] + cfg.camera_above_centre_m, 0.5, 1.7))
    yaw = math.atan2(c[1] - ey, c[0] - ex)
    pitch = math.atan2(c[2] - ez, cfg.distance_m)
    return CloseUp(obj.id, float(wrap_angle(bearing_rad)), (ex, ey, ez), yaw, pitch)


def feasible(view: CloseUp, obj: SceneObject, nav: NavGrid, renderer: Renderer) -> bool:
    """The eye stands on free floor and sees the object's centre unoccluded."""
    eye = np.array(view.eye)
    cell = nav.grid.world_to_cell(eye[None, :2])[0]
    if not nav.grid.in_bounds(cell[None])[0]:
        return False
    if not nav.free_floor[cell[0], cell[1]]:
        return False
    target = obj.centre - eye
    hits = renderer.cast(eye[None], (target / np.linalg.norm(target))[None])
    return bool(hits.hit[0] and renderer.face_object[hits.face[0]] == obj.id)


def _first_feasible(
    obj: SceneObject,
    bearings: np.ndarray,
    nav: NavGrid,
    renderer: Renderer,
    cfg: TargetImageConfig,
) -> CloseUp | None:
    for b in bearings:
        view = _eye(obj, float(b), cfg)
        if feasible(view, obj, nav, renderer):
            return view
    return None


def target_viewpoint(
    obj: SceneObject,
    nav: NavGrid,
    renderer: Renderer,
    rng: np.random.Generator,
    cfg: TargetImageConfig | None = None,
) -> CloseUp:
    """The viewpoint of ``obj``'s target image (seeded by ``rng``)."""
    cfg = cfg or TargetImageConfig()
    spread = math.radians(40.0) if obj.looks.get("against_wall", True) else math.pi
    offsets = rng.uniform(-spread, spread, size=24)
    # Fall back to any bearing when the favoured arc is blocked (an island, a corner).
    fallback = rng.permutation(np.linspace(-math.pi, math.pi, 36, endpoint=False))
    view = _first_feasible(
        obj, np.concatenate([obj.yaw_rad + offsets, fallback]), nav, renderer, cfg
    )
    if view is None:
        raise ConnavError(f"object {obj.id} ({obj.name}) has no clear close-up viewpoint")
    return view


def viewpoint_round(
    obj: SceneObject,
    base: CloseUp,
    nav: NavGrid,
    renderer: Renderer,
    rng: np.random.Generator,
    cfg: TargetImageConfig | None = None,
    min_deg: float = 60.0,
    max_deg: float = 120.0,
) -> CloseUp | None:
    """A close-up ``min..max_deg`` further round ``obj`` than ``base``, or None if blocked."""
    cfg = cfg or TargetImageConfig()
    steps = np.radians(np.arange(min_deg, max_deg + 1e-9, 5.0))
    offsets = np.concatenate([steps, -steps])
    return _first_feasible(obj, base.bearing_rad + rng.permutation(offsets), nav, renderer, cfg)


def render_closeup(
    renderer: Renderer,
    view: CloseUp,
    cfg: TargetImageConfig | None = None,
    hide_object: bool = False,
) -> np.ndarray:
    """The ``(H, W, 3)`` uint8 image seen from ``view`` (without its object if ``hide_object``)."""
    cfg = cfg or TargetImageConfig()
    return renderer.render_look(
        np.array(view.eye),
        view.yaw_rad,
        view.pitch_rad,
        cfg.width_px,
        cfg.height_px,
        cfg.hfov_deg,
        hide_object=view.object_id if hide_object else None,
    ).rgb


def target_images(
    objects: list[SceneObject],
    nav: NavGrid,
    renderer: Renderer,
    seed: int,
    cfg: TargetImageConfig | None = None,
) -> tuple[list[CloseUp], np.ndarray]:
    """Viewpoints and images ``(N, H, W, 3)`` of every object's target image.

    Each object draws from its own stream (``SeedSequence([seed, id])``) so adding an object
    changes no other target image.
    """
    cfg = cfg or TargetImageConfig()
    views = [
        target_viewpoint(o, nav, renderer, np.random.default_rng([seed, o.id]), cfg)
        for o in objects
    ]
    images = np.stack([render_closeup(renderer, v, cfg) for v in views])
    return views, images
