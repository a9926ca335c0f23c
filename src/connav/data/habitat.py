"""Episodes in habitat-lab's dataset schema: our frame to habitat's and back, the export of a
scene's episodes (``connav dataset export``) and the reader a sweep's ``episodes:`` runs.

**Frames.** connav is REP 103 (x forward, y left, z up, yaw counter-clockwise about z);
habitat is y-up (X right, Y up, an agent looks along its -Z). A point maps as
``habitat (X, Y, Z) = (x, z, -y)`` and back as ``(x, y, z) = (X, -Z, Y)``: the rotation
about +x by -90°, the inverse of the one that loads a glTF (y-up) file into connav
(:mod:`connav.world.scene`). So habitat's world frame is the frame of the scene's own
``scene.glb`` (glTF, y-up, metres), the file that ``scene_id`` names. A heading ``yaw`` about
our z becomes a rotation about habitat's Y by ``phi = yaw - pi/2`` (yaw 0, our +x, is habitat's
+X, and an agent at rest looks along -Z): ``start_rotation = [0, sin(phi/2), 0, cos(phi/2)]``
as habitat's ``[x, y, z, w]``. Read back, the quaternion turns the agent's -Z and the heading
is that direction's angle in our xy-plane; a start that is not upright is refused.

**Schema.** InstanceImageNav-v1 (``habitat.datasets.image_nav``): the file holds
``episodes`` and ``goals`` (one per target, keyed ``<scene file stem>_<goal_object_id>`` as
habitat's ``goal_key``; an episode's own ``goals`` list is empty there, and a file whose
episodes carry their goals, as PointNav's do, is read too). Our own fields go where
habitat's loader ignores them: per episode under ``info.connav``, per file under the
top-level ``connav``. See ``docs/ecosystem_habitat.md`` for every field.
"""

from __future__ import annotations

import functools
import gzip
import json
import math
import os
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from connav.config import WorldConfig
from connav.data.episodes import SCENARIOS, make_episode
from connav.errors import ConnavError, is_int, is_number
from connav.fileio import atomic_write_many
from connav.geometry import SE2
from connav.world.navgrid import NavGrid
from connav.world.render import Renderer
from connav.world.scene import Scene
from connav.world.targets import target_viewpoint

FORMAT = "connav-episodes"
FORMAT_VERSION = 1
SCENE_FILE = "scene.glb"  # what Scene.save writes: the mesh a scene_id names
# How far habitat's fields may be from our exact ones (floats a tool rewrote, rounded).
_AGREE_M = 1e-6
_AGREE_RAD = 1e-6
# A quaternion this far from unit length is not a rotation (JSON rounding stays far below).
_UNIT_TOL = 1e-3
# The most an agent's forward axis may leave the floor plane (sin of the tilt).
_UPRIGHT_TOL = 1e-3


# --------------------------------------------------------------------------- frames


def to_habitat_position(x_m: float, y_m: float, z_m: float = 0.0) -> list[float]:
    """Our ``(x, y, z)`` [m] as habitat's ``[X, Y, Z]`` (y-up)."""
    return [float(x_m), float(z_m), -float(y_m)]


def from_habitat_position(p: Sequence[float]) -> tuple[float, float, float]:
    """Habitat's ``[X, Y, Z]`` as our ``(x, y, z)`` [m]."""
    return (float(p[0]), -float(p[2]), float(p[1]))


def quat_multiply(a: Sequence[float], b: Sequence[float]) -> list[float]:
    """The Hamilton product ``a ⊗ b`` of two ``[x, y, z, w]`` quaternions (``b`` acts first)."""
    ax, ay, az, aw = (float(v) for v in a)
    bx, by, bz, bw = (float(v) for v in b)
    return [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]


def quat_rotate(q: Sequence[float] | np.ndarray, v: Sequence[float]) -> np.ndarray:
    """The vector ``v`` turned by the unit quaternion ``q`` (``[x, y, z, w]``)."""
    u = np.array([float(q[0]), float(q[1]), float(q[2])])
    w = float(q[3])
    vv = np.asarray(v, dtype=np.float64)
    t = 2.0 * np.cross(u, vv)
    return np.asarray(vv + w * t + np.cross(u, t), dtype=np.float64)


def yaw_to_habitat_quaternion(yaw_rad: float) -> list[float]:
    """Habitat's ``[x, y, z, w]`` rotation of an agent whose heading is ``yaw_rad`` in our frame."""
    half = 0.5 * (float(yaw_rad) - math.pi / 2)
    return [0.0, math.sin(half), 0.0, math.cos(half)]


def camera_to_habitat_quaternion(yaw_rad: float, pitch_rad: float) -> list[float]:
    """Habitat's rotation of a camera looking along ``yaw_rad`` (our frame), pitched up by
    ``pitch_rad`` (negative looks down): the heading about Y after the pitch about X."""
    half = 0.5 * float(pitch_rad)
    return quat_multiply(
        yaw_to_habitat_quaternion(yaw_rad), [math.sin(half), 0.0, 0.0, math.cos(half)]
    )


def _unit(q: Sequence[Any], where: str) -> np.ndarray:
    if not isinstance(q, list | tuple) or len(q) != 4:
        raise ConnavError(f"{where}: must be a quaternion [x, y, z, w], got {_short(q)}")
    a = np.array([_finite(v, where) for v in q])
    n = float(np.linalg.norm(a))
    if abs(n - 1.0) > _UNIT_TOL:
        raise ConnavError(f"{where}: quaternion {_short(q)} is not of unit length ({n:.6g})")
    return np.asarray(a / n, dtype=np.float64)


def forward_of(q: Sequence[Any], where: str = "rotation") -> np.ndarray:
    """The direction (habitat's frame) an agent or camera of rotation ``q`` looks along."""
    return quat_rotate(_unit(q, where), [0.0, 0.0, -1.0])


def habitat_quaternion_to_yaw(q: Sequence[Any], where: str = "start_rotation") -> float:
    """Our heading [rad] of an upright agent of habitat rotation ``q``; a tilted one is refused."""
    f = forward_of(q, where)
    if abs(f[1]) > _UPRIGHT_TOL:
        raise ConnavError(
            f"{where}: quaternion {_short(q)} tilts the agent "
            f"({math.degrees(math.asin(min(1.0, abs(f[1])))):.3g} deg); a start is upright, a "
            "rotation about Y"
        )
    # Habitat's forward (X, ·, Z) is our (x, y) = (X, -Z).
    return math.atan2(-float(f[2]), float(f[0]))


def habitat_quaternion_to_camera(q: Sequence[Any], where: str = "rotation") -> tuple[float, float]:
    """``(yaw_rad, pitch_rad)`` in our frame of a camera of habitat rotation ``q``."""
    f = forward_of(q, where)
    return math.atan2(-float(f[2]), float(f[0])), math.asin(max(-1.0, min(1.0, float(f[1]))))


def exact_pose(x_m: float, y_m: float, yaw_rad: float) -> SE2:
    """An ``SE2`` that keeps the bits of a yaw already in ``[-pi, pi)``: wrapping again can
    move it by one ulp, and a start read back must be the start written."""
    pose = SE2(x_m, y_m, yaw_rad)
    if -math.pi <= yaw_rad < math.pi:
        object.__setattr__(pose, "yaw_rad", float(yaw_rad))
    return pose


def goal_key(scene_id: str, goal_object_id: str) -> str:
    """Habitat's key of an instance-image goal: the scene file's stem (without ``.glb``, then
    ``.basis``) and the object id."""
    sid = os.path.basename(scene_id)
    for suffix in (".glb", ".basis"):
        if sid.endswith(suffix):
            sid = sid[: -len(suffix)]
    return f"{sid}_{goal_object_id}"


# --------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class DatasetEpisode:
    """One episode of a habitat-schema file, in our frame. ``scenario`` and ``seed`` come
    from ``info.connav`` (else ``start`` and the episode's index in the file); the teacher's
    poses are ours alone (None in a file we did not write)."""

    index: int
    episode_id: str
    scene_id: str  # as written in the file
    target_id: int
    student_start: SE2
    scenario: str = "start"
    seed: int = 0
    geodesic_distance_m: float | None = None
    object_category: str | None = None
    teacher_start: SE2 | None = None
    teacher_goal: SE2 | None = None


def _short(v: Any) -> str:
    text = json.dumps(v) if _jsonable(v) else repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _jsonable(v: Any) -> bool:
    try:
        json.dumps(v)
    except (TypeError, ValueError):
        return False
    return True


def _finite(v: Any, where: str) -> float:
    if not is_number(v) or not math.isfinite(v):
        raise ConnavError(f"{where}: must hold finite numbers, got {_short(v)}")
    return float(v)


def _vector(v: Any, n: int, where: str) -> list[float]:
    if not isinstance(v, list | tuple) or len(v) != n:
        raise ConnavError(f"{where}: must be a list of {n} numbers, got {_short(v)}")
    return [_finite(x, where) for x in v]


def _object_id(v: Any, where: str) -> int:
    # Habitat writes object ids as strings; ours are integers.
    if isinstance(v, str) and v.strip().isdigit():
        return int(v)
    if isinstance(v, int) and not isinstance(v, bool) and v >= 0:
        return v
    raise ConnavError(
        f"{where}: must be an object id of the scene (an integer >= 0), got {_short(v)}"
    )


def _pose_triple(v: Any, where: str) -> SE2:
    x, y, yaw = _vector(v, 3, where)
    return exact_pose(x, y, yaw)


def _read_text(path: Path) -> str:
    if not path.is_file():
        raise ConnavError(f"episodes file not found: {path}")
    raw = path.read_bytes()
    if raw[:2] == b"\x1f\x8b":
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError, zlib.error) as exc:
            raise ConnavError(f"{path}: corrupt gzip data: {exc}") from exc
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConnavError(f"{path}: not UTF-8 JSON (nor gzipped JSON)") from exc


def _check_goal(goal: Any, where: str, target: int) -> None:
    """The parts of a goal we rely on or that habitat's loader needs."""
    if not isinstance(goal, dict):
        raise ConnavError(f"{where}: must be an object, got {_short(goal)}")
    _vector(goal.get("position"), 3, f"{where}.position")
    if "object_id" in goal and _object_id(goal["object_id"], f"{where}.object_id") != target:
        raise ConnavError(
            f"{where}.object_id: {_short(goal['object_id'])} is not the episode's "
            f"goal_object_id {target}"
        )
    views = goal.get("view_points", [])
    if views is not None:
        if not isinstance(views, list):
            raise ConnavError(f"{where}.view_points: must be a list, got {_short(views)}")
        for j, vp in enumerate(views):
            state = vp.get("agent_state") if isinstance(vp, dict) else None
            if not isinstance(state, dict):
                raise ConnavError(f"{where}.view_points[{j}]: needs an agent_state object")
            _vector(state.get("position"), 3, f"{where}.view_points[{j}].agent_state.position")


def parse_dataset(data: Any, where: str) -> list[DatasetEpisode]:
    """The episodes of a decoded habitat-schema file (``where`` names it in errors)."""
    if not isinstance(data, dict):
        raise ConnavError(f"{where}: the top level must be an object with 'episodes'")
    raw = data.get("episodes")
    if not isinstance(raw, list):
        raise ConnavError(f"{where}: 'episodes' must be a list, got {_short(raw)}")
    if not raw:
        raise ConnavError(f"{where}: 'episodes' is empty")
    goals = data.get("goals", {})
    if not isinstance(goals, dict):
        raise ConnavError(
            f"{where}: 'goals' must be an object keyed by goal key, got {_short(goals)}"
        )
    out: list[DatasetEpisode] = []
    seen_ids: dict[tuple[str, str], int] = {}
    seen_keys: dict[tuple[str, str, int, int], int] = {}
    for i, ep in enumerate(raw):
        at = f"{where}: episodes[{i}]"
        if not isinstance(ep, dict):
            raise ConnavError(f"{at}: must be an object, got {_short(ep)}")
        for name in ("episode_id", "scene_id", "start_position", "start_rotation"):
            if name not in ep:
                raise ConnavError(f"{at}: '{name}' is missing")
        eid = ep["episode_id"]
        if isinstance(eid, bool) or not isinstance(eid, str | int):
            raise ConnavError(f"{at}.episode_id: must be a string, got {_short(eid)}")
        scene_id = ep["scene_id"]
        if not isinstance(scene_id, str) or not scene_id:
            raise ConnavError(f"{at}.scene_id: must be a non-empty string, got {_short(scene_id)}")
        if "goal_object_id" not in ep:
            raise ConnavError(
                f"{at}: 'goal_object_id' is missing (connav runs instance-image-goal episodes: "
                "one object to find)"
            )
        target = _object_id(ep["goal_object_id"], f"{at}.goal_object_id")
        x, y, _ = from_habitat_position(_vector(ep["start_position"], 3, f"{at}.start_position"))
        yaw = habitat_quaternion_to_yaw(ep["start_rotation"], f"{at}.start_rotation")
        image_id = ep.get("goal_image_id", 0)
        if not is_int(image_id) or image_id < 0:
            raise ConnavError(
                f"{at}.goal_image_id: must be an integer >= 0, got {_short(image_id)}"
            )
        category = ep.get("object_category")
        if category is not None and not isinstance(category, str):
            raise ConnavError(f"{at}.object_category: must be a string, got {_short(category)}")
        own_goals = ep.get("goals") or []
        if not isinstance(own_goals, list):
            raise ConnavError(f"{at}.goals: must be a list, got {_short(own_goals)}")
        key = goal_key(scene_id, str(ep["goal_object_id"]))
        if own_goals:
            _check_goal(own_goals[0], f"{at}.goals[0]", target)
        elif key in goals:
            _check_goal(goals[key], f"{where}: goals[{key!r}]", target)
        else:
            raise ConnavError(
                f"{at}: no goal: its 'goals' list is empty and the file's 'goals' has no {key!r}"
            )
        info = ep.get("info") or {}
        if not isinstance(info, dict):
            raise ConnavError(f"{at}.info: must be an object, got {_short(info)}")
        geo = info.get("geodesic_distance")
        geodesic = None if geo is None else _finite(geo, f"{at}.info.geodesic_distance")
        ours = info.get("connav") or {}
        if not isinstance(ours, dict):
            raise ConnavError(f"{at}.info.connav: must be an object, got {_short(ours)}")
        scenario = ours.get("scenario", "start")
        if scenario not in SCENARIOS:
            raise ConnavError(
                f"{at}.info.connav.scenario: unknown scenario {_short(scenario)} "
                f"(known: {', '.join(SCENARIOS)})"
            )
        seed = ours.get("seed", i)
        if not is_int(seed) or seed < 0:
            raise ConnavError(f"{at}.info.connav.seed: must be an integer >= 0, got {_short(seed)}")
        start = SE2(x, y, yaw)
        if "student_start" in ours:
            exact = _pose_triple(ours["student_start"], f"{at}.info.connav.student_start")
            if (
                abs(exact.x_m - x) > _AGREE_M
                or abs(exact.y_m - y) > _AGREE_M
                or abs(float(SE2(0, 0, exact.yaw_rad - yaw).yaw_rad)) > _AGREE_RAD
            ):
                raise ConnavError(
                    f"{at}: start_position/start_rotation and info.connav.student_start "
                    "disagree; edit both, or drop info.connav.student_start"
                )
            start = exact  # the same start, to the bit
        teachers = [
            _pose_triple(ours[k], f"{at}.info.connav.{k}") if k in ours else None
            for k in ("teacher_start", "teacher_goal")
        ]
        uniq = (scene_id, str(eid))
        if uniq in seen_ids:
            raise ConnavError(
                f"{at}.episode_id: {_short(eid)} of scene {scene_id!r} is also "
                f"episodes[{seen_ids[uniq]}]'s"
            )
        seen_ids[uniq] = i
        # A sweep's row is keyed by (scene, scenario, target, seed): two episodes may not share it.
        row_key = (scene_id, scenario, target, seed)
        if row_key in seen_keys:
            raise ConnavError(
                f"{at}: the same scene, scenario, target ({target}) and seed ({seed}) as "
                f"episodes[{seen_keys[row_key]}]; give it another info.connav.seed"
            )
        seen_keys[row_key] = i
        out.append(
            DatasetEpisode(
                i,
                str(eid),
                scene_id,
                target,
                start,
                scenario,
                seed,
                geodesic,
                category,
                teachers[0],
                teachers[1],
            )
        )
    return out


def read_dataset(path: str | Path) -> list[DatasetEpisode]:
    """The episodes of a habitat-schema ``.json.gz`` (or plain ``.json``) file; a missing,
    corrupt or malformed file is refused naming the file, the episode index and the field."""
    p = Path(path)
    st = p.stat() if p.is_file() else None
    key = (str(p.resolve()), st.st_mtime_ns, st.st_size) if st else None
    if key is None:
        raise ConnavError(f"episodes file not found: {p}")
    return list(_read_cached(key, str(p)))


@functools.lru_cache(maxsize=8)
def _read_cached(key: tuple[str, int, int], shown: str) -> tuple[DatasetEpisode, ...]:
    # Validation and the sweep's resolve both read the file: parse it once per version.
    text = _read_text(Path(key[0]))
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConnavError(f"{shown}: not valid JSON: {exc}") from exc
    return tuple(parse_dataset(data, shown))


def scene_folder(scene_id: str, dataset_path: str | Path) -> Path:
    """The connav scene folder a ``scene_id`` names: the folder itself, or a file in it (our
    export writes ``FOLDER/scene.glb``; an HM3D ``.glb`` imported with ``--out`` its own
    folder resolves too). A relative id is taken from the episodes file's folder."""
    p = Path(scene_id)
    if not p.is_absolute():
        p = Path(os.path.normpath(Path(dataset_path).parent / p))
    if p.is_dir() and (p / "scene.json").is_file():
        return p
    if not p.is_dir() and (p.parent / "scene.json").is_file():
        return p.parent
    raise ConnavError(
        f"scene_id {scene_id!r}: no connav scene at {p} (a folder with scene.json, or a file in "
        "one); import a mesh with `connav scene import MESH --objects OBJECTS.json --out FOLDER`"
    )


# --------------------------------------------------------------------------- writing


def _scene_id_for(scene_dir: Path, out: Path) -> str:
    """``scene.glb`` of the scene, relative to the episodes file's folder (as the reader
    resolves it), with forward slashes as habitat writes them."""
    rel = os.path.relpath(Path(scene_dir).resolve() / SCENE_FILE, Path(out).resolve().parent)
    return Path(rel).as_posix()


def _room_of(scene: Scene, xy: np.ndarray) -> str | None:
    for room in scene.rooms:
        if room.contains(float(xy[0]), float(xy[1])):
            return room.name
    return None


def _goal_entry(
    scene: Scene,
    nav: NavGrid,
    renderer: Renderer,
    target_id: int,
    goal_cells: np.ndarray,
    config: WorldConfig,
    image_seed: int,
) -> dict[str, Any]:
    obj = scene.object(target_id)
    centre = obj.centre
    views_xy = nav.grid.cell_to_world(goal_cells)
    facing = np.arctan2(centre[1] - views_xy[:, 1], centre[0] - views_xy[:, 0])
    view_points = [
        {
            "agent_state": {
                "position": to_habitat_position(xy[0], xy[1]),
                "rotation": yaw_to_habitat_quaternion(float(yaw)),
            },
            "iou": None,
        }
        for xy, yaw in zip(views_xy, facing, strict=True)
    ]
    # The target image's camera, drawn as EpisodeRunner draws it (image seed, object id).
    ti = config.target_image
    close = target_viewpoint(obj, nav, renderer, np.random.default_rng([image_seed, obj.id]), ti)
    return {
        "position": to_habitat_position(*centre),
        "radius": None,
        "object_id": str(obj.id),
        "object_name": obj.name,
        "object_category": obj.category,
        "room_id": None,
        "room_name": _room_of(scene, centre[:2]),
        "view_points": view_points,
        "image_goals": [
            {
                "position": to_habitat_position(*close.eye),
                "rotation": camera_to_habitat_quaternion(close.yaw_rad, close.pitch_rad),
                "hfov": ti.hfov_deg,
                "image_dimensions": [ti.height_px, ti.width_px],
                "frame_coverage": None,
                "object_coverage": None,
            }
        ],
        "object_surface_area": None,
    }


def export_dataset(
    scene: Scene,
    scene_dir: str | Path,
    target_ids: Iterable[int],
    scenarios: Sequence[str],
    seed: int,
    out: str | Path,
    config: WorldConfig | None = None,
    image_seed: int = 0,
) -> dict[str, Any]:
    """Write the episodes of ``(scenario, target)`` for ``seed`` — in a sweep's order,
    scenario then target — to ``out`` (gzipped when it ends in ``.gz``) in habitat's
    InstanceImageNav-v1 schema; returns the file's content. ``scene`` is the one loaded from
    ``scene_dir`` (its ``scene.glb`` is the episodes' ``scene_id``)."""
    cfg = config or WorldConfig()
    for s in scenarios:
        if s not in SCENARIOS:
            raise ConnavError(f"unknown scenario {s!r} (known: {', '.join(SCENARIOS)})")
    if seed < 0:
        raise ConnavError(f"the seed must be >= 0, got {seed}")
    ids = list(target_ids)
    outp = Path(out)
    if not (outp.name.endswith(".json.gz") or outp.name.endswith(".json")):
        raise ConnavError(f"--out must end in .json.gz (or .json), got {outp.name}")
    renderer = Renderer(scene)
    nav = NavGrid.from_scene(scene, cfg.robot, cfg.map.resolution_m)
    scene_id = _scene_id_for(Path(scene_dir), outp)
    goals: dict[str, dict[str, Any]] = {}
    to_goal: dict[int, np.ndarray] = {}
    episodes: list[dict[str, Any]] = []
    for scenario in scenarios:
        for target in ids:
            ep = make_episode(scene, nav, renderer, target, scenario, seed, cfg)
            if target not in to_goal:
                to_goal[target] = nav.distance_field_cells(ep.goal_cells, "any")
                goals[goal_key(scene_id, str(target))] = _goal_entry(
                    scene, nav, renderer, target, ep.goal_cells, cfg, image_seed
                )
            cell = nav.grid.world_to_cell(ep.student_start.xy[None])[0]
            start = ep.student_start
            obj = scene.object(target)
            episodes.append(
                {
                    "episode_id": str(len(episodes)),
                    "scene_id": scene_id,
                    "start_position": to_habitat_position(start.x_m, start.y_m),
                    "start_rotation": yaw_to_habitat_quaternion(start.yaw_rad),
                    "info": {
                        "geodesic_distance": float(to_goal[target][cell[0], cell[1]]),
                        "connav": {
                            "scenario": scenario,
                            "seed": seed,
                            "student_start": list(start.as_tuple()),
                            "teacher_start": list(ep.teacher_start.as_tuple()),
                            "teacher_goal": list(ep.teacher_goal.as_tuple()),
                        },
                    },
                    "goals": [],
                    "goal_object_id": str(target),
                    "goal_image_id": 0,
                    "object_category": obj.category,
                }
            )
    data: dict[str, Any] = {
        "episodes": episodes,
        "goals": goals,
        "connav": {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "frame": "habitat y-up: (X, Y, Z) = (x, z, -y) of connav's z-up (x forward, y left)",
            "image_seed": image_seed,
        },
    }
    text = json.dumps(data, separators=(",", ":")).encode()
    # mtime 0: the same episodes give the same bytes.
    payload = gzip.compress(text, mtime=0) if outp.name.endswith(".gz") else text
    outp.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_many({outp: payload})
    return data
