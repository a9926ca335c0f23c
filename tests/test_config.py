"""Tests for connav.config: the paper's defaults, dict and YAML round trips, refusal of unknown
or mistyped fields by their dotted path, file errors, and frozen configs."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from connav.config import (
    CameraConfig,
    DetectorConfig,
    HouseConfig,
    MapConfig,
    RobotConfig,
    TargetImageConfig,
    WorldConfig,
    dump_config,
    from_dict,
    load_config,
    to_dict,
)
from connav.errors import ConnavError

ALL_CONFIGS = [
    CameraConfig,
    RobotConfig,
    DetectorConfig,
    MapConfig,
    HouseConfig,
    TargetImageConfig,
    WorldConfig,
]


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "cfg.yaml"
    p.write_text(text)
    return p


# --------------------------------------------------------------------------- defaults
def test_paper_defaults() -> None:
    d = DetectorConfig()
    assert (d.range_m, d.fov_deg, d.observe_radius_m) == (1.6, 40.0, 3.2)
    assert MapConfig().resolution_m == 0.1
    w = WorldConfig()
    assert w.detector == d
    assert w.map == MapConfig()
    assert w.camera == CameraConfig() and w.house == HouseConfig()


# --------------------------------------------------------------------------- dicts
def test_to_dict_by_hand() -> None:
    d = to_dict(WorldConfig())
    assert list(d) == ["camera", "robot", "detector", "map", "house", "target_image"]
    assert d["detector"] == {"range_m": 1.6, "fov_deg": 40.0, "observe_radius_m": 3.2}
    assert d["map"] == {"resolution_m": 0.1}
    # Tuples become lists, ready for YAML / JSON.
    assert d["house"]["n_cols_choices"] == [4]
    assert d["house"]["room_width_m"] == [4.5, 6.0]
    assert d["camera"] == {
        "width_px": 128,
        "height_px": 128,
        "hfov_deg": 70.0,
        "height_m": 0.75,
        "pitch_deg": -10.0,
    }


def test_from_dict_of_to_dict_is_identity() -> None:
    cfg = WorldConfig(
        camera=CameraConfig(width_px=320, height_px=240, hfov_deg=90.0),
        detector=DetectorConfig(range_m=2.5),
        map=MapConfig(resolution_m=0.05),
        house=HouseConfig(n_cols_choices=(3, 4, 5), room_width_m=(4.0, 7.5)),
    )
    back = from_dict(WorldConfig, to_dict(cfg))
    assert back == cfg
    assert back != WorldConfig()
    assert isinstance(back.house.n_cols_choices, tuple)
    assert isinstance(back.house.room_width_m, tuple)


def test_from_dict_fills_defaults_and_makes_ints_floats() -> None:
    cfg = from_dict(WorldConfig, {"camera": {"hfov_deg": 90}, "house": {"room_width_m": [4, 6]}})
    assert cfg.camera == CameraConfig(hfov_deg=90.0)
    assert type(cfg.camera.hfov_deg) is float
    assert cfg.house.room_width_m == (4.0, 6.0)
    assert all(type(v) is float for v in cfg.house.room_width_m)
    assert cfg.detector == DetectorConfig()
    assert from_dict(WorldConfig, {}) == WorldConfig()


positive = st.floats(0.01, 100.0, allow_nan=False)
worlds = st.builds(
    WorldConfig,
    camera=st.builds(
        CameraConfig,
        width_px=st.integers(1, 4096),
        height_px=st.integers(1, 4096),
        hfov_deg=st.floats(1.0, 179.0),
        pitch_deg=st.floats(-90.0, 90.0),
    ),
    detector=st.builds(DetectorConfig, range_m=positive, fov_deg=positive),
    map=st.builds(MapConfig, resolution_m=positive),
    house=st.builds(
        HouseConfig,
        n_cols_choices=st.lists(st.integers(1, 8), min_size=1, max_size=4).map(tuple),
        room_width_m=st.tuples(positive, positive),
    ),
)


@settings(max_examples=100, deadline=None)
@given(worlds)
def test_dict_and_yaml_round_trip(cfg: WorldConfig) -> None:
    assert from_dict(WorldConfig, to_dict(cfg)) == cfg
    assert from_dict(WorldConfig, yaml.safe_load(dump_config(cfg))) == cfg


# --------------------------------------------------------------------------- YAML files
def test_dump_config_text_by_hand() -> None:
    text = dump_config(WorldConfig())
    assert "detector:\n  range_m: 1.6\n  fov_deg: 40.0\n  observe_radius_m: 3.2\n" in text
    assert "map:\n  resolution_m: 0.1\n" in text
    assert text.startswith("camera:\n  width_px: 128\n")


def test_dump_then_load_round_trip(tmp_path: Path) -> None:
    cfg = WorldConfig(
        robot=RobotConfig(radius_m=0.25, turn_deg=30.0),
        house=HouseConfig(min_targets=50, n_cols_choices=(2, 3)),
        target_image=TargetImageConfig(width_px=96, height_px=64),
    )
    p = write(tmp_path, dump_config(cfg))
    assert load_config(WorldConfig, p) == cfg
    assert load_config(WorldConfig, str(p)) == cfg  # a str path works too


def test_load_partial_and_empty_files(tmp_path: Path) -> None:
    cfg = load_config(WorldConfig, write(tmp_path, "detector:\n  range_m: 2.0\n"))
    assert cfg == WorldConfig(detector=DetectorConfig(range_m=2.0))
    assert load_config(WorldConfig, write(tmp_path, "")) == WorldConfig()
    assert load_config(WorldConfig, write(tmp_path, "# only a comment\n")) == WorldConfig()
    assert load_config(DetectorConfig, write(tmp_path, "fov_deg: 60\n")) == DetectorConfig(
        fov_deg=60.0
    )


# --------------------------------------------------------------------------- refusals
@pytest.mark.parametrize(
    ("text", "path"),
    [
        ("cameraa:\n  width_px: 1\n", "cameraa"),
        ("camera:\n  widht_px: 128\n", "camera.widht_px"),
        ("house:\n  min_targets: 5\n  n_cols: 3\n", "house.n_cols"),
        ("map:\n  resolution: 0.1\n", "map.resolution"),
    ],
)
def test_unknown_field_is_named_by_its_dotted_path(tmp_path: Path, text: str, path: str) -> None:
    with pytest.raises(ConnavError, match=f"unknown config field '{re.escape(path)}'"):
        load_config(WorldConfig, write(tmp_path, text))


def test_unknown_field_lists_the_known_ones() -> None:
    with pytest.raises(ConnavError) as info:
        from_dict(WorldConfig, {"detector": {"range": 1.0}})
    assert "'detector.range'" in str(info.value)
    assert "fov_deg, observe_radius_m, range_m" in str(info.value)


WRONG_TYPES = [
    # (YAML, field path, what the message says)
    ("camera:\n  width_px: '128'\n", "camera.width_px", "integer"),
    ("camera:\n  width_px: true\n", "camera.width_px", "integer"),
    ("camera:\n  width_px: 12.5\n", "camera.width_px", "integer"),
    ("camera:\n  width_px: null\n", "camera.width_px", "integer"),
    ("house:\n  min_targets: [100]\n", "house.min_targets", "integer"),
    ("detector:\n  range_m: '1.6'\n", "detector.range_m", "number"),
    ("detector:\n  range_m: false\n", "detector.range_m", "number"),
    ("detector:\n  range_m: .nan\n", "detector.range_m", "finite"),
    ("detector:\n  range_m: .inf\n", "detector.range_m", "finite"),
    ("detector:\n  range_m: -.inf\n", "detector.range_m", "finite"),
    ("house:\n  room_width_m: [4.5]\n", "house.room_width_m", "needs 2 values"),
    ("house:\n  room_width_m: [4.5, 5, 6]\n", "house.room_width_m", "needs 2 values"),
    ("house:\n  room_width_m: 4.5\n", "house.room_width_m", "list"),
    ("house:\n  room_width_m: [4.5, x]\n", "house.room_width_m[1]", "number"),
    ("house:\n  n_cols_choices: [4, '5']\n", "house.n_cols_choices[1]", "integer"),
    ("house:\n  n_cols_choices: 4\n", "house.n_cols_choices", "list"),
    ("detector: 5\n", "detector", "mapping"),
    ("map: null\n", "map", "mapping"),
    ("camera: [128, 128]\n", "camera", "mapping"),
]


@pytest.mark.parametrize(("text", "path", "what"), WRONG_TYPES)
def test_wrong_type_is_named(tmp_path: Path, text: str, path: str, what: str) -> None:
    with pytest.raises(ConnavError, match=f"config field '{re.escape(path)}' (must|needs)") as info:
        load_config(WorldConfig, write(tmp_path, text))
    assert what in str(info.value)


@pytest.mark.parametrize("bad", [math.nan, math.inf, "0.1", True, None, [0.1]])
def test_from_dict_refuses_bad_python_values(bad: Any) -> None:
    with pytest.raises(ConnavError, match=r"'map\.resolution_m'"):
        from_dict(WorldConfig, {"map": {"resolution_m": bad}})


def test_huge_integer_for_a_float_is_named(tmp_path: Path) -> None:
    p = write(tmp_path, "detector:\n  range_m: 1" + "0" * 400 + "\n")
    with pytest.raises(ConnavError, match=r"'detector\.range_m'"):
        load_config(WorldConfig, p)


# --------------------------------------------------------------------------- file errors
def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConnavError, match="config file not found"):
        load_config(WorldConfig, tmp_path / "nope.yaml")
    with pytest.raises(ConnavError, match="config file not found"):
        load_config(WorldConfig, tmp_path)  # a folder is not a config file


@pytest.mark.parametrize(
    "text", ["camera: {width_px: 1\n", "camera:\n  width_px: 1\n   bad: [\n", "a: b: c\n"]
)
def test_invalid_yaml(tmp_path: Path, text: str) -> None:
    with pytest.raises(ConnavError, match="is not valid YAML"):
        load_config(WorldConfig, write(tmp_path, text))


@pytest.mark.parametrize("text", ["- camera\n- robot\n", "42\n", "just a string\n"])
def test_top_level_must_be_a_mapping(tmp_path: Path, text: str) -> None:
    with pytest.raises(ConnavError, match="must hold a mapping at the top level"):
        load_config(WorldConfig, write(tmp_path, text))


def test_binary_file_is_a_connav_error(tmp_path: Path) -> None:
    p = tmp_path / "cfg.yaml"
    p.write_bytes(b"\xff\xfe\x00camera: {}\n")
    with pytest.raises(ConnavError, match=r"cfg\.yaml"):
        load_config(WorldConfig, p)


# --------------------------------------------------------------------------- frozen
@pytest.mark.parametrize("cls", ALL_CONFIGS)
def test_configs_are_frozen(cls: type) -> None:
    cfg = cls()
    name = dataclasses.fields(cfg)[0].name
    before = getattr(cfg, name)
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(cfg, name, before)
    assert getattr(cfg, name) == before


def test_nested_config_is_frozen_too() -> None:
    cfg = WorldConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.detector.range_m = 3.0  # type: ignore[misc]
    assert cfg.detector.range_m == 1.6
