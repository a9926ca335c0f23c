"""The ``connav head`` commands (train, report and measure the per-cell target head) and
``connav retrieval``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from connav.cli.common import _fail, _load_world, app, parse_seeds
from connav.errors import ConnavError

head_app = typer.Typer(no_args_is_help=True, help="Train and measure the per-cell target head.")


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
    pool: Annotated[
        int, typer.Option(help="head: score blocks of POOL x POOL cells (1: single cells).")
    ] = 1,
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
        if pool != 1 and similarity != "head":
            raise ConnavError("--pool applies to --similarity head only")
        if pool < 1:
            raise ConnavError(f"--pool must be at least 1 cell, got {pool}")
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
            pool=pool,
        )
    except (ConnavError, OSError) as exc:
        _fail(exc)
    row = {"backbone": DEFAULT_BACKBONE, "similarity": similarity, "size_px": size}
    if pool != 1:
        row["pool"] = pool
    typer.echo(json.dumps({**row, "gallery_px": gallery_size or size, **res.as_dict()}))


def _block_sides(text: str) -> tuple[int, ...]:
    """``--closeup-blocks``: comma-separated whole numbers of cells (empty: none)."""
    parts = [p.strip() for p in text.split(",")] if text.strip() else []
    try:
        return tuple(int(p) for p in parts)
    except ValueError:
        raise ConnavError(
            f"--closeup-blocks must be whole numbers of cells separated by commas, got {text!r}"
        ) from None


@head_app.command("train")
def head_train(
    out: Annotated[Path, typer.Option(help="Weights file to write (.pt; its record: .json).")],
    seeds: Annotated[str, typer.Option(help="Training house seeds.")] = "1000-1023",
    views: Annotated[int, typer.Option(help="Views rendered per house.")] = 300,
    variants: Annotated[int, typer.Option(help="Close-ups per target.")] = 6,
    closeups: Annotated[
        int,
        typer.Option(
            help="Close-ups per target taken as views (0: robot views only, the default "
            "'colour' head; 2: the 'closeups' head, and with --closeup-blocks 2,3 the "
            "'blocks' head)."
        ),
    ] = 0,
    closeup_blocks: Annotated[
        str,
        typer.Option(
            help="With --closeups: the close-ups are learnt at blocks of this many cells a side, "
            "one per view size (128 px, 224 px), e.g. 2,3 (empty: single cells)."
        ),
    ] = "",
    steps: Annotated[int, typer.Option(help="Optimiser steps.")] = 3000,
    seed: Annotated[int, typer.Option(help="Training seed.")] = 0,
    members: Annotated[
        int,
        typer.Option(
            help="Heads trained alike with the seeds SEED, SEED+1, ... and shipped as one "
            "whose scores are their mean (1: one head; 3: the 'ensemble' head)."
        ),
    ] = 1,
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
    from connav.data.cellhead_data import CloseupSampleConfig, SampleConfig
    from connav.eval.head_training import train_and_record
    from connav.perception.cellhead import TrainConfig

    try:
        seed_list = parse_seeds(seeds)
        if views < 1 or steps < 1 or variants < 1:
            raise ConnavError("--views, --variants and --steps must be at least 1")
        if closeups < 0:
            raise ConnavError(f"--closeups must be 0 or more, got {closeups}")
        blocks = _block_sides(closeup_blocks)
        if blocks and not closeups:
            raise ConnavError("--closeup-blocks needs --closeups")
        record = train_and_record(
            out,
            seed_list,
            SampleConfig(views=views, variants=variants),
            TrainConfig(steps=steps, seed=seed),
            cache,
            validate=validate,
            progress=lambda m: typer.echo(m, err=True),
            closeups=CloseupSampleConfig(per_target=closeups, pools=blocks) if closeups else None,
            members=members,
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
        world = WorldConfig().with_camera_px(camera_px)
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
