"""The ``connav episode`` commands: one episode (``run``) and ``batch`` (an alias of
``connav sweep`` for one scene, writing JSON lines)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from connav.cli.common import _fail, parse_pose
from connav.errors import ConnavError

episode_app = typer.Typer(no_args_is_help=True, help="Run object-navigation episodes.")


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
        list[str] | None,
        typer.Option(
            help="proposed: ask the proxy at tcp://HOST:PORT (connav proxy serve); repeated: "
            "several teachers, the student takes one by auction (--teacher-choice)."
        ),
    ] = None,
    teacher_key: Annotated[
        list[Path] | None,
        typer.Option(
            help="The teacher's public key (NAME.key) for CurveZMQ; one per --teacher, in order."
        ),
    ] = None,
    teacher_choice: Annotated[
        str, typer.Option(help="Several --teacher: auction (bids) | random.")
    ] = "auction",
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
    camera_px: Annotated[
        int | None,
        typer.Option(
            help="The student camera's side [px] (default: its student's own, 224 for search, "
            "128 for paper)."
        ),
    ] = None,
    ros_maps: Annotated[
        Path | None,
        typer.Option(
            help="Also write the student's obstacle and object maps for ROS map_server here "
            "(obstacle_map.yaml/.pgm, object_map.yaml/.pgm, in its own frame)."
        ),
    ] = None,
) -> None:
    """Run one episode; write metrics.json and episode.png (and --ros-maps)."""
    from connav import viz
    from connav.agent import AgentConfig
    from connav.eval.episode import METHODS, EpisodeRunner, TransferConfig, student_ros_maps
    from connav.eval.plots import episode_outcome_figure
    from connav.fileio import atomic_write_many
    from connav.world.scene import Scene

    try:
        if method not in METHODS:
            raise ConnavError(f"unknown method {method!r} (known: {', '.join(METHODS)})")
        if scenario not in ("start", "start_goal"):
            raise ConnavError(f"unknown scenario {scenario!r} (known: start, start_goal)")
        start_pose = parse_pose(start) if start is not None else None
        if ros_maps is not None and ros_maps.exists() and not ros_maps.is_dir():
            raise ConnavError(f"--ros-maps {ros_maps} is a file, not a folder")
        remote = None
        teachers, keys = teacher or [], teacher_key or []
        if teachers:
            from connav.transfer.network import RemoteTeacher

            if method != "proposed":
                raise ConnavError("--teacher applies to --method proposed")
            if localizer not in (None, "learned") or pe != 0.0:
                raise ConnavError(
                    "a --teacher runs its own (learned) localiser: drop --localizer and --pe"
                )
            if keys and len(keys) != len(teachers):
                raise ConnavError(
                    f"give one --teacher-key per --teacher ({len(teachers)}), got {len(keys)}"
                )
            localizer = "learned"
            remote = [
                RemoteTeacher.from_options(
                    t,
                    keys[i] if keys else None,
                    client_key,
                    teacher_timeout_s,
                    teacher_retries,
                )
                for i, t in enumerate(teachers)
            ]
        elif keys or client_key is not None:
            raise ConnavError("--teacher-key and --client-key apply with --teacher")
        transfer = TransferConfig(
            localizer=localizer or "synthetic", p_error=pe, choice=teacher_choice
        )
        agent = AgentConfig(student=student, camera_px=camera_px)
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
        files = {out / "metrics.json": text.encode()}
        if ros_maps is not None:
            ros_maps.mkdir(parents=True, exist_ok=True)
            files.update(student_ros_maps(res.student, ros_maps))
        atomic_write_many(files)  # the metrics and the maps: all or none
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
    """Run every (target, scenario, method) episode of a scene; print the summary. An alias
    of `connav sweep` for one scene and one seed, on the same code: the same episodes and
    rows, written as JSON lines to --out (target by target) instead of a SQLite file."""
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
    lost = [t for t in ids if not sc_obj.object(t).detectable]  # the sweep left them out
    if lost:
        typer.echo(
            f"batch: skipped {len(lost)} targets that no traversable cell can detect "
            "(marked by connav scene import)",
            err=True,
        )
