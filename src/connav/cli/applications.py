"""The ``connav applications`` commands: experiments on what the protocol's parts are worth."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from connav.cli.common import _fail
from connav.errors import ConnavError

applications_app = typer.Typer(
    no_args_is_help=True, help="Experiments on the protocol's answer forms (docs/applications.md)."
)


# The options both experiments take.
_Scene = Annotated[str, typer.Option(help="house:SEED or a scene folder.")]
_Targets = Annotated[int, typer.Option(help="The scene's first N targets.")]
_Scenarios = Annotated[str, typer.Option(help="Comma-separated.")]
_Executor = Annotated[str, typer.Option(help="serial | process | ray")]
_Workers = Annotated[int, typer.Option(help="process: processes; ray: actors.")]
_Progress = Annotated[bool, typer.Option(help="Show a progress bar on stderr.")]


def _names(option: str, text: str) -> list[str]:
    names = [p.strip() for p in text.split(",")]
    if not all(names):
        raise ConnavError(f"{option} must be names separated by commas, got {text!r}")
    return names


@applications_app.command("forms")
def applications_forms(
    out: Annotated[
        Path, typer.Option(help="Output folder: FORM.sqlite, wo_merge.sqlite, forms.md/csv, PNG.")
    ],
    scene: _Scene = "house:0",
    targets: _Targets = 100,
    scenarios: _Scenarios = "start,start_goal",
    forms: Annotated[
        str, typer.Option(help="Answer forms, comma-separated (sparse, dense, peaksK, text).")
    ] = "dense,sparse,peaks5,peaks1,text",
    executor: _Executor = "process",
    workers: _Workers = 2,
    progress: _Progress = True,
) -> None:
    """SPL against bytes: `proposed` (synthetic localiser, P^E 0) asking its teacher in each
    answer form, and `wo_merge` as the floor, on one grid; writes the table (forms.md,
    forms.csv) and the figure (spl_bytes.png). A rerun resumes."""
    from connav.eval.applications import forms_markdown, forms_sweeps, run_forms_experiment

    try:
        if workers < 1:
            raise ConnavError(f"--workers must be >= 1, got {workers}")
        names = _names("--scenarios", scenarios), _names("--forms", forms)
        sweeps = forms_sweeps(out, scene, targets, *names)
        n = None if executor == "serial" else workers
        summary, _ = run_forms_experiment(out, sweeps, executor, n, progress)
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(forms_markdown(summary), nl=False)
    typer.echo(f"applications forms: wrote {out}/forms.md, forms.csv, spl_bytes.png", err=True)


@applications_app.command("auction")
def applications_auction(
    out: Annotated[
        Path, typer.Option(help="Output folder: auction/random/single.sqlite, auction.md.")
    ],
    scene: _Scene = "house:0",
    targets: _Targets = 100,
    scenarios: _Scenarios = "start,start_goal",
    teachers: Annotated[int, typer.Option(help="Teachers per episode (the own one included).")] = 4,
    executor: _Executor = "process",
    workers: _Workers = 2,
    progress: _Progress = True,
) -> None:
    """Several teachers: `proposed` (synthetic localiser, P^E 0) with its own teacher and
    --teachers - 1 others whose drives are elsewhere, choosing by auction and at random,
    against its own teacher alone (oracle) and no teacher (wo_merge), paired by episode;
    writes auction.md. A rerun resumes."""
    from connav.eval.auction_eval import (
        auction_markdown,
        experiment_configs,
        run_auction_experiment,
    )
    from connav.eval.runner import validate

    try:
        if workers < 1:
            raise ConnavError(f"--workers must be >= 1, got {workers}")
        names = tuple(_names("--scenarios", scenarios))
        configs = experiment_configs(scene, targets, teachers, names, str(out / "scenes"))
        for cfg in configs.values():
            validate(cfg)
        n = None if executor == "serial" else workers
        table = run_auction_experiment(out, configs, executor, n, progress)
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(auction_markdown(table), nl=False)
    typer.echo(f"applications auction: wrote {out}/auction.md", err=True)
