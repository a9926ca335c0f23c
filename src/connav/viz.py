"""Pictures of worlds: the bird's-eye map with numbered targets and the target gallery.

Plotting lives here, out of the algorithm modules; matplotlib runs headless (Agg).
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from connav.fileio import atomic_write_many
from connav.geometry import GridSpec
from connav.world.navgrid import NavGrid
from connav.world.render import Renderer, topdown
from connav.world.scene import Scene


def save_figure(fig: Figure, path: str | Path, dpi: int = 110) -> None:
    """Save ``fig`` as PNG atomically and close it."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_many({p: buf.getvalue()})


def birdseye_figure(scene: Scene, nav: NavGrid, renderer: Renderer) -> Figure:
    """Top-down render with rooms named, untraversable floor shaded, targets numbered."""
    grid: GridSpec = nav.grid
    wall_h = float(scene.metadata.get("wall_height_m", 2.5))
    image = topdown(renderer, grid, wall_h - 0.05).astype(np.float32)
    blocked = ~nav.traversable
    image[blocked] *= 0.55  # dim what the robot cannot reach
    x0, x1, y0, y1 = grid.extent_m
    fig, ax = plt.subplots(figsize=(max(6.0, (x1 - x0) / 2.0), max(4.0, (y1 - y0) / 2.0)))
    ax.imshow(image.astype(np.uint8), origin="lower", extent=grid.extent_m, interpolation="nearest")
    for room in scene.rooms:
        ax.text(
            (room.x_min + room.x_max) / 2,
            (room.y_min + room.y_max) / 2,
            room.name,
            ha="center",
            va="center",
            fontsize=8,
            color="white",
            bbox={"facecolor": "black", "alpha": 0.45, "pad": 1.5, "edgecolor": "none"},
        )
    for o in scene.targets:
        ax.text(
            o.x_m,
            o.y_m,
            str(o.id),
            ha="center",
            va="center",
            fontsize=5.5,
            color="black",
            bbox={"facecolor": "yellow", "alpha": 0.8, "pad": 0.6, "edgecolor": "none"},
        )
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{len(scene.targets)} targets, {len(scene.rooms)} rooms")
    return fig


def gallery_figure(ids: list[int], images: np.ndarray, columns: int = 12) -> Figure:
    """The target images in a numbered grid."""
    n = len(ids)
    cols = min(columns, max(1, n))
    rows = max(1, math.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(cols * 1.1, rows * 1.2))
    flat = np.atleast_1d(axes).ravel()
    for ax in flat:
        ax.axis("off")
    for ax, oid, img in zip(flat, ids, images):
        ax.imshow(img)
        ax.set_title(str(oid), fontsize=6, pad=1)
    fig.subplots_adjust(wspace=0.05, hspace=0.25)
    return fig
