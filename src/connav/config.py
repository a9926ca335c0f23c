"""Frozen dataclass configs with the paper's defaults; YAML in and out.

Every field carries its unit in its name. ``load_config`` refuses unknown or mistyped
fields with a message naming the field, before anything runs.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import yaml

from connav.errors import ConnavError, is_int, is_number


@dataclass(frozen=True)
class CameraConfig:
    """The robot's pinhole RGB-D camera."""

    width_px: int = 128
    height_px: int = 128
    hfov_deg: float = 70.0
    height_m: float = 0.75  # above the floor
    pitch_deg: float = -10.0  # negative looks down


@dataclass(frozen=True)
class RobotConfig:
    """Body and motion model: four translations on the grid plus turning in place."""

    radius_m: float = 0.18
    height_m: float = 1.0  # obstacles between obstacle_min_z_m and this block the robot
    obstacle_min_z_m: float = 0.05
    step_m: float = 0.25
    turn_deg: float = 45.0


@dataclass(frozen=True)
class DetectorConfig:
    """The paper's ideal detector and observation model."""

    range_m: float = 1.6
    fov_deg: float = 40.0
    observe_radius_m: float = 3.2


@dataclass(frozen=True)
class MapConfig:
    resolution_m: float = 0.1


@dataclass(frozen=True)
class HouseConfig:
    """Procedural house generator (see ``connav.world.houses``)."""

    min_targets: int = 100
    n_cols_choices: tuple[int, ...] = (4,)
    room_width_m: tuple[float, float] = (4.5, 6.0)
    room_depth_m: tuple[float, float] = (4.5, 6.0)
    corridor_width_m: tuple[float, float] = (1.8, 2.2)
    wall_height_m: float = 2.5
    door_width_m: float = 1.0
    wall_slot_spacing_m: float = 1.2


@dataclass(frozen=True)
class TargetImageConfig:
    """The close-up image of a target that the student is given."""

    distance_m: float = 1.0
    camera_above_centre_m: float = 0.35
    width_px: int = 224
    height_px: int = 224
    hfov_deg: float = 60.0


@dataclass(frozen=True)
class WorldConfig:
    camera: CameraConfig = field(default_factory=CameraConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    map: MapConfig = field(default_factory=MapConfig)
    house: HouseConfig = field(default_factory=HouseConfig)
    target_image: TargetImageConfig = field(default_factory=TargetImageConfig)

    def with_camera_px(self, px: int) -> WorldConfig:
        """The same world seen by a square camera of ``px`` pixels a side (e.g. a teacher's
        224 px history)."""
        cam = dataclasses.replace(self.camera, width_px=px, height_px=px)
        return dataclasses.replace(self, camera=cam)


T = TypeVar("T")


def to_dict(cfg: Any) -> dict[str, Any]:
    """A plain nested dict (tuples become lists) ready for YAML or JSON."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, dict):
            raise ConnavError(f"config field '{where}' must be a mapping, got {value!r}")
        return from_dict(tp, value, prefix=where + ".")
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConnavError(f"config field '{where}' must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConnavError(f"config field '{where}' needs {len(args)} values, got {value!r}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _coerce(value, members[0], where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConnavError(f"config field '{where}' must be true or false, got {value!r}")
        return value
    if tp is int:
        if not is_int(value):
            raise ConnavError(f"config field '{where}' must be an integer, got {value!r}")
        return value
    if tp is float:
        if not is_number(value):
            raise ConnavError(f"config field '{where}' must be a number, got {value!r}")
        try:
            f = float(value)
        except OverflowError as exc:
            raise ConnavError(f"config field '{where}' is too large") from exc
        if not math.isfinite(f):
            raise ConnavError(f"config field '{where}' must be finite, got {value!r}")
        return f
    if tp is str:
        if not isinstance(value, str):
            raise ConnavError(f"config field '{where}' must be a string, got {value!r}")
        return value
    return value


def from_dict(cls: type[T], data: dict[str, Any], prefix: str = "") -> T:
    """Build ``cls`` from a nested dict; unknown or mistyped fields are refused by name."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConnavError(
            f"unknown config field '{prefix}{unknown[0]}' (known: {', '.join(sorted(names))})"
        )
    kwargs = {k: _coerce(v, hints[k], prefix + k) for k, v in data.items()}
    return cls(**kwargs)


def load_config(cls: type[T], path: str | Path) -> T:
    return from_dict(cls, load_yaml_mapping(path))


def load_yaml_mapping(path: str | Path) -> dict[str, Any]:
    """The top-level mapping of a YAML config file; one clear error for anything else."""
    p = Path(path)
    if not p.is_file():
        raise ConnavError(f"config file not found: {p}")
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8")) or {}
    except UnicodeDecodeError as exc:
        raise ConnavError(f"config file {p} is not UTF-8 text") from exc
    except yaml.YAMLError as exc:
        one_line = " ".join(str(exc).split())
        raise ConnavError(f"config file {p} is not valid YAML: {one_line}") from exc
    if not isinstance(data, dict):
        raise ConnavError(f"config file {p} must hold a mapping at the top level")
    return data


def dump_config(cfg: Any) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)
