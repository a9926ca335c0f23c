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
    scene: Annotated[str, typer.Option(help="house:SEED or a scene folder.")] = "house:0",
    targets: Annotated[int, typer.Option(help="The scene's first N targets.")] = 100,
    scenarios: Annotated[str, typer.Option(help="Comma-separated.")] = "start,start_goal",
    forms: Annotated[
        str, typer.Option(help="Answer forms, comma-separated (sparse, dense, peaksK, text).")
    ] = "dense,sparse,peaks5,peaks1,text",
    executor: Annotated[str, typer.Option(help="serial | process | ray")] = "process",
    workers: Annotated[int, typer.Option(help="process: processes; ray: actors.")] = 2,
    progress: Annotated[bool, typer.Option(help="Show a progress bar on stderr.")] = True,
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
