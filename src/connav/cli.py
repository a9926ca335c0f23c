"""The ``connav`` command.

Bad input gives one line ``error: ...`` on stderr and exit status 1; nothing half-written.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import numpy as np
import typer

from connav.errors import ConnavError
from connav.geometry import SE2

if TYPE_CHECKING:
    from connav.config import WorldConfig
    from connav.world.navgrid import NavGrid
    from connav.world.render import Renderer
    from connav.world.scene import Scene

app = typer.Typer(
    add_completion=False, no_args_is_help=True, help=__doc__, pretty_exceptions_enable=False
)
scene_app = typer.Typer(no_args_is_help=True, help="Generate, import, render and draw scenes.")
app.add_typer(scene_app, name="scene")
episode_app = typer.Typer(no_args_is_help=True, help="Run object-navigation episodes.")
app.add_typer(episode_app, name="episode")
head_app = typer.Typer(no_args_is_help=True, help="Train and measure the per-cell target head.")
app.add_typer(head_app, name="head")
history_app = typer.Typer(no_args_is_help=True, help="Record and check teacher histories.")
app.add_typer(history_app, name="history")
proxy_app = typer.Typer(
    no_args_is_help=True, help="Serve a teacher's history to students over the network."
)
app.add_typer(proxy_app, name="proxy")


def parse_seeds(text: str) -> list[int]:
    """``"1000-1011"`` or ``"3,5,7"`` (or a mix) → a list of seeds."""
    seeds: list[int] = []
    try:
        for part in (p.strip() for p in text.split(",")):
            if "-" in part[1:]:
                a, b = part.split("-", 1) if not part.startswith("-") else (part, "")
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ValueError
                seeds.extend(range(lo, hi + 1))
            elif part:
                seeds.append(int(part))
    except ValueError:
        raise ConnavError(f"seeds must be like 1000-1011 or 1,2,3, got {text!r}") from None
    if not seeds:
        raise ConnavError(f"no seeds in {text!r}")
    return seeds


def parse_pose(text: str) -> SE2:
    """``X,Y,YAW`` in metres and radians; ``YAW`` may end in ``deg``."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise ConnavError(f"pose must be X,Y,YAW (metres, radians or e.g. 90deg), got {text!r}")
    try:
        x, y = float(parts[0]), float(parts[1])
        yaw_txt = parts[2].lower()
        yaw = math.radians(float(yaw_txt[:-3])) if yaw_txt.endswith("deg") else float(yaw_txt)
    except ValueError as exc:
        raise ConnavError(f"pose must be X,Y,YAW with numbers, got {text!r}") from exc
    if not all(math.isfinite(v) for v in (x, y, yaw)):
        raise ConnavError(f"pose must be finite, got {text!r}")
    return SE2(x, y, yaw)


def _fail(exc: Exception) -> None:
    typer.echo(f"error: {exc}", err=True)
    raise typer.Exit(code=1)


@scene_app.command("generate")
def scene_generate(
    seed: Annotated[int, typer.Option(help="House seed; the same seed gives the same files.")],
    out: Annotated[Path, typer.Option(help="Output folder for scene.glb + scene.json.")],
) -> None:
    """Write a procedural multi-room house with 100+ target objects."""
    from connav.world.houses import generate_house

    try:
        t0 = time.perf_counter()
        scene = generate_house(seed)
        scene.save(out)
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(
        f"wrote {out}/scene.glb + scene.json: {len(scene.rooms)} rooms, "
        f"{len(scene.targets)} targets ({time.perf_counter() - t0:.2f} s)"
    )


@scene_app.command("import")
def scene_import(
    mesh: Annotated[Path, typer.Argument(help="A .glb, .gltf, .obj or .ply mesh.")],
    objects: Annotated[Path, typer.Option(help="Objects JSON (up_axis, unit_m, objects).")],
    out: Annotated[Path, typer.Option(help="Output scene folder.")],
) -> None:
    """Import an external mesh (e.g. an HM3D house you own) with its objects."""
    from connav.world.scene import Scene

    try:
        scene = Scene.import_mesh(mesh, objects)
        scene.save(out)
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(f"wrote {out}: {len(scene.meshes)} meshes, {len(scene.objects)} objects")


def _load_world(scene_dir: Path) -> tuple[WorldConfig, Scene, Renderer, NavGrid]:
    from connav.config import WorldConfig
    from connav.world.navgrid import NavGrid
    from connav.world.render import Renderer
    from connav.world.scene import Scene

    cfg = WorldConfig()
    scene = Scene.load(scene_dir)
    renderer = Renderer(scene)
    nav = NavGrid.from_scene(scene, cfg.robot, cfg.map.resolution_m)
    return cfg, scene, renderer, nav


@scene_app.command("render")
def scene_render(
    scene_dir: Annotated[Path, typer.Argument(help="Scene folder.")],
    pose: Annotated[str, typer.Option(help="X,Y,YAW in the world frame [m, rad or 90deg].")],
    out: Annotated[Path, typer.Option(help="Output PNG.")],
    width: Annotated[int, typer.Option(help="Image width [px].")] = 128,
    height: Annotated[int, typer.Option(help="Image height [px].")] = 128,
    depth_out: Annotated[
        Path | None, typer.Option(help="Also write depth [mm] as 16-bit PNG.")
    ] = None,
) -> None:
    """Render the robot camera's RGB-D view at a pose."""
    import dataclasses

    from connav.fileio import atomic_write_many, png_bytes

    try:
        p = parse_pose(pose)
        if width <= 0 or height <= 0 or width > 4096 or height > 4096:
            raise ConnavError(f"image size must be 1..4096 px, got {width}x{height}")
        cfg, _, renderer, nav = _load_world(scene_dir)
        nav.check_inside(p)
        cam = dataclasses.replace(cfg.camera, width_px=width, height_px=height)
        view = renderer.render(p, cam)
        files = {out: png_bytes(view.rgb)}
        if depth_out is not None:
            mm = np.clip(view.depth_m * 1000.0 + 0.5, 0, 65535).astype(np.uint16)
            files[depth_out] = png_bytes(mm)
        for path in files:
            path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_many(files)  # both images, or neither
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(f"wrote {out}")


@scene_app.command("show")
def scene_show(
    scene_dir: Annotated[Path, typer.Argument(help="Scene folder.")],
    out: Annotated[Path, typer.Option(help="Output PNG of the bird's-eye map.")],
    gallery: Annotated[
        Path | None, typer.Option(help="Output PNG of the target gallery (default: beside).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the target images' viewpoints.")] = 0,
) -> None:
    """Draw the bird's-eye map (rooms, obstacles, numbered targets) and the target gallery."""
    from connav import viz
    from connav.world.targets import target_images

    try:
        cfg, scene, renderer, nav = _load_world(scene_dir)
        viz.save_figure(viz.birdseye_figure(scene, nav, renderer), out)
        targets = scene.targets
        _, images = target_images(targets, nav, renderer, seed, cfg.target_image)
        gpath = gallery or out.with_name(out.stem + "_targets.png")
        viz.save_figure(viz.gallery_figure([o.id for o in targets], images), gpath)
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(f"wrote {out} and {gpath}")


@app.command("retrieval")
def retrieval(
    scene_dir: Annotated[Path, typer.Argument(help="Scene folder.")],
    seed: Annotated[int, typer.Option(help="Seed of the viewpoints.")] = 0,
    size: Annotated[int, typer.Option(help="Target image side [px].")] = 224,
    gallery_size: Annotated[
        int | None, typer.Option(help="Gallery close-ups' side [px] (default: --size).")
    ] = None,
    similarity: Annotated[
        str, typer.Option(help="'head' (the shipped cell head) or 'cosine' (backbone).")
    ] = "head",
    weights: Annotated[Path | None, typer.Option(help="Head weights (default: shipped).")] = None,
) -> None:
    """Top-1/top-5 retrieval of each target image among close-ups taken 60–120° round."""
    import dataclasses

    from connav.eval.retrieval import evaluate_retrieval
    from connav.perception.backbones import DEFAULT_BACKBONE, make_backbone
    from connav.perception.cellhead import CellMatcher, load_cell_head

    try:
        if similarity not in ("head", "cosine"):
            raise ConnavError(f"unknown similarity {similarity!r} (known: head, cosine)")
        if min(size, gallery_size or size) < 16:
            raise ConnavError("--size and --gallery-size must be at least 16 px")
        cfg, scene, renderer, nav = _load_world(scene_dir)
        icfg = dataclasses.replace(cfg.target_image, width_px=size, height_px=size)
        backbone = make_backbone(DEFAULT_BACKBONE)
        res = evaluate_retrieval(
            scene,
            backbone,
            seed,
            cfg,
            icfg,
            nav=nav,
            renderer=renderer,
            control=True,
            matcher=CellMatcher(backbone, load_cell_head(weights))
            if similarity == "head"
            else None,
            gallery_px=gallery_size,
        )
    except (ConnavError, OSError) as exc:
        _fail(exc)
    row = {"backbone": DEFAULT_BACKBONE, "similarity": similarity, "size_px": size}
    typer.echo(json.dumps({**row, "gallery_px": gallery_size or size, **res.as_dict()}))


@head_app.command("train")
def head_train(
    out: Annotated[Path, typer.Option(help="Weights file to write (.pt; its record: .json).")],
    seeds: Annotated[str, typer.Option(help="Training house seeds.")] = "1000-1023",
    views: Annotated[int, typer.Option(help="Views rendered per house.")] = 300,
    variants: Annotated[int, typer.Option(help="Close-ups per target.")] = 6,
    steps: Annotated[int, typer.Option(help="Optimiser steps.")] = 3000,
    seed: Annotated[int, typer.Option(help="Training seed.")] = 0,
    cache: Annotated[Path, typer.Option(help="Folder caching each house's features.")] = Path(
        "out/head_cache"
    ),
    validate: Annotated[
        bool, typer.Option(help="Measure the validation house into the record.")
    ] = True,
) -> None:
    """Train the per-cell head on renders of generated houses and write its training record
    beside it (reproduces the shipped one with the defaults; never train on the seeds you
    evaluate)."""
    from connav.data.cellhead_data import SampleConfig
    from connav.eval.head_training import train_and_record
    from connav.perception.cellhead import TrainConfig

    try:
        seed_list = parse_seeds(seeds)
        if views < 1 or steps < 1 or variants < 1:
            raise ConnavError("--views, --variants and --steps must be at least 1")
        record = train_and_record(
            out,
            seed_list,
            SampleConfig(views=views, variants=variants),
            TrainConfig(steps=steps, seed=seed),
            cache,
            validate=validate,
            progress=lambda m: typer.echo(m, err=True),
        )
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(
        f"wrote {out} and {out.with_suffix('.json')}: {len(seed_list)} houses, {steps} steps "
        f"(samples {record['samples_s']:.0f} s, training {record['training_s']:.0f} s)"
    )
    if "validation" in record:
        typer.echo(json.dumps(record["validation"]))


@head_app.command("report")
def head_report_cmd(
    houses: Annotated[str, typer.Option(help="Generated house seeds, e.g. 0,3 or 0-2.")] = "0",
    targets: Annotated[int, typer.Option(help="First N targets for the maps (0: all).")] = 0,
    measures: Annotated[
        str, typer.Option(help="Comma-separated: episodes, tour, retrieval.")
    ] = "episodes,tour,retrieval",
    weights: Annotated[Path | None, typer.Option(help="Head weights (default: shipped).")] = None,
    seed: Annotated[int, typer.Option(help="Episode, tour and target-image seed.")] = 0,
    out: Annotated[Path | None, typer.Option(help="Also write the tables here (.md).")] = None,
) -> None:
    """The head's figures with the erased-object control, one command: maps of the
    per-episode teacher histories (both scenarios) and of a tour, and retrieval with 128 and
    224 px galleries. Prints one JSON line per row, then the markdown tables."""
    from connav.eval.head_report import check_measures, head_report, markdown_tables
    from connav.fileio import atomic_write_many
    from connav.perception.backbones import DEFAULT_BACKBONE, make_backbone
    from connav.perception.cellhead import CellMatcher, load_cell_head

    try:
        seed_list = parse_seeds(houses)
        chosen = [m.strip() for m in measures.split(",") if m.strip()]
        check_measures(chosen)
        if targets < 0:
            raise ConnavError("--targets must be 0 (all) or more")
        if out is not None and out.suffix != ".md":
            raise ConnavError(f"--out must be a markdown file (.md), got {out}")
        matcher = CellMatcher(make_backbone(DEFAULT_BACKBONE), load_cell_head(weights))
        rows = []
        for house in seed_list:
            for row in head_report(
                house, matcher, targets, chosen, seed, progress=lambda m: typer.echo(m, err=True)
            ):
                typer.echo(json.dumps(row))
                rows.append(row)
        tables = markdown_tables(rows)
        if out is not None:
            out.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_many({out: tables.encode()})
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(tables, nl=False)


@head_app.command("eval")
def head_eval(
    house: Annotated[int, typer.Option(help="Seed of the generated house to measure on.")] = 0,
    seed: Annotated[int, typer.Option(help="Episode and target-image seed.")] = 0,
    targets: Annotated[int, typer.Option(help="First N targets (0: all).")] = 0,
    camera_px: Annotated[int, typer.Option(help="Side of the trajectory's views [px].")] = 224,
    trajectory: Annotated[
        str, typer.Option(help="'tour' (one teacher tour) or 'episodes' (one drive each).")
    ] = "tour",
    weights: Annotated[Path | None, typer.Option(help="Head weights (default: shipped).")] = None,
    control: Annotated[bool, typer.Option(help="Also run the target-erased control.")] = True,
    scenario: Annotated[
        str, typer.Option(help="episodes: start | start_goal | both (one row each).")
    ] = "start",
) -> None:
    """Object-map figures (AUC, best cell within 1 m, erased control) on teacher trajectories."""
    import dataclasses

    from connav.config import WorldConfig
    from connav.eval.object_map_eval import evaluate_object_maps, evaluate_tour_maps
    from connav.perception.backbones import DEFAULT_BACKBONE, make_backbone
    from connav.perception.cellhead import CellMatcher, load_cell_head
    from connav.world.houses import generate_house

    try:
        if trajectory not in ("tour", "episodes"):
            raise ConnavError(f"unknown trajectory {trajectory!r} (known: tour, episodes)")
        scenarios = ["start", "start_goal"] if scenario == "both" else [scenario]
        if scenarios[0] not in ("start", "start_goal"):
            raise ConnavError(f"unknown scenario {scenario!r} (known: start, start_goal, both)")
        world = WorldConfig()
        world = dataclasses.replace(
            world,
            camera=dataclasses.replace(world.camera, width_px=camera_px, height_px=camera_px),
        )
        scene = generate_house(house, world)
        ids = [o.id for o in scene.targets][: targets or None]
        backbone = make_backbone(DEFAULT_BACKBONE)
        matcher = CellMatcher(backbone, load_cell_head(weights))
        row = {"house": house, "camera_px": camera_px, "trajectory": trajectory}
        if trajectory == "tour":
            for sc in evaluate_tour_maps(
                scene, matcher, seed, world, target_ids=ids, control=control
            ):
                typer.echo(json.dumps({**row, **sc.summary()}))
        else:
            for name in scenarios:
                for sc in evaluate_object_maps(
                    scene,
                    backbone,
                    seed,
                    world,
                    target_ids=ids,
                    control=control,
                    matcher=matcher,
                    scenario=name,
                ):
                    typer.echo(json.dumps({**row, "scenario": name, **sc.summary()}))
    except (ConnavError, OSError) as exc:
        _fail(exc)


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


@proxy_app.command("keygen")
def proxy_keygen(
    folder: Annotated[Path, typer.Argument(help="Folder for the key files.")],
    name: Annotated[str, typer.Option(help="The key's name: NAME.key and NAME.key_secret.")],
) -> None:
    """Write a CurveZMQ keypair: NAME.key (public, to hand out) and NAME.key_secret (keep)."""
    from connav.transfer.network import keygen

    try:
        public, secret = keygen(folder, name)
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(json.dumps({"public": str(public), "secret": str(secret)}))


@proxy_app.command("serve")
def proxy_serve(
    history: Annotated[Path, typer.Option(help="The teacher's history folder.")],
    bind: Annotated[
        str, typer.Option(help="tcp://HOST:PORT to listen on (port 0: a free one).")
    ] = "tcp://127.0.0.1:5555",
    key: Annotated[
        Path | None, typer.Option(help="CurveZMQ: this teacher's NAME.key_secret.")
    ] = None,
    allow: Annotated[
        Path | None, typer.Option(help="CurveZMQ: folder of the students' allowed NAME.key files.")
    ] = None,
    deadline_s: Annotated[
        float, typer.Option(help="An answer computed later than this (seconds) is an error reply.")
    ] = 2.0,
) -> None:
    """Answer students' object-map and localize queries on a history (its learned localiser
    trains on the first start, then is reused from HISTORY/.connav). Prints the bound endpoint
    as JSON on stdout, one JSON log line per request on stderr; SIGTERM or Ctrl-C stops it."""
    import logging
    import signal

    from connav.data.history import load_history
    from connav.perception.backbones import DEFAULT_BACKBONE, make_backbone
    from connav.perception.cellhead import CellMatcher
    from connav.transfer.localizers import learned_localizer
    from connav.transfer.network import LOG, ProxyServer, ServerKeys, parse_endpoint
    from connav.transfer.proxy import StudentProxy

    try:
        parse_endpoint(bind, "--bind", bind=True)
        if not (math.isfinite(deadline_s) and deadline_s > 0):
            raise ConnavError(f"--deadline-s must be > 0, got {deadline_s}")
        if (key is None) != (allow is None):
            raise ConnavError("give both --key and --allow, or neither")
        keys = ServerKeys.load(key, allow) if key is not None and allow is not None else None
        if not history.is_dir():
            raise ConnavError(f"history folder not found: {history}")
        h = load_history(history)
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        LOG.addHandler(handler)
        LOG.setLevel(logging.INFO)
        LOG.propagate = False
        # The first start trains the place classifier (then cached in HISTORY/.connav).
        LOG.info(json.dumps({"event": "loading", "history": str(history), "views": len(h)}))
        proxy = StudentProxy(h, CellMatcher(make_backbone(DEFAULT_BACKBONE)))
        proxy.localizer = learned_localizer(h)  # as `connav history localizer`
        server = ProxyServer(proxy, bind, keys, deadline_s)
    except (ConnavError, OSError) as exc:
        _fail(exc)

    def stop(_signum: int, _frame: object) -> None:
        server.stop_event.set()  # the loop sees it within 0.1 s and closes everything

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)

    def announce(endpoint: str) -> None:
        # The endpoint once bound (a port 0 bind picks a free one), for scripts to read.
        typer.echo(json.dumps({"endpoint": endpoint, "history": str(history)}))
        sys.stdout.flush()

    try:
        server.serve(announce)
    except (ConnavError, OSError) as exc:
        _fail(exc)


@app.command("localizer-eval")
def localizer_eval(
    scene: Annotated[Path, typer.Option(help="Scene folder.")],
    seed: Annotated[int, typer.Option(help="Tour seed.")] = 0,
    setting: Annotated[
        str, typer.Option(help="paper | fast (the classifier's training).")
    ] = "fast",
    min_inliers: Annotated[int, typer.Option(help="ORB/RANSAC inliers to accept a place.")] = 0,
) -> None:
    """Accuracy, rejection rate and effective P^E of the learned localiser on a house."""
    from connav.eval.localizer_eval import evaluate_localizer
    from connav.perception.placenet import PLACENET_SETTINGS, OrbConfig
    from connav.world.scene import Scene

    try:
        if setting not in PLACENET_SETTINGS:
            raise ConnavError(
                f"unknown --setting {setting!r} (known: {', '.join(PLACENET_SETTINGS)})"
            )
        orb = OrbConfig(min_inliers=min_inliers) if min_inliers > 0 else None
        res = evaluate_localizer(Scene.load(scene), seed, PLACENET_SETTINGS[setting], orb)
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(json.dumps(res.as_dict()))


@episode_app.command("run")
def episode_run(
    scene: Annotated[Path, typer.Option(help="Scene folder.")],
    target: Annotated[int, typer.Option(help="Target object id.")],
    scenario: Annotated[str, typer.Option(help="start | start_goal")],
    method: Annotated[str, typer.Option(help="wo_merge | frontier | proposed")],
    out: Annotated[Path, typer.Option(help="Output folder (metrics.json, episode.png).")],
    seed: Annotated[int, typer.Option(help="Episode seed.")] = 0,
    localizer: Annotated[
        str | None,
        typer.Option(help="proposed: synthetic (default) | learned; a --teacher runs learned."),
    ] = None,
    pe: Annotated[float, typer.Option(help="proposed: P^E of the synthetic localiser.")] = 0.0,
    gif: Annotated[bool, typer.Option(help="Also write episode.gif of the run.")] = False,
    start: Annotated[
        str | None, typer.Option(help="Student start X,Y,YAW (world) instead of the generated one.")
    ] = None,
    teacher: Annotated[
        str | None,
        typer.Option(help="proposed: ask the proxy at tcp://HOST:PORT (connav proxy serve)."),
    ] = None,
    teacher_key: Annotated[
        Path | None, typer.Option(help="The teacher's public key (NAME.key) for CurveZMQ.")
    ] = None,
    client_key: Annotated[
        Path | None, typer.Option(help="This student's keypair (NAME.key_secret) for CurveZMQ.")
    ] = None,
    teacher_timeout_s: Annotated[
        float, typer.Option(help="Wait for one reply (seconds) before retrying.")
    ] = 5.0,
    teacher_retries: Annotated[
        int, typer.Option(help="Retries of a request before the teacher is taken as gone.")
    ] = 2,
    student: Annotated[
        str, typer.Option(help="search (the default student) | paper (the paper's, as written).")
    ] = "search",
) -> None:
    """Run one episode; write metrics.json and episode.png."""
    from connav import viz
    from connav.agent import AgentConfig
    from connav.eval.episode import METHODS, EpisodeRunner, TransferConfig
    from connav.eval.plots import episode_outcome_figure
    from connav.fileio import atomic_write_many
    from connav.world.scene import Scene

    try:
        if method not in METHODS:
            raise ConnavError(f"unknown method {method!r} (known: {', '.join(METHODS)})")
        if scenario not in ("start", "start_goal"):
            raise ConnavError(f"unknown scenario {scenario!r} (known: start, start_goal)")
        start_pose = parse_pose(start) if start is not None else None
        remote = None
        if teacher is not None:
            from connav.transfer.network import RemoteTeacher

            if method != "proposed":
                raise ConnavError("--teacher applies to --method proposed")
            if localizer not in (None, "learned") or pe != 0.0:
                raise ConnavError(
                    "a --teacher runs its own (learned) localiser: drop --localizer and --pe"
                )
            localizer = "learned"
            remote = RemoteTeacher.from_options(
                teacher, teacher_key, client_key, teacher_timeout_s, teacher_retries
            )
        elif teacher_key is not None or client_key is not None:
            raise ConnavError("--teacher-key and --client-key apply with --teacher")
        transfer = TransferConfig(localizer=localizer or "synthetic", p_error=pe)
        agent = AgentConfig(student=student)
        runner = EpisodeRunner(Scene.load(scene))
        res = runner.run(
            target,
            scenario,
            method,
            seed,
            agent=agent,
            student_start=start_pose,
            transfer=transfer,
            teacher=remote,
        )
        tr, ep = res.trace, res.episode
        fig = episode_outcome_figure(res, runner.scene.object(target).centre[:2])
        out.mkdir(parents=True, exist_ok=True)
        viz.save_figure(fig, out / "episode.png")
        if gif:
            viz.save_gif(runner.sim, ep.student_start, tr.poses_own, out / "episode.gif")
        text = json.dumps({**res.record(), "episode": ep.to_json()}, indent=1) + "\n"
        atomic_write_many({out / "metrics.json": text.encode()})
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(json.dumps(res.record()))


@episode_app.command("batch")
def episode_batch(
    scene: Annotated[Path, typer.Option(help="Scene folder.")],
    out: Annotated[Path, typer.Option(help="Output JSON-lines file.")],
    scenarios: Annotated[str, typer.Option(help="Comma-separated scenarios.")] = "start,start_goal",
    methods: Annotated[str, typer.Option(help="Comma-separated methods.")] = "wo_merge,frontier",
    targets: Annotated[str, typer.Option(help="'all' or comma-separated target ids.")] = "all",
    seed: Annotated[int, typer.Option(help="Episode seed.")] = 0,
    workers: Annotated[int, typer.Option(help="Processes (default: all cores).")] = 0,
    pe: Annotated[str, typer.Option(help="proposed: comma-separated P^E values.")] = "0",
    localizer: Annotated[
        str, typer.Option(help="proposed: synthetic (one run per --pe) or learned.")
    ] = "synthetic",
    anchor: Annotated[
        str, typer.Option(help="synthetic: a right answer's pose, view (true) or class.")
    ] = "view",
) -> None:
    """Run every (target, scenario, method) episode of a scene; print the summary."""
    from connav.eval.batch import run_batch, summarise
    from connav.eval.episode import METHODS, TransferConfig
    from connav.world.scene import Scene

    try:
        sc = [s.strip() for s in scenarios.split(",") if s.strip()]
        me = [m.strip() for m in methods.split(",") if m.strip()]
        for s in sc:
            if s not in ("start", "start_goal"):
                raise ConnavError(f"unknown scenario {s!r} (known: start, start_goal)")
        for m in me:
            if m not in METHODS:
                raise ConnavError(f"unknown method {m!r} (known: {', '.join(METHODS)})")
        sc_obj = Scene.load(scene)
        if targets == "all":
            ids = [o.id for o in sc_obj.targets]
        else:
            try:
                ids = [int(t) for t in targets.split(",")]
            except ValueError as exc:
                raise ConnavError(f"targets must be 'all' or ids, got {targets!r}") from exc
            for t in ids:
                if not sc_obj.object(t).is_target:
                    raise ConnavError(f"object {t} is not a target")
        try:
            pes = [float(v) for v in pe.split(",") if v.strip()]
        except ValueError:
            raise ConnavError(f"--pe must be comma-separated numbers, got {pe!r}") from None
        for v in pes:
            if not 0.0 <= v <= 1.0:
                raise ConnavError(f"--pe values must be in [0, 1], got {v}")
        TransferConfig(localizer=localizer, anchor=anchor)  # refuses bad ones before any episode
        rows = run_batch(scene, ids, sc, me, seed, out, workers or None, pes, localizer, anchor)
    except (ConnavError, OSError) as exc:
        _fail(exc)
    for row in summarise(rows):
        typer.echo(json.dumps(row))


@app.command("sweep")
def sweep(
    config: Annotated[
        Path | None, typer.Argument(help="Sweep config YAML (fields of SweepConfig).")
    ] = None,
    db: Annotated[Path | None, typer.Option(help="SQLite results file (required).")] = None,
    preset: Annotated[
        str | None,
        typer.Option(help="A named sweep instead: paper (the paper's student) | search."),
    ] = None,
    executor: Annotated[str, typer.Option(help="serial | process | ray")] = "serial",
    workers: Annotated[
        int, typer.Option(help="process: processes; ray: actors (default: all cores).")
    ] = 0,
    address: Annotated[
        str | None, typer.Option(help="ray: the cluster to join (default: start one here).")
    ] = None,
    resume: Annotated[bool, typer.Option(help="Skip the episodes already in --db.")] = False,
    progress: Annotated[bool, typer.Option(help="Show a progress bar on stderr.")] = True,
    teacher: Annotated[
        str | None,
        typer.Option(help="proposed: every episode asks the proxy at tcp://HOST:PORT."),
    ] = None,
    teacher_key: Annotated[
        Path | None, typer.Option(help="With --teacher: its public key (CurveZMQ).")
    ] = None,
    client_key: Annotated[
        Path | None, typer.Option(help="With --teacher: the students' keypair (CurveZMQ).")
    ] = None,
) -> None:
    """Run a grid of episodes (scenes × scenarios × targets × seeds × methods × P^E) into a
    SQLite file, one committed row per episode; print the summary per configuration."""
    import dataclasses

    from connav.eval.batch import summarise
    from connav.eval.runner import load_rows, load_sweep_config, run_sweep, validate
    from connav.eval.runner import preset as sweep_preset

    try:
        if db is None:
            raise ConnavError("give --db RESULTS.sqlite")
        if (config is None) == (preset is None):
            raise ConnavError("give either CONFIG.yaml or --preset NAME (e.g. --preset paper)")
        cfg = load_sweep_config(config) if config is not None else sweep_preset(str(preset))
        if teacher is not None or teacher_key is not None or client_key is not None:
            if teacher is None:
                raise ConnavError("--teacher-key and --client-key apply with --teacher")
            cfg = dataclasses.replace(
                cfg,
                teacher=teacher,
                teacher_key=str(teacher_key) if teacher_key is not None else cfg.teacher_key,
                client_key=str(client_key) if client_key is not None else cfg.client_key,
            )
            validate(cfg)
        res = run_sweep(
            cfg,
            db,
            executor=executor,
            workers=workers or None,
            address=address,
            resume=resume,
            progress=progress,
        )
        rows = load_rows(db)
    except (ConnavError, OSError) as exc:
        _fail(exc)
    for row in summarise(rows):
        typer.echo(json.dumps(row))
    typer.echo(
        f"sweep: {res.ran} episodes run, {res.skipped} already in {db}, "
        f"{res.tasks} in the grid ({res.wall_s:.1f} s)",
        err=True,
    )


@app.command("report")
def report(
    db: Annotated[Path, typer.Option(help="SQLite results file of a sweep.")],
    out: Annotated[Path, typer.Option(help="Output folder.")],
    pictures: Annotated[
        bool, typer.Option(help="Re-run and draw a few episodes (two per scenario).")
    ] = True,
    beside: Annotated[
        list[Path] | None,
        typer.Option(help="Another sweep's results file to report side by side (repeatable)."),
    ] = None,
) -> None:
    """The paper's figure, the summary, paired and failure tables (Markdown) and an HTML page
    from --db (and each --beside store, e.g. the paper's student's sweep)."""
    from connav.eval.report import write_report_from_db

    try:
        page = write_report_from_db(db, out, pictures, beside=beside or [])
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(str(page))


@app.command("reproduce")
def reproduce(
    out: Annotated[
        Path, typer.Option(help="Output folder (search.sqlite, paper.sqlite, the report).")
    ] = Path("out/reproduce"),
    executor: Annotated[str, typer.Option(help="serial | process | ray")] = "process",
    workers: Annotated[int, typer.Option(help="Processes or actors (default: all cores).")] = 0,
) -> None:
    """The paper's experiment (1,600 episodes) twice, by the default student (`sweep --preset
    search`, OUT/search.sqlite) and by the paper's (`--preset paper`, OUT/paper.sqlite), and
    one report of both side by side in OUT; a rerun resumes where a stopped one ended."""
    from connav.eval.report import write_report_from_db
    from connav.eval.runner import preset, run_sweep

    try:
        dbs = {name: out / f"{name}.sqlite" for name in ("search", "paper")}
        for name, db in dbs.items():
            run_sweep(preset(name), db, executor, workers or None, resume=True)
        page = write_report_from_db(dbs["search"], out, beside=[dbs["paper"]])
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(str(page))


@app.command("bench")
def bench(
    seed: Annotated[int, typer.Option(help="House seed.")] = 0,
    repeats: Annotated[int, typer.Option(help="Timed repeats per case.")] = 20,
    quick: Annotated[bool, typer.Option(help="Fewer repeats of the slow cases.")] = False,
) -> None:
    """Time the budgeted operations; prints median, min and max [ms]."""
    from connav.eval.bench import format_table, run_benchmarks

    typer.echo(format_table(run_benchmarks(seed=seed, repeats=repeats, quick=quick)))


@app.command("demo")
def demo(
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("out/demo"),
    seed: Annotated[int, typer.Option(help="House seed.")] = 0,
    targets: Annotated[int, typer.Option(help="Targets of the small experiment.")] = 16,
    workers: Annotated[int, typer.Option(help="Processes (default: all cores).")] = 0,
) -> None:
    """Generate a house, draw its map, target gallery and a few views; run a small version of
    the paper's experiment on it (both scenarios, ``proposed`` at P^E 0, 0.5 and 1, the two
    baselines) into OUT/results.sqlite and write OUT/report.html. A rerun resumes."""
    from connav import viz
    from connav.fileio import write_png
    from connav.world.houses import generate_house
    from connav.world.targets import target_images

    try:
        t0 = time.perf_counter()
        scene_dir = out / "scene"
        generate_house(seed).save(scene_dir)
        cfg, scene, renderer, nav = _load_world(scene_dir)
        viz.save_figure(viz.birdseye_figure(scene, nav, renderer), out / "map.png")
        _, images = target_images(scene.targets, nav, renderer, seed, cfg.target_image)
        viz.save_figure(
            viz.gallery_figure([o.id for o in scene.targets], images), out / "targets.png"
        )
        rng = np.random.default_rng(seed)
        import dataclasses

        cam = dataclasses.replace(cfg.camera, width_px=320, height_px=240)
        for i in range(4):
            write_png(out / f"view_{i}.png", renderer.render(nav.sample_free_pose(rng), cam).rgb)
        from connav.eval.report import write_report_from_db
        from connav.eval.runner import SweepConfig, run_sweep

        sweep_cfg = SweepConfig(
            scenes=(str(scene_dir),),
            p_errors=(0.0, 0.5, 1.0),
            targets=targets,
            scene_cache=str(out / "scenes"),
        )
        db = out / "results.sqlite"
        res = run_sweep(sweep_cfg, db, "process", workers or None, resume=True)
        page = write_report_from_db(db, out)
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(
        f"demo: {len(scene.targets)} targets; wrote {out}/map.png, targets.png, view_0..3.png; "
        f"{res.ran} episodes run ({res.skipped} already there), report {page} "
        f"({time.perf_counter() - t0:.1f} s)"
    )


def main() -> None:
    try:
        app()
    except (ConnavError, OSError) as exc:  # bad input or an unwritable path: one clear line
        typer.echo(f"error: {exc}", err=True)
        sys.exit(1)


if __name__ == "__main__":
    main()
