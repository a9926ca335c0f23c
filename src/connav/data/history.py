"""A teacher's history on disk: what a real robot could hand over.

Folder layout::

    history.csv     t,x,y,yaw,action,image,depth   (one row per view, times increasing)
    camera.json     {"width_px", "height_px", "hfov_deg", "height_m", "pitch_deg"}
    images/…png     RGB views (PNG or JPEG)
    depth/…png      z-depth as 16-bit PNG in millimetres (0 = no return); optional column

Poses ``x, y [m], yaw [rad]`` are in the teacher's own frame (its start pose, REP 103);
``action`` is the move that led to the view (``""`` for the first). :func:`load_history`
checks everything up front and raises one :class:`HistoryError` naming the file and row;
:func:`record_history` writes a folder from the simulator, all or nothing.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import os
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from connav.config import CameraConfig
from connav.errors import ConnavError
from connav.geometry import SE2
from connav.world.render import Renderer

COLUMNS = ("t", "x", "y", "yaw", "action", "image", "depth")
ACTIONS = (
    "",
    "move_forward",
    "move_backward",
    "move_left",
    "move_right",
    "turn_left",
    "turn_right",
)
_CAMERA_KEYS = ("width_px", "height_px", "hfov_deg", "height_m", "pitch_deg")


class HistoryError(ConnavError):
    """A history folder that cannot be used as it is."""


@dataclass
class History:
    """Views of a teacher in its own frame. ``rgb`` ``(N, H, W, 3)`` uint8 and ``depth_m``
    ``(N, H, W)`` float32 are loaded lazily from ``folder`` or given in memory."""

    times_s: np.ndarray  # (N,)
    poses: np.ndarray  # (N, 3) x, y, yaw in the teacher frame
    actions: list[str]
    camera: CameraConfig
    image_paths: list[Path]
    depth_paths: list[Path] | None
    folder: Path | None = None
    _rgb: np.ndarray | None = None
    _depth: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def rgb(self) -> np.ndarray:
        if self._rgb is None:
            self._rgb = np.stack([_read_rgb(p, self.camera) for p in self.image_paths])
        return self._rgb

    @property
    def depth_m(self) -> np.ndarray | None:
        if self._depth is None and self.depth_paths is not None:
            self._depth = np.stack([_read_depth(p, self.camera) for p in self.depth_paths])
        return self._depth

    def pose(self, i: int) -> SE2:
        return SE2(*self.poses[i])

    def hash_images_into(self, h: Any) -> None:
        """Feed each image file's name and SHA-256 to the hash ``h`` (a ``hashlib`` object):
        the part of a cache key next to the folder that says which views it was made from."""
        for p in self.image_paths:
            h.update(p.name.encode())
            h.update(hashlib.sha256(p.read_bytes()).digest())


def _read_rgb(path: Path, cam: CameraConfig) -> np.ndarray:
    try:
        with Image.open(path) as im:
            a = np.asarray(im.convert("RGB"))
    except (OSError, ValueError) as exc:
        raise HistoryError(f"{path}: not a readable image ({exc})") from None
    if a.shape[:2] != (cam.height_px, cam.width_px):
        raise HistoryError(
            f"{path}: image is {a.shape[1]}×{a.shape[0]} px, camera.json says "
            f"{cam.width_px}×{cam.height_px}"
        )
    return a


def _read_depth(path: Path, cam: CameraConfig) -> np.ndarray:
    try:
        with Image.open(path) as im:
            a = np.asarray(im)
    except (OSError, ValueError) as exc:
        raise HistoryError(f"{path}: not a readable depth image ({exc})") from None
    if a.shape != (cam.height_px, cam.width_px) or a.dtype != np.uint16:
        raise HistoryError(
            f"{path}: depth must be a 16-bit single-channel PNG of "
            f"{cam.width_px}×{cam.height_px} px (millimetres), got {a.dtype} {a.shape}"
        )
    return a.astype(np.float32) / 1000.0


def _camera(folder: Path) -> CameraConfig:
    path = folder / "camera.json"
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise HistoryError(f"{path} is missing") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise HistoryError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(raw, dict) or set(_CAMERA_KEYS) - set(raw):
        raise HistoryError(f"{path}: needs the keys {', '.join(_CAMERA_KEYS)}")
    try:
        vals = {k: raw[k] for k in _CAMERA_KEYS}
        cam = CameraConfig(
            width_px=int(vals["width_px"]),
            height_px=int(vals["height_px"]),
            hfov_deg=float(vals["hfov_deg"]),
            height_m=float(vals["height_m"]),
            pitch_deg=float(vals["pitch_deg"]),
        )
    except (TypeError, ValueError) as exc:
        raise HistoryError(f"{path}: {exc}") from None
    if cam.width_px < 1 or cam.height_px < 1 or not 0 < cam.hfov_deg < 180:
        raise HistoryError(f"{path}: image size must be ≥ 1 px and hfov_deg in (0, 180)")
    return cam


def load_history(folder: str | os.PathLike[str]) -> History:
    """Read and check a history folder (images are read when first used, but every file
    named in the table must exist)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise HistoryError(f"history folder {folder} does not exist")
    cam = _camera(folder)
    table = folder / "history.csv"
    try:
        with table.open(newline="") as fh:
            reader = csv.DictReader(fh)
            header = reader.fieldnames or []
            missing = [c for c in COLUMNS[:6] if c not in header]
            if missing:
                raise HistoryError(f"{table}: missing column(s) {', '.join(missing)}")
            rows = list(reader)
    except FileNotFoundError:
        raise HistoryError(f"{table} is missing") from None
    except (OSError, csv.Error, UnicodeDecodeError) as exc:
        raise HistoryError(f"{table}: unreadable ({exc})") from None
    if not rows:
        raise HistoryError(f"{table}: no views")
    has_depth = "depth" in header
    times: list[float] = []
    poses: list[list[float]] = []
    actions: list[str] = []
    images: list[Path] = []
    depths: list[Path] = []
    for n, row in enumerate(rows, start=2):  # row 1 is the header
        where = f"{table} row {n}"
        try:
            vals = [float(row[k]) for k in ("t", "x", "y", "yaw")]
        except (TypeError, ValueError):
            raise HistoryError(f"{where}: t, x, y, yaw must be numbers") from None
        if not all(math.isfinite(v) for v in vals):
            raise HistoryError(f"{where}: t, x, y, yaw must be finite, got {vals}")
        if times and vals[0] <= times[-1]:
            raise HistoryError(f"{where}: times must increase (t = {vals[0]} after {times[-1]})")
        action = (row.get("action") or "").strip()
        if action not in ACTIONS:
            raise HistoryError(f"{where}: unknown action {action!r}")
        image = folder / (row.get("image") or "")
        if not row.get("image") or not image.is_file():
            raise HistoryError(f"{where}: image {row.get('image')!r} not found")
        if has_depth:
            depth = folder / (row.get("depth") or "")
            if not row.get("depth") or not depth.is_file():
                raise HistoryError(f"{where}: depth image {row.get('depth')!r} not found")
            depths.append(depth)
        times.append(vals[0])
        poses.append(vals[1:])
        actions.append(action)
        images.append(image)
    return History(
        np.array(times),
        np.array(poses),
        actions,
        cam,
        images,
        depths if has_depth else None,
        folder,
    )


def record_history(renderer: Renderer, poses_world: np.ndarray, camera: CameraConfig) -> History:
    """Render a teacher's views along ``(N, 3)`` world poses into an in-memory history, in
    the teacher's own frame (its first pose); actions from consecutive poses."""
    world = [SE2(*p) for p in poses_world]
    if not world:
        raise HistoryError("a history needs at least one pose")
    views = [renderer.render(p, camera) for p in world]
    start_inv = world[0].inverse()
    own = [start_inv @ p for p in world]
    actions = [""] + [action_between(a, b) for a, b in itertools.pairwise(own)]
    return History(
        np.arange(len(own), dtype=np.float64),
        np.array([p.as_tuple() for p in own]),
        actions,
        camera,
        [],
        None,
        None,
        np.stack([v.rgb for v in views]),
        np.stack([v.depth_m for v in views]),
    )


def action_between(a: SE2, b: SE2) -> str:
    """The move that takes pose ``a`` to ``b`` (by the larger of translation and rotation)."""
    rel = a.inverse() @ b
    if math.hypot(rel.x_m, rel.y_m) > 1e-6:
        if abs(rel.x_m) >= abs(rel.y_m):
            return "move_forward" if rel.x_m > 0 else "move_backward"
        return "move_left" if rel.y_m > 0 else "move_right"
    if abs(rel.yaw_rad) > 1e-9:
        return "turn_left" if rel.yaw_rad > 0 else "turn_right"
    return "move_forward"


def write_history(
    out: str | os.PathLike[str],
    poses_own: np.ndarray,
    rgb: np.ndarray,
    depth_m: np.ndarray | None,
    camera: CameraConfig,
    step_s: float = 1.0,
    times_s: np.ndarray | None = None,
    actions: Sequence[str] | None = None,
) -> Path:
    """Write a history folder: all of it or nothing (built in a temporary sibling, then
    renamed). ``out`` must not exist yet. Times are ``times_s`` (increasing by at least the
    table's millisecond) or one every ``step_s``; actions are ``actions`` or
    :func:`action_between` consecutive poses."""
    out = Path(out)
    if out.exists():
        raise HistoryError(f"{out} exists already; choose a new folder")
    n = len(poses_own)
    times = np.arange(n) * step_s if times_s is None else np.asarray(times_s, dtype=np.float64)
    if len(times) != n or (n > 1 and np.diff(np.round(times, 3)).min() <= 0):
        raise HistoryError(f"write_history needs {n} times that increase by >= 1 ms")
    if actions is not None and (len(actions) != n or set(actions) - set(ACTIONS)):
        raise HistoryError(f"write_history needs {n} actions from {ACTIONS}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="." + out.name, dir=out.parent))
    try:
        (tmp / "images").mkdir()
        if depth_m is not None:
            (tmp / "depth").mkdir()
        cam = {k: getattr(camera, k) for k in _CAMERA_KEYS}
        (tmp / "camera.json").write_text(json.dumps(cam, indent=1))
        with (tmp / "history.csv").open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(COLUMNS if depth_m is not None else COLUMNS[:6])
            prev: SE2 | None = None
            for i, p in enumerate(poses_own):
                pose = SE2(*p)
                name = f"images/{i:06d}.png"
                Image.fromarray(rgb[i]).save(tmp / name, compress_level=1)
                if actions is not None:
                    action = actions[i]
                else:
                    action = "" if prev is None else action_between(prev, pose)
                row = [f"{times[i]:.3f}", f"{pose.x_m:.4f}", f"{pose.y_m:.4f}"]
                row += [f"{pose.yaw_rad:.6f}", action]
                row.append(name)
                if depth_m is not None:
                    dname = f"depth/{i:06d}.png"
                    mm = np.clip(np.round(depth_m[i] * 1000.0), 0, 65535).astype(np.uint16)
                    Image.fromarray(mm).save(tmp / dname, compress_level=1)
                    row.append(dname)
                w.writerow(row)
                prev = pose
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
