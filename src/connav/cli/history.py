"""The ``connav history`` commands (record, import from a ROS bag and check teacher
histories, train their localiser) and ``connav localizer-eval``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import numpy as np
import typer

from connav.cli.common import _fail, _load_world, app
from connav.errors import ConnavError

if TYPE_CHECKING:
    from connav.transfer.images import ImageEncoding

history_app = typer.Typer(
    no_args_is_help=True, help="Record, import (ROS bags) and check teacher histories."
)


@history_app.command("record")
def history_record(
    scene: Annotated[Path, typer.Option(help="Scene folder.")],
    out: Annotated[Path, typer.Option(help="New history folder to write.")],
    target: Annotated[
        int | None, typer.Option(help="The episode's target id (omit with --tour).")
    ] = None,
    scenario: Annotated[str, typer.Option(help="start | start_goal")] = "start",
    seed: Annotated[int, typer.Option(help="Episode (or tour) seed.")] = 0,
    tour: Annotated[bool, typer.Option(help="Record one tour of the house instead.")] = False,
    camera_px: Annotated[int, typer.Option(help="The teacher camera's side [px].")] = 224,
) -> None:
    """Record a teacher's history (views, depth, poses in its own frame) from the simulator."""
    import dataclasses

    from connav.data.episodes import make_episode
    from connav.data.history import record_history, write_history
    from connav.data.tour import teacher_tour

    try:
        if camera_px < 32:
            raise ConnavError(f"--camera-px must be at least 32, got {camera_px}")
        if out.exists():
            raise ConnavError(f"{out} exists already; choose a new folder")
        cfg, sc, renderer, nav = _load_world(scene)
        if tour:
            world = teacher_tour(nav, seed)
        else:
            if target is None:
                raise ConnavError("give --target ID (or --tour)")
            world = make_episode(sc, nav, renderer, target, scenario, seed, cfg).teacher_path
        cam = dataclasses.replace(cfg.camera, width_px=camera_px, height_px=camera_px)
        h = record_history(renderer, world, cam)
        write_history(out, h.poses, h.rgb, h.depth_m, cam)
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(f"wrote {out}: {len(h)} views at {camera_px} px")


@history_app.command("check")
def history_check(folder: Annotated[Path, typer.Argument(help="History folder.")]) -> None:
    """Validate a history folder (table, camera, every image); print a summary."""
    from connav.data.history import load_history

    try:
        h = load_history(folder)
        _ = h.rgb
        depth = h.depth_m
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(
        json.dumps(
            {
                "views": len(h),
                "camera_px": [h.camera.width_px, h.camera.height_px],
                "depth": depth is not None,
                "path_m": float(np.hypot(*np.diff(h.poses[:, :2], axis=0).T).sum()),
            }
        )
    )


@history_app.command("import-bag")
def history_import_bag(
    bag: Annotated[
        Path, typer.Argument(help="ROS 1 .bag file, or ROS 2 bag folder (metadata.yaml).")
    ],
    out: Annotated[Path, typer.Option(help="New history folder to write.")],
    rgb_topic: Annotated[
        str, typer.Option(help="Colour: sensor_msgs/Image (rgb8, bgr8) or CompressedImage.")
    ] = "/camera/color/image_raw",
    depth_topic: Annotated[
        str,
        typer.Option(help="Depth aligned to colour: sensor_msgs/Image, 16UC1 [mm] or 32FC1 [m]."),
    ] = "/camera/aligned_depth_to_color/image_raw",
    camera_info_topic: Annotated[
        str, typer.Option(help="sensor_msgs/CameraInfo of the colour camera (fx → hfov).")
    ] = "/camera/color/camera_info",
    odom_topic: Annotated[str, typer.Option(help="Poses: nav_msgs/Odometry.")] = "/odom",
    tf: Annotated[
        bool, typer.Option("--tf", help="Poses from /tf and /tf_static instead of --odom-topic.")
    ] = False,
    odom_frame: Annotated[str, typer.Option(help="--tf: the chain's top frame.")] = "odom",
    base_frame: Annotated[str, typer.Option(help="--tf: the robot's frame.")] = "base_link",
    max_dt_s: Annotated[
        float, typer.Option(help="Pair a colour image with depth and pose this close [s].")
    ] = 0.05,
    camera_height_m: Annotated[
        float, typer.Option(help="The camera's height above the base frame [m].")
    ] = 0.75,
    camera_pitch_deg: Annotated[
        float, typer.Option(help="The camera's pitch [deg] (negative looks down).")
    ] = -10.0,
    hfov_deg: Annotated[
        float | None,
        typer.Option(help="Horizontal FOV [deg] instead of reading --camera-info-topic."),
    ] = None,
) -> None:
    """Turn a robot's ROS bag into a history folder (views, depth, poses in its own frame)."""
    from connav.data.bags import BagImportConfig, import_bag

    try:
        cfg = BagImportConfig(
            rgb_topic=rgb_topic,
            depth_topic=depth_topic,
            camera_info_topic=camera_info_topic,
            odom_topic=odom_topic,
            use_tf=tf,
            odom_frame=odom_frame,
            base_frame=base_frame,
            max_dt_s=max_dt_s,
            camera_height_m=camera_height_m,
            camera_pitch_deg=camera_pitch_deg,
            hfov_deg=hfov_deg,
        )
        result = import_bag(bag, out, cfg)
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(json.dumps(result.summary()))


@history_app.command("localizer")
def history_localizer(
    folder: Annotated[Path, typer.Argument(help="History folder.")],
) -> None:
    """Train the learned localiser on a history (saved in FOLDER/.connav/, reused after)."""
    from connav.data.history import load_history
    from connav.transfer.localizers import learned_localizer

    try:
        loc = learned_localizer(load_history(folder))
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(json.dumps({"places": len(loc.places), **loc.classifier.meta}))


@app.command("localizer-eval")
def localizer_eval(
    scene: Annotated[Path, typer.Option(help="Scene folder.")],
    seed: Annotated[int, typer.Option(help="Tour seed.")] = 0,
    setting: Annotated[
        str, typer.Option(help="paper | fast (the classifier's training).")
    ] = "fast",
    min_inliers: Annotated[int, typer.Option(help="ORB/RANSAC inliers to accept a place.")] = 0,
    query_encoding: Annotated[
        list[str] | None,
        typer.Option(
            help="PX:QUALITY[:FORMAT] of the query images (FORMAT jpeg (default) or webp; "
            "repeat: one JSON line each, one training); without it, the rendered views."
        ),
    ] = None,
) -> None:
    """Accuracy, rejection rate and effective P^E of the learned localiser on a house."""
    from connav.eval.localizer_eval import evaluate_query_encodings
    from connav.perception.placenet import PLACENET_SETTINGS, OrbConfig
    from connav.world.scene import Scene

    try:
        if setting not in PLACENET_SETTINGS:
            raise ConnavError(
                f"unknown --setting {setting!r} (known: {', '.join(PLACENET_SETTINGS)})"
            )
        encodings: tuple[ImageEncoding | None, ...] = tuple(
            _encoding(e) for e in query_encoding or []
        ) or (None,)
        orb = OrbConfig(min_inliers=min_inliers) if min_inliers > 0 else None
        results = evaluate_query_encodings(
            Scene.load(scene), encodings, seed, PLACENET_SETTINGS[setting], orb
        )
    except (ConnavError, OSError) as exc:
        _fail(exc)
    for enc, (size, res) in zip(encodings, results):
        extra = {}
        if enc is not None:
            extra = {"query_px": enc.side_px, "quality": enc.quality, "format": enc.fmt}
            extra["query_bytes"] = size
        typer.echo(json.dumps({**extra, **res.as_dict()}))


def _encoding(text: str) -> ImageEncoding:
    """``PX:QUALITY[:FORMAT]`` → its encoding, refused with the option's name."""
    from connav.transfer.images import ImageEncoding, ImageError

    parts = text.split(":")
    try:
        if len(parts) not in (2, 3):
            raise ValueError
        px, quality = int(parts[0]), int(parts[1])
    except ValueError:
        raise ConnavError(
            f"--query-encoding must be PX:QUALITY[:FORMAT] (e.g. 128:75:webp), got {text!r}"
        ) from None
    try:
        return ImageEncoding(quality, px, parts[2] if len(parts) == 3 else "jpeg")
    except ImageError as exc:
        raise ConnavError(f"--query-encoding {text!r}: {exc}") from None
