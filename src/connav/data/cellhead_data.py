"""Training samples for the per-cell head (``connav.perception.cellhead``), rendered from
generated houses.

Per house: each target's close-up from ``variants`` different viewpoints (the target images of
that many image seeds), and ``views`` robot-camera views at each image size, most of them aimed
near a random target from 0.5–3.2 m (so that objects appear at every place in the image and at
every size), the rest from random free poses. Each feature cell is labelled from the object-id
image: the target whose pixels cover at least ``min_fraction`` of the cell's block, background
when targets cover less than ``max_background_fraction``, otherwise ambiguous.

Use houses of other seeds than those you evaluate on: the package's head is trained on seeds
1000–1023 (see ``docs/object_map.md``), validated on 2000–2001 and evaluated on 0–7.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from connav.config import WorldConfig
from connav.errors import ConnavError, is_int
from connav.fileio import atomic_write_many
from connav.geometry import SE2
from connav.perception.backbones import Backbone
from connav.perception.cellhead import HouseSamples, block_means, check_pool
from connav.perception.colour import block_edges, cell_histograms, centre_histograms
from connav.world.houses import generate_house
from connav.world.navgrid import NavGrid
from connav.world.render import Renderer, View
from connav.world.scene import SceneObject
from connav.world.targets import target_images, target_viewpoint, viewpoint_round

#: What a cached house holds (2: colour histograms beside the features); part of its key.
_VERSION = 2


@dataclass(frozen=True)
class SampleConfig:
    views: int = 300
    variants: int = 6
    sizes: tuple[int, ...] = (128, 224)
    aimed_fraction: float = 0.8
    min_range_m: float = 0.5
    max_range_m: float = 3.2
    max_yaw_offset_deg: float = 35.0
    min_fraction: float = 0.2
    max_background_fraction: float = 0.02


@dataclass(frozen=True)
class CloseupSampleConfig:
    """Close-ups of the targets taken as *views*, beside the robot views: an image whose
    middle the object fills, as a gallery close-up shows it (``connav.eval.retrieval``) or a
    robot right in front of it. Each is taken ``60-120°`` further round the object than one of
    its target images (image seeds ``seed * 1000 + i``), rendered at every size of
    ``sizes`` and labelled cell by cell as the robot views are (``SampleConfig``'s
    fractions)."""

    per_target: int = 2
    sizes: tuple[int, ...] = (128, 224)
    #: One per size of ``sizes``: the close-ups are learnt at blocks of this many cells a
    #: side (every position, stride one cell; the head reads a block's mean features and
    #: mean cell histograms, as retrieval by blocks reads a gallery image); empty: single
    #: cells at every size.
    pools: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.pools and (
            len(self.pools) != len(self.sizes) or any(not is_int(p) or p < 1 for p in self.pools)
        ):
            raise ConnavError(
                f"close-ups need one pool (a whole number of cells, at least 1) per size "
                f"{self.sizes}, got {self.pools}"
            )


def block_labels(
    object_id: np.ndarray,
    target_ids: np.ndarray,
    h: int,
    w: int,
    cfg: SampleConfig,
    pool: int = 1,
) -> np.ndarray:
    """``(h - pool + 1, w - pool + 1)`` int16 labels of one ``(H, W)`` object-id image split
    into ``h × w`` cells, of every block of ``pool × pool`` cells (stride one cell; 1: the
    cells themselves): index into ``target_ids``, ``-1`` background, ``-2`` ambiguous."""
    hh, ww = object_id.shape
    block = (block_edges(hh, h)[:, None] * w + block_edges(ww, w)[None, :]).ravel()
    lookup = {int(t): i for i, t in enumerate(target_ids)}
    index = np.array([lookup.get(int(o), -1) for o in range(int(object_id.max()) + 1)] or [-1])
    oid = object_id.ravel()
    tix = np.where(oid >= 0, index[np.maximum(oid, 0)], -1)
    k = len(target_ids)
    per_cell = np.bincount(block * (k + 1) + tix + 1, minlength=h * w * (k + 1)).reshape(h, w, -1)
    if pool > 1:  # a block's counts: the sum of its cells'
        windows = np.lib.stride_tricks.sliding_window_view(per_cell, (pool, pool), axis=(0, 1))
        per_cell = windows.sum(axis=(-2, -1))
    bh, bw = per_cell.shape[:2]
    counts = per_cell.reshape(bh * bw, -1)
    size = counts.sum(axis=1)
    frac = counts[:, 1:] / size[:, None]
    best = frac.argmax(axis=1)
    best_frac = frac[np.arange(bh * bw), best]
    labels = np.full(bh * bw, -2, dtype=np.int16)
    labels[frac.sum(axis=1) < cfg.max_background_fraction] = -1
    labels[best_frac >= cfg.min_fraction] = best[best_frac >= cfg.min_fraction]
    return labels.reshape(bh, bw)


def _aimed_pose(nav: NavGrid, centre: np.ndarray, cfg: SampleConfig, rng: np.random.Generator):
    gx, gy = nav.grid.cell_centres()
    tx, ty = gx[nav.traversable], gy[nav.traversable]
    d = np.hypot(tx - centre[0], ty - centre[1])
    near = np.nonzero((d >= cfg.min_range_m) & (d <= cfg.max_range_m))[0]
    if len(near) == 0:
        return None
    i = near[int(rng.integers(len(near)))]
    yaw = math.atan2(centre[1] - ty[i], centre[0] - tx[i])
    yaw += math.radians(rng.uniform(-cfg.max_yaw_offset_deg, cfg.max_yaw_offset_deg))
    return SE2(float(tx[i]), float(ty[i]), yaw)


def house_samples(
    seed: int,
    backbone: Backbone,
    config: WorldConfig | None = None,
    cfg: SampleConfig | None = None,
) -> HouseSamples:
    """Render and featurise the training samples of the house of ``seed``."""
    world = config or WorldConfig()
    cfg = cfg or SampleConfig()
    nav, renderer, targets, target_ids = _house(seed, world)
    feats, tcols = [], []
    for v in range(cfg.variants):
        _, images = target_images(targets, nav, renderer, seed * 1000 + v, world.target_image)
        feats.append(backbone.feature_map(images).mean(dim=(2, 3)).numpy().astype(np.float16))
        tcols.append(centre_histograms(images).astype(np.float16))
    rng = np.random.default_rng([seed, 7])
    poses: list[SE2] = []
    while len(poses) < cfg.views:
        pose = None
        if rng.random() < cfg.aimed_fraction:
            obj = targets[int(rng.integers(len(targets)))]
            pose = _aimed_pose(nav, obj.centre, cfg, rng)
        poses.append(pose if pose is not None else nav.sample_free_pose(rng))
    cells: dict[int, np.ndarray] = {}
    labels: dict[int, np.ndarray] = {}
    colours: dict[int, np.ndarray] = {}
    for size in cfg.sizes:
        cam = dataclasses.replace(world.camera, width_px=size, height_px=size)
        views = [renderer.render(p, cam) for p in poses]
        cells[size], labels[size], colours[size] = _featurised(views, backbone, target_ids, cfg)
    return HouseSamples(np.stack(feats), cells, labels, np.stack(tcols), colours)


def _house(
    seed: int, world: WorldConfig
) -> tuple[NavGrid, Renderer, list[SceneObject], np.ndarray]:
    """The generated house of ``seed``: its nav grid, renderer, targets and their ids."""
    scene = generate_house(seed, world)
    targets = list(scene.targets)
    if not targets:
        raise ConnavError(f"house {seed} has no targets")
    nav = NavGrid.from_scene(scene, world.robot, world.map.resolution_m)
    return nav, Renderer(scene), targets, np.array([o.id for o in targets])


def _featurised(
    views: list[View], backbone: Backbone, target_ids: np.ndarray, cfg: SampleConfig, pool: int = 1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rendered views' float16 feature maps ``(N, C, h, w)``, int16 cell labels
    ``(N, h, w)`` and float16 cell colour histograms ``(N, h, w, bins)``; with ``pool`` > 1,
    those of every block of ``pool × pool`` cells (``block_means``), ``h - pool + 1`` a side."""
    rgb = np.stack([v.rgb for v in views])
    fm = backbone.feature_map(rgb)
    h, w = int(fm.shape[-2]), int(fm.shape[-1])
    labels = np.stack([block_labels(v.object_id, target_ids, h, w, cfg, pool) for v in views])
    fm, colours = block_means(fm, cell_histograms(rgb, h, w), pool)
    assert colours is not None
    return fm.numpy().astype(np.float16), labels, colours.astype(np.float16)


def closeup_samples(
    seed: int,
    backbone: Backbone,
    config: WorldConfig | None = None,
    cfg: CloseupSampleConfig | None = None,
    labels: SampleConfig | None = None,
) -> HouseSamples:
    """Render and featurise the close-up views of the house of ``seed``
    (``CloseupSampleConfig``); their ``target_features`` are empty (``(0, K, C)``): they
    join a house's robot views, not its target images (:func:`with_closeups`)."""
    world = config or WorldConfig()
    cfg = cfg or CloseupSampleConfig()
    lab = labels or SampleConfig()
    pools = cfg.pools or (1,) * len(cfg.sizes)
    for size, pool in zip(cfg.sizes, pools, strict=True):
        # Refused before anything is rendered: the feature map of one blank view.
        h, w = backbone.feature_map(np.zeros((size, size, 3), np.uint8)).shape[-2:]
        check_pool(pool, int(h), int(w), size, size)
    nav, renderer, targets, target_ids = _house(seed, world)
    icfg = world.target_image
    looks = []
    for i in range(cfg.per_target):
        for o in targets:
            base = target_viewpoint(
                o, nav, renderer, np.random.default_rng([seed * 1000 + i, o.id]), icfg
            )
            other = viewpoint_round(
                o, base, nav, renderer, np.random.default_rng([seed, o.id, i, 2]), icfg
            )
            if other is not None:
                looks.append(other)
    cells: dict[int, np.ndarray] = {}
    label_maps: dict[int, np.ndarray] = {}
    colours: dict[int, np.ndarray] = {}
    for size, pool in zip(cfg.sizes, pools, strict=True):
        views = [
            renderer.render_look(np.array(v.eye), v.yaw_rad, v.pitch_rad, size, size, icfg.hfov_deg)
            for v in looks
        ]
        cells[size], label_maps[size], colours[size] = _featurised(
            views, backbone, target_ids, lab, pool
        )
    channels = next(iter(cells.values())).shape[1] if cells else 0
    empty = np.zeros((0, len(targets), channels), np.float16)
    return HouseSamples(empty, cells, label_maps, None, colours)


def with_closeups(house: HouseSamples, closeups: HouseSamples) -> HouseSamples:
    """A house's samples with its close-up views appended to its robot views, size by size.
    Close-ups learnt at blocks (fewer than the views' cells a side) are padded to the views'
    grid with cells labelled ambiguous (``-2``), which the loss leaves out."""

    def padded(b: np.ndarray, like: np.ndarray, axes: tuple[int, int], value: float) -> np.ndarray:
        pad = [(0, 0)] * b.ndim
        for ax in axes:
            pad[ax] = (0, like.shape[ax] - b.shape[ax])
        return np.pad(b, pad, constant_values=value)

    def join(
        a: dict[int, np.ndarray], b: dict[int, np.ndarray], axes: tuple[int, int], value: float
    ) -> dict[int, np.ndarray]:
        return {
            s: np.concatenate([a[s], padded(b[s], a[s], axes, value)]) if s in b else a[s]
            for s in a
        }

    return HouseSamples(
        house.target_features,
        join(house.cells, closeups.cells, (2, 3), 0.0),
        join(house.labels, closeups.labels, (1, 2), -2),
        house.target_colours,
        join(house.colours, closeups.colours, (1, 2), 0.0),
    )


def save_samples(samples: HouseSamples, path: Path) -> None:
    arrays: dict[str, np.ndarray] = {"target_features": samples.target_features}
    if samples.target_colours is not None:
        arrays["target_colours"] = samples.target_colours
    for size in samples.cells:
        arrays[f"cells_{size}"] = samples.cells[size]
        arrays[f"labels_{size}"] = samples.labels[size]
        if size in samples.colours:
            arrays[f"colours_{size}"] = samples.colours[size]
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    atomic_write_many({path: buf.getvalue()})


def load_samples(path: Path) -> HouseSamples:
    try:
        with np.load(path) as z:
            sizes = sorted(int(k.split("_")[1]) for k in z.files if k.startswith("cells_"))
            return HouseSamples(
                z["target_features"],
                {s: z[f"cells_{s}"] for s in sizes},
                {s: z[f"labels_{s}"] for s in sizes},
                z["target_colours"] if "target_colours" in z.files else None,
                {s: z[f"colours_{s}"] for s in sizes if f"colours_{s}" in z.files},
            )
    except (OSError, KeyError, ValueError) as exc:
        raise ConnavError(f"training samples {path} are unreadable: {exc}") from exc


def cached_house_samples(
    seeds: list[int],
    backbone: Backbone,
    cache_dir: Path,
    config: WorldConfig | None = None,
    cfg: SampleConfig | None = None,
    progress: Callable[[int], None] | None = None,
    closeups: CloseupSampleConfig | None = None,
) -> list[HouseSamples]:
    """``house_samples`` for each seed, cached as ``cache_dir/house_<seed>_<key>.npz``; with
    ``closeups``, its close-up views (``closeup_samples``, cached beside them under their own
    key) appended."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    world, sample = config or WorldConfig(), cfg or SampleConfig()

    def key(*settings: object) -> str:
        # The file name carries the settings, so a cache made with others is never reused.
        return hashlib.sha256(
            repr((world, *settings, backbone.name, _VERSION)).encode()
        ).hexdigest()[:10]

    # The close-ups' key holds the robot views' settings too (their labels' fractions).
    views_key, closeups_key = key(sample), key(sample, closeups)
    out = []
    for seed in seeds:
        path = cache_dir / f"house_{seed}_{views_key}.npz"
        if path.is_file():
            s = load_samples(path)
        else:
            s = house_samples(seed, backbone, config, cfg)
            save_samples(s, path)
        if closeups is not None:
            cpath = cache_dir / f"closeups_{seed}_{closeups_key}.npz"
            if cpath.is_file():
                c = load_samples(cpath)
            else:
                c = closeup_samples(seed, backbone, config, closeups, cfg)
                save_samples(c, cpath)
            s = with_closeups(s, c)
        out.append(s)
        if progress is not None:
            progress(seed)
    return out
