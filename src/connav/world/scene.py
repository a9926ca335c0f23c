"""A scene: triangle meshes (trimesh) plus the objects in them, saved as ``scene.glb`` +
``scene.json``.

Inside connav a scene is z-up and in metres. The GLB on disk follows glTF (y-up, metres);
``scene.json`` states the file's up-axis and unit so that an external mesh (an HM3D house a
user owns, an ``.obj`` or ``.ply``) loads through the same path.

Mesh nodes are named ``obj<ID>_<part>`` for the parts of object ``ID`` and anything else for
the structure (walls, floors, ceiling). For an imported mesh, whose nodes carry no object ids,
a face belongs to the smallest object box that holds its centroid.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from connav.errors import ConnavError, is_int
from connav.fileio import atomic_write_many

SCENE_FORMAT_VERSION = 1
_OBJ_NODE = re.compile(r"^obj(\d+)_")

# glTF is y-up; connav is z-up (REP 103). Rotation about +x by +90°: (x, y, z) -> (x, -z, y).
_Y_UP_TO_Z_UP = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)
_UP_AXES = {"z": np.eye(4), "y": _Y_UP_TO_Z_UP}


@dataclass(frozen=True)
class SceneObject:
    """One object of a scene. Box corners are world z-up metres."""

    id: int
    name: str
    category: str
    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float
    bbox_min: tuple[float, float, float]
    bbox_max: tuple[float, float, float]
    is_target: bool = True
    looks: dict[str, Any] = field(default_factory=dict)
    # False: no traversable cell can detect this target (``connav scene import`` checks it);
    # it stays in the scene and sweeps skip it.
    detectable: bool = True

    @property
    def centre(self) -> np.ndarray:
        return 0.5 * (np.asarray(self.bbox_min) + np.asarray(self.bbox_max))

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["bbox_min"] = list(self.bbox_min)
        d["bbox_max"] = list(self.bbox_max)
        if self.detectable:
            del d["detectable"]  # only the exception is written: scene files stay as they were
        return d

    @staticmethod
    def from_json(d: dict[str, Any], where: str) -> SceneObject:
        for key in ("id",):
            if not is_int(d.get(key)):
                raise ConnavError(f"{where}: object id must be an integer, got {d.get(key)!r}")
        for flag in ("is_target", "detectable"):
            if not isinstance(d.get(flag, True), bool):
                raise ConnavError(
                    f"{where}: object {d['id']}: {flag} must be true or false, got {d.get(flag)!r}"
                )
        try:
            obj = SceneObject(
                id=int(d["id"]),
                name=str(d.get("name", f"object {d['id']}")),
                category=str(d.get("category", "object")),
                x_m=float(d.get("x_m", 0.0)),
                y_m=float(d.get("y_m", 0.0)),
                z_m=float(d.get("z_m", 0.0)),
                yaw_rad=float(d.get("yaw_rad", 0.0)),
                bbox_min=_triple(d["bbox_min"]),
                bbox_max=_triple(d["bbox_max"]),
                is_target=bool(d.get("is_target", True)),
                looks=dict(d.get("looks", {})),
                detectable=bool(d.get("detectable", True)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ConnavError(f"{where}: bad object entry {d!r}: {exc!r}") from exc
        values = [obj.x_m, obj.y_m, obj.z_m, obj.yaw_rad, *obj.bbox_min, *obj.bbox_max]
        if not all(math.isfinite(v) for v in values):
            raise ConnavError(f"{where}: object {obj.id} has a non-finite pose or box")
        if any(lo > hi for lo, hi in zip(obj.bbox_min, obj.bbox_max)):
            raise ConnavError(f"{where}: object {obj.id} has bbox_min > bbox_max")
        return obj


@dataclass(frozen=True)
class Room:
    """An axis-aligned room footprint [m]."""

    name: str
    x_min: float
    y_min: float
    x_max: float
    y_max: float

    def contains(self, x: float, y: float) -> bool:
        return self.x_min <= x <= self.x_max and self.y_min <= y <= self.y_max


def _triple(v: Any) -> tuple[float, float, float]:
    a = [float(x) for x in v]
    if len(a) != 3:
        raise ValueError(f"expected 3 numbers, got {v!r}")
    return (a[0], a[1], a[2])


@dataclass
class Scene:
    """Meshes keyed by node name (z-up, metres), objects, rooms and free-form metadata."""

    meshes: dict[str, trimesh.Trimesh]
    objects: list[SceneObject]
    rooms: list[Room] = field(default_factory=list)
    metadata: dict[str, Any] = field(default_factory=dict)

    # ---------------------------------------------------------------- queries
    @property
    def targets(self) -> list[SceneObject]:
        return [o for o in self.objects if o.is_target]

    def object(self, object_id: int) -> SceneObject:
        for o in self.objects:
            if o.id == object_id:
                return o
        raise ConnavError(f"unknown object id {object_id} (scene has {len(self.objects)} objects)")

    def bounds(self) -> np.ndarray:
        """``(2, 3)`` min and max corner of all meshes [m]."""
        lo = np.min([m.bounds[0] for m in self.meshes.values()], axis=0)
        hi = np.max([m.bounds[1] for m in self.meshes.values()], axis=0)
        return np.stack([lo, hi])

    def face_object_ids(self) -> dict[str, np.ndarray]:
        """Per mesh, the object id of each face (``-1`` for structure)."""
        out: dict[str, np.ndarray] = {}
        boxes = [(o.id, np.asarray(o.bbox_min), np.asarray(o.bbox_max)) for o in self.objects]
        by_volume = sorted(boxes, key=lambda b: float(np.prod(b[2] - b[1])), reverse=True)
        for name, mesh in self.meshes.items():
            m = _OBJ_NODE.match(name)
            if m is not None:
                out[name] = np.full(len(mesh.faces), int(m.group(1)), dtype=np.int32)
                continue
            ids = np.full(len(mesh.faces), -1, dtype=np.int32)
            if self.metadata.get("assign_faces_by_box", False) and boxes:
                c = mesh.triangles_center
                # Largest first, so the smallest box that holds a centroid wins.
                for oid, lo, hi in by_volume:
                    inside = np.all((c >= lo - 1e-6) & (c <= hi + 1e-6), axis=1)
                    ids[inside] = oid
            out[name] = ids
        return out

    # ---------------------------------------------------------------- disk
    def save(self, out_dir: str | Path) -> None:
        """Write ``scene.glb`` and ``scene.json``; both appear together or not at all."""
        out = Path(out_dir)
        if out.exists() and not out.is_dir():
            raise ConnavError(f"cannot write a scene into {out}: it is a file, not a folder")
        out.mkdir(parents=True, exist_ok=True)
        glb = export_glb(self.meshes)
        meta = {
            "format_version": SCENE_FORMAT_VERSION,
            "mesh": {"file": "scene.glb", "up_axis": "y", "unit_m": 1.0},
            "metadata": self.metadata,
            "rooms": [asdict(r) for r in self.rooms],
            "objects": [o.to_json() for o in self.objects],
        }
        text = json.dumps(meta, indent=1, sort_keys=True) + "\n"
        atomic_write_many({out / "scene.glb": glb, out / "scene.json": text.encode()})

    @staticmethod
    def load(scene_dir: str | Path) -> Scene:
        d = Path(scene_dir)
        if not d.is_dir():
            raise ConnavError(f"scene folder not found: {d}")
        meta_path = d / "scene.json"
        if not meta_path.is_file():
            raise ConnavError(f"no scene.json in {d}")
        try:
            meta = json.loads(meta_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ConnavError(f"malformed {meta_path}: {exc}") from exc
        if not isinstance(meta, dict):
            raise ConnavError(f"malformed {meta_path}: top level must be an object")
        mesh_info = meta.get("mesh", {})
        if not isinstance(mesh_info, dict) or "file" not in mesh_info:
            raise ConnavError(f"malformed {meta_path}: 'mesh.file' is missing")
        mesh_path = d / str(mesh_info["file"])
        meshes = load_meshes(
            mesh_path,
            up_axis=str(mesh_info.get("up_axis", "z")),
            unit_m=_finite_positive(mesh_info.get("unit_m", 1.0), f"{meta_path}: mesh.unit_m"),
        )
        objects = _parse_objects(meta.get("objects", []), str(meta_path))
        try:
            rooms = [Room(**r) for r in meta.get("rooms", [])]
        except TypeError as exc:
            raise ConnavError(f"malformed {meta_path}: bad room entry: {exc}") from exc
        metadata = meta.get("metadata", {})
        if not isinstance(metadata, dict):
            raise ConnavError(f"malformed {meta_path}: 'metadata' must be an object")
        return Scene(meshes=meshes, objects=objects, rooms=rooms, metadata=metadata)

    @staticmethod
    def import_mesh(mesh_path: str | Path, objects_json: str | Path) -> Scene:
        """An external mesh plus an objects JSON::

            {"up_axis": "y", "unit_m": 1.0,
             "objects": [{"id": 0, "name": "red chair", "category": "chair",
                          "bbox_min": [x, y, z], "bbox_max": [x, y, z], "is_target": true}]}

        Object boxes are given in the mesh file's own axes and units; they are converted to
        connav's z-up metres here.
        """
        jp = Path(objects_json)
        if not jp.is_file():
            raise ConnavError(f"objects file not found: {jp}")
        try:
            spec = json.loads(jp.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ConnavError(f"malformed {jp}: {exc}") from exc
        if not isinstance(spec, dict):
            raise ConnavError(f"malformed {jp}: top level must be an object")
        up = str(spec.get("up_axis", "z"))
        unit = _finite_positive(spec.get("unit_m", 1.0), f"{jp}: unit_m")
        meshes = load_meshes(Path(mesh_path), up_axis=up, unit_m=unit)
        raw = spec.get("objects", [])
        if not isinstance(raw, list):
            raise ConnavError(f"malformed {jp}: 'objects' must be a list")
        tf = _UP_AXES[up]
        converted = []
        for entry in raw:
            if not isinstance(entry, dict):
                raise ConnavError(f"malformed {jp}: object entries must be objects")
            obj = SceneObject.from_json(entry, str(jp))
            corners = trimesh.bounds.corners(np.array([obj.bbox_min, obj.bbox_max])) * unit
            corners = trimesh.transform_points(corners, tf)
            lo, hi = corners.min(axis=0), corners.max(axis=0)
            c = 0.5 * (lo + hi)
            converted.append(
                SceneObject(
                    id=obj.id,
                    name=obj.name,
                    category=obj.category,
                    x_m=float(c[0]),
                    y_m=float(c[1]),
                    z_m=float(lo[2]),
                    yaw_rad=obj.yaw_rad,
                    bbox_min=_triple(lo),
                    bbox_max=_triple(hi),
                    is_target=obj.is_target,
                    looks=obj.looks,
                )
            )
        _check_unique_ids(converted, str(jp))
        metadata = {"source": str(Path(mesh_path).name), "assign_faces_by_box": True}
        return Scene(meshes=meshes, objects=converted, rooms=[], metadata=metadata)


def _finite_positive(v: Any, where: str) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError) as exc:
        raise ConnavError(f"{where} must be a number, got {v!r}") from exc
    if not (math.isfinite(f) and f > 0):
        raise ConnavError(f"{where} must be a positive number, got {v!r}")
    return f


def _parse_objects(raw: Any, where: str) -> list[SceneObject]:
    if not isinstance(raw, list):
        raise ConnavError(f"malformed {where}: 'objects' must be a list")
    objs = []
    for entry in raw:
        if not isinstance(entry, dict):
            raise ConnavError(f"malformed {where}: object entries must be objects")
        objs.append(SceneObject.from_json(entry, where))
    _check_unique_ids(objs, where)
    return objs


def _check_unique_ids(objs: Iterable[SceneObject], where: str) -> None:
    seen: set[int] = set()
    for o in objs:
        if o.id in seen:
            raise ConnavError(f"{where}: object id {o.id} appears twice")
        seen.add(o.id)


def export_glb(meshes: dict[str, trimesh.Trimesh]) -> bytes:
    """GLB bytes (y-up) of z-up meshes; node order is the dict's sorted keys."""
    to_y_up = np.linalg.inv(_Y_UP_TO_Z_UP)
    scene = trimesh.Scene()
    for name in sorted(meshes):
        mesh = meshes[name]
        visual = mesh.visual
        if isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == "face":
            # glTF has no face colours; trimesh writes vertex colours, which would blend
            # faces sharing a vertex. Give each face its own vertices first.
            colours = np.asarray(visual.face_colors)
            flat = np.asarray(mesh.vertices)[np.asarray(mesh.faces)].reshape(-1, 3)
            mesh = trimesh.Trimesh(
                flat,
                np.arange(len(flat)).reshape(-1, 3),
                vertex_colors=np.repeat(colours, 3, axis=0),
                process=False,
            )
        # The axis change rides on the node transform, so no mesh is copied.
        scene.add_geometry(mesh, node_name=name, geom_name=name, transform=to_y_up)
    data = scene.export(file_type="glb")
    assert isinstance(data, bytes)
    return data


def load_meshes(path: Path, up_axis: str = "z", unit_m: float = 1.0) -> dict[str, trimesh.Trimesh]:
    """Load a ``.glb/.gltf/.obj/.ply`` into z-up metre meshes keyed by node name."""
    if up_axis not in _UP_AXES:
        raise ConnavError(f"up_axis must be one of {sorted(_UP_AXES)}, got {up_axis!r}")
    if not path.is_file():
        raise ConnavError(f"mesh file not found: {path}")
    try:
        loaded = trimesh.load(str(path), force="scene", process=False)
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise ConnavError(f"cannot read mesh {path}: {exc}") from exc
    if not isinstance(loaded, trimesh.Scene) or len(loaded.geometry) == 0:
        raise ConnavError(f"cannot read mesh {path}: it holds no triangle geometry")
    tf = _UP_AXES[up_axis] @ np.diag([unit_m, unit_m, unit_m, 1.0])
    meshes: dict[str, trimesh.Trimesh] = {}
    nodes = list(loaded.graph.nodes_geometry)
    uses: dict[str, int] = {}
    for node in nodes:
        name = str(loaded.graph[node][1])
        uses[name] = uses.get(name, 0) + 1
    for node in nodes:
        node_tf, geom_key = loaded.graph[node]
        geom_name = str(geom_key)
        geom = loaded.geometry[geom_name]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        # A geometry that several nodes instance must be copied before moving it.
        m = geom.copy() if uses[geom_name] > 1 else geom
        m.apply_transform(tf @ node_tf)
        meshes[str(node)] = m
    if not meshes:
        raise ConnavError(f"cannot read mesh {path}: it holds no triangle geometry")
    return meshes
