"""ROS maps out: the object map (and any probability grid) as map_server YAML + PGM, read
back here the way map_server reads them; ``connav episode run --ros-maps`` writes the
student's obstacle and object maps, all or nothing."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from conftest import read_pgm
from connav.cli import app
from connav.config import CameraConfig
from connav.geometry import SE2, GridSpec
from connav.mapping.merge import merge_channels
from connav.mapping.object_map import ObjectMap, ObjectMapConfig
from connav.mapping.ros_maps import probability_to_ros, ros_map_files

MAP_SERVER_KEYS = {
    "image",
    "resolution",
    "origin",
    "negate",
    "occupied_thresh",
    "free_thresh",
    "mode",
}


def map_server_load(path_yaml: Path) -> tuple[dict[str, Any], np.ndarray]:
    """What map_server publishes for a YAML: its fields and the ``nav_msgs/OccupancyGrid``
    data as ``(height, width)`` int, row 0 the lowest y (map_server flips the image's rows:
    ``data[(height - j - 1) * width + i]`` is pixel ``(j, i)``). Modes trinary and scale of
    map_server's image loader (``occ = (255 - v) / 255``; scale: ``99 (occ - free) /
    (occupied - free)``, truncated)."""
    meta = yaml.safe_load(path_yaml.read_text(encoding="utf-8"))
    assert set(meta) == MAP_SERVER_KEYS
    img = read_pgm(path_yaml.parent / meta["image"]).astype(np.float64)
    if meta["negate"]:
        img = 255.0 - img
    occ = (255.0 - img) / 255.0
    occ_th, free_th = meta["occupied_thresh"], meta["free_thresh"]
    if meta["mode"] == "trinary":
        between = np.full(occ.shape, -1)
    else:
        assert meta["mode"] == "scale"
        between = (99.0 * (occ - free_th) / (occ_th - free_th)).astype(int)
    data = np.where(occ > occ_th, 100, np.where(occ < free_th, 0, between))
    return meta, data[::-1]


# ------------------------------------------------------------------ a probability grid
# map_server's cell is 100·p to the PGM's 1/255 (half of it each way, 0.2 in percent) and
# its truncation (up to 1 below).
PERCENT_TOL = 1.0 + 100 / 510 + 1e-9
GRID = GridSpec(1.0, -2.0, 0.05, 3, 4)  # 3 rows × 4 columns; row 0 is the lowest y
PROB = np.array(
    [
        [0.0, 0.5, 1.0, 0.123],
        [0.25, 0.995, 0.99, 0.7],
        [0.01, 0.5, 0.333, 0.9],
    ],
    dtype=np.float32,
)


def test_a_probability_map_by_hand() -> None:
    meta, img = probability_to_ros(PROB, GRID, "p.pgm")
    assert meta == {
        "image": "p.pgm",
        "resolution": 0.05,
        "origin": [1.0, -2.0, 0.0],
        "negate": 0,
        "occupied_thresh": 0.99,
        "free_thresh": 0.0,
        "mode": "scale",
    }
    assert img.dtype == np.uint8 and img.shape == (3, 4)
    # The image's first row is the grid's top row (highest y); dark is likely.
    np.testing.assert_array_equal(
        img[0], np.round(255 * (1 - PROB[2].astype(np.float64))).astype(np.uint8)
    )
    assert img[2, 0] == 255 and img[2, 2] == 0


def test_map_server_reads_the_probability_in_percent(tmp_path: Path) -> None:
    files = ros_map_files(tmp_path / "p.yaml", *probability_to_ros(PROB, GRID, "p.pgm"))
    for path, data in files.items():
        path.write_bytes(data)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.pgm", "p.yaml"]
    assert (tmp_path / "p.pgm").read_bytes().startswith(b"P5\n4 3\n255\n")
    meta, data = map_server_load(tmp_path / "p.yaml")
    assert meta["mode"] == "scale" and data.shape == GRID.shape
    # Above 0.99 it is 100.
    assert np.all(np.abs(data - 100 * PROB) <= PERCENT_TOL)
    assert data[1, 1] == 100 and data[0, 2] == 100 and data[0, 0] == 0
    assert data[0, 1] in (49, 50)


def test_bad_probabilities_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="do not match the grid"):
        probability_to_ros(PROB[:2], GRID)
    for bad in (np.nan, 1.5, -0.1):
        p = PROB.copy()
        p[1, 1] = bad
        with pytest.raises(ValueError, match=r"finite and in \[0, 1\]"):
            probability_to_ros(p, GRID)
    meta, img = probability_to_ros(PROB, GRID, "m.pgm")
    with pytest.raises(ValueError, match="YAML path"):
        ros_map_files(tmp_path / "m.pgm", meta, img)
    with pytest.raises(ValueError, match="image"):
        ros_map_files(tmp_path / "other.yaml", meta, img)


def test_object_map_save_ros_round_trip(tmp_path: Path) -> None:
    cam = CameraConfig(width_px=16, height_px=12, pitch_deg=0.0)
    grid = GridSpec(-2.0, -2.0, 0.1, 40, 50)
    om = ObjectMap(grid, cam, ObjectMapConfig(estimator="paper"))
    om.add_view(np.full((12, 16), 2.0, dtype=np.float32), SE2(0.0, 0.0, 0.5), 10.0)
    path = tmp_path / "maps" / "object_map.yaml"
    om.save_ros(path)
    assert sorted(p.name for p in path.parent.iterdir()) == ["object_map.pgm", "object_map.yaml"]
    _, data = map_server_load(path)
    prob = om.probability()
    assert data.shape == grid.shape
    assert np.all(np.abs(data - 100 * prob) <= PERCENT_TOL)
    assert (data == 100).sum() == (prob > 0.99).sum() > 10  # the view's wedge


# ------------------------------------------------------------------ episodes
def _episode_args(house, tmp_path: Path) -> list[str]:  # type: ignore[no-untyped-def]
    scene = tmp_path / "scene"
    house.scene.save(scene)
    target = house.scene.targets[4].id
    return ["episode", "run", "--scene", str(scene), "--target", str(target),
            "--scenario", "start", "--method", "wo_merge", "--seed", "1"]  # fmt: skip


def test_the_student_maps_read_back_as_the_student_holds_them(house, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from connav.eval.episode import EpisodeRunner, student_ros_maps

    runner = EpisodeRunner(house.scene, house.config)
    res = runner.run(house.scene.targets[4].id, "start", "wo_merge", 1)
    files = student_ros_maps(res.student, tmp_path)
    assert sorted(p.name for p in files) == [
        "object_map.pgm", "object_map.yaml", "obstacle_map.pgm", "obstacle_map.yaml"
    ]  # fmt: skip
    for path, data in files.items():
        path.write_bytes(data)
    student = res.student
    g = student.grid
    meta, obstacle = map_server_load(tmp_path / "obstacle_map.yaml")
    assert meta["mode"] == "trinary" and meta["origin"] == [g.origin_x_m, g.origin_y_m, 0.0]
    assert meta["resolution"] == g.resolution_m
    assert read_pgm(tmp_path / "obstacle_map.pgm").shape == (g.rows, g.cols)
    occ = student.occupancy
    expect = np.where(occ.occupied, 100, np.where(occ.free, 0, -1))
    np.testing.assert_array_equal(obstacle, expect)
    assert obstacle[g.rows // 2, g.cols // 2] == 0  # the student's start cell: free floor
    meta, obj = map_server_load(tmp_path / "object_map.yaml")
    assert meta["mode"] == "scale"
    prob, _ = merge_channels(student.object_map.probability(), student.teacher_aligned)
    assert np.all(np.abs(obj - 100 * prob) <= PERCENT_TOL)
    assert len(np.unique(obj)) > 3  # its views moved the map off the prior


def test_episode_run_writes_ros_maps(house, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    args = _episode_args(house, tmp_path)
    maps, out = tmp_path / "ros", tmp_path / "ep"
    res = CliRunner().invoke(app, [*args, "--out", str(out), "--ros-maps", str(maps)])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in maps.iterdir()) == [
        "object_map.pgm", "object_map.yaml", "obstacle_map.pgm", "obstacle_map.yaml"
    ]  # fmt: skip
    assert json.loads((out / "metrics.json").read_text())["method"] == "wo_merge"
    for name in ("obstacle_map", "object_map"):
        meta, data = map_server_load(maps / f"{name}.yaml")
        assert meta["image"] == f"{name}.pgm" and data.shape == read_pgm(maps / meta["image"]).shape


def test_ros_maps_on_a_file_is_refused_before_the_episode(house, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    args = _episode_args(house, tmp_path)
    not_a_dir, out = tmp_path / "maps.txt", tmp_path / "ep"
    not_a_dir.write_text("mine")
    res = CliRunner().invoke(app, [*args, "--out", str(out), "--ros-maps", str(not_a_dir)])
    assert res.exit_code == 1 and "--ros-maps" in res.stderr and "is a file" in res.stderr
    assert len(res.stderr.splitlines()) == 1
    assert not out.exists() and not_a_dir.read_text() == "mine"
