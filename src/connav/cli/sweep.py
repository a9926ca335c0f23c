"""The commands of many episodes and their results: ``connav sweep``, ``report``,
``reproduce``, ``bench`` and ``demo``."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from connav.cli.common import _fail, _load_world, app
from connav.errors import ConnavError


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
    if res.undetectable:
        typer.echo(
            f"sweep: skipped {res.undetectable} targets that no traversable cell can detect "
            "(marked by connav scene import)",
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
