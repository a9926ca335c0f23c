"""Robot bags in (``connav history import-bag``): small ROS 1 and ROS 2 bags written here with
rosbags' own writers, imported, checked against what was written and by ``history check``;
every bad bag refused with one line naming the topic, message or option, and nothing
written; and an imported drive of house 0 serving a proxy and a ``proposed`` episode."""

from __future__ import annotations

import inspect
import io
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from typer.testing import CliRunner, Result

from connav.cli import app
from connav.config import RobotConfig
from connav.data.bags import BagError, BagImportConfig, _Link, import_bag, move_between
from connav.data.history import load_history
from connav.geometry import SE2

runner = CliRunner()
TS = {1: get_typestore(Stores.ROS1_NOETIC), 2: get_typestore(Stores.ROS2_HUMBLE)}
# rosbags' Noetic store leaves out tf2_msgs: its definition, as a ROS 1 bag embeds it.
TS[1].register(
    get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
)
RGB, DEPTH, INFO = (
    "/camera/color/image_raw",
    "/camera/aligned_depth_to_color/image_raw",
    "/camera/color/camera_info",
)
T0_NS = 1_700_000_000_000_000_000  # a wall-clock start, as a robot's bag has
FX = 20.0  # 32 px wide: hfov = 2 atan(16 / 20) = 77.32°
W, H = 32, 24


def run(*args: Any) -> Result:
    return runner.invoke(app, [str(a) for a in args])


def assert_error(result: Result, *fragments: str, out: Path) -> None:
    """Exit 1, one stderr line ``error: ...`` with every fragment, and nothing written."""
    assert result.exit_code == 1, (result.output, result.exception)
    assert isinstance(result.exception, SystemExit), result.exception
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for frag in fragments:
        assert frag in lines[0], (frag, lines[0])
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith("." + out.name)]


# --------------------------------------------------------------------------- writing bags
def _t(ts: Any, name: str) -> Any:
    return ts.types[name]


def _header(ts: Any, t_ns: int, frame: str) -> Any:
    stamp = _t(ts, "builtin_interfaces/msg/Time")(sec=t_ns // 10**9, nanosec=t_ns % 10**9)
    cls = _t(ts, "std_msgs/msg/Header")
    if "seq" in cls.__dataclass_fields__:  # ROS 1
        return cls(seq=0, stamp=stamp, frame_id=frame)
    return cls(stamp=stamp, frame_id=frame)


def _quat(ts: Any, yaw: float) -> Any:
    return _t(ts, "geometry_msgs/msg/Quaternion")(
        x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)
    )


def _vec(ts: Any, name: str, x: float, y: float, z: float) -> Any:
    return _t(ts, name)(x=x, y=y, z=z)


def image_msg(ts: Any, t_ns: int, a: np.ndarray, encoding: str) -> Any:
    h, w = a.shape[:2]
    raw = np.ascontiguousarray(a).tobytes()
    return _t(ts, "sensor_msgs/msg/Image")(
        header=_header(ts, t_ns, "camera"),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=len(raw) // h,
        data=np.frombuffer(raw, dtype=np.uint8),
    )


def compressed_msg(ts: Any, t_ns: int, rgb: np.ndarray, fmt: str) -> Any:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format=fmt.upper(), **({"quality": 95} if fmt == "jpeg" else {}))
    return _t(ts, "sensor_msgs/msg/CompressedImage")(
        header=_header(ts, t_ns, "camera"),
        format=fmt,
        data=np.frombuffer(buf.getvalue(), dtype=np.uint8),
    )


def info_msg(ts: Any, t_ns: int, w: int, h: int, fx: float) -> Any:
    cls = _t(ts, "sensor_msgs/msg/CameraInfo")
    k = np.array([fx, 0, w / 2, 0, fx, h / 2, 0, 0, 1], dtype=np.float64)
    p = np.array([fx, 0, w / 2, 0, 0, fx, h / 2, 0, 0, 0, 1, 0], dtype=np.float64)
    roi = _t(ts, "sensor_msgs/msg/RegionOfInterest")(
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    arrays = {"d": np.zeros(5), "k": k, "r": np.eye(3).ravel(), "p": p}
    if "K" in cls.__dataclass_fields__:  # ROS 1 spells them in capitals
        arrays = {n.upper(): v for n, v in arrays.items()}
    return cls(
        header=_header(ts, t_ns, "camera"),
        height=h,
        width=w,
        distortion_model="plumb_bob",
        binning_x=0,
        binning_y=0,
        roi=roi,
        **arrays,
    )


def odom_msg(ts: Any, t_ns: int, pose: SE2) -> Any:
    g = "geometry_msgs/msg/"
    pose_msg = _t(ts, g + "Pose")(
        position=_vec(ts, g + "Point", pose.x_m, pose.y_m, 0.0),
        orientation=_quat(ts, pose.yaw_rad),
    )
    twist = _t(ts, g + "Twist")(
        linear=_vec(ts, g + "Vector3", 0, 0, 0), angular=_vec(ts, g + "Vector3", 0, 0, 0)
    )
    return _t(ts, "nav_msgs/msg/Odometry")(
        header=_header(ts, t_ns, "odom"),
        child_frame_id="base_link",
        pose=_t(ts, g + "PoseWithCovariance")(pose=pose_msg, covariance=np.zeros(36)),
        twist=_t(ts, g + "TwistWithCovariance")(twist=twist, covariance=np.zeros(36)),
    )


def tf_msg(ts: Any, t_ns: int, parent: str, child: str, pose: SE2, z: float = 0.0) -> Any:
    g = "geometry_msgs/msg/"
    tr = _t(ts, g + "TransformStamped")(
        header=_header(ts, t_ns, parent),
        child_frame_id=child,
        transform=_t(ts, g + "Transform")(
            translation=_vec(ts, g + "Vector3", pose.x_m, pose.y_m, z),
            rotation=_quat(ts, pose.yaw_rad),
        ),
    )
    return _t(ts, "tf2_msgs/msg/TFMessage")(transforms=[tr])


Message = tuple[str, str, int, Any]  # topic, type, bag time [ns], message (or raw bytes)


def write_bag(path: Path, ros: int, messages: list[Message], storage: str = "sqlite3") -> Path:
    """A bag of ``messages`` (bytes are written as they are: a corrupt message)."""
    ts = TS[ros]
    ser = ts.serialize_ros1 if ros == 1 else ts.serialize_cdr
    if ros == 1:
        writer: Any = Writer1(path)
    else:
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=8, storage_plugin=plugin)
    with writer:
        conns: dict[str, Any] = {}
        for topic, msgtype, t_ns, msg in sorted(messages, key=lambda m: m[2]):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            data = msg if isinstance(msg, bytes) else bytes(ser(msg, msgtype))
            writer.write(conns[topic], t_ns, data)
    return path


@dataclass
class Drive:
    """A synthetic drive: world poses, colour and depth per frame, at 5 Hz."""

    poses: list[SE2]
    rgb: np.ndarray
    depth_m: np.ndarray
    stamps: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.stamps:
            self.stamps = [T0_NS + i * 200_000_000 for i in range(len(self.poses))]


def synthetic_drive(n: int = 6) -> Drive:
    rng = np.random.default_rng(0)
    poses = [SE2(2.0, -1.0, 0.3)]
    for _ in range(n - 1):
        poses.append(poses[-1] @ SE2(0.25, 0.0, 0.2))  # forward, turning left a little
    rgb = rng.integers(0, 256, size=(n, H, W, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 6.0, size=(n, H, W)).astype(np.float32)
    return Drive(poses, rgb, depth)


# The bag's odometry frame is not the history's: the robot started somewhere in it.
ODOM_FROM_WORLD = SE2(-3.0, 5.0, 1.1)


@dataclass(frozen=True)
class Spec:
    """How a drive goes into a bag."""

    ros: int = 1
    storage: str = "sqlite3"
    colour: str = "rgb8"  # rgb8 | bgr8 | png | jpeg
    depth: str = "16UC1"  # 16UC1 | 32FC1
    poses: str = "odom"  # odom | tf
    depth_offset_ns: int = 20_000_000  # depth 20 ms after colour, inside the 50 ms default
    odom_offset_ns: int = 0
    corrupt: int | None = None  # the colour message whose bytes are cut short
    colour_encoding: str | None = None  # override the raw colour encoding
    depth_encoding: str | None = None


def drive_messages(d: Drive, s: Spec) -> list[Message]:
    ts = TS[s.ros]
    msgs: list[Message] = []
    odom = [ODOM_FROM_WORLD @ p for p in d.poses]
    for i, t in enumerate(d.stamps):
        rgb = d.rgb[i]
        if s.colour in ("png", "jpeg"):
            cmsg: Any = compressed_msg(ts, t, rgb, s.colour)
            ctype = "sensor_msgs/msg/CompressedImage"
        else:
            a = rgb[:, :, ::-1] if s.colour == "bgr8" else rgb
            cmsg = image_msg(ts, t, a, s.colour_encoding or s.colour)
            ctype = "sensor_msgs/msg/Image"
        if s.corrupt == i:
            ser = ts.serialize_ros1 if s.ros == 1 else ts.serialize_cdr
            cmsg = bytes(ser(cmsg, ctype))[:40]
        msgs.append((RGB, ctype, t + 1000, cmsg))
        dep = d.depth_m[i]
        if s.depth == "16UC1":
            darr: np.ndarray = np.round(dep * 1000).astype("<u2")
        else:
            darr = dep.astype("<f4").copy()
            darr[0, 0] = np.nan  # REP 117: no measurement
        td = t + s.depth_offset_ns
        msgs.append(
            (
                DEPTH,
                "sensor_msgs/msg/Image",
                td,
                image_msg(ts, td, darr, s.depth_encoding or s.depth),
            )
        )
        to = t + s.odom_offset_ns
        if s.poses == "odom":
            msgs.append((("/odom"), "nav_msgs/msg/Odometry", to, odom_msg(ts, to, odom[i])))
        else:
            # base_footprint is 0.1 m behind base_link: the chain composes two links.
            foot = odom[i] @ SE2(-0.1, 0.0, 0.0)
            msgs.append(
                (
                    "/tf",
                    "tf2_msgs/msg/TFMessage",
                    to,
                    tf_msg(ts, to, "odom", "base_footprint", foot),
                )
            )
    msgs.append(
        (INFO, "sensor_msgs/msg/CameraInfo", d.stamps[0], info_msg(ts, d.stamps[0], W, H, FX))
    )
    if s.poses == "tf":
        static = tf_msg(ts, d.stamps[0], "base_footprint", "base_link", SE2(0.1, 0.0, 0.0), 0.2)
        msgs.append(("/tf_static", "tf2_msgs/msg/TFMessage", d.stamps[0], static))
    return msgs


def bag_path(tmp_path: Path, s: Spec) -> Path:
    return tmp_path / ("drive.bag" if s.ros == 1 else "drive")


def make_bag(tmp_path: Path, s: Spec, d: Drive | None = None) -> Path:
    d = d or synthetic_drive()
    return write_bag(bag_path(tmp_path, s), s.ros, drive_messages(d, s), s.storage)


def expected_own(d: Drive) -> np.ndarray:
    first = d.poses[0].inverse()
    return np.array([(first @ p).as_tuple() for p in d.poses])


# --------------------------------------------------------------------------- round trips
SPECS = [
    Spec(ros=1, colour="rgb8", depth="16UC1", poses="odom"),
    Spec(ros=1, colour="bgr8", depth="32FC1", poses="tf"),
    Spec(ros=2, colour="png", depth="32FC1", poses="odom"),
    Spec(ros=2, storage="mcap", colour="jpeg", depth="16UC1", poses="tf"),
]


@pytest.mark.parametrize(
    "spec", SPECS, ids=lambda s: f"ros{s.ros}-{s.storage}-{s.colour}-{s.depth}-{s.poses}"
)
def test_a_bag_imports_to_the_history_it_holds(tmp_path: Path, spec: Spec) -> None:
    d = synthetic_drive()
    bag = make_bag(tmp_path, spec, d)
    out = tmp_path / "hist"
    args = ["--tf"] if spec.poses == "tf" else []
    r = run("history", "import-bag", bag, "--out", out, *args)
    assert r.exit_code == 0, (r.output, r.exception)
    summary = json.loads(r.stdout)
    assert summary["views"] == 6 and summary["without_depth"] == summary["without_pose"] == 0
    assert summary["camera_px"] == [W, H]
    assert summary["start_stamp_s"] == pytest.approx(T0_NS / 1e9)  # header stamps, not bag time

    h = load_history(out)
    assert len(h) == 6
    np.testing.assert_allclose(h.poses, expected_own(d), atol=2e-4)
    np.testing.assert_allclose(h.poses[0], 0.0, atol=1e-9)  # the first view is the origin
    np.testing.assert_allclose(h.times_s, np.arange(6) * 0.2, atol=1e-6)
    cam = json.loads((out / "camera.json").read_text())
    assert cam == {
        "width_px": W,
        "height_px": H,
        "hfov_deg": pytest.approx(math.degrees(2 * math.atan(W / 2 / FX))),
        "height_m": 0.75,
        "pitch_deg": -10.0,
    }
    if spec.colour == "jpeg":  # what the JPEG holds, decoded
        jpeg = [
            Image.open(io.BytesIO(bytes(compressed_msg(TS[2], 0, a, "jpeg").data))) for a in d.rgb
        ]
        np.testing.assert_array_equal(h.rgb, np.stack([np.asarray(j.convert("RGB")) for j in jpeg]))
    else:
        np.testing.assert_array_equal(h.rgb, d.rgb)  # bgr8 swapped back, PNG lossless
    assert h.depth_m is not None
    expect = d.depth_m.copy()
    if spec.depth == "32FC1":
        expect[:, 0, 0] = 0.0  # NaN: no return
    assert np.abs(h.depth_m - expect).max() <= 0.0005 + 1e-6
    assert h.actions[0] == "" and set(h.actions[1:]) <= {"move_forward", "turn_left"}

    check = run("history", "check", out)
    assert check.exit_code == 0, check.output
    assert json.loads(check.stdout)["views"] == 6


def test_options_set_the_camera_and_pairing(tmp_path: Path) -> None:
    d = synthetic_drive()
    # Depth 80 ms after colour: out of the default 50 ms, inside --max-dt-s 0.1.
    bag = make_bag(tmp_path, Spec(depth_offset_ns=80_000_000), d)
    out = tmp_path / "hist"
    cfg = BagImportConfig(max_dt_s=0.1, camera_height_m=0.3, camera_pitch_deg=0.0, hfov_deg=60.0)
    result = import_bag(bag, out, cfg)
    assert result.views == 6
    h = load_history(out)
    assert (h.camera.height_m, h.camera.pitch_deg, h.camera.hfov_deg) == (0.3, 0.0, 60.0)


def test_unpaired_colour_images_are_left_out_and_counted(tmp_path: Path) -> None:
    d = synthetic_drive()
    msgs = [m for m in drive_messages(d, Spec()) if not (m[0] == DEPTH and m[2] > d.stamps[4])]
    bag = write_bag(tmp_path / "d.bag", 1, msgs)
    result = import_bag(bag, tmp_path / "hist")
    assert (result.views, result.without_depth, result.colour_messages) == (4, 2, 6)
    np.testing.assert_allclose(
        load_history(tmp_path / "hist").poses, expected_own(d)[:4], atol=2e-4
    )


def test_poses_are_interpolated_between_samples() -> None:
    link = _Link()
    g = TS[2]
    vec, q = _vec(g, "geometry_msgs/msg/Vector3", 0, 0, 0), _quat(g, 0.0)
    link.add(0, vec, q, "here")
    link.add(100, _vec(g, "geometry_msgs/msg/Vector3", 1.0, 2.0, 0.0), _quat(g, 1.0), "here")
    m, ok = link.at(np.array([50, 100, 130, 170]), max_dt_ns=50)
    np.testing.assert_allclose(m[0, :2, 3], [0.5, 1.0])
    assert math.atan2(m[0, 1, 0], m[0, 0, 0]) == pytest.approx(0.5)  # nlerp's midpoint is exact
    np.testing.assert_allclose(m[2, :2, 3], [1.0, 2.0])  # never extrapolated
    assert ok.tolist() == [True, True, True, False]


def test_move_between_by_hand() -> None:
    a = SE2(1.0, 2.0, math.pi / 2)
    r = RobotConfig()
    assert move_between(a, a @ SE2(0.25, 0.01, 0.02)) == "move_forward"
    assert move_between(a, a @ SE2(-0.2, 0.0, 0.0)) == "move_backward"
    assert move_between(a, a @ SE2(0.0, -0.2, 0.0)) == "move_right"
    # A turn in place with odometry drift is a turn, not a move.
    assert move_between(a, a @ SE2(0.004, 0.0, math.radians(40))) == "turn_left"
    assert move_between(a, a @ SE2(0.0, 0.0, -0.3), r) == "turn_right"
    assert move_between(a, a @ SE2(0.0002, 0.0, 0.0)) == ""


def test_the_command_defaults_are_the_configs() -> None:
    from connav.cli.history import history_import_bag

    cfg = BagImportConfig()
    params = inspect.signature(history_import_bag).parameters
    for name in ("rgb_topic", "depth_topic", "camera_info_topic", "odom_topic", "odom_frame",
                 "base_frame", "max_dt_s", "camera_height_m", "camera_pitch_deg", "hfov_deg"):  # fmt: skip
        assert params[name].default == getattr(cfg, name), name
    assert params["tf"].default == cfg.use_tf


# --------------------------------------------------------------------------- bad bags
BadCase = tuple[Spec, list[str], tuple[str, ...]]
BAD: dict[str, BadCase] = {
    "missing rgb topic": (
        Spec(),
        ["--rgb-topic", "/nope"],
        ("topic /nope (--rgb-topic) is not in", RGB),
    ),
    "missing depth topic": (Spec(ros=2), ["--depth-topic", "/d"], ("topic /d (--depth-topic)",)),
    "missing odometry": (Spec(poses="tf"), [], ("topic /odom (--odom-topic) is not in",)),
    "missing tf": (Spec(), ["--tf"], ("topic /tf (--tf) is not in",)),
    "missing camera info": (
        Spec(),
        ["--camera-info-topic", "/ci"],
        ("topic /ci (--camera-info-topic)",),
    ),
    "topic of another type": (Spec(), ["--depth-topic", "/odom"], ("holds nav_msgs/msg/Odometry",)),
    "no tf chain": (
        Spec(poses="tf"),
        ["--tf", "--base-frame", "camera"],
        ("no chain from odom", "--base-frame"),
    ),
    "depth out of sync": (
        Spec(depth_offset_ns=700_000_000),
        [],
        ("not synchronised", DEPTH, "--max-dt-s 0.05"),
    ),
    "odometry out of sync": (
        Spec(odom_offset_ns=-3_000_000_000),
        [],
        ("not synchronised", "/odom"),
    ),
    "corrupt colour message": (Spec(corrupt=2), [], (f"topic {RGB}: message 2", "corrupt")),
    "corrupt ros2 message": (Spec(ros=2, corrupt=0), [], (f"topic {RGB}: message 0", "corrupt")),
    "unknown colour encoding": (
        Spec(colour_encoding="rgba8"),
        [],
        ("unknown colour encoding 'rgba8'", "rgb8, bgr8"),
    ),
    "unknown depth encoding": (
        Spec(depth_encoding="mono16"),
        [],
        ("unknown depth encoding 'mono16'", "16UC1, 32FC1"),
    ),
    "bad --max-dt-s": (Spec(), ["--max-dt-s", "0"], ("--max-dt-s",)),
    "bad --hfov-deg": (Spec(), ["--hfov-deg", "200"], ("--hfov-deg",)),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_a_bad_bag_is_refused_and_nothing_is_written(tmp_path: Path, case: str) -> None:
    spec, args, fragments = BAD[case]
    if spec.colour_encoding == "rgba8":  # four channels, so that only the name is wrong
        d = synthetic_drive()
        bag = bag_path(tmp_path, spec)
        msgs = drive_messages(d, replace(spec, colour_encoding=None))
        ts = TS[spec.ros]
        rgba = np.concatenate([d.rgb, np.full((*d.rgb.shape[:3], 1), 255, np.uint8)], axis=3)
        write_bag(bag, spec.ros, _swap_colour(msgs, ts, rgba, "rgba8"))
    else:
        bag = make_bag(tmp_path, spec)
    out = tmp_path / "hist"
    assert_error(run("history", "import-bag", bag, "--out", out, *args), *fragments, out=out)


def _swap_colour(msgs: list[Message], ts: Any, images: np.ndarray, encoding: str) -> list[Message]:
    out: list[Message] = []
    k = 0
    for m in msgs:
        if m[0] == RGB:
            out.append((RGB, m[1], m[2], image_msg(ts, m[2] - 1000, images[k], encoding)))
            k += 1
        else:
            out.append(m)
    return out


def test_depth_not_aligned_to_colour_is_refused(tmp_path: Path) -> None:
    d = synthetic_drive()
    small = replace(d, depth_m=d.depth_m[:, :12, :16].copy())
    bag = make_bag(tmp_path, Spec(), small)
    out = tmp_path / "hist"
    assert_error(
        run("history", "import-bag", bag, "--out", out), "16×12", "32×24", "aligned", out=out
    )


def test_bad_paths_are_refused(tmp_path: Path) -> None:
    out = tmp_path / "hist"
    assert_error(
        run("history", "import-bag", tmp_path / "none.bag", "--out", out), "does not exist", out=out
    )
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag at all")
    assert_error(
        run("history", "import-bag", junk, "--out", out), "not a readable ROS bag", out=out
    )
    (tmp_path / "folder").mkdir()
    assert_error(
        run("history", "import-bag", tmp_path / "folder", "--out", out), "metadata.yaml", out=out
    )
    db3 = tmp_path / "x.db3"
    db3.write_bytes(b"")
    assert_error(run("history", "import-bag", db3, "--out", out), "folder that holds it", out=out)


def test_an_existing_out_is_not_touched(tmp_path: Path) -> None:
    bag = make_bag(tmp_path, Spec())
    out = tmp_path / "hist"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    r = run("history", "import-bag", bag, "--out", out)
    assert r.exit_code == 1 and "exists already" in r.stderr
    assert [p.name for p in out.iterdir()] == ["mine.txt"]
    with pytest.raises(BagError, match="exists already"):
        import_bag(bag, out)


# --------------------------------------------------------------------------- a real house
@pytest.mark.slow
def test_an_imported_drive_serves_a_proxy_and_a_proposed_episode(
    tmp_path: Path, house, monkeypatch: pytest.MonkeyPatch
) -> None:  # type: ignore[no-untyped-def]
    """House 0's teacher drive of one episode, rendered at 224 px (the teacher's camera,
    ``TransferConfig``), recorded as a ROS 2 bag
    (odometry in a frame of its own, depth 32FC1), imported: its proxy answers as the
    proxy of the same drive held in memory, and a ``proposed`` episode runs on it."""
    from connav.eval.episode import EpisodeRunner, TransferConfig
    from connav.mapping.object_map import TEACHER_MAP_CONFIGS
    from connav.perception.cellhead import DEFAULT_HEAD
    from connav.transfer.proxy import StudentProxy

    PX = 224
    ep_runner = EpisodeRunner(house.scene, house.config)
    target = house.scene.targets[0].id
    episode = ep_runner.episode(target, "start", 0)
    memory = ep_runner.teacher_history(episode, PX)
    assert memory.depth_m is not None
    world = [SE2(*p) for p in episode.teacher_path]
    d = Drive(world, memory.rgb, memory.depth_m)
    ts = TS[2]
    msgs = drive_messages(d, Spec(ros=2, depth="32FC1"))
    msgs = [m for m in msgs if m[0] != INFO]
    fx = PX / 2 / math.tan(math.radians(memory.camera.hfov_deg) / 2)
    msgs.append((INFO, "sensor_msgs/msg/CameraInfo", T0_NS, info_msg(ts, T0_NS, PX, PX, fx)))
    bag = write_bag(tmp_path / "drive", 2, msgs)
    out = tmp_path / "hist"
    r = run("history", "import-bag", bag, "--out", out)
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["views"] == len(world)
    imported = load_history(out)
    assert imported.camera == replace(memory.camera, hfov_deg=imported.camera.hfov_deg)
    assert imported.camera.hfov_deg == pytest.approx(memory.camera.hfov_deg)
    np.testing.assert_allclose(imported.poses, memory.poses, atol=2e-4)

    matcher = ep_runner.matcher_for(DEFAULT_HEAD)
    cfg = TEACHER_MAP_CONFIGS[DEFAULT_HEAD]
    from_bag = StudentProxy(imported, matcher, map_config=cfg)
    in_memory = StudentProxy(memory, matcher, map_config=cfg)
    code = ep_runner.target_code(target)
    a, b = from_bag.object_map(code), in_memory.object_map(code)
    assert len(a.indices) > 0 and len(b.indices) > 0, (len(a.indices), len(b.indices))

    def best_xy(m: Any) -> np.ndarray:
        r_c = np.unravel_index(int(np.argmax(m.dense())), m.grid.shape)
        return m.grid.cell_to_world(np.array(r_c)[None])[0]

    assert np.hypot(*(best_xy(a) - best_xy(b))) <= 0.15

    # A proposed episode whose teacher is the imported history (the synthetic localiser's
    # truth is the episode's teacher frame, which the import reproduces).
    transfer = TransferConfig(teacher_camera_px=PX)
    reference = ep_runner.run(target, "start", "proposed", 0, transfer=transfer)
    monkeypatch.setattr(ep_runner, "proxy", lambda *_a, **_k: from_bag)
    res = ep_runner.run(target, "start", "proposed", 0, transfer=transfer)
    assert res.bytes_down > 0 and res.trace.localizations >= 1
    assert res.teacher_map_error_m is not None and reference.teacher_map_error_m is not None
    assert abs(res.teacher_map_error_m - reference.teacher_map_error_m) <= 0.15
