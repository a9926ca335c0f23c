"""The ``connav dataset`` commands: a scene's episodes as a file in habitat-lab's schema
(``export``), which a sweep's ``episodes:`` field runs (``docs/ecosystem_habitat.md``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from connav.cli.common import _fail
from connav.errors import ConnavError

dataset_app = typer.Typer(
    no_args_is_help=True, help="Episodes as files in habitat-lab's dataset schema."
)


def _pick_targets(ids: list[int], text: str) -> list[int]:
    """``all`` or ``N`` (the first N target ids, in id order)."""
    if text == "all":
        return ids
    try:
        n = int(text)
    except ValueError:
        raise ConnavError(f"--targets must be 'all' or a count, got {text!r}") from None
    if n < 1:
        raise ConnavError(f"--targets must be >= 1, got {n}")
    if n > len(ids):
        raise ConnavError(f"--targets asks for {n} targets, the scene has {len(ids)}")
    return ids[:n]


@dataset_app.command("export")
def dataset_export(
    scene: Annotated[Path, typer.Option(help="Scene folder (scene.glb + scene.json).")],
    out: Annotated[Path, typer.Option(help="Output episodes file, FILE.json.gz.")],
    targets: Annotated[
        str, typer.Option(help="'all' or N: the scene's first N target ids.")
    ] = "all",
    scenarios: Annotated[str, typer.Option(help="Comma-separated scenarios.")] = "start,start_goal",
    seed: Annotated[int, typer.Option(help="Episode seed.")] = 0,
) -> None:
    """Write the scene's episodes (scenario × target, one seed) in habitat-lab's
    InstanceImageNav-v1 schema; `episodes: FILE.json.gz` in a sweep config runs them. Targets
    that no traversable cell can detect are left out (as sweeps leave them)."""
    from connav.data.habitat import export_dataset
    from connav.world.scene import Scene

    try:
        sc = [s.strip() for s in scenarios.split(",") if s.strip()]
        if not sc:
            raise ConnavError("--scenarios is empty")
        if len(set(sc)) != len(sc):
            raise ConnavError(f"--scenarios lists a scenario twice: {scenarios}")
        loaded = Scene.load(scene)
        chosen = _pick_targets(sorted(o.id for o in loaded.targets), targets)
        lost = {o.id for o in loaded.targets if not o.detectable}
        ids = [t for t in chosen if t not in lost]
        if not ids:
            raise ConnavError("no target of the choice can be detected: no episode to write")
        data = export_dataset(loaded, scene, ids, sc, seed, out)
    except (ConnavError, OSError) as exc:
        _fail(exc)
    skipped = len(chosen) - len(ids)
    if skipped:
        typer.echo(f"left out {skipped} targets that no traversable cell can detect", err=True)
    episodes = data["episodes"]
    typer.echo(
        f"wrote {out}: {len(episodes)} episodes ({len(sc)} scenarios x {len(ids)} targets, "
        f"seed {seed}), scene_id {episodes[0]['scene_id']}"
    )
