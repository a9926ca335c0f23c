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


def figure_png(fig: Figure, dpi: int = 110) -> bytes:
    """``fig`` as PNG bytes; the figure is closed."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def save_figure(fig: Figure, path: str | Path, dpi: int = 110) -> None:
    """Save ``fig`` as PNG atomically and close it."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_many({p: figure_png(fig, dpi)})


def birdseye_image(scene: Scene, nav: NavGrid, renderer: Renderer) -> np.ndarray:
    """The ``(rows, cols, 3)`` uint8 top-down render of ``nav.grid`` (row 0 = lowest y), the
    floor the robot cannot reach dimmed."""
    wall_h = float(scene.metadata.get("wall_height_m", 2.5))
    image = topdown(renderer, nav.grid, wall_h - 0.05).astype(np.float32)
    image[~nav.traversable] *= 0.55  # dim what the robot cannot reach
    return image.astype(np.uint8)


def figure_array(fig: Figure, dpi: int = 100) -> np.ndarray:
    """``fig`` drawn by Agg at its own size (no tight crop, so equal figures give equal shapes)
    as an ``(H, W, 3)`` uint8 array; the figure is closed."""
    fig.set_dpi(dpi)
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())  # type: ignore[attr-defined]
    plt.close(fig)
    return np.ascontiguousarray(rgba[..., :3])


def birdseye_figure(scene: Scene, nav: NavGrid, renderer: Renderer) -> Figure:
    """Top-down render with rooms named, untraversable floor shaded, targets numbered."""
    grid: GridSpec = nav.grid
    image = birdseye_image(scene, nav, renderer)
    x0, x1, y0, y1 = grid.extent_m
    fig, ax = plt.subplots(figsize=(max(6.0, (x1 - x0) / 2.0), max(4.0, (y1 - y0) / 2.0)))
    ax.imshow(image, origin="lower", extent=grid.extent_m, interpolation="nearest")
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


def episode_birdseye_array(
    grid: GridSpec,
    background: np.ndarray,
    goal_cells: np.ndarray,
    path_xy: np.ndarray,
    pose_xy_yaw: tuple[float, float, float],
    target_xy: np.ndarray,
    title: str,
    width_in: float = 6.4,
    dpi: int = 100,
) -> np.ndarray:
    """One frame of an episode seen from above (world frame, ground truth, for the reader):
    ``background`` (:func:`birdseye_image`), the cells from which the target is detectable
    (green), the path so far (orange), the robot and its heading (blue) and the target (gold
    star). The frame's size depends on the grid only, so every frame of a scene has the same
    shape (a video's frames must)."""
    x0, x1, y0, y1 = grid.extent_m
    aspect = (y1 - y0) / max(x1 - x0, 1e-9)
    fig, ax = plt.subplots(figsize=(width_in, max(2.0, width_in * aspect) + 0.6))
    ax.imshow(background, origin="lower", extent=grid.extent_m, interpolation="nearest")
    if len(goal_cells):
        mask = np.zeros((*grid.shape, 4), dtype=np.float32)
        mask[goal_cells[:, 0], goal_cells[:, 1]] = (0.1, 0.8, 0.2, 0.45)
        ax.imshow(mask, origin="lower", extent=grid.extent_m, interpolation="nearest")
    path = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    if len(path):
        ax.plot(path[:, 0], path[:, 1], "-", color="tab:orange", lw=1.2)
    x, y, yaw = pose_xy_yaw
    arrow_m = 0.5
    ax.plot(x, y, "o", color="tab:blue", ms=5)
    ax.plot(
        [x, x + arrow_m * math.cos(yaw)], [y, y + arrow_m * math.sin(yaw)], "-", color="tab:blue"
    )
    ax.plot(target_xy[0], target_xy[1], "*", ms=12, color="gold", mec="k")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title, fontsize=9)
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.1, top=0.92)
    return figure_array(fig, dpi)


def gallery_figure(ids: list[int], images: np.ndarray, columns: int = 12) -> Figure:
    """The target images in a numbered grid: one mosaic in one axes (a hundred axes took
    seconds to lay out and save)."""
    n = len(ids)
    cols = min(columns, max(1, n))
    rows = max(1, math.ceil(n / cols))
    fig, ax = plt.subplots(figsize=(cols * 1.1, rows * 1.2))
    ax.axis("off")
    if n == 0:
        return fig
    imgs = np.asarray(images)[:n]
    h, w = imgs.shape[1:3]
    gap, top = max(1, w // 20), max(1, h // 5)  # between tiles; the number's strip above each
    mosaic = np.full((rows * (h + top), cols * (w + gap), 3), 255, dtype=np.uint8)
    for k, (oid, img) in enumerate(zip(ids, imgs)):
        r, c = divmod(k, cols)
        y, x = r * (h + top) + top, c * (w + gap)
        mosaic[y : y + h, x : x + w] = img[..., :3]
        ax.text(x + w / 2, y - top / 2, str(oid), fontsize=6, ha="center", va="center")
    ax.imshow(mosaic, interpolation="antialiased")
    fig.subplots_adjust(left=0, right=1, bottom=0, top=1)
    return fig


def episode_figure(
    grid: GridSpec,
    occupied: np.ndarray,
    free: np.ndarray,
    object_logodds: np.ndarray,
    poses_own: np.ndarray,
    subgoals_own: np.ndarray,
    target_own_xy: np.ndarray | None,
    title: str,
    swept: np.ndarray | None = None,
) -> Figure:
    """Two panels in the robot's own frame: the obstacle map with the path and sub-goals (and
    the detector's ``swept`` cells, light green on free floor, dark green on surfaces), and
    the object map (log-odds) with the target (ground truth, drawn for the reader only)."""
    known = occupied | free
    rows, cols = np.nonzero(known)
    if len(rows):
        pad = 20
        r0, r1 = max(0, rows.min() - pad), min(grid.rows, rows.max() + pad)
        c0, c1 = max(0, cols.min() - pad), min(grid.cols, cols.max() + pad)
    else:
        r0, r1, c0, c1 = 0, grid.rows, 0, grid.cols
    x0 = grid.origin_x_m + c0 * grid.resolution_m
    y0 = grid.origin_y_m + r0 * grid.resolution_m
    extent = (x0, x0 + (c1 - c0) * grid.resolution_m, y0, y0 + (r1 - r0) * grid.resolution_m)
    occ = np.full((r1 - r0, c1 - c0, 3), 0.55)
    occ[free[r0:r1, c0:c1]] = 1.0
    occ[occupied[r0:r1, c0:c1]] = 0.0
    if swept is not None:
        sw = swept[r0:r1, c0:c1]
        occ[sw & free[r0:r1, c0:c1]] = (0.72, 0.92, 0.72)
        occ[sw & occupied[r0:r1, c0:c1]] = (0.0, 0.45, 0.0)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    axes[0].imshow(occ, origin="lower", extent=extent, interpolation="nearest")
    lo = np.where(known, object_logodds, np.nan)[r0:r1, c0:c1]
    vmax = float(np.nanmax(np.abs(lo))) if np.any(np.isfinite(lo)) else 1.0
    im = axes[1].imshow(
        lo,
        origin="lower",
        extent=extent,
        cmap="RdBu_r",
        vmin=-vmax,
        vmax=vmax,
        interpolation="nearest",
    )
    fig.colorbar(im, ax=axes[1], fraction=0.046, label="object-map log-odds")
    for ax in axes:
        if len(poses_own):
            ax.plot(poses_own[:, 0], poses_own[:, 1], "-", color="tab:orange", lw=1.2)
            ax.plot(poses_own[0, 0], poses_own[0, 1], "o", color="tab:green", label="start")
        if len(subgoals_own):
            ax.plot(
                subgoals_own[:, 0], subgoals_own[:, 1], "x", color="tab:purple", label="sub-goals"
            )
            for i, (x, y) in enumerate(subgoals_own):
                ax.text(x, y, str(i), fontsize=6, color="tab:purple")
        if target_own_xy is not None:
            ax.plot(
                target_own_xy[0],
                target_own_xy[1],
                "*",
                ms=12,
                color="gold",
                mec="k",
                label="target",
            )
        ax.set_xlabel("x [m] (robot's own frame)")
        ax.set_ylabel("y [m]")
    axes[0].legend(loc="upper right", fontsize=7)
    axes[0].set_title("obstacle map, path, sub-goals")
    axes[1].set_title("student's object map")
    fig.suptitle(title)
    return fig


def save_gif(
    sim: object,
    start_world: object,
    poses_own: list[tuple[float, float, float]],
    path: str | Path,
    every: int = 2,
) -> None:
    """An animated GIF of the robot's camera along its run (every ``every``-th pose)."""
    import io

    from PIL import Image

    from connav.geometry import SE2
    from connav.world.sim import IndoorSim

    assert isinstance(sim, IndoorSim) and isinstance(start_world, SE2)
    frames = []
    for pose in poses_own[::every]:
        world = start_world @ SE2(*pose)
        frames.append(Image.fromarray(sim.renderer.render(world, sim.config.camera).rgb))
    if not frames:
        return
    buf = io.BytesIO()
    frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:], duration=120, loop=0)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_many({p: buf.getvalue()})
