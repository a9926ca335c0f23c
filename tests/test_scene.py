"""Tests for connav.world.scene (save/load, axes and units, face ids, import, bad input) and,
lightly, the procedural houses of connav.world.houses."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import CHECKER, World, box_mesh, coloured_box, tiny_scene
from connav.errors import ConnavError
from connav.geometry import SE2
from connav.world.render import Renderer
from connav.world.scene import Room, Scene, SceneObject

# ---------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def saved_tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("tiny") / "scene"
    tiny_scene().save(out)
    return out


@pytest.fixture
def scene_copy(saved_tiny: Path, tmp_path: Path) -> Path:
    """A fresh copy of the saved tiny scene that a test may corrupt."""
    dst = tmp_path / "scene"
    shutil.copytree(saved_tiny, dst)
    return dst


def edit_json(scene_dir: Path, change: Callable[[dict[str, Any]], None]) -> None:
    p = scene_dir / "scene.json"
    meta = json.loads(p.read_text())
    change(meta)
    p.write_text(json.dumps(meta))


def obj_entry(oid: Any, lo: list[float], hi: list[float], **extra: Any) -> dict[str, Any]:
    return {"id": oid, "name": f"o{oid}", "bbox_min": lo, "bbox_max": hi, **extra}


# ---------------------------------------------------------------- round trip


def test_save_writes_exactly_the_two_files(saved_tiny: Path) -> None:
    assert sorted(os.listdir(saved_tiny)) == ["scene.glb", "scene.json"]
    meta = json.loads((saved_tiny / "scene.json").read_text())
    assert meta["mesh"] == {"file": "scene.glb", "up_axis": "y", "unit_m": 1.0}


def test_round_trip_preserves_geometry_and_appearance(saved_tiny: Path) -> None:
    orig = tiny_scene()
    loaded = Scene.load(saved_tiny)
    assert sorted(loaded.meshes) == sorted(orig.meshes)
    for name, m in orig.meshes.items():
        got = loaded.meshes[name]
        # z-up metres again after the y-up file; the same triangles in the same order
        # (face-coloured meshes are written with a vertex per corner, so compare corners).
        np.testing.assert_allclose(got.triangles, m.triangles, atol=1e-6, err_msg=name)
    np.testing.assert_allclose(loaded.bounds(), [[0, 0, -0.02], [8, 4, 2.5]], atol=1e-6)
    # The floor's UVs and texture survive.
    floor = loaded.meshes["floor"]
    assert isinstance(floor.visual, trimesh.visual.TextureVisuals)
    np.testing.assert_allclose(floor.visual.uv, orig.meshes["floor"].visual.uv, atol=1e-6)
    image = getattr(floor.visual.material, "baseColorTexture", None)
    np.testing.assert_array_equal(np.asarray(image.convert("RGB")), CHECKER)
    # Vertex colours survive exactly, and so does a uniform face colour.
    np.testing.assert_array_equal(
        loaded.meshes["partition"].visual.vertex_colors,
        orig.meshes["partition"].visual.vertex_colors,
    )
    np.testing.assert_array_equal(
        loaded.meshes["wall_s"].visual.face_colors[:, :3],
        np.tile([200, 180, 160], (12, 1)),
    )


def test_round_trip_preserves_objects_rooms_metadata(saved_tiny: Path) -> None:
    orig = tiny_scene()
    loaded = Scene.load(saved_tiny)
    assert loaded.objects == orig.objects
    assert loaded.rooms == orig.rooms
    assert loaded.metadata == {"name": "tiny", "seed": 7, "nested": {"a": [1, 2.5], "b": None}}
    assert [o.id for o in loaded.targets] == [2]
    assert loaded.object(2).looks == {"colour": "red", "against_wall": False}
    np.testing.assert_allclose(loaded.object(2).centre, [3.05, 1.05, 0.45])
    with pytest.raises(ConnavError, match="unknown object id 9"):
        loaded.object(9)


def test_glb_on_disk_is_y_up(saved_tiny: Path) -> None:
    raw = trimesh.load(str(saved_tiny / "scene.glb"), force="scene")
    # The walls are 2.5 m tall: in the file that height runs along +y; the room's 4 m depth
    # (z-up y) runs along -z.
    np.testing.assert_allclose(raw.bounds, [[0, -0.02, -4], [8, 2.5, 0]], atol=1e-6)
    orig = tiny_scene().meshes["partition"].vertices
    tf, geom = raw.graph["partition"]
    on_disk = trimesh.transform_points(raw.geometry[geom].vertices, tf)
    # (x, y, z) z-up -> (x, z, -y) y-up
    np.testing.assert_allclose(on_disk, np.c_[orig[:, 0], orig[:, 2], -orig[:, 1]], atol=1e-6)


def test_loaded_scene_renders_like_the_original(saved_tiny: Path) -> None:
    orig, loaded = Renderer(tiny_scene()), Renderer(Scene.load(saved_tiny))
    for pose in (SE2(2.05, 2.05, 0.3), SE2(6.05, 1.55, 2.4)):
        a = orig.render_look(np.array([pose.x_m, pose.y_m, 1.2]), pose.yaw_rad, -0.3, 48, 32, 80)
        b = loaded.render_look(np.array([pose.x_m, pose.y_m, 1.2]), pose.yaw_rad, -0.3, 48, 32, 80)
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_allclose(a.depth_m, b.depth_m, atol=1e-5)
        np.testing.assert_array_equal(a.object_id, b.object_id)


def test_round_trip_keeps_distinct_face_colours(tmp_path: Path) -> None:
    box = coloured_box((0, 0, 0), (1, 1, 1), (255, 0, 0))
    fc = box.visual.face_colors.copy()
    fc[6:, :3] = (0, 0, 255)  # half the faces blue
    box.visual = trimesh.visual.ColorVisuals(box, face_colors=fc)
    Scene({"box": box}, []).save(tmp_path)
    before = Renderer(Scene({"box": box}, [])).face_rgb
    after = Renderer(Scene.load(tmp_path)).face_rgb
    np.testing.assert_allclose(after, before, atol=1 / 255)


def test_save_overwrites_a_previous_scene_and_leaves_no_temporaries(tmp_path: Path) -> None:
    tiny_scene().save(tmp_path)
    other = Scene({"cube": box_mesh((0, 0, 0), (1, 2, 3))}, [], [], {"v": 2})
    other.save(tmp_path)
    assert sorted(os.listdir(tmp_path)) == ["scene.glb", "scene.json"]
    loaded = Scene.load(tmp_path)
    assert list(loaded.meshes) == ["cube"] and loaded.objects == [] and loaded.metadata == {"v": 2}
    np.testing.assert_allclose(loaded.bounds(), [[0, 0, 0], [1, 2, 3]], atol=1e-6)


def test_save_onto_a_file_is_refused(tmp_path: Path) -> None:
    target = tmp_path / "scene"
    target.write_text("keep me")
    with pytest.raises(ConnavError, match="it is a file, not a folder"):
        tiny_scene().save(target)
    assert target.read_text() == "keep me"
    assert sorted(os.listdir(tmp_path)) == ["scene"]


def test_save_under_a_file_raises_and_writes_nothing(tmp_path: Path) -> None:
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("x")
    with pytest.raises((OSError, ConnavError)):
        tiny_scene().save(blocker / "scene")
    assert sorted(os.listdir(tmp_path)) == ["not_a_dir"]
    assert blocker.read_text() == "x"


def test_save_failing_on_the_second_file_leaves_neither(tmp_path: Path) -> None:
    (tmp_path / "scene.json").mkdir()  # the rename of scene.json onto a folder fails
    with pytest.raises(OSError):
        tiny_scene().save(tmp_path)
    assert not (tmp_path / "scene.glb").exists()


# ---------------------------------------------------------------- face ids


def test_face_object_ids_from_node_names() -> None:
    ids = tiny_scene().face_object_ids()
    assert set(ids) == set(tiny_scene().meshes)
    np.testing.assert_array_equal(ids["obj0001_top"], np.full(12, 1))
    np.testing.assert_array_equal(ids["obj0002_body"], np.full(12, 2))
    for name in ("floor", "wall_s", "wall_n", "wall_w", "wall_e", "partition"):
        assert np.all(ids[name] == -1), name
        assert ids[name].shape == (len(tiny_scene().meshes[name].faces),)


def test_face_object_ids_name_pattern_and_box_assignment() -> None:
    cube = box_mesh((0, 0, 0), (1, 1, 1))
    meshes = {
        "obj0042_m0": cube.copy(),  # leading zeros
        "obj7_leg": cube.copy(),
        "obj12": cube.copy(),  # no underscore: structure
        "xobj3_a": cube.copy(),  # does not start with obj
        "objA_b": cube.copy(),
    }
    objects = [SceneObject(3, "a", "b", 0, 0, 0, 0, (-1, -1, -1), (2, 2, 2))]
    s = Scene(meshes, objects)
    ids = s.face_object_ids()
    assert ids["obj0042_m0"].tolist() == [42] * 12
    assert ids["obj7_leg"].tolist() == [7] * 12
    for name in ("obj12", "xobj3_a", "objA_b"):
        assert ids[name].tolist() == [-1] * 12, name
    # With box assignment on, structure faces inside object 3's box take its id, named
    # object parts keep theirs.
    s.metadata["assign_faces_by_box"] = True
    ids = s.face_object_ids()
    assert ids["obj12"].tolist() == [3] * 12
    assert ids["obj0042_m0"].tolist() == [42] * 12


# ---------------------------------------------------------------- import


def _chair_and_floor_cm() -> tuple[np.ndarray, np.ndarray]:
    """A y-up centimetre mesh: a 4 m × 3 m floor (y = 0, extending along -z) and a
    40 × 50 × 40 cm chair block standing on it at x 80..120, z -120..-80."""
    floor_v = np.array([[0, 0, 0], [400, 0, 0], [400, 0, -300], [0, 0, -300]], dtype=float)
    floor_f = np.array([[0, 1, 2], [0, 2, 3]])
    chair = box_mesh((80, 0, -120), (120, 50, -80))
    v = np.vstack([floor_v, chair.vertices])
    f = np.vstack([floor_f, chair.faces + 4])
    return v, f


def _write_obj(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    lines = [f"v {a:.6f} {b:.6f} {c:.6f}" for a, b, c in v]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")


def _write_ply(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    head = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(v)}",
        "property float x",
        "property float y",
        "property float z",
        f"element face {len(f)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    body = [f"{a:.6f} {b:.6f} {c:.6f}" for a, b, c in v] + [f"3 {a} {b} {c}" for a, b, c in f]
    path.write_text("\n".join(head + body) + "\n")


IMPORT_SPEC = {
    "up_axis": "y",
    "unit_m": 0.01,
    "objects": [
        obj_entry(5, [80, 0, -120], [120, 50, -80], category="chair"),  # the chair block
        obj_entry(6, [-10, -10, -310], [410, 300, 10], is_target=False),  # the whole room
        obj_entry(8, [300, 0, -50], [350, 20, -10]),  # holds no face
    ],
}


@pytest.mark.parametrize("writer", [_write_obj, _write_ply], ids=["obj", "ply"])
def test_import_mesh_converts_axes_units_and_assigns_faces(
    tmp_path: Path, writer: Callable[[Path, np.ndarray, np.ndarray], None]
) -> None:
    v, f = _chair_and_floor_cm()
    ext = "obj" if writer is _write_obj else "ply"
    mesh_path = tmp_path / f"house.{ext}"
    writer(mesh_path, v, f)
    (tmp_path / "objects.json").write_text(json.dumps(IMPORT_SPEC))
    s = Scene.import_mesh(mesh_path, tmp_path / "objects.json")
    # (x, y, z) y-up cm -> (x, -z, y) / 100 z-up m
    np.testing.assert_allclose(s.bounds(), [[0, 0, 0], [4, 3, 0.5]], atol=1e-6)
    all_v = np.vstack([m.vertices for m in s.meshes.values()])
    expect = np.c_[v[:, 0], -v[:, 2], v[:, 1]] / 100
    # Same point set (a loader may reorder vertices).
    np.testing.assert_allclose(np.unique(all_v.round(6), axis=0), np.unique(expect, axis=0))
    by_id = {o.id: o for o in s.objects}
    assert by_id[5].bbox_min == pytest.approx((0.8, 0.8, 0.0))
    assert by_id[5].bbox_max == pytest.approx((1.2, 1.2, 0.5))
    assert (by_id[5].x_m, by_id[5].y_m, by_id[5].z_m) == pytest.approx((1.0, 1.0, 0.0))
    assert by_id[5].category == "chair" and by_id[5].is_target
    assert by_id[6].bbox_min == pytest.approx((-0.1, -0.1, -0.1))
    assert by_id[6].bbox_max == pytest.approx((4.1, 3.1, 3.0))
    assert not by_id[6].is_target
    assert s.metadata["source"] == f"house.{ext}"
    # Faces go to the smallest box holding their centroid: the chair's to 5, the floor's to
    # 6 (the room), none to 8.
    ids = s.face_object_ids()
    for name, mesh in s.meshes.items():
        c = mesh.triangles_center
        on_chair = (c[:, 2] > 1e-6) | (
            (np.abs(c[:, 0] - 1.0) <= 0.2 + 1e-9) & (np.abs(c[:, 1] - 1.0) <= 0.2 + 1e-9)
        )
        np.testing.assert_array_equal(ids[name], np.where(on_chair, 5, 6))
    assert sum(int((i == 5).sum()) for i in ids.values()) == 12
    assert sum(int((i == 6).sum()) for i in ids.values()) == 2


@settings(max_examples=20, deadline=None)
@given(
    lo=st.tuples(*[st.floats(-500, 500, allow_nan=False)] * 3),
    size=st.tuples(*[st.floats(0, 300, allow_nan=False)] * 3),
    unit=st.sampled_from([0.001, 0.01, 0.0254, 1.0]),
    up=st.sampled_from(["y", "z"]),
)
def test_import_mesh_box_conversion(
    lo: tuple[float, float, float], size: tuple[float, float, float], unit: float, up: str
) -> None:
    hi = [a + b for a, b in zip(lo, size)]
    with tempfile.TemporaryDirectory() as d:
        v, f = _chair_and_floor_cm()
        _write_obj(Path(d) / "m.obj", v, f)
        spec = {"up_axis": up, "unit_m": unit, "objects": [obj_entry(1, list(lo), hi)]}
        (Path(d) / "o.json").write_text(json.dumps(spec))
        obj = Scene.import_mesh(Path(d) / "m.obj", Path(d) / "o.json").objects[0]
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    if up == "z":
        exp_lo, exp_hi = (x0, y0, z0), (x1, y1, z1)
    else:  # (x, y, z) -> (x, -z, y)
        exp_lo, exp_hi = (x0, -z1, y0), (x1, -z0, y1)
    exp_lo = tuple(unit * a for a in exp_lo)
    exp_hi = tuple(unit * a for a in exp_hi)
    assert obj.bbox_min == pytest.approx(exp_lo, abs=1e-9)
    assert obj.bbox_max == pytest.approx(exp_hi, abs=1e-9)
    assert obj.z_m == pytest.approx(exp_lo[2], abs=1e-9)
    assert (obj.x_m, obj.y_m) == pytest.approx(
        ((exp_lo[0] + exp_hi[0]) / 2, (exp_lo[1] + exp_hi[1]) / 2), abs=1e-9
    )


def test_import_mesh_bad_input(tmp_path: Path) -> None:
    v, f = _chair_and_floor_cm()
    _write_obj(tmp_path / "m.obj", v, f)
    spec = tmp_path / "o.json"

    def attempt(content: str, mesh: str = "m.obj") -> pytest.ExceptionInfo[ConnavError]:
        spec.write_text(content)
        with pytest.raises(ConnavError) as info:
            Scene.import_mesh(tmp_path / mesh, spec)
        return info

    with pytest.raises(ConnavError, match="objects file not found"):
        Scene.import_mesh(tmp_path / "m.obj", tmp_path / "missing.json")
    assert "malformed" in str(attempt("{oops").value)
    assert "top level must be an object" in str(attempt("[1, 2]").value)
    assert "'objects' must be a list" in str(attempt('{"objects": {"id": 1}}').value)
    assert "up_axis must be one of" in str(attempt('{"up_axis": "x", "objects": []}').value)
    assert "unit_m" in str(attempt('{"unit_m": -1, "objects": []}').value)
    assert "unit_m" in str(attempt('{"unit_m": "cm", "objects": []}').value)
    assert "mesh file not found" in str(attempt('{"objects": []}', mesh="nope.obj").value)
    dup = json.dumps({"objects": [obj_entry(1, [0, 0, 0], [1, 1, 1])] * 2})
    assert "object id 1 appears twice" in str(attempt(dup).value)


# ---------------------------------------------------------------- bad input on load


def test_load_missing_folder_and_missing_json(tmp_path: Path) -> None:
    with pytest.raises(ConnavError, match="scene folder not found"):
        Scene.load(tmp_path / "nowhere")
    with pytest.raises(ConnavError, match=r"no scene\.json"):
        Scene.load(tmp_path)


def test_load_malformed_json(scene_copy: Path) -> None:
    (scene_copy / "scene.json").write_text('{"mesh": {"file": "scene.glb"')
    with pytest.raises(ConnavError, match="malformed"):
        Scene.load(scene_copy)
    (scene_copy / "scene.json").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ConnavError, match="malformed"):
        Scene.load(scene_copy)
    (scene_copy / "scene.json").write_text("[]")
    with pytest.raises(ConnavError, match="top level must be an object"):
        Scene.load(scene_copy)


def _set_objects(value: Any) -> Callable[[dict[str, Any]], None]:
    def change(meta: dict[str, Any]) -> None:
        meta["objects"] = value

    return change


def _set_mesh(**kw: Any) -> Callable[[dict[str, Any]], None]:
    def change(meta: dict[str, Any]) -> None:
        meta["mesh"].update(kw)

    return change


BAD_JSON = {
    "objects not a list": (_set_objects({"id": 1}), "'objects' must be a list"),
    "object not a dict": (_set_objects([5]), "object entries must be objects"),
    "missing bbox": (_set_objects([{"id": 1, "bbox_min": [0, 0, 0]}]), "bad object entry"),
    "bbox of 2": (_set_objects([obj_entry(1, [0, 0], [1, 1])]), "bad object entry"),
    "bbox not numbers": (_set_objects([obj_entry(1, ["a", 0, 0], [1, 1, 1])]), "bad object"),
    "bbox_min > bbox_max": (
        _set_objects([obj_entry(4, [0, 2, 0], [1, 1, 1])]),
        "object 4 has bbox_min > bbox_max",
    ),
    "nan in box": (
        _set_objects([obj_entry(4, [0, float("nan"), 0], [1, 1, 1])]),
        "object 4 has a non-finite pose or box",
    ),
    "infinite pose": (
        _set_objects([obj_entry(4, [0, 0, 0], [1, 1, 1], x_m=float("inf"))]),
        "object 4 has a non-finite pose or box",
    ),
    "duplicate ids": (
        _set_objects([obj_entry(3, [0, 0, 0], [1, 1, 1]), obj_entry(3, [2, 2, 2], [3, 3, 3])]),
        "object id 3 appears twice",
    ),
    "unknown up_axis": (_set_mesh(up_axis="x"), r"up_axis must be one of \['y', 'z'\]"),
    "zero unit": (_set_mesh(unit_m=0), "mesh.unit_m must be a positive number"),
    "nan unit": (_set_mesh(unit_m=float("nan")), "mesh.unit_m must be a positive number"),
    "missing mesh file": (_set_mesh(file="other.glb"), "mesh file not found"),
    "no mesh entry": (lambda m: m.pop("mesh"), "'mesh.file' is missing"),
    "bad room": (lambda m: m.update(rooms=[{"name": "r"}]), "bad room entry"),
    "metadata list": (lambda m: m.update(metadata=[1]), "'metadata' must be an object"),
}


@pytest.mark.parametrize("case", sorted(BAD_JSON))
def test_load_bad_scene_json(scene_copy: Path, case: str) -> None:
    change, message = BAD_JSON[case]
    edit_json(scene_copy, change)
    with pytest.raises(ConnavError, match=message):
        Scene.load(scene_copy)


def test_load_corrupt_or_empty_mesh(scene_copy: Path) -> None:
    rng = np.random.default_rng(0)
    (scene_copy / "scene.glb").write_bytes(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(ConnavError, match="cannot read mesh"):
        Scene.load(scene_copy)
    (scene_copy / "scene.glb").write_bytes(b"")
    with pytest.raises(ConnavError, match="cannot read mesh"):
        Scene.load(scene_copy)


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        (obj_entry(1, [0, 0, 0], [1, 1, 1], is_target="false"), "is_target must be true or false"),
        (obj_entry(1, [0, 0, 0], [1, 1, 1], is_target=0), "is_target must be true or false"),
        (obj_entry("3", [0, 0, 0], [1, 1, 1]), "object id must be an integer"),
        (obj_entry(1.5, [0, 0, 0], [1, 1, 1]), "object id must be an integer"),
        (obj_entry(True, [0, 0, 0], [1, 1, 1]), "object id must be an integer"),
    ],
)
def test_load_refuses_mistyped_object_fields(
    scene_copy: Path, entry: dict[str, Any], message: str
) -> None:
    edit_json(scene_copy, _set_objects([entry]))
    with pytest.raises(ConnavError, match=message):
        Scene.load(scene_copy)


def test_room_contains() -> None:
    r = Room("r", 0.0, 1.0, 2.0, 3.0)
    assert r.contains(0.0, 1.0) and r.contains(2.0, 3.0) and r.contains(1.0, 2.0)
    assert not r.contains(-0.01, 2.0) and not r.contains(1.0, 3.01)


# ---------------------------------------------------------------- generated houses


def test_house_layout_and_targets(house: World) -> None:
    s = house.scene
    assert len(s.rooms) >= 5
    (x0, y0, _), (x1, y1, _) = s.bounds()
    assert 12.0 <= max(x1 - x0, y1 - y0) <= 25.0
    targets = s.targets
    assert len(targets) >= 100
    looks = [(t.looks["shape"], t.looks["colour"], t.looks["pattern"]) for t in targets]
    assert len(set(looks)) == len(looks)
    assert len({o.id for o in s.objects}) == len(s.objects)
    rooms = {r.name: r for r in s.rooms}
    for t in targets:
        cx, cy, _ = t.centre
        assert rooms[t.looks["room"]].contains(cx, cy), (t.id, t.name, t.looks["room"])
        assert t.bbox_min[2] >= -1e-9  # standing on the floor, not in it
    # Every object mesh belongs to an object of the scene.
    ids = {o.id for o in s.objects}
    part_ids = {int(n[3:7]) for n in s.meshes if n.startswith("obj")}
    assert part_ids == ids


def test_house_is_reproducible_byte_for_byte(house: World, tmp_path: Path) -> None:
    from connav.world.houses import generate_house

    house.scene.save(tmp_path / "a")
    generate_house(0, house.config).save(tmp_path / "b")
    for name in ("scene.glb", "scene.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_saved_house_loads_and_renders_the_same(house: World, tmp_path: Path) -> None:
    house.scene.save(tmp_path)
    loaded = Scene.load(tmp_path)
    assert loaded.objects == house.scene.objects and loaded.rooms == house.scene.rooms
    r = Renderer(loaded)
    pose = house.nav.sample_free_pose(np.random.default_rng(3))
    a, b = house.renderer.render(pose, house.config.camera), r.render(pose, house.config.camera)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.object_id, b.object_id)
    np.testing.assert_allclose(a.depth_m, b.depth_m, atol=1e-5)
