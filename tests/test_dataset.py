"""Episodes in habitat-lab's schema (``connav.data.habitat``, ``connav dataset export``, a
sweep's ``episodes:``): the frame and quaternion conversion (property tests), a hand-written
habitat file read, the exact round trip ours → file → ours, a sweep over an exported file
giving the rows of the same episodes run as a grid, and bad files refused naming the field
and the episode.

``tests/data/habitat_episodes.json.gz`` (``zcat`` shows it) was written by hand to habitat's
InstanceImageNav-v1 field names: three episodes on the tiny scene's pillar (target 2), the
first two with their goal in the file's ``goals`` (habitat's ``goal_key`` ``scene_2``), the
third carrying its own, PointNav-style; its ``scene_id`` is ``tiny/scene.glb``, next to the
file once a test has copied it beside a saved tiny scene.
"""

from __future__ import annotations

import gzip
import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from connav.data.episodes import make_episode
from connav.data.habitat import (
    camera_to_habitat_quaternion,
    exact_pose,
    forward_of,
    from_habitat_position,
    goal_key,
    habitat_quaternion_to_camera,
    habitat_quaternion_to_yaw,
    quat_rotate,
    read_dataset,
    to_habitat_position,
    yaw_to_habitat_quaternion,
)
from connav.errors import ConnavError
from connav.eval.runner import load_rows, resolve, run_sweep, sweep_from_dict
from connav.geometry import wrap_angle
from test_cli import assert_error, assert_ok, run
from test_runner import strip

FIXTURE = Path(__file__).parent / "data" / "habitat_episodes.json.gz"
fast = settings(max_examples=300, deadline=None)
finite = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False, allow_infinity=False)
angles = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False, allow_infinity=False)
wrapped = st.floats(min_value=-math.pi, max_value=math.pi, exclude_max=True, allow_nan=False)


def angle_gap(a: float, b: float) -> float:
    return abs(float(wrap_angle(a - b)))


# --------------------------------------------------------------------------- frames


@fast
@given(finite, finite, finite)
def test_positions_round_trip_exactly(x: float, y: float, z: float) -> None:
    h = to_habitat_position(x, y, z)
    assert h == [x, z, -y]  # X right = our x, Y up = our z, Z = -our y (back)
    assert from_habitat_position(h) == (x, y, z)


@fast
@given(angles)
def test_a_heading_becomes_a_rotation_about_y_and_back(yaw: float) -> None:
    q = yaw_to_habitat_quaternion(yaw)
    assert q[0] == 0.0 and q[2] == 0.0  # about habitat's Y only
    assert math.isclose(float(np.linalg.norm(q)), 1.0, abs_tol=1e-12)
    # The agent's -Z is turned onto our heading, written in habitat's frame.
    want = to_habitat_position(math.cos(yaw), math.sin(yaw), 0.0)
    np.testing.assert_allclose(forward_of(q), want, atol=1e-12)
    assert angle_gap(habitat_quaternion_to_yaw(q), yaw) < 1e-12
    # q and -q are one rotation.
    assert angle_gap(habitat_quaternion_to_yaw([-v for v in q]), yaw) < 1e-12


def test_the_axes_by_hand() -> None:
    # Habitat's agent at rest looks along -Z: our +y (left of our x).
    assert angle_gap(habitat_quaternion_to_yaw([0.0, 0.0, 0.0, 1.0]), math.pi / 2) < 1e-15
    np.testing.assert_allclose(yaw_to_habitat_quaternion(math.pi / 2), [0, 0, 0, 1], atol=1e-15)
    # Our x forward is habitat's +X: a quarter turn clockwise seen from above (-90° about Y).
    h = math.sqrt(0.5)
    np.testing.assert_allclose(yaw_to_habitat_quaternion(0.0), [0, -h, 0, h], atol=1e-15)
    np.testing.assert_allclose(forward_of([0, -h, 0, h]), [1, 0, 0], atol=1e-15)


@fast
@given(angles, st.floats(min_value=-1.5, max_value=1.5, allow_nan=False))
def test_camera_rotations_round_trip(yaw: float, pitch: float) -> None:
    q = camera_to_habitat_quaternion(yaw, pitch)
    f = forward_of(q)
    assert math.isclose(f[1], math.sin(pitch), abs_tol=1e-12)  # looking down: Y < 0
    y2, p2 = habitat_quaternion_to_camera(q)
    assert angle_gap(y2, yaw) < 1e-9
    assert math.isclose(p2, pitch, abs_tol=1e-9)
    # No roll: the camera's right (+X) stays level.
    assert abs(quat_rotate(q, [1.0, 0.0, 0.0])[1]) < 1e-12


@fast
@given(finite, finite, wrapped)
def test_exact_pose_keeps_the_bits_of_a_wrapped_yaw(x: float, y: float, yaw: float) -> None:
    p = exact_pose(x, y, yaw)
    assert (p.x_m, p.y_m, p.yaw_rad) == (x, y, yaw)


@pytest.mark.parametrize(
    ("q", "fragment"),
    [
        ([0.0, 0.0, 1.0], "quaternion [x, y, z, w]"),
        ([0.0, 0.5, 0.0, 0.5], "not of unit length"),
        ([math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)], "tilts the agent"),
        ([0.0, "a", 0.0, 1.0], "finite numbers"),
        ([0.0, float("nan"), 0.0, 1.0], "finite numbers"),
    ],
)
def test_bad_rotations_are_refused(q: list[Any], fragment: str) -> None:
    with pytest.raises(ConnavError, match="start_rotation") as err:
        habitat_quaternion_to_yaw(q)
    assert fragment in str(err.value)


def test_goal_key_is_habitats() -> None:
    assert goal_key("hm3d/val/00800-TEEsavR23oF/TEEsavR23oF.basis.glb", "153") == "TEEsavR23oF_153"
    assert goal_key("../h0/scene.glb", "7") == "scene_7"


# --------------------------------------------------------------------------- the fixture


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The fixture file beside a saved tiny scene (its scene_id is tiny/scene.glb)."""
    from conftest import tiny_scene

    root = tmp_path_factory.mktemp("habitat")
    tiny_scene().save(root / "tiny")
    shutil.copy(FIXTURE, root / FIXTURE.name)
    return root


def fixture_data() -> dict[str, Any]:
    data: dict[str, Any] = json.loads(gzip.decompress(FIXTURE.read_bytes()))
    return data


def test_the_hand_written_habitat_file_is_read() -> None:
    eps = read_dataset(FIXTURE)
    assert [e.episode_id for e in eps] == ["0", "1", "2"]
    assert {e.target_id for e in eps} == {2}
    assert {e.scene_id for e in eps} == {"tiny/scene.glb"}
    assert [e.scenario for e in eps] == ["start"] * 3  # no info.connav: ours by default
    assert [e.seed for e in eps] == [0, 1, 2]  # the index in the file
    want = [(1.55, 2.05, 0.0), (6.05, 1.05, math.pi / 2), (5.05, 3.05, -math.pi)]
    for e, (x, y, yaw) in zip(eps, want, strict=True):
        assert math.isclose(e.student_start.x_m, x) and math.isclose(e.student_start.y_m, y)
        assert angle_gap(e.student_start.yaw_rad, yaw) < 1e-12
        assert e.object_category == "pillar"
        assert e.teacher_start is None
    assert [e.geodesic_distance_m for e in eps] == [1.2, 4.1, 3.6]


def test_the_hand_written_file_resolves_to_sweep_tasks(tiny_dir: Path) -> None:
    cfg = sweep_from_dict(
        {"episodes": str(tiny_dir / FIXTURE.name), "methods": ["wo_merge", "frontier"]}
    )
    plans, tasks = resolve(cfg)
    assert [p.folder for p in plans] == [tiny_dir / "tiny"]
    assert [(t.scene, t.target, t.seed, t.method) for t in tasks] == [
        (str(tiny_dir / "tiny"), 2, s, m) for s in range(3) for m in ("wo_merge", "frontier")
    ]
    assert all(t.start is not None for t in tasks)


# --------------------------------------------------------------------------- round trip


@pytest.fixture(scope="module")
def exported(house_dir: Path) -> Path:
    """House 0's first 2 targets, both scenarios, seed 0, exported by the command."""
    out = house_dir.parent / "data" / "house0.json.gz"
    res = run("dataset", "export", "--scene", house_dir, "--out", out, "--targets", 2, "--seed", 0)
    assert_ok(res)
    assert "4 episodes" in res.stdout
    return out


def test_round_trip_is_exact(house, house_dir: Path, exported: Path) -> None:  # type: ignore[no-untyped-def]
    from connav.world.scene import Scene

    scene = Scene.load(house_dir)  # the scene the file names, as the sweep loads it
    from connav.world.navgrid import NavGrid
    from connav.world.render import Renderer

    nav = NavGrid.from_scene(scene, house.config.robot, house.config.map.resolution_m)
    renderer = Renderer(scene)
    eps = read_dataset(exported)
    targets = sorted(o.id for o in scene.targets)[:2]
    assert [(e.scenario, e.target_id) for e in eps] == [
        (s, t) for s in ("start", "start_goal") for t in targets
    ]
    data = json.loads(gzip.decompress(exported.read_bytes()))
    for e, raw in zip(eps, data["episodes"], strict=True):
        ours = make_episode(scene, nav, renderer, e.target_id, e.scenario, e.seed, house.config)
        assert e.student_start == ours.student_start  # to the bit
        assert e.teacher_start == ours.teacher_start
        assert e.teacher_goal == ours.teacher_goal
        assert e.seed == 0
        # scene_id is the scene's GLB, relative to the file, and resolves back to the folder.
        assert raw["scene_id"] == "../house0/scene.glb"
        assert raw["goals"] == []
        goal = data["goals"][goal_key(raw["scene_id"], raw["goal_object_id"])]
        assert goal["object_id"] == str(e.target_id)
        centre = scene.object(e.target_id).centre
        assert from_habitat_position(goal["position"]) == tuple(float(v) for v in centre)
        # The view points are the cells the target is detectable from, facing it.
        views = np.array(
            [from_habitat_position(v["agent_state"]["position"])[:2] for v in goal["view_points"]]
        )
        cells = nav.grid.world_to_cell(views)
        assert sorted(map(tuple, cells.tolist())) == sorted(map(tuple, ours.goal_cells.tolist()))
        v0 = goal["view_points"][0]["agent_state"]
        yaw0 = habitat_quaternion_to_yaw(v0["rotation"])
        bearing = math.atan2(centre[1] - views[0, 1], centre[0] - views[0, 0])
        assert angle_gap(yaw0, bearing) < 1e-9
        image = goal["image_goals"][raw["goal_image_id"]]
        assert image["image_dimensions"] == [224, 224] and image["hfov"] == 60.0
        # The geodesic: the any-angle distance from the start to the goal region.
        assert e.geodesic_distance_m is not None and e.geodesic_distance_m >= 0.0
        d = nav.distance_field_cells(ours.goal_cells, "any")
        cell = nav.grid.world_to_cell(ours.student_start.xy[None])[0]
        assert e.geodesic_distance_m == float(d[cell[0], cell[1]])
    assert data["connav"]["format"] == "connav-episodes"


def test_export_is_byte_identical(house_dir: Path, exported: Path, tmp_path: Path) -> None:
    again = exported.parent / "again.json.gz"
    assert_ok(run("dataset", "export", "--scene", house_dir, "--out", again, "--targets", 2))
    assert again.read_bytes() == exported.read_bytes()


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--targets", "0"], "--targets must be >= 1"),
        (["--targets", "lots"], "'all' or a count"),
        (["--targets", "9999"], "asks for 9999 targets"),
        (["--scenarios", "anywhere"], "unknown scenario"),
        (["--seed", "-1"], ">= 0"),
    ],
)
def test_export_refuses_bad_options(
    house_dir: Path, tmp_path: Path, args: list[str], fragment: str
) -> None:
    out = tmp_path / "x.json.gz"
    res = run("dataset", "export", "--scene", house_dir, "--out", out, *args)
    assert_error(res, fragment, absent=(out,))


def test_export_refuses_a_missing_scene_and_a_bad_name(house_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "x.json.gz"
    assert_error(
        run("dataset", "export", "--scene", tmp_path / "nope", "--out", out),
        "scene folder not found",
        absent=(out,),
    )
    bad = tmp_path / "x.txt"
    res = run("dataset", "export", "--scene", house_dir, "--out", bad, "--targets", 1)
    assert_error(res, ".json.gz", absent=(bad,))


# --------------------------------------------------------------------------- sweeps


@pytest.mark.slow
def test_a_sweep_of_the_exported_file_gives_the_grids_rows(
    house_dir: Path, exported: Path, tmp_path: Path
) -> None:
    common: dict[str, Any] = {
        "methods": ["frontier", "proposed"],
        "p_errors": [0.0],
        "agent": {"max_steps": 15},
    }
    grid = {
        **common,
        "scenes": [str(house_dir)],
        "scenarios": ["start", "start_goal"],
        "targets": 2,
        "seeds": [0],
    }
    direct = run_sweep(sweep_from_dict(grid), tmp_path / "grid.sqlite", progress=False)
    # On the process pool: the file's starts travel to the workers with their tasks.
    from_file = run_sweep(
        sweep_from_dict({**common, "episodes": str(exported)}),
        tmp_path / "file.sqlite",
        executor="process",
        workers=2,
        progress=False,
    )
    assert direct.tasks == from_file.tasks == 8
    a, b = strip(load_rows(tmp_path / "grid.sqlite")), strip(load_rows(tmp_path / "file.sqlite"))
    assert a == b
    assert {r["scene"] for r in b} == {str(house_dir)}


# --------------------------------------------------------------------------- bad files


def _write(path: Path, data: Any) -> Path:
    path.write_bytes(gzip.compress(json.dumps(data).encode(), mtime=0))
    return path


def _mutate(change: Any) -> dict[str, Any]:
    data = fixture_data()
    change(data)
    return data


def _set(i: int, key: str, value: Any) -> Any:
    return lambda d: d["episodes"][i].__setitem__(key, value)


def _drop(i: int, key: str) -> Any:
    return lambda d: d["episodes"][i].pop(key)


def _ours(i: int, **fields: Any) -> Any:
    return lambda d: d["episodes"][i].setdefault("info", {}).setdefault("connav", {}).update(fields)


BAD_FILES = [
    ("top-level list", lambda d: None, ["top level must be an object"]),
    ("no episodes", lambda d: d.__setitem__("episodes", []), ["'episodes' is empty"]),
    ("missing start", _drop(1, "start_rotation"), ["episodes[1]", "'start_rotation' is missing"]),
    ("short position", _set(1, "start_position", [1.0, 0.0]), ["episodes[1].start_position"]),
    ("3-vector rotation", _set(1, "start_rotation", [0, 0, 1]), ["episodes[1].start_rotation"]),
    (
        "tilted",
        _set(1, "start_rotation", [0.3826834323650898, 0, 0, 0.9238795325112867]),
        ["episodes[1]", "tilts"],
    ),
    ("not unit", _set(1, "start_rotation", [0, 0, 0, 2.0]), ["episodes[1]", "unit length"]),
    ("object id", _set(1, "goal_object_id", "chair"), ["episodes[1].goal_object_id"]),
    ("no object id", _drop(1, "goal_object_id"), ["episodes[1]", "'goal_object_id' is missing"]),
    ("no goal", lambda d: d.__setitem__("goals", {}), ["episodes[0]", "no goal", "scene_2"]),
    (
        "goal of another object",
        lambda d: d["goals"]["scene_2"].__setitem__("object_id", "5"),
        ["goals['scene_2'].object_id", "not the episode's goal_object_id 2"],
    ),
    ("scenario", _ours(1, scenario="anywhere"), ["episodes[1].info.connav.scenario"]),
    ("seed", _ours(1, seed=-3), ["episodes[1].info.connav.seed"]),
    ("same key", _ours(1, seed=0), ["episodes[1]", "as episodes[0]"]),
    ("same id", _set(1, "episode_id", "0"), ["episodes[1].episode_id", "episodes[0]"]),
    (
        "our start disagrees",
        _ours(1, student_start=[6.05, 1.05, 0.0]),
        ["episodes[1]", "disagree"],
    ),
    ("no scene", _set(1, "scene_id", "elsewhere/scene.glb"), ["episodes[1].scene_id"]),
    ("geodesic", lambda d: d["episodes"][1]["info"].update(geodesic_distance="far"), ["geodesic"]),
]


@pytest.mark.parametrize(("name", "change", "fragments"), BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_bad_files_are_refused_naming_the_field_and_the_episode(
    tiny_dir: Path, name: str, change: Any, fragments: list[str]
) -> None:
    data: Any = [] if name == "top-level list" else _mutate(change)
    path = _write(tiny_dir / f"bad_{name.replace(' ', '_')}.json.gz", data)
    with pytest.raises(ConnavError) as err:
        sweep_from_dict({"episodes": str(path), "methods": ["wo_merge"]})
    text = str(err.value)
    assert text.startswith("config field 'episodes': "), text
    assert str(path) in text
    for frag in fragments:
        assert frag in text, (frag, text)


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        (None, "episodes file not found"),
        (b"\x1f\x8b\x08\x00garbage", "corrupt gzip"),
        (gzip.compress(b'{"episodes": [', mtime=0), "not valid JSON"),
        (b"\xff\xfe\x00binary", "not UTF-8"),
    ],
)
def test_unreadable_files_are_refused(tmp_path: Path, content: bytes | None, fragment: str) -> None:
    path = tmp_path / "eps.json.gz"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ConnavError, match="config field 'episodes'") as err:
        sweep_from_dict({"episodes": str(path)})
    assert fragment in str(err.value)


def test_the_grid_axes_do_not_apply_with_an_episodes_file(tiny_dir: Path) -> None:
    path = str(tiny_dir / FIXTURE.name)
    for field, value in (("scenes", ["house:1"]), ("targets", 3), ("seeds", [1])):
        with pytest.raises(ConnavError, match=f"config field '{field}': does not apply"):
            sweep_from_dict({"episodes": path, field: value})


def test_a_target_the_scene_lacks_is_refused_before_anything_runs(tiny_dir: Path) -> None:
    # Object 1 (the table) is in the scene but no target; 9 is not in it at all.
    for oid in ("1", "9"):
        data = _mutate(_set(2, "goal_object_id", oid))
        data["episodes"][2]["goals"][0]["object_id"] = oid
        path = _write(tiny_dir / f"target_{oid}.json.gz", data)
        cfg = sweep_from_dict({"episodes": str(path), "methods": ["wo_merge"]})
        with pytest.raises(ConnavError, match=r"episodes\[2\].goal_object_id: " + oid):
            resolve(cfg)


def test_the_cli_sweep_refuses_a_bad_file_and_writes_nothing(
    tiny_dir: Path, tmp_path: Path
) -> None:
    path = _write(tmp_path / "bad.json.gz", _mutate(_set(1, "start_rotation", [0, 0, 0, 2.0])))
    cfg = tmp_path / "sweep.yaml"
    cfg.write_text(f"episodes: {path}\nmethods: [wo_merge]\n")
    db = tmp_path / "r.sqlite"
    assert_error(run("sweep", cfg, "--db", db), "'episodes'", "episodes[1]", absent=(db,))


def test_a_start_inside_a_wall_is_refused_before_anything_runs(tiny_dir: Path) -> None:
    # x = 0.05 m is inside the tiny room's west wall.
    path = _write(tiny_dir / "wall.json.gz", _mutate(_set(1, "start_position", [0.05, 0.0, -2.05])))
    cfg = sweep_from_dict({"episodes": str(path), "methods": ["wo_merge"]})
    with pytest.raises(ConnavError, match=r"episodes\[1\].start_position: pose \(0.05, 2.05\)"):
        resolve(cfg)


def test_a_sweep_runs_the_hand_written_file(tiny_dir: Path, tmp_path: Path) -> None:
    cfg = sweep_from_dict(
        {
            "episodes": str(tiny_dir / FIXTURE.name),
            "methods": ["wo_merge"],
            "agent": {"max_steps": 5},
        }
    )
    res = run_sweep(cfg, tmp_path / "r.sqlite", progress=False)
    assert (res.tasks, res.ran) == (3, 3)
    rows = load_rows(tmp_path / "r.sqlite")
    assert sorted(r["seed"] for r in rows) == [0, 1, 2]
    assert {r["scene"] for r in rows} == {str(tiny_dir / "tiny")}
    assert all(r["steps"] <= 5 for r in rows)
