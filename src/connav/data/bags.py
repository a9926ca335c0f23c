"""Robot bags in: a ROS 1 (``.bag``) or ROS 2 (a folder with ``metadata.yaml`` and its
``.db3`` / ``.mcap``) recording becomes a teacher's history folder (``connav.data.history``),
read with the pure-Python ``rosbags`` package (no ROS installation).

What is read:

* colour: ``sensor_msgs/Image`` (``rgb8``, ``bgr8``) or ``sensor_msgs/CompressedImage``
  (JPEG or PNG);
* depth: ``sensor_msgs/Image``, ``16UC1`` (millimetres) or ``32FC1`` (metres; NaN and ±inf,
  REP 117's "no measurement", become 0 = no return), the same size as the colour images
  (record depth aligned to colour);
* poses: ``nav_msgs/Odometry``, or ``tf2_msgs/TFMessage`` on ``/tf`` and ``/tf_static``
  (the chain of transforms from ``odom_frame`` down to ``base_frame``);
* intrinsics: the first ``sensor_msgs/CameraInfo``: ``hfov = 2 atan(width / (2 fx))``.

Pairing: every colour image is one view. Its depth is the depth image nearest in time,
within ``max_dt_s``; its pose is interpolated at its time between the two pose samples
around it (linear in position, normalised linear in the quaternion), and needs a sample
within ``max_dt_s`` (for tf: on every moving link of the chain). Times are the messages'
header stamps (the capture time; the bag's record time where a stamp is 0). Colour images
without a depth or a pose are left out and counted. Poses are re-expressed in the history's
own frame (the first view is the origin); actions are the moves between consecutive views
(:func:`move_between`).

The camera is taken to stand ``camera_height_m`` above the base frame's origin, looking
along its x axis, pitched by ``camera_pitch_deg`` (the history's camera model). Bad input
raises one :class:`BagError` naming the topic, message or option; nothing is written unless
the whole history is (:func:`connav.data.history.write_history`).
"""

from __future__ import annotations

import io
import itertools
import math
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from connav.config import CameraConfig, RobotConfig
from connav.data.history import write_history
from connav.errors import ConnavError
from connav.geometry import SE2

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
TF_TOPIC, TF_STATIC_TOPIC = "/tf", "/tf_static"
COLOUR_ENCODINGS = ("rgb8", "bgr8")
DEPTH_ENCODINGS = ("16UC1", "32FC1")


class BagError(ConnavError):
    """A bag that cannot become a history as it is."""


@dataclass(frozen=True)
class BagImportConfig:
    """Which topics hold what, and how they are paired (defaults: a RealSense camera with
    depth aligned to colour, wheel odometry on ``/odom``)."""

    rgb_topic: str = "/camera/color/image_raw"
    depth_topic: str = "/camera/aligned_depth_to_color/image_raw"
    camera_info_topic: str = "/camera/color/camera_info"
    odom_topic: str = "/odom"
    use_tf: bool = False  # poses from /tf + /tf_static instead of odom_topic
    odom_frame: str = "odom"
    base_frame: str = "base_link"
    max_dt_s: float = 0.05
    camera_height_m: float = CameraConfig.height_m
    camera_pitch_deg: float = CameraConfig.pitch_deg
    hfov_deg: float | None = None  # given: camera_info_topic is not read

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_dt_s) and self.max_dt_s > 0):
            raise BagError(f"--max-dt-s must be a positive number of seconds, got {self.max_dt_s}")
        if not (math.isfinite(self.camera_height_m) and self.camera_height_m > 0):
            raise BagError(f"--camera-height-m must be > 0, got {self.camera_height_m}")
        if not (math.isfinite(self.camera_pitch_deg) and abs(self.camera_pitch_deg) < 90):
            raise BagError(f"--camera-pitch-deg must be in (-90, 90), got {self.camera_pitch_deg}")
        if self.hfov_deg is not None and not 0 < self.hfov_deg < 180:
            raise BagError(f"--hfov-deg must be in (0, 180), got {self.hfov_deg}")
        if self.rgb_topic == self.depth_topic:
            raise BagError(f"--rgb-topic and --depth-topic are both {self.rgb_topic}")
        if self.use_tf and self.odom_frame.strip("/") == self.base_frame.strip("/"):
            raise BagError("--odom-frame and --base-frame must name two different frames")


@dataclass
class BagImport:
    """What :func:`import_bag` wrote and left out."""

    out: Path
    views: int
    camera: CameraConfig
    colour_messages: int
    without_depth: int  # colour images with no depth image within max_dt_s
    without_pose: int  # … with no pose within max_dt_s
    duplicates: int  # … in the same millisecond as the previous view (the table's unit)
    start_stamp_s: float  # the first view's time in the bag's clock [s]
    duration_s: float
    path_m: float
    notes: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        c = self.camera
        return {
            "out": str(self.out),
            "views": self.views,
            "colour_messages": self.colour_messages,
            "without_depth": self.without_depth,
            "without_pose": self.without_pose,
            "duplicates": self.duplicates,
            "camera_px": [c.width_px, c.height_px],
            "hfov_deg": round(c.hfov_deg, 3),
            "start_stamp_s": self.start_stamp_s,
            "duration_s": round(self.duration_s, 3),
            "path_m": round(self.path_m, 3),
            "notes": self.notes,
        }


# ---------------------------------------------------------------------- reading
def _open(bag: Path) -> Any:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if bag.is_file():
        if bag.suffix != ".bag":
            hint = " (give the folder that holds it)" if bag.suffix in (".db3", ".mcap") else ""
            raise BagError(
                f"{bag}: a ROS 1 bag is a .bag file, a ROS 2 bag a folder with metadata.yaml{hint}"
            )
    elif bag.is_dir():
        if not (bag / "metadata.yaml").is_file():
            raise BagError(f"{bag}: a ROS 2 bag folder needs its metadata.yaml")
    else:
        raise BagError(f"bag {bag} does not exist")
    # ROS 2 bags before Iron carry no message definitions: read them with Humble's.
    try:
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # rosbags raises its own and struct/yaml errors on bad files
        raise BagError(f"{bag}: not a readable ROS bag ({exc})") from None
    return reader


def _connections(
    reader: Any, bag: Path, topic: str, option: str, types: tuple[str, ...]
) -> list[Any]:
    """The connections of ``topic``, refused when it is missing, empty or of another type."""
    topics = reader.topics
    if topic not in topics:
        have = ", ".join(f"{t} ({i.msgtype})" for t, i in sorted(topics.items())) or "none"
        raise BagError(f"topic {topic} ({option}) is not in {bag}; its topics: {have}")
    conns = list(topics[topic].connections)
    bad = sorted({c.msgtype for c in conns} - set(types))
    if bad:
        raise BagError(
            f"topic {topic} ({option}) holds {', '.join(bad)}; expected {' or '.join(types)}"
        )
    if not any(c.msgcount for c in conns):
        raise BagError(f"topic {topic} ({option}) has no messages in {bag}")
    return conns


def _messages(reader: Any, bag: Path, conns: list[Any]) -> Iterator[tuple[Any, int, int, Any]]:
    """``(connection, ordinal within its topic, bag time [ns], message)`` in bag order; a
    message that does not deserialise is refused naming its topic and ordinal."""
    count: dict[str, int] = {}
    try:
        for conn, t_ns, raw in reader.messages(connections=conns):
            k = count.get(conn.topic, 0)
            count[conn.topic] = k + 1
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as exc:  # a generated deserialiser trips on bad bytes anywhere
                raise BagError(
                    f"topic {conn.topic}: message {k} (bag time {t_ns / 1e9:.3f} s) is corrupt "
                    f"({exc or type(exc).__name__})"
                ) from None
            yield conn, k, t_ns, msg
    except BagError:
        raise
    except Exception as exc:  # a broken chunk, index or compression
        raise BagError(f"{bag}: unreadable ({exc})") from None


def _stamp_ns(msg: Any, bag_ns: int) -> int:
    stamp = msg.header.stamp
    ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return ns if ns != 0 else bag_ns


# ---------------------------------------------------------------------- poses
@dataclass
class _Link:
    """One parent → child transform over time (a single sample when static)."""

    stamps: list[int] = field(default_factory=list)
    xyz: list[tuple[float, float, float]] = field(default_factory=list)
    quat: list[tuple[float, float, float, float]] = field(default_factory=list)
    static: bool = False

    def add(self, stamp: int, t: Any, q: Any, where: str) -> None:
        xyz = (float(t.x), float(t.y), float(t.z))
        quat = (float(q.x), float(q.y), float(q.z), float(q.w))
        if not all(map(math.isfinite, xyz + quat)) or math.hypot(*quat) < 1e-9:
            raise BagError(f"{where}: the pose is not finite or its quaternion is zero")
        self.stamps.append(stamp)
        self.xyz.append(xyz)
        self.quat.append(quat)

    def at(self, times_ns: np.ndarray, max_dt_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """``(M, 4, 4)`` transforms at ``times_ns`` and whether each had a sample within
        ``max_dt_ns`` (interpolated between the samples around it, never extrapolated)."""
        xyz, quat = np.array(self.xyz), np.array(self.quat)
        n = len(times_ns)
        if self.static:  # the latest sample holds at every time
            return _matrices(np.repeat(xyz[-1:], n, 0), np.repeat(quat[-1:], n, 0)), np.ones(
                n, dtype=bool
            )
        ts = np.array(self.stamps, dtype=np.int64)
        order = np.argsort(ts, kind="stable")
        ts, xyz, quat = ts[order], xyz[order], quat[order]
        k = np.searchsorted(ts, times_ns)
        lo, hi = np.clip(k - 1, 0, len(ts) - 1), np.clip(k, 0, len(ts) - 1)
        gap = np.minimum(np.abs(times_ns - ts[lo]), np.abs(ts[hi] - times_ns))
        span = (ts[hi] - ts[lo]).astype(np.float64)
        w = np.where(span > 0, (times_ns - ts[lo]) / np.where(span > 0, span, 1.0), 0.0)
        w = np.clip(w, 0.0, 1.0)[:, None]
        q_lo, q_hi = quat[lo], quat[hi]
        q_hi = np.where(np.sum(q_lo * q_hi, axis=1, keepdims=True) < 0, -q_hi, q_hi)
        q = (1 - w) * q_lo + w * q_hi
        return _matrices((1 - w) * xyz[lo] + w * xyz[hi], q), gap <= max_dt_ns


def _matrices(xyz: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """``(M, 4, 4)`` homogeneous transforms from translations and ``(x, y, z, w)``
    quaternions (normalised here)."""
    x, y, z, w = (quat / np.linalg.norm(quat, axis=1, keepdims=True)).T
    m = np.zeros((len(xyz), 4, 4))
    m[:, 0, :3] = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], 1)
    m[:, 1, :3] = np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], 1)
    m[:, 2, :3] = np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], 1)
    m[:, :3, 3] = xyz
    m[:, 3, 3] = 1.0
    return m


def _chain(links: dict[tuple[str, str], _Link], top: str, bottom: str) -> list[_Link]:
    """The links from frame ``top`` down to ``bottom`` (tf's tree: one parent per frame)."""
    parent: dict[str, str] = {}
    for p, c in links:
        if c in parent and parent[c] != p:
            raise BagError(f"tf: frame {c} has two parents, {parent[c]} and {p}")
        parent[c] = p
    path = [bottom]
    while path[-1] != top:
        up = parent.get(path[-1])
        if up is None or up in path:
            frames = ", ".join(sorted({f for pair in links for f in pair})) or "none"
            raise BagError(
                f"tf has no chain from {top} (--odom-frame) to {bottom} (--base-frame); "
                f"its frames: {frames}"
            )
        path.append(up)
    path.reverse()
    return [links[(a, b)] for a, b in itertools.pairwise(path)]


def move_between(a: SE2, b: SE2, robot: RobotConfig | None = None) -> str:
    """The history action from pose ``a`` to ``b`` of a robot that moves freely: the larger
    of the translation in steps (``robot.step_m``) and the rotation in turns
    (``robot.turn_deg``) names it; ``""`` when it stood still (under 1 mm and 0.1°)."""
    r = robot or RobotConfig()
    rel = a.inverse() @ b
    dist = math.hypot(rel.x_m, rel.y_m)
    if dist < 1e-3 and abs(rel.yaw_rad) < math.radians(0.1):
        return ""
    if dist / r.step_m >= abs(rel.yaw_rad) / math.radians(r.turn_deg):
        if abs(rel.x_m) >= abs(rel.y_m):
            return "move_forward" if rel.x_m > 0 else "move_backward"
        return "move_left" if rel.y_m > 0 else "move_right"
    return "turn_left" if rel.yaw_rad > 0 else "turn_right"


# ---------------------------------------------------------------------- images
def _where(topic: str, k: int) -> str:
    return f"topic {topic}: message {k}"


def _pixels(msg: Any, where: str, channels: int, itemsize: int) -> np.ndarray:
    """The ``(height, width * channels * itemsize)`` bytes of a ``sensor_msgs/Image``
    (rows may be padded to ``step``)."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = (
        np.frombuffer(bytes(msg.data), dtype=np.uint8)
        if not isinstance(msg.data, np.ndarray)
        else msg.data
    )
    if h < 1 or w < 1 or step < w * channels * itemsize or len(data) != h * step:
        raise BagError(f"{where} is corrupt: {len(data)} bytes of data for {w}×{h} px, step {step}")
    return data.reshape(h, step)[:, : w * channels * itemsize]


def _colour(msg: Any, msgtype: str, where: str) -> np.ndarray:
    if msgtype == COMPRESSED:
        fmt = str(msg.format).lower()
        if "compresseddepth" in fmt or not any(k in fmt for k in ("jpeg", "jpg", "png")):
            raise BagError(f"{where}: unknown compressed format {msg.format!r} (known: jpeg, png)")
        try:
            with Image.open(io.BytesIO(bytes(msg.data))) as im:
                if im.format not in ("JPEG", "PNG"):
                    raise BagError(f"{where}: compressed data is {im.format}, not JPEG or PNG")
                return np.asarray(im.convert("RGB"))
        except (OSError, ValueError, struct.error) as exc:
            raise BagError(f"{where} is corrupt: not a readable image ({exc})") from None
    enc = str(msg.encoding)
    if enc not in COLOUR_ENCODINGS:
        raise BagError(
            f"{where}: unknown colour encoding {enc!r} (known: {', '.join(COLOUR_ENCODINGS)})"
        )
    rgb = _pixels(msg, where, 3, 1).reshape(int(msg.height), int(msg.width), 3)
    return np.ascontiguousarray(rgb[:, :, ::-1] if enc == "bgr8" else rgb)


def _depth(msg: Any, where: str) -> np.ndarray:
    enc = str(msg.encoding)
    if enc not in DEPTH_ENCODINGS:
        raise BagError(
            f"{where}: unknown depth encoding {enc!r} (known: {', '.join(DEPTH_ENCODINGS)})"
        )
    order = ">" if msg.is_bigendian else "<"
    dtype = np.dtype(order + ("u2" if enc == "16UC1" else "f4"))
    raw = np.ascontiguousarray(_pixels(msg, where, 1, dtype.itemsize))
    values = raw.view(dtype).reshape(int(msg.height), int(msg.width))
    if enc == "16UC1":
        return values.astype(np.float32) / 1000.0
    d = values.astype(np.float32)
    d[~np.isfinite(d)] = 0.0  # REP 117: NaN no measurement, +inf too far, -inf too close
    if np.any(d < 0):
        raise BagError(f"{where}: depth has negative values (32FC1 is metres, 0 = no return)")
    return d


def _check_encoding(msg: Any, msgtype: str, where: str, depth: bool) -> tuple[int, int] | None:
    """Refuse an unknown encoding before any image is decoded; the raw size, if known."""
    if msgtype == COMPRESSED:
        return None
    known = DEPTH_ENCODINGS if depth else COLOUR_ENCODINGS
    if str(msg.encoding) not in known:
        what = "depth" if depth else "colour"
        raise BagError(
            f"{where}: unknown {what} encoding {str(msg.encoding)!r} (known: {', '.join(known)})"
        )
    return int(msg.width), int(msg.height)


# ---------------------------------------------------------------------- import
def _camera_info(reader: Any, bag: Path, cfg: BagImportConfig) -> tuple[int, int, np.ndarray]:
    conns = _connections(reader, bag, cfg.camera_info_topic, "--camera-info-topic", (CAMERA_INFO,))
    for _, k, _, msg in _messages(reader, bag, conns):
        kmat = getattr(msg, "k", None)
        kmat = getattr(msg, "K", None) if kmat is None else kmat
        k9 = np.asarray(kmat, dtype=np.float64).ravel()
        if len(k9) != 9:
            raise BagError(f"{_where(cfg.camera_info_topic, k)} is corrupt: K has {len(k9)} values")
        return int(msg.width), int(msg.height), k9
    raise BagError(f"topic {cfg.camera_info_topic} (--camera-info-topic) has no messages")


def _hfov(
    cfg: BagImportConfig,
    info: tuple[int, int, np.ndarray] | None,
    size: tuple[int, int],
    notes: list[str],
) -> float:
    if info is None:
        assert cfg.hfov_deg is not None
        return cfg.hfov_deg
    w_info, h_info, k9 = info
    fx, fy, cx, cy = k9[0], k9[4], k9[2], k9[5]
    where = f"topic {cfg.camera_info_topic} (--camera-info-topic)"
    if w_info < 1 or h_info < 1 or not (math.isfinite(fx) and fx > 0):
        raise BagError(
            f"{where}: no calibration (width {w_info}, height {h_info}, fx {fx}); give --hfov-deg"
        )
    w, h = size
    if abs(w_info / h_info - w / h) > 0.01 * (w / h):
        raise BagError(
            f"{where} is for {w_info}×{h_info} px, the colour images are {w}×{h} px: "
            "not the same camera (or give --hfov-deg)"
        )
    # The history's pinhole has square pixels and a centred principal point.
    if not math.isfinite(fy) or abs(fy - fx) > 0.02 * fx:
        notes.append(f"fx {fx:.1f} and fy {fy:.1f} differ: the history's camera uses fx")
    if abs(cx - w_info / 2) > 0.05 * w_info or abs(cy - h_info / 2) > 0.05 * h_info:
        notes.append(
            f"principal point ({cx:.1f}, {cy:.1f}) is off the image centre; the history's "
            "camera takes it centred"
        )
    return math.degrees(2 * math.atan(w_info / (2 * fx)))


def _pose_links(reader: Any, bag: Path, cfg: BagImportConfig) -> list[_Link]:
    """The chain whose product is the base frame's pose in the odometry frame."""
    if not cfg.use_tf:
        conns = _connections(reader, bag, cfg.odom_topic, "--odom-topic", (ODOMETRY,))
        link = _Link()
        for _, k, t_ns, msg in _messages(reader, bag, conns):
            p = msg.pose.pose
            link.add(_stamp_ns(msg, t_ns), p.position, p.orientation, _where(cfg.odom_topic, k))
        return [link]
    conns = _connections(reader, bag, TF_TOPIC, "--tf", (TF_MESSAGE,))
    if TF_STATIC_TOPIC in reader.topics:
        conns += _connections(reader, bag, TF_STATIC_TOPIC, "--tf", (TF_MESSAGE,))
    links: dict[tuple[str, str], _Link] = {}
    for conn, k, t_ns, msg in _messages(reader, bag, conns):
        static = conn.topic == TF_STATIC_TOPIC
        for tr in msg.transforms:
            key = (str(tr.header.frame_id).strip("/"), str(tr.child_frame_id).strip("/"))
            link = links.setdefault(key, _Link(static=static))
            link.static = link.static and static
            where = f"{_where(conn.topic, k)} ({key[0]} → {key[1]})"
            link.add(_stamp_ns(tr, t_ns), tr.transform.translation, tr.transform.rotation, where)
    return _chain(links, cfg.odom_frame.strip("/"), cfg.base_frame.strip("/"))


def _nearest(sorted_ns: np.ndarray, times_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest of ``sorted_ns`` to each of ``times_ns`` and its distance [ns]."""
    k = np.searchsorted(sorted_ns, times_ns)
    lo, hi = np.clip(k - 1, 0, len(sorted_ns) - 1), np.clip(k, 0, len(sorted_ns) - 1)
    d_lo, d_hi = np.abs(times_ns - sorted_ns[lo]), np.abs(sorted_ns[hi] - times_ns)
    return np.where(d_lo <= d_hi, lo, hi), np.minimum(d_lo, d_hi)


def import_bag(
    bag: str | os.PathLike[str], out: str | os.PathLike[str], config: BagImportConfig | None = None
) -> BagImport:
    """Turn ``bag`` into the new history folder ``out`` (see the module's docstring)."""
    bag, out = Path(bag), Path(out)
    cfg = config or BagImportConfig()
    if out.exists():
        raise BagError(f"{out} exists already; choose a new folder")
    reader = _open(bag)
    try:
        return _import(reader, bag, out, cfg)
    finally:
        reader.close()


def _import(reader: Any, bag: Path, out: Path, cfg: BagImportConfig) -> BagImport:
    rgb_conns = _connections(reader, bag, cfg.rgb_topic, "--rgb-topic", (IMAGE, COMPRESSED))
    depth_conns = _connections(reader, bag, cfg.depth_topic, "--depth-topic", (IMAGE,))
    info = _camera_info(reader, bag, cfg) if cfg.hfov_deg is None else None
    links = _pose_links(reader, bag, cfg)

    # First pass: stamps only (and every encoding checked), so that only the paired
    # images are decoded and held.
    stamps: dict[str, list[int]] = {cfg.rgb_topic: [], cfg.depth_topic: []}
    sizes: dict[str, tuple[int, int]] = {}
    for conn, k, t_ns, msg in _messages(reader, bag, rgb_conns + depth_conns):
        is_depth = conn.topic == cfg.depth_topic
        stamps[conn.topic].append(_stamp_ns(msg, t_ns))
        size = _check_encoding(msg, conn.msgtype, _where(conn.topic, k), is_depth)
        if size is not None:
            first = sizes.setdefault(conn.topic, size)
            if size != first:
                raise BagError(
                    f"{_where(conn.topic, k)} is {size[0]}×{size[1]} px, the topic's first "
                    f"{first[0]}×{first[1]} px"
                )
    if cfg.rgb_topic in sizes and sizes[cfg.rgb_topic] != sizes[cfg.depth_topic]:
        (cw, ch), (dw, dh) = sizes[cfg.rgb_topic], sizes[cfg.depth_topic]
        raise BagError(
            f"depth on {cfg.depth_topic} is {dw}×{dh} px, colour on {cfg.rgb_topic} {cw}×{ch} "
            "px: record depth aligned to colour (e.g. /camera/aligned_depth_to_color/image_raw)"
        )

    # Pairing, on the colour images in time order.
    c_ns = np.array(stamps[cfg.rgb_topic], dtype=np.int64)
    d_ns = np.array(stamps[cfg.depth_topic], dtype=np.int64)
    c_order = np.argsort(c_ns, kind="stable")
    d_order = np.argsort(d_ns, kind="stable")
    max_dt = int(round(cfg.max_dt_s * 1e9))
    d_near, d_gap = _nearest(d_ns[d_order], c_ns[c_order])
    has_depth = d_gap <= max_dt
    if not has_depth.any():
        raise BagError(
            f"no colour image on {cfg.rgb_topic} has a depth image on {cfg.depth_topic} within "
            f"--max-dt-s {cfg.max_dt_s} (nearest: {d_gap.min() / 1e9:.3f} s): the streams are "
            "not synchronised"
        )
    mats = np.broadcast_to(np.eye(4), (len(c_ns), 4, 4)).copy()
    has_pose = np.ones(len(c_ns), dtype=bool)
    for link in links:  # from the odometry frame down to the base
        step, ok = link.at(c_ns[c_order], max_dt)
        mats = mats @ step
        has_pose &= ok
    pose_src = f"tf {cfg.odom_frame} → {cfg.base_frame}" if cfg.use_tf else cfg.odom_topic
    if not (has_depth & has_pose).any():
        raise BagError(
            f"no colour image on {cfg.rgb_topic} with its depth has a pose ({pose_src}) within "
            f"--max-dt-s {cfg.max_dt_s}: the streams are not synchronised"
        )
    keep: list[int] = []  # positions in time order
    duplicates = 0
    paired = np.flatnonzero(has_depth & has_pose)
    # The table's times are whole milliseconds from the first view, and must increase.
    ms = (c_ns[c_order[paired]] - c_ns[c_order[paired[0]]] + 500_000) // 1_000_000
    last_ms = -1
    for pos, t_ms in zip(paired.tolist(), ms.tolist()):
        if t_ms <= last_ms:
            duplicates += 1
            continue
        keep.append(pos)
        last_ms = t_ms
    want_rgb = {int(c_order[pos]): view for view, pos in enumerate(keep)}  # ordinal → view
    want_depth: dict[int, list[int]] = {}  # one depth image may serve several views
    for view, pos in enumerate(keep):
        want_depth.setdefault(int(d_order[d_near[pos]]), []).append(view)

    # Second pass: decode the paired images.
    rgb: list[np.ndarray | None] = [None] * len(keep)
    dep: list[np.ndarray | None] = [None] * len(keep)
    for conn, k, _, msg in _messages(reader, bag, rgb_conns + depth_conns):
        where = _where(conn.topic, k)
        if conn.topic == cfg.depth_topic:
            if k in want_depth:
                image = _depth(msg, where)
                for view in want_depth[k]:
                    dep[view] = image
        elif k in want_rgb:
            rgb[want_rgb[k]] = _colour(msg, conn.msgtype, where)
    shapes = {a.shape for a in rgb if a is not None}
    if len(shapes) != 1:
        raise BagError(f"the images on {cfg.rgb_topic} have different sizes: {sorted(shapes)}")
    rgb_a = np.stack([a for a in rgb if a is not None])
    h, w = rgb_a.shape[1:3]
    for d in dep:
        if d is None or d.shape != (h, w):
            got = "none" if d is None else f"{d.shape[1]}×{d.shape[0]} px"
            raise BagError(
                f"depth on {cfg.depth_topic} is {got}, colour on {cfg.rgb_topic} {w}×{h} px: "
                "record depth aligned to colour"
            )
    depth_a = np.stack([d for d in dep if d is not None])

    notes: list[str] = []
    cam = CameraConfig(
        width_px=int(w),
        height_px=int(h),
        hfov_deg=_hfov(cfg, info, (int(w), int(h)), notes),
        height_m=cfg.camera_height_m,
        pitch_deg=cfg.camera_pitch_deg,
    )
    odom = [SE2(float(a[0, 3]), float(a[1, 3]), math.atan2(a[1, 0], a[0, 0])) for a in mats[keep]]
    origin = odom[0].inverse()
    own = [origin @ p for p in odom]
    poses = np.array([p.as_tuple() for p in own])
    times_ns = c_ns[c_order[keep]]
    times = ((times_ns - times_ns[0] + 500_000) // 1_000_000) / 1000.0
    actions = [""] + [move_between(a, b) for a, b in itertools.pairwise(own)]
    write_history(out, poses, rgb_a, depth_a, cam, times_s=times, actions=actions)
    return BagImport(
        out=out,
        views=len(keep),
        camera=cam,
        colour_messages=len(c_ns),
        without_depth=int((~has_depth).sum()),
        without_pose=int((has_depth & ~has_pose).sum()),
        duplicates=duplicates,
        start_stamp_s=float(times_ns[0]) / 1e9,
        duration_s=float(times[-1]),
        path_m=float(np.hypot(*np.diff(poses[:, :2], axis=0).T).sum()),
        notes=notes,
    )
