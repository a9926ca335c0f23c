"""The ``connav`` command.

Bad input gives one line ``error: ...`` on stderr and exit status 1; nothing half-written.

One module per command group: ``scene``, ``episode``, ``head`` (and ``retrieval``),
``history`` (and ``localizer-eval``), ``proxy``, ``dataset``, ``applications``, ``sweep``
(and ``report``, ``reproduce``, ``bench``, ``demo``); ``common`` holds the root ``app`` and
the shared parsers.
"""

from __future__ import annotations

import sys

import typer

from connav.allocator import keep_freed_memory

# Importing a command module registers its top-level commands on ``app`` (in this order:
# retrieval, localizer-eval, sweep, ...); the groups follow, in the order of ``--help``.
from connav.cli import (  # noqa: F401 (sweep: registers)
    applications,
    dataset,
    episode,
    head,
    history,
    proxy,
    scene,
    sweep,
)
from connav.cli.common import app, parse_pose, parse_seeds
from connav.errors import ConnavError

app.add_typer(scene.scene_app, name="scene")
app.add_typer(episode.episode_app, name="episode")
app.add_typer(head.head_app, name="head")
app.add_typer(history.history_app, name="history")
app.add_typer(proxy.proxy_app, name="proxy")
app.add_typer(dataset.dataset_app, name="dataset")
app.add_typer(applications.applications_app, name="applications")

__all__ = ["app", "main", "parse_pose", "parse_seeds"]


def main() -> None:
    keep_freed_memory()
    try:
        app()
    except (ConnavError, OSError) as exc:  # bad input or an unwritable path: one clear line
        typer.echo(f"error: {exc}", err=True)
        sys.exit(1)
