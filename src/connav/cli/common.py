"""What every ``connav`` command module shares: the root ``app``, argument parsers (seeds,
poses), the one-line error exit, and loading a scene's world."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from connav.errors import ConnavError
from connav.geometry import SE2

if TYPE_CHECKING:
    from connav.config import WorldConfig
    from connav.world.navgrid import NavGrid
    from connav.world.render import Renderer
    from connav.world.scene import Scene

# The root's help (``connav --help``).
HELP = """The ``connav`` command.

Bad input gives one line ``error: ...`` on stderr and exit status 1; nothing half-written.
"""

app = typer.Typer(
    add_completion=False, no_args_is_help=True, help=HELP, pretty_exceptions_enable=False
)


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
