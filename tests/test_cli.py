"""Tests for the ``connav`` command line: ``scene generate / render / show / import`` in-process
through ``typer.testing.CliRunner``, one subprocess run of the installed console script, and
``parse_pose``.

Every bad input must give exit status 1, exactly one line ``error: ...`` on stderr naming the
problem, and no file written. House 0 is generated once per module (about 1.5 s); each render
loads the scene again (about 1 s); ``scene show`` (about 10 s) runs once.
"""

from __future__ import annotations

import json
import math
import shutil
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image
from typer.testing import CliRunner, Result

from connav.cli import app, parse_pose
from connav.config import CameraConfig
from connav.errors import ConnavError
from connav.world.scene import Scene

runner = CliRunner()
fast = settings(max_examples=200, deadline=None)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
CONNAV = Path(sys.executable).with_name("connav")  # the venv's installed console script


def run(*args: Any) -> Result:
    return runner.invoke(app, [str(a) for a in args])


def assert_ok(result: Result) -> None:
    assert result.exit_code == 0, (result.output, result.exception)
    assert result.exception is None, result.exception


def assert_error(result: Result, *fragments: str, absent: tuple[Path, ...] = ()) -> None:
    """Exit 1, exactly one stderr line ``error: ...`` holding every fragment, nothing on
    stdout, and none of ``absent`` on disk."""
    assert result.exit_code == 1, (result.output, result.exception)
    # A stray exception (a traceback for the user) would show up here, not as a SystemExit.
    assert isinstance(result.exception, SystemExit), result.exception
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: "), lines[0]
    for frag in fragments:
        assert frag in lines[0], (frag, lines[0])
    assert result.stdout == ""
    for p in absent:
        assert not p.exists(), f"{p} was written"


def png_header(path: Path) -> tuple[int, int, int, int]:
    """``(width, height, bit depth, colour type)`` from a PNG's IHDR chunk."""
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    return width, height, data[24], data[25]


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """House 0 written by ``connav scene generate``. Treat as read-only."""
    out = tmp_path_factory.mktemp("house0") / "scene"
    assert_ok(run("scene", "generate", "--seed", 0, "--out", out))
    return out


@pytest.fixture(scope="module")
def meta(scene_dir: Path) -> dict[str, Any]:
    return json.loads((scene_dir / "scene.json").read_text())


def room(meta: dict[str, Any], name: str) -> dict[str, Any]:
    (r,) = [r for r in meta["rooms"] if r["name"] == name]
    return r


def corridor_pose(meta: dict[str, Any]) -> tuple[float, float]:
    """On the corridor's centre line, 1 m in from its west end: clear of every wall."""
    c = room(meta, "corridor")
    return c["x_min"] + 1.0, 0.5 * (c["y_min"] + c["y_max"])


def west_room(meta: dict[str, Any]) -> dict[str, Any]:
    """The south-west room: its west wall is the house's outer wall, with no door."""
    rooms = [r for r in meta["rooms"] if r["name"] != "corridor"]
    return min(rooms, key=lambda r: (r["x_min"], r["y_min"]))


@pytest.fixture
def broken_copy(scene_dir: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "broken"
    shutil.copytree(scene_dir, dst)
    return dst


# --------------------------------------------------------------------------- generate
def test_generate_writes_a_loadable_scene(scene_dir: Path, meta: dict[str, Any]) -> None:
    assert sorted(p.name for p in scene_dir.iterdir()) == ["scene.glb", "scene.json"]
    glb = (scene_dir / "scene.glb").read_bytes()
    # GLB header: magic, container version 2, total length.
    assert glb[:4] == b"glTF"
    assert struct.unpack("<II", glb[4:12]) == (2, len(glb))
    assert meta["format_version"] == 1
    assert meta["mesh"] == {"file": "scene.glb", "up_axis": "y", "unit_m": 1.0}
    assert meta["metadata"]["seed"] == 0
    # 4 rooms per row, 2 rows, plus the corridor; at least HouseConfig.min_targets targets.
    assert len(meta["rooms"]) == 9
    n_targets = sum(o["is_target"] for o in meta["objects"])
    assert n_targets >= 100
    scene = Scene.load(scene_dir)
    assert len(scene.targets) == n_targets
    assert [r.name for r in scene.rooms] == [r["name"] for r in meta["rooms"]]


def test_generate_is_byte_identical_per_seed(scene_dir: Path, tmp_path: Path) -> None:
    again, other = tmp_path / "again", tmp_path / "other"
    res = run("scene", "generate", "--seed", 0, "--out", again)
    assert_ok(res)
    n_targets = sum(
        o["is_target"] for o in json.loads((again / "scene.json").read_text())["objects"]
    )
    assert res.stdout.startswith(
        f"wrote {again}/scene.glb + scene.json: 9 rooms, {n_targets} targets"
    )
    assert_ok(run("scene", "generate", "--seed", 1, "--out", other))
    for name in ("scene.glb", "scene.json"):
        assert (again / name).read_bytes() == (scene_dir / name).read_bytes(), name
        # ... and the seed matters, so the comparison above can fail.
        assert (other / name).read_bytes() != (scene_dir / name).read_bytes(), name


def test_generate_refuses_a_negative_seed(tmp_path: Path) -> None:
    out = tmp_path / "neg"
    assert_error(run("scene", "generate", "--seed", -1, "--out", out), "seed", absent=(out,))


def test_generate_onto_an_existing_file_is_an_error_line(tmp_path: Path) -> None:
    out = tmp_path / "a_file"
    out.write_text("keep me\n")
    assert_error(run("scene", "generate", "--seed", 0, "--out", out))
    assert out.read_text() == "keep me\n"


def test_generated_walls_stay_inside_their_room(scene_dir: Path) -> None:
    scene = Scene.load(scene_dir)
    rooms = {r.name.replace(" ", "_"): r for r in scene.rooms}
    strays = []
    for name, mesh in scene.meshes.items():
        if not name.startswith("wall_"):
            continue
        key = name[len("wall_") :].rsplit("_", 1)[0]
        r = rooms[key]
        (x0, y0, _), (x1, y1, _) = mesh.bounds
        eps = 1e-6
        if x0 < r.x_min - eps or x1 > r.x_max + eps or y0 < r.y_min - eps or y1 > r.y_max + eps:
            strays.append((name, (r.x_min, r.y_min, r.x_max, r.y_max), mesh.bounds[:, :2]))
    assert strays == []


# --------------------------------------------------------------------------- render
def test_render_writes_rgb_and_depth_png(
    scene_dir: Path, meta: dict[str, Any], tmp_path: Path
) -> None:
    x, y = corridor_pose(meta)
    out, depth = tmp_path / "view.png", tmp_path / "depth.png"
    w, h = 96, 64
    res = run(
        "scene", "render", scene_dir, "--pose", f"{x},{y},0", "--out", out,
        "--width", w, "--height", h, "--depth-out", depth,
    )  # fmt: skip
    assert_ok(res)
    assert res.stdout == f"wrote {out}\n"
    assert png_header(out) == (w, h, 8, 2)  # 8-bit RGB
    assert png_header(depth) == (w, h, 16, 0)  # 16-bit greyscale
    rgb = np.asarray(Image.open(out))
    assert rgb.shape == (h, w, 3)
    assert rgb.std() > 5.0  # an actual picture, not a blank
    mm = np.asarray(Image.open(depth)).astype(np.int64)
    assert mm.shape == (h, w)
    assert 100 < np.median(mm[mm > 0]) < 30000
    # The bottom row sees the corridor floor (z = 0). For a pinhole camera at height c,
    # pitched down by p, with focal length f [px], the z-depth of the floor seen by a pixel
    # v px below the image centre is c * f / (f * sin p + v * cos p), whatever its column.
    cam = CameraConfig()
    f = 0.5 * w / math.tan(math.radians(cam.hfov_deg) / 2)  # 68.55 px
    p = math.radians(-cam.pitch_deg)
    v = (h - 1) + 0.5 - 0.5 * h  # 31.5 px
    expect_mm = 1000 * cam.height_m * f / (f * math.sin(p) + v * math.cos(p))  # 1197.7 mm
    centre = mm[-1, w // 2 - 4 : w // 2 + 4]
    assert np.all(np.abs(centre - expect_mm) <= 2), (centre, expect_mm)


def test_render_yaw_units_and_repeatability(
    scene_dir: Path, meta: dict[str, Any], tmp_path: Path
) -> None:
    x, y = corridor_pose(meta)

    def render(yaw: str, name: str) -> bytes:
        out = tmp_path / name
        args = ("--pose", f"{x},{y},{yaw}", "--out", out, "--width", 48, "--height", 40)
        assert_ok(run("scene", "render", scene_dir, *args))
        assert png_header(out)[:2] == (48, 40)
        return out.read_bytes()

    rad = render(repr(math.pi / 2), "rad.png")
    deg = render("90deg", "deg.png")
    deg_again = render("90deg", "deg_again.png")
    east = render("0", "east.png")
    assert deg == rad
    assert deg_again == deg
    assert east != deg  # yaw is used at all, so the equalities above mean something


BAD_POSES = [
    ("1,2", "X,Y,YAW"),
    ("a,b,c", "numbers"),
    ("nan,1,0", "finite"),
]


@pytest.mark.parametrize(("pose", "fragment"), BAD_POSES)
def test_render_bad_pose_text(scene_dir: Path, tmp_path: Path, pose: str, fragment: str) -> None:
    out, depth = tmp_path / "v.png", tmp_path / "d.png"
    res = run("scene", "render", scene_dir, "--pose", pose, "--out", out, "--depth-out", depth)
    assert_error(res, fragment, repr(pose), absent=(out, depth))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("width", "height"), [(0, 64), (64, 0), (-3, 64), (4097, 64)])
def test_render_bad_image_size(scene_dir: Path, tmp_path: Path, width: int, height: int) -> None:
    out = tmp_path / "v.png"
    res = run(
        "scene", "render", scene_dir, "--pose", "1,1,0", "--out", out,
        "--width", width, "--height", height,
    )  # fmt: skip
    assert_error(res, "image size", f"{width}x{height}", absent=(out,))
    assert list(tmp_path.iterdir()) == []


def test_render_missing_scene_folder(tmp_path: Path) -> None:
    out = tmp_path / "v.png"
    missing = tmp_path / "no_such_scene"
    res = run("scene", "render", missing, "--pose", "1,1,0", "--out", out)
    assert_error(res, "scene folder not found", str(missing), absent=(out,))


def test_render_malformed_scene_json(broken_copy: Path, tmp_path: Path) -> None:
    (broken_copy / "scene.json").write_text('{"format_version": 1, "mesh": {garbage\n')
    out = tmp_path / "v.png"
    res = run("scene", "render", broken_copy, "--pose", "1,1,0", "--out", out)
    assert_error(res, "malformed", "scene.json", absent=(out,))


def test_render_scene_json_of_binary_garbage(broken_copy: Path, tmp_path: Path) -> None:
    (broken_copy / "scene.json").write_bytes(np.random.default_rng(1).bytes(500))
    out = tmp_path / "v.png"
    res = run("scene", "render", broken_copy, "--pose", "1,1,0", "--out", out)
    assert_error(res, "malformed", "scene.json", absent=(out,))


def test_render_unreadable_mesh(broken_copy: Path, tmp_path: Path) -> None:
    (broken_copy / "scene.glb").write_bytes(np.random.default_rng(0).bytes(4000))
    out = tmp_path / "v.png"
    res = run("scene", "render", broken_copy, "--pose", "1,1,0", "--out", out)
    assert_error(res, "cannot read mesh", "scene.glb", absent=(out,))


def test_render_pose_outside_the_house(scene_dir: Path, tmp_path: Path) -> None:
    out, depth = tmp_path / "v.png", tmp_path / "d.png"
    res = run("scene", "render", scene_dir, "--pose", "-5,-5,0", "--out", out, "--depth-out", depth)
    assert_error(res, "outside the house", "(-5.00, -5.00)", absent=(out, depth))


def test_render_pose_inside_a_wall(scene_dir: Path, meta: dict[str, Any], tmp_path: Path) -> None:
    r = west_room(meta)
    # Each room's west wall is a 0.1 m slab on x in [x_min, x_min + 0.1].
    x, y = r["x_min"] + 0.05, 0.5 * (r["y_min"] + r["y_max"])
    out, depth = tmp_path / "v.png", tmp_path / "d.png"
    res = run(
        "scene", "render", scene_dir, "--pose", f"{x},{y},0", "--out", out, "--depth-out", depth
    )
    assert_error(res, "inside a wall", absent=(out, depth))


def test_render_pose_inside_an_east_wall(
    scene_dir: Path, meta: dict[str, Any], tmp_path: Path
) -> None:
    r = west_room(meta)
    key = r["name"].replace(" ", "_")
    scene = Scene.load(scene_dir)
    # A full-height piece of the room's east wall (x in [x_max - 0.1, x_max]) inside the room.
    (lo, hi) = next(
        m.bounds
        for name, m in sorted(scene.meshes.items())
        if name.startswith(f"wall_{key}_e") and m.bounds[0, 2] < 0.01
        and m.bounds[0, 1] >= r["y_min"] and m.bounds[1, 1] <= r["y_max"]
    )  # fmt: skip
    x, y = r["x_max"] - 0.05, 0.5 * (lo[1] + hi[1])
    assert lo[0] < x < hi[0] and lo[1] < y < hi[1]
    out = tmp_path / "v.png"
    res = run("scene", "render", scene_dir, "--pose", f"{x},{y},0", "--out", out)
    assert_error(res, "inside a wall", absent=(out,))


def test_render_depth_into_a_missing_folder_is_all_or_nothing(
    scene_dir: Path, meta: dict[str, Any], tmp_path: Path
) -> None:
    x, y = corridor_pose(meta)
    out, depth = tmp_path / "v.png", tmp_path / "no_dir" / "d.png"
    res = run(
        "scene", "render", scene_dir, "--pose", f"{x},{y},0", "--out", out,
        "--width", 16, "--height", 16, "--depth-out", depth,
    )  # fmt: skip
    if res.exit_code == 0:  # either both files, like --out's folder is created ...
        assert out.is_file() and depth.is_file()
    else:  # ... or one error line and neither file
        assert_error(res, absent=(out, depth))


# --------------------------------------------------------------------------- show
def test_show_writes_map_and_gallery(scene_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "figs" / "map.png"
    res = run("scene", "show", scene_dir, "--out", out)
    assert_ok(res)
    gallery = tmp_path / "figs" / "map_targets.png"
    assert res.stdout == f"wrote {out} and {gallery}\n"
    for p in (out, gallery):
        w, h, depth, _ = png_header(p)
        assert p.stat().st_size > 10_000, p
        assert w > 200 and h > 200 and depth == 8, (p, w, h)
    assert out.read_bytes() != gallery.read_bytes()


def test_show_missing_scene_folder(tmp_path: Path) -> None:
    out = tmp_path / "map.png"
    res = run("scene", "show", tmp_path / "nope", "--out", out)
    assert_error(res, "scene folder not found", absent=(out, tmp_path / "map_targets.png"))


# --------------------------------------------------------------------------- import
# A 4 x 4 floor quad and a 1 x 2 x 1 box on it, written y-up in units of 0.5 m.
# In connav's z-up metres, (x, y, z) -> 0.5 * (x, -z, y): the floor covers [0, 2] x [0, 2] at
# z = 0 and the box [0.5, 1] x [0.5, 1] x [0, 1].
OBJ_TEXT = """\
v 0 0 0
v 4 0 0
v 4 0 -4
v 0 0 -4
v 1 0 -1
v 2 0 -1
v 2 0 -2
v 1 0 -2
v 1 2 -1
v 2 2 -1
v 2 2 -2
v 1 2 -2
f 1 2 3
f 1 3 4
f 5 7 6
f 5 8 7
f 9 10 11
f 9 11 12
f 5 6 10
f 5 10 9
f 6 7 11
f 6 11 10
f 7 8 12
f 7 12 11
f 8 5 9
f 8 9 12
"""
BOX = {
    "id": 7,
    "name": "grey box",
    "category": "box",
    "bbox_min": [1, 0, -2],
    "bbox_max": [2, 2, -1],
}


@pytest.fixture
def obj_mesh(tmp_path: Path) -> Path:
    p = tmp_path / "room.obj"
    p.write_text(OBJ_TEXT)
    return p


def write_json(path: Path, data: Any) -> Path:
    path.write_text(json.dumps(data))
    return path


def test_import_converts_axes_and_units(obj_mesh: Path, tmp_path: Path) -> None:
    spec = write_json(tmp_path / "objects.json", {"up_axis": "y", "unit_m": 0.5, "objects": [BOX]})
    out = tmp_path / "imported"
    res = run("scene", "import", obj_mesh, "--objects", spec, "--out", out)
    assert_ok(res)
    scene = Scene.load(out)
    assert res.stdout == f"wrote {out}: {len(scene.meshes)} meshes, 1 objects\n"
    np.testing.assert_allclose(scene.bounds(), [[0, 0, 0], [2, 2, 1]], atol=1e-6)
    (o,) = scene.objects
    assert (o.id, o.name, o.category, o.is_target) == (7, "grey box", "box", True)
    np.testing.assert_allclose(o.bbox_min, (0.5, 0.5, 0.0), atol=1e-12)
    np.testing.assert_allclose(o.bbox_max, (1.0, 1.0, 1.0), atol=1e-12)
    np.testing.assert_allclose((o.x_m, o.y_m, o.z_m), (0.75, 0.75, 0.0), atol=1e-12)
    assert scene.metadata == {"source": "room.obj", "assign_faces_by_box": True}
    # The floor's 2 faces are structure; the box's 12 faces fall inside object 7's box.
    ids = np.concatenate(list(scene.face_object_ids().values()))
    assert sorted(ids.tolist()) == [-1] * 2 + [7] * 12


GOOD_SPEC = {"up_axis": "y", "unit_m": 0.5, "objects": [BOX]}
BAD_SPECS = [
    ("not json at all {", "malformed"),
    ([BOX], "top level must be an object"),
    ({**GOOD_SPEC, "objects": {"0": BOX}}, "'objects' must be a list"),
    ({**GOOD_SPEC, "objects": [1]}, "object entries must be objects"),
    ({**GOOD_SPEC, "objects": [{"id": 1, "bbox_min": [0, 0, 0]}]}, "bad object entry"),
    ({**GOOD_SPEC, "objects": [{**BOX, "bbox_max": [1, 2]}]}, "bad object entry"),
    ({**GOOD_SPEC, "objects": [{**BOX, "bbox_min": [3, 0, -2]}]}, "bbox_min > bbox_max"),
    ({**GOOD_SPEC, "objects": [{**BOX, "x_m": "NaN"}]}, "non-finite"),
    ({**GOOD_SPEC, "objects": [BOX, BOX]}, "object id 7 appears twice"),
    ({**GOOD_SPEC, "unit_m": -1}, "unit_m must be a positive number"),
    ({**GOOD_SPEC, "unit_m": "big"}, "unit_m must be a number"),
    ({**GOOD_SPEC, "up_axis": "x"}, "up_axis must be one of"),
]


@pytest.mark.parametrize(("spec", "fragment"), BAD_SPECS)
def test_import_bad_objects_json(obj_mesh: Path, tmp_path: Path, spec: Any, fragment: str) -> None:
    p = tmp_path / "objects.json"
    if isinstance(spec, str):
        p.write_text(spec)
    else:
        write_json(p, spec)
    out = tmp_path / "imported"
    res = run("scene", "import", obj_mesh, "--objects", p, "--out", out)
    assert_error(res, fragment, absent=(out,))


def test_import_missing_files(obj_mesh: Path, tmp_path: Path) -> None:
    out = tmp_path / "imported"
    spec = write_json(tmp_path / "objects.json", GOOD_SPEC)
    res = run("scene", "import", obj_mesh, "--objects", tmp_path / "nope.json", "--out", out)
    assert_error(res, "objects file not found", absent=(out,))
    res = run("scene", "import", tmp_path / "nope.obj", "--objects", spec, "--out", out)
    assert_error(res, "mesh file not found", absent=(out,))


def test_import_refuses_a_string_for_is_target(obj_mesh: Path, tmp_path: Path) -> None:
    spec = {**GOOD_SPEC, "objects": [{**BOX, "is_target": "false"}]}
    out = tmp_path / "imported"
    res = run("scene", "import", obj_mesh, "--objects", write_json(tmp_path / "o.json", spec),
              "--out", out)  # fmt: skip
    assert_error(res, "is_target", absent=(out,))


def test_import_reports_and_marks_the_targets_no_cell_can_detect(
    obj_mesh: Path, tmp_path: Path
) -> None:
    # Object 9's box holds no face of the mesh: no ray can ever hit it.
    ghost = {"id": 9, "name": "ghost", "category": "box", "bbox_min": [3, 0, 3],
             "bbox_max": [3.5, 1, 3.5]}  # fmt: skip
    spec = write_json(tmp_path / "objects.json", {**GOOD_SPEC, "objects": [BOX, ghost]})
    out = tmp_path / "imported"
    res = run("scene", "import", obj_mesh, "--objects", spec, "--out", out)
    assert_ok(res)
    assert res.stdout == f"wrote {out}: 1 meshes, 2 objects\n"
    lines = res.stderr.splitlines()
    assert lines[0].startswith("target 7 (grey box): detectable from ")
    assert lines[1] == "target 9 (ghost): no traversable cell can detect it"
    assert "1 of 2 targets cannot be detected" in lines[2] and lines[2].endswith(": 9")
    raw = json.loads((out / "scene.json").read_text())["objects"]
    assert [o.get("detectable") for o in raw] == [None, False]  # only the exception is written
    scene = Scene.load(out)
    assert [(o.id, o.is_target, o.detectable) for o in scene.objects] == [
        (7, True, True),
        (9, True, False),
    ]
    bad = {**GOOD_SPEC, "objects": [{**BOX, "detectable": "no"}]}
    res = run("scene", "import", obj_mesh, "--objects", write_json(tmp_path / "b.json", bad),
              "--out", tmp_path / "bad")  # fmt: skip
    assert_error(res, "detectable must be true or false", absent=(tmp_path / "bad",))


# --------------------------------------------------------------------------- console script
def test_console_script_error_is_one_line(broken_copy: Path, tmp_path: Path) -> None:
    """The one subprocess test: the installed entry point, with trimesh failing for real."""
    assert CONNAV.is_file(), f"console script not installed at {CONNAV}"
    (broken_copy / "scene.glb").write_bytes(np.random.default_rng(0).bytes(4000))
    out = tmp_path / "v.png"
    proc = subprocess.run(
        [str(CONNAV), "scene", "render", str(broken_copy), "--pose", "1,1,0", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 1, proc.stderr
    assert proc.stdout == ""
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: cannot read mesh "), lines[0]
    assert not out.exists()


# --------------------------------------------------------------------------- parse_pose
finite = st.floats(allow_nan=False, allow_infinity=False)


def angle_diff(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2.0 * math.pi))


@fast
@given(finite, finite, st.floats(-1e3, 1e3))
def test_parse_pose_round_trips_formatted_floats(x: float, y: float, yaw: float) -> None:
    p = parse_pose(f"{x!r},{y!r},{yaw!r}")
    assert p.x_m == x and p.y_m == y  # repr is exact
    assert -math.pi <= p.yaw_rad < math.pi
    assert angle_diff(p.yaw_rad, yaw) <= 1e-12


@fast
@given(finite, finite, st.floats(-1e4, 1e4), st.sampled_from(["deg", "DEG", " deg", "Deg"]))
def test_parse_pose_degrees(x: float, y: float, deg: float, suffix: str) -> None:
    p = parse_pose(f" {x!r} , {y!r} , {deg!r}{suffix} ")
    assert p.x_m == x and p.y_m == y
    assert angle_diff(p.yaw_rad, math.radians(deg)) <= 1e-12


@pytest.mark.parametrize(
    ("text", "x", "y", "yaw"),
    [
        ("1,2,90deg", 1.0, 2.0, math.pi / 2),
        ("1,2,1.5707963267948966", 1.0, 2.0, math.pi / 2),
        ("-3.5, 0.25, -45deg", -3.5, 0.25, -math.pi / 4),
        ("0,0,450deg", 0.0, 0.0, math.pi / 2),  # wrapped into [-pi, pi)
        ("0,0,180deg", 0.0, 0.0, -math.pi),
        ("0,0,-180deg", 0.0, 0.0, -math.pi),
        ("1e3,-2e-3,7", 1000.0, -0.002, 7 - 2 * math.pi),
    ],
)
def test_parse_pose_by_hand(text: str, x: float, y: float, yaw: float) -> None:
    p = parse_pose(text)
    assert (p.x_m, p.y_m) == (x, y)
    assert p.yaw_rad == pytest.approx(yaw, abs=1e-12)


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("1,2", "X,Y,YAW"),
        ("1,2,3,4", "X,Y,YAW"),
        ("", "X,Y,YAW"),
        ("1;2;3", "X,Y,YAW"),
        ("a,b,c", "numbers"),
        ("1,2,", "numbers"),
        ("1,2,deg", "numbers"),
        ("1,2,90rad", "numbers"),
        ("nan,1,0", "finite"),
        ("1,inf,0", "finite"),
        ("1,2,nan", "finite"),
        ("1,2,-infdeg", "finite"),
        ("1,2,1e999", "finite"),
    ],
)
def test_parse_pose_refuses(text: str, fragment: str) -> None:
    with pytest.raises(ConnavError, match=fragment) as info:
        parse_pose(text)
    assert repr(text) in str(info.value)


@fast
@given(st.text(alphabet=st.characters(codec="utf-8"), max_size=30))
def test_parse_pose_only_ever_raises_connav_error(text: str) -> None:
    try:
        p = parse_pose(text)
    except ConnavError:
        return
    assert all(math.isfinite(v) for v in (p.x_m, p.y_m, p.yaw_rad))


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--pool", "0"], "--pool must be at least 1"),
        (["--pool", "2", "--similarity", "cosine"], "--pool applies to --similarity head"),
        (["--pool", "8"], "pool must be an integer in [1, 7] cells (a 224 x 224 px image's"),
        (["--pool", "5", "--gallery-size", "128"], "[1, 4] cells (a 128 x 128 px image's"),
    ],
)
def test_retrieval_bad_pool(scene_dir: Path, args: list[str], fragment: str) -> None:
    """One error line naming the option (a 224 px close-up's feature map is 7 x 7 cells, a
    128 px one's 4 x 4), given before any close-up is rendered."""
    assert_error(run("retrieval", scene_dir, *args), fragment)
