"""The ``connav scene`` commands: generate, import, render and draw scenes."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from connav.cli.common import _fail, _load_world, parse_pose
from connav.errors import ConnavError

scene_app = typer.Typer(no_args_is_help=True, help="Generate, import, render and draw scenes.")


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
    """Import an external mesh (e.g. an HM3D house you own) with its objects. Reports on
    stderr, per target, whether some traversable cell can detect it; a target none can is
    kept, marked (``"detectable": false`` in scene.json), and sweeps skip it."""
    import dataclasses

    from connav.data.episodes import detectable_counts
    from connav.world.scene import Scene

    try:
        scene = Scene.import_mesh(mesh, objects)
        counts = detectable_counts(scene)
        scene.objects = [
            dataclasses.replace(o, detectable=counts[o.id] > 0) if o.is_target else o
            for o in scene.objects
        ]
        scene.save(out)
    except (ConnavError, OSError) as exc:
        _fail(exc)
    for o in scene.targets:
        n = counts[o.id]
        status = f"detectable from {n} cells" if n else "no traversable cell can detect it"
        typer.echo(f"target {o.id} ({o.name}): {status}", err=True)
    lost = [o.id for o in scene.targets if not o.detectable]
    if lost:
        typer.echo(
            f"{len(lost)} of {len(scene.targets)} targets cannot be detected from any "
            f"traversable cell (marked in scene.json; sweeps skip them): "
            f"{', '.join(map(str, lost))}",
            err=True,
        )
    typer.echo(f"wrote {out}: {len(scene.meshes)} meshes, {len(scene.objects)} objects")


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
