"""Are the targets distinguishable? Retrieval of each target image among close-ups of all
targets taken 60–120° further round.

For every target with such a second viewpoint, the target image is the query and the
round-view close-ups of all those targets are the gallery; similarity is the backbone's
cosine (dot product of L2-normalised global embeddings). Top-k is the fraction of queries
whose own object ranks within the first k (ties count against the query). The control
erases the object from each target image: what is still retrieved then is the room.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from connav.config import TargetImageConfig, WorldConfig
from connav.perception.backbones import Backbone
from connav.world.navgrid import NavGrid
from connav.world.render import Renderer
from connav.world.scene import Scene
from connav.world.targets import render_closeup, target_images, viewpoint_round


@dataclass(frozen=True)
class RetrievalResult:
    n_targets: int  # targets in the scene
    n_queries: int  # targets with a clear viewpoint further round
    top1: float
    top5: float
    ranks: np.ndarray  # (n_queries,) 0 = own object ranked first
    # The control: the same queries rendered with their object erased.
    erased_top1: float = float("nan")
    erased_top5: float = float("nan")

    def as_dict(self) -> dict[str, float | int]:
        return {
            "n_targets": self.n_targets,
            "n_queries": self.n_queries,
            "top1": self.top1,
            "top5": self.top5,
            "erased_top1": self.erased_top1,
            "erased_top5": self.erased_top5,
        }


def retrieval_ranks(query: np.ndarray, gallery: np.ndarray) -> np.ndarray:
    """Rank of the matching gallery row for each query row (row ``i`` matches row ``i``)."""
    sim = query @ gallery.T
    own = np.diag(sim)[:, None]
    return (sim >= own).sum(axis=1) - 1


def evaluate_retrieval(
    scene: Scene,
    backbone: Backbone,
    seed: int,
    config: WorldConfig | None = None,
    image_config: TargetImageConfig | None = None,
    nav: NavGrid | None = None,
    renderer: Renderer | None = None,
    control: bool = False,
) -> RetrievalResult:
    """Retrieval over ``scene``'s targets; ``control`` also scores queries with the object
    erased from the target image (chance is ``1 / n_queries``)."""
    cfg = config or WorldConfig()
    icfg = image_config or cfg.target_image
    renderer = renderer or Renderer(scene)
    nav = nav or NavGrid.from_scene(scene, cfg.robot, cfg.map.resolution_m)
    targets = scene.targets
    views, images = target_images(targets, nav, renderer, seed, icfg)
    keep, round_images = [], []
    for i, (obj, view) in enumerate(zip(targets, views)):
        other = viewpoint_round(
            obj, view, nav, renderer, np.random.default_rng([seed, obj.id, 1]), icfg
        )
        if other is not None:
            keep.append(i)
            round_images.append(render_closeup(renderer, other, icfg))
    if not keep:
        return RetrievalResult(len(targets), 0, 0.0, 0.0, np.zeros(0, dtype=np.int64))
    q = backbone.embed(images[keep])
    g = backbone.embed(np.stack(round_images))
    ranks = retrieval_ranks(q, g)
    erased_top1 = erased_top5 = float("nan")
    if control:
        erased = np.stack(
            [render_closeup(renderer, views[i], icfg, hide_object=True) for i in keep]
        )
        erased_ranks = retrieval_ranks(backbone.embed(erased), g)
        erased_top1 = float(np.mean(erased_ranks == 0))
        erased_top5 = float(np.mean(erased_ranks < 5))
    return RetrievalResult(
        n_targets=len(targets),
        n_queries=len(keep),
        top1=float(np.mean(ranks == 0)),
        top5=float(np.mean(ranks < 5)),
        ranks=ranks,
        erased_top1=erased_top1,
        erased_top5=erased_top5,
    )
