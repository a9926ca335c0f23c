"""How good is the object map? Measured on teacher-style trajectories of a generated house.

For every target, the ``start`` episode's teacher trajectory (which sees the target at its
start) is rendered; each estimator × similarity builds the target's object map from those
views. Reported per configuration:

* ``auc`` — mean over targets of the AUC of the per-view similarity for views that show the
  target (≥ 0.3 % of the pixels, within 3.2 m) against views that do not;
* ``within_1m`` — the fraction of targets whose map *claims* the target within 1 m
  (horizontal) of its centre: the map's best cell lies there and holds evidence for it
  (log-odds above 0, the prior). A map without evidence anywhere claims nothing: its arg-max
  is only the cell its views spoke least against, which in a history that starts or ends at
  the target lies near it by construction. ``median_error_m``: the median distance of the
  best cell, claimed or not;
* the control ``within_1m_erased`` — the same with the target erased from every view (the map
  should then not find it: what it still finds, it finds by the room); ``claims_erased``, how
  often such a map claims the target anywhere, and ``within_1m_erased_argmax``, how often its
  arg-max lies within 1 m all the same.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch
from scipy.stats import rankdata

from connav.config import CameraConfig, WorldConfig
from connav.data.episodes import make_episode
from connav.data.tour import TourConfig, teacher_tour
from connav.geometry import SE2
from connav.mapping.object_map import (
    COSINE_MAP_CONFIG,
    TEACHER_MAP_CONFIG,
    ObjectMap,
    ObjectMapConfig,
    ViewGeometry,
)
from connav.perception.backbones import Backbone
from connav.perception.cellhead import CellMatcher
from connav.perception.similarity import (
    cell_similarity,
    oracle_cell_similarity,
    oracle_view_similarity,
    view_similarity,
)
from connav.world.navgrid import NavGrid
from connav.world.render import Renderer
from connav.world.scene import Scene
from connav.world.targets import target_images

CONFIGS = (
    ("paper", "learned"),
    ("bearing", "learned"),
    ("paper", "head"),
    ("bearing", "head"),
    ("paper", "oracle"),
    ("bearing", "oracle"),
)


def auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (Mann–Whitney), NaN if one class is empty."""
    lab = np.asarray(labels, dtype=bool)
    n1, n0 = int(lab.sum()), int((~lab).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    r = rankdata(scores)
    return float((r[lab].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


@dataclass
class MapScore:
    estimator: str
    similarity: str
    errors_m: list[float] = dataclasses.field(default_factory=list)
    errors_erased_m: list[float] = dataclasses.field(default_factory=list)
    aucs: list[float] = dataclasses.field(default_factory=list)
    # The log-odds of each map's best cell (> 0: the map claims the target there).
    best_logodds: list[float] = dataclasses.field(default_factory=list)
    best_logodds_erased: list[float] = dataclasses.field(default_factory=list)

    def add(self, best: tuple[float, float], erased: bool = False) -> None:
        """One map's ``(error [m], best log-odds)`` (from :func:`_best_error`)."""
        (self.errors_erased_m if erased else self.errors_m).append(best[0])
        (self.best_logodds_erased if erased else self.best_logodds).append(best[1])

    def summary(self) -> dict[str, float | str | int]:
        e, lo = np.asarray(self.errors_m), np.asarray(self.best_logodds)
        ee, elo = np.asarray(self.errors_erased_m), np.asarray(self.best_logodds_erased)
        nan = float("nan")
        return {
            "estimator": self.estimator,
            "similarity": self.similarity,
            "targets": len(e),
            "auc": float(np.nanmean(self.aucs)) if self.aucs else nan,
            "within_1m": float(np.mean((e <= 1.0) & (lo > 0))) if len(e) else nan,
            "median_error_m": float(np.median(e)) if len(e) else nan,
            "within_1m_erased": float(np.mean((ee <= 1.0) & (elo > 0))) if len(ee) else nan,
            "claims_erased": float(np.mean(elo > 0)) if len(ee) else nan,
            "within_1m_erased_argmax": float(np.mean(ee <= 1.0)) if len(ee) else nan,
        }


def evaluate_object_maps(
    scene: Scene,
    backbone: Backbone,
    seed: int,
    config: WorldConfig | None = None,
    map_config: ObjectMapConfig | None = None,
    configs: Iterable[tuple[str, str]] = CONFIGS,
    target_ids: list[int] | None = None,
    control: bool = True,
    matcher: CellMatcher | None = None,
    cosine_map_config: ObjectMapConfig | None = None,
    scenario: str = "start",
) -> list[MapScore]:
    """Score each (estimator, similarity) of ``configs``; similarity ``learned`` is the
    backbone's cosine, ``head`` the cell head's logits (``matcher``, default: the shipped head),
    ``oracle`` ground truth. Head scores are mapped with ``map_config`` (default: the teacher map's
    ``TEACHER_MAP_CONFIG``), the others with ``cosine_map_config`` (``COSINE_MAP_CONFIG``).
    These are the per-episode teacher trajectories of ``scenario`` (one drive each, the
    histories ``proposed`` asks); see :func:`evaluate_tour_maps` for one tour of the house."""
    cfg = config or WorldConfig()
    hcfg = map_config or TEACHER_MAP_CONFIG
    mcfg = cosine_map_config or COSINE_MAP_CONFIG
    configs = tuple(configs)
    if any(sim == "head" for _, sim in configs) and matcher is None:
        matcher = CellMatcher(backbone)
    renderer = Renderer(scene)
    nav = NavGrid.from_scene(scene, cfg.robot, cfg.map.resolution_m)
    targets = [o for o in scene.targets if target_ids is None or o.id in target_ids]
    _, timgs = target_images(targets, nav, renderer, seed, cfg.target_image)
    temb = backbone.embed(timgs)
    tcode = matcher.target_code(timgs) if matcher is not None else temb
    scores = {c: MapScore(*c) for c in configs}
    cam = cfg.camera
    for obj, t_emb, t_code in zip(targets, temb, tcode):
        ep = make_episode(scene, nav, renderer, obj.id, scenario, seed, cfg)
        poses = [SE2(*p) for p in ep.teacher_path]
        views = [renderer.render(p, cam) for p in poses]
        rgb = np.stack([v.rgb for v in views])
        depth = np.stack([v.depth_m for v in views])
        oid = np.stack([v.object_id for v in views])
        fm = backbone.feature_map(rgb)
        emb = _unit_gap(fm)
        head_sims = _head_sims(matcher, t_code, fm, rgb)
        frac = oracle_view_similarity(np.where(depth <= 3.2, oid, -1), obj.id)
        labels = frac >= 0.003
        sims = {
            ("paper", "learned"): view_similarity(t_emb, emb),
            ("bearing", "learned"): cell_similarity(t_emb, fm),
            ("paper", "head"): head_sims,
            ("bearing", "head"): head_sims,
            ("paper", "oracle"): oracle_view_similarity(oid, obj.id),
            ("bearing", "oracle"): oracle_cell_similarity(oid, obj.id, fm.shape[-2], fm.shape[-1]),
        }
        erased_sims: dict[tuple[str, str], np.ndarray] = {}
        erased_depth = depth
        if control:
            hidden = [renderer.render(p, cam, hide_object=obj.id) for p in poses]
            hrgb = np.stack([v.rgb for v in hidden])
            erased_depth = np.stack([v.depth_m for v in hidden])
            hfm = backbone.feature_map(hrgb)
            erased_sims = {
                ("paper", "learned"): view_similarity(t_emb, _unit_gap(hfm)),
                ("bearing", "learned"): cell_similarity(t_emb, hfm),
                ("paper", "head"): _head_sims(matcher, t_code, hfm, hrgb),
                ("bearing", "head"): _head_sims(matcher, t_code, hfm, hrgb),
            }
        for key, score in scores.items():
            s = sims[key]
            kcfg = hcfg if key[1] == "head" else mcfg
            per_view = s if s.ndim == 1 else s.reshape(len(s), -1).max(axis=1)
            score.aucs.append(auc(per_view, labels))
            kcfg = dataclasses.replace(kcfg, estimator=key[0])
            score.add(_best_error(nav, cam, kcfg, poses, depth, s, obj.centre))
            if key in erased_sims:
                best = _best_error(
                    nav, cam, kcfg, poses, erased_depth, erased_sims[key], obj.centre
                )
                score.add(best, erased=True)
    return list(scores.values())


def _similarity(
    key: tuple[str, str],
    t_emb: np.ndarray,
    t_code: np.ndarray,
    target_id: int,
    emb: np.ndarray,
    fm: torch.Tensor,
    codes: np.ndarray,
    oid: np.ndarray,
    matcher: CellMatcher,
) -> np.ndarray:
    estimator, similarity = key
    if similarity == "head":
        return matcher.scores(t_code, codes)
    if similarity == "learned":
        return view_similarity(t_emb, emb) if estimator == "paper" else cell_similarity(t_emb, fm)
    if estimator == "paper":
        return oracle_view_similarity(oid, target_id)
    return oracle_cell_similarity(oid, target_id, fm.shape[-2], fm.shape[-1])


def _unit_gap(fm: torch.Tensor) -> np.ndarray:
    """The backbone's ``embed`` of images whose feature maps are ``fm`` (one CNN pass)."""
    return torch.nn.functional.normalize(fm.mean(dim=(2, 3)), dim=1).numpy()


def _head_sims(
    matcher: CellMatcher | None, t_code: np.ndarray, fm: torch.Tensor, rgb: np.ndarray
) -> np.ndarray:
    if matcher is None:
        return np.zeros((len(fm), *fm.shape[-2:]), dtype=np.float32)
    return matcher.scores(t_code, matcher.view_codes_of(fm, rgb))


def _best_error(
    nav: NavGrid,
    camera: CameraConfig,
    mcfg: ObjectMapConfig,
    poses: list[SE2],
    depth: np.ndarray,
    sims: np.ndarray,
    centre: np.ndarray,
    geometry: list[ViewGeometry] | None = None,
) -> tuple[float, float]:
    """The map's best cell: its distance from ``centre`` [m] and its log-odds (inf and -inf
    for a map without views)."""
    om = ObjectMap(nav.grid, camera, mcfg)
    for i, (p, d, s) in enumerate(zip(poses, depth, sims)):
        om.add_view(d, p, s, geometry=None if geometry is None else geometry[i])
    best = om.best_cell()
    if best is None:
        return float("inf"), float("-inf")
    xy = nav.grid.cell_to_world(np.array([best]))[0]
    logodds = float(om.logodds()[best])
    return float(np.hypot(xy[0] - centre[0], xy[1] - centre[1])), logodds


def evaluate_tour_maps(
    scene: Scene,
    matcher: CellMatcher,
    seed: int,
    config: WorldConfig | None = None,
    map_config: ObjectMapConfig | None = None,
    cosine_map_config: ObjectMapConfig | None = None,
    configs: Iterable[tuple[str, str]] = CONFIGS,
    target_ids: list[int] | None = None,
    control: bool = True,
    tour: TourConfig | None = None,
    control_targets: int | None = None,
) -> list[MapScore]:
    """The same figures on one teacher tour of the house (``connav.data.tour``): every target
    the tour sees (≥ 0.3 % of a view's pixels, within 3.2 m) gets the map of all tour views.
    The control re-renders, with the target erased, only the views that show some of it (the
    others are unchanged by erasing it); ``control_targets`` limits it to the first N targets
    the tour sees."""
    cfg = config or WorldConfig()
    hcfg = map_config or TEACHER_MAP_CONFIG
    mcfg = cosine_map_config or COSINE_MAP_CONFIG
    backbone = matcher.backbone
    renderer = Renderer(scene)
    nav = NavGrid.from_scene(scene, cfg.robot, cfg.map.resolution_m)
    cam = cfg.camera
    poses = [SE2(*p) for p in teacher_tour(nav, seed, tour)]
    views = [renderer.render(p, cam) for p in poses]
    depth = np.stack([v.depth_m for v in views])
    oid = np.stack([v.object_id for v in views])
    rgb = np.stack([v.rgb for v in views])
    fm = backbone.feature_map(rgb)
    emb = _unit_gap(fm)
    codes = matcher.view_codes_of(fm, rgb)
    targets = [o for o in scene.targets if target_ids is None or o.id in target_ids]
    _, timgs = target_images(targets, nav, renderer, seed, cfg.target_image)
    tfm = backbone.feature_map(timgs)
    temb, tcode = _unit_gap(tfm), matcher.target_codes_of(tfm, timgs)
    configs = tuple(configs)
    scores = {c: MapScore(*c) for c in configs}
    near = np.where(depth <= 3.2, oid, -1)
    # Each view's pixel count per object id, once (not one pass over every id image per target).
    ids = max([int(near.max()), *(o.id for o in targets)]) + 2  # id -1 (none) is column 0
    near_counts = np.stack([np.bincount(v.ravel() + 1, minlength=ids) for v in near])
    geoms: dict[tuple[str, tuple[int, ...]], list[ViewGeometry]] = {}

    def geometry(kcfg: ObjectMapConfig, shape: tuple[int, ...]) -> list[ViewGeometry]:
        key = (kcfg.estimator, shape)
        if key not in geoms:
            om = ObjectMap(nav.grid, cam, kcfg)
            hw = (shape[0], shape[1]) if len(shape) == 2 else (1, 1)
            geoms[key] = [om.view_geometry(d, p, hw) for d, p in zip(depth, poses)]
        return geoms[key]

    seen = 0
    for obj, t_emb, t_code in zip(targets, temb, tcode):
        # The same float32 fractions as oracle_view_similarity(near, obj.id).
        labels = (near_counts[:, obj.id + 1] / near[0].size).astype(np.float32) >= 0.003
        if not labels.any():
            continue
        seen += 1
        # Only the similarities of the asked-for configurations (the oracle's per-block pass
        # over 1,000+ id images is not free).
        sims = {
            key: _similarity(key, t_emb, t_code, obj.id, emb, fm, codes, oid, matcher)
            for key in configs
        }
        erased: dict[tuple[str, str], np.ndarray] = {}
        erased_depth = depth
        shows = np.zeros(0, dtype=np.int64)
        if control and (control_targets is None or seen <= control_targets):
            shows = np.nonzero((oid == obj.id).any(axis=(1, 2)))[0]
            hidden = [renderer.render(poses[i], cam, hide_object=obj.id) for i in shows]
            erased_depth = depth.copy()
            erased_depth[shows] = np.stack([v.depth_m for v in hidden])
            hrgb = np.stack([v.rgb for v in hidden])
            hfm = fm.clone()
            hfm[shows] = backbone.feature_map(hrgb)
            hcodes = codes.copy()
            hcodes[shows] = matcher.view_codes_of(hfm[shows], hrgb)
            erased = {
                ("paper", "learned"): view_similarity(t_emb, _unit_gap(hfm)),
                ("bearing", "learned"): cell_similarity(t_emb, hfm),
                ("paper", "head"): matcher.scores(t_code, hcodes),
                ("bearing", "head"): matcher.scores(t_code, hcodes),
            }
        for key, score in scores.items():
            kcfg = dataclasses.replace(hcfg if key[1] == "head" else mcfg, estimator=key[0])
            s = sims[key]
            per_view = s if s.ndim == 1 else s.reshape(len(s), -1).max(axis=1)
            score.aucs.append(auc(per_view, labels))
            geo = geometry(kcfg, s.shape[1:])
            score.add(_best_error(nav, cam, kcfg, poses, depth, s, obj.centre, geo))
            if key in erased:
                om = ObjectMap(nav.grid, cam, kcfg)
                hw = (s.shape[1], s.shape[2]) if s.ndim == 3 else (1, 1)
                egeo = list(geo)
                for i in shows:
                    egeo[i] = om.view_geometry(erased_depth[i], poses[i], hw)
                best = _best_error(
                    nav, cam, kcfg, poses, erased_depth, erased[key], obj.centre, egeo
                )
                score.add(best, erased=True)
    return list(scores.values())
