"""How good is the object map? Measured on teacher-style trajectories of a generated house.

For every target, the ``start`` episode's teacher trajectory (which sees the target at its
start) is rendered; each estimator × similarity builds the target's object map from those
views. Reported per configuration:

* ``auc`` — mean over targets of the AUC of the per-view similarity for views that show the
  target (≥ 0.3 % of the pixels, within 3.2 m) against views that do not;
* ``within_1m`` — the fraction of targets whose map's best cell lies within 1 m (horizontal) of
  the target's centre; ``median_error_m`` the median of that distance;
* the control ``within_1m_erased`` — the same with the target erased from every view (the map
  should then not find it: what it still finds, it finds by the room).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy.stats import rankdata

from connav.config import CameraConfig, WorldConfig
from connav.data.episodes import make_episode
from connav.geometry import SE2
from connav.mapping.object_map import ObjectMap, ObjectMapConfig
from connav.perception.backbones import Backbone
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

CONFIGS = (("paper", "learned"), ("bearing", "learned"), ("paper", "oracle"), ("bearing", "oracle"))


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

    def summary(self) -> dict[str, float | str | int]:
        e = np.asarray(self.errors_m)
        ee = np.asarray(self.errors_erased_m)
        return {
            "estimator": self.estimator,
            "similarity": self.similarity,
            "targets": len(e),
            "auc": float(np.nanmean(self.aucs)) if self.aucs else float("nan"),
            "within_1m": float(np.mean(e <= 1.0)) if len(e) else float("nan"),
            "median_error_m": float(np.median(e)) if len(e) else float("nan"),
            "within_1m_erased": float(np.mean(ee <= 1.0)) if len(ee) else float("nan"),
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
) -> list[MapScore]:
    cfg = config or WorldConfig()
    mcfg = map_config or ObjectMapConfig()
    renderer = Renderer(scene)
    nav = NavGrid.from_scene(scene, cfg.robot, cfg.map.resolution_m)
    targets = [o for o in scene.targets if target_ids is None or o.id in target_ids]
    _, timgs = target_images(targets, nav, renderer, seed, cfg.target_image)
    temb = backbone.embed(timgs)
    scores = {c: MapScore(*c) for c in configs}
    cam = cfg.camera
    for obj, t_emb in zip(targets, temb):
        ep = make_episode(scene, nav, renderer, obj.id, "start", seed, cfg)
        poses = [SE2(*p) for p in ep.teacher_path]
        views = [renderer.render(p, cam) for p in poses]
        rgb = np.stack([v.rgb for v in views])
        depth = np.stack([v.depth_m for v in views])
        oid = np.stack([v.object_id for v in views])
        fm = backbone.feature_map(rgb)
        emb = backbone.embed(rgb)
        frac = oracle_view_similarity(np.where(depth <= 3.2, oid, -1), obj.id)
        labels = frac >= 0.003
        sims = {
            ("paper", "learned"): view_similarity(t_emb, emb),
            ("bearing", "learned"): cell_similarity(t_emb, fm),
            ("paper", "oracle"): oracle_view_similarity(oid, obj.id),
            ("bearing", "oracle"): oracle_cell_similarity(oid, obj.id, fm.shape[-2], fm.shape[-1]),
        }
        erased_sims: dict[tuple[str, str], np.ndarray] = {}
        erased_depth = depth
        if control:
            hidden = [renderer.render(p, cam, hide_object=obj.id) for p in poses]
            hrgb = np.stack([v.rgb for v in hidden])
            erased_depth = np.stack([v.depth_m for v in hidden])
            erased_sims = {
                ("paper", "learned"): view_similarity(t_emb, backbone.embed(hrgb)),
                ("bearing", "learned"): cell_similarity(t_emb, backbone.feature_map(hrgb)),
            }
        for key, score in scores.items():
            s = sims[key]
            per_view = s if s.ndim == 1 else s.reshape(len(s), -1).max(axis=1)
            score.aucs.append(auc(per_view, labels))
            score.errors_m.append(
                _best_error(
                    nav,
                    cam,
                    dataclasses.replace(mcfg, estimator=key[0]),
                    poses,
                    depth,
                    s,
                    obj.centre,
                )
            )
            if key in erased_sims:
                score.errors_erased_m.append(
                    _best_error(
                        nav,
                        cam,
                        dataclasses.replace(mcfg, estimator=key[0]),
                        poses,
                        erased_depth,
                        erased_sims[key],
                        obj.centre,
                    )
                )
    return list(scores.values())


def _best_error(
    nav: NavGrid,
    camera: CameraConfig,
    mcfg: ObjectMapConfig,
    poses: list[SE2],
    depth: np.ndarray,
    sims: np.ndarray,
    centre: np.ndarray,
) -> float:
    om = ObjectMap(nav.grid, camera, mcfg)
    for p, d, s in zip(poses, depth, sims):
        om.add_view(d, p, s)
    best = om.best_cell()
    if best is None:
        return float("inf")
    xy = nav.grid.cell_to_world(np.array([best]))[0]
    return float(np.hypot(xy[0] - centre[0], xy[1] - centre[1]))
