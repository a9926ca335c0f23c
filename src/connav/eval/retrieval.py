"""Are the targets distinguishable? Retrieval of each target image among close-ups of all
targets taken 60–120° further round.

For every target with such a second viewpoint, the target image is the query and the
round-view close-ups of all those targets are the gallery. Two similarities: the backbone's
cosine (dot product of L2-normalised global embeddings), and, given a ``CellMatcher``, the
per-cell head's, as the object map reads it: a gallery image scores the best of its cells'
logits against the query's code. Top-k is the fraction of queries
whose own object ranks within the first k (ties count against the query). The control
erases the object from each target image: what is still retrieved then is the room.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from connav.config import TargetImageConfig, WorldConfig
from connav.errors import ConnavError
from connav.perception.backbones import Backbone
from connav.perception.cellhead import CellMatcher, block_means, check_pool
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
    return similarity_ranks(query @ gallery.T)


def similarity_ranks(sim: np.ndarray) -> np.ndarray:
    """Rank of entry ``(i, i)`` within row ``i`` of a ``(Q, Q)`` similarity matrix (ties count
    against the query)."""
    own = np.diag(sim)[:, None]
    return (sim >= own).sum(axis=1) - 1


def head_similarities(
    matcher: CellMatcher, queries: np.ndarray, gallery: np.ndarray, pool: int = 1
) -> np.ndarray:
    """``(Q, G)`` similarities of uint8 query images ``(Q, H, W, 3)`` to gallery images: the
    best cell logit of each gallery image against each query's target code. ``pool`` > 1
    scores blocks of ``pool × pool`` cells instead (every position, stride one cell): the
    head reads a block's mean features and the mean of its cells' colour histograms (the
    histogram of the block, the cells being equal), as it reads one cell."""
    if pool == 1:
        codes = matcher.view_codes(gallery)  # (G, h, w, D)
    else:
        codes = pooled_view_codes(matcher, gallery, pool)
    return np.stack(
        [
            matcher.scores(t, codes).reshape(len(codes), -1).max(axis=1)
            for t in matcher.target_code(queries)
        ]
    )


def pooled_view_codes(matcher: CellMatcher, images: np.ndarray, pool: int) -> np.ndarray:
    """``(N, h − pool + 1, w − pool + 1, D)`` codes of every ``pool × pool`` block of the
    views' cells: the head on the block's mean features (and mean cell histograms)."""
    import torch

    from connav.perception.colour import cell_histograms

    fm = torch.as_tensor(matcher.backbone.feature_map(images))
    h, w = int(fm.shape[-2]), int(fm.shape[-1])
    check_pool(pool, h, w, images.shape[-2], images.shape[-3])
    hist = cell_histograms(images, h, w) if matcher.head.config.colour_bins else None
    return matcher.head.cell_codes(*block_means(fm, hist, pool))


def evaluate_retrieval(
    scene: Scene,
    backbone: Backbone,
    seed: int,
    config: WorldConfig | None = None,
    image_config: TargetImageConfig | None = None,
    nav: NavGrid | None = None,
    renderer: Renderer | None = None,
    control: bool = False,
    matcher: CellMatcher | None = None,
    gallery_px: int | None = None,
    pool: int = 1,
) -> RetrievalResult:
    """Retrieval over ``scene``'s targets with the backbone's cosine, or with ``matcher``'s
    head when given; ``control`` also scores queries with the object erased from the target
    image (chance is ``1 / n_queries``). ``gallery_px``: the side of the gallery's close-ups
    (default: the queries' ``image_config``), e.g. the robot camera's 128 px against 224 px
    target images; ``pool``: the head scores blocks of ``pool × pool`` cells
    (:func:`head_similarities`)."""
    (res,) = evaluate_retrievals(
        scene,
        backbone,
        seed,
        [matcher],
        config,
        image_config,
        nav,
        renderer,
        control,
        gallery_px,
        pool,
    )
    return res


def evaluate_retrievals(
    scene: Scene,
    backbone: Backbone,
    seed: int,
    matchers: Sequence[CellMatcher | None],
    config: WorldConfig | None = None,
    image_config: TargetImageConfig | None = None,
    nav: NavGrid | None = None,
    renderer: Renderer | None = None,
    control: bool = False,
    gallery_px: int | None = None,
    pool: int | Sequence[int] = 1,
) -> list[RetrievalResult]:
    """:func:`evaluate_retrieval` once per entry of ``matchers`` (None: the backbone's cosine)
    on the same rendered queries, gallery and erased queries; ``pool``: one block size for
    every head, or one per entry of ``matchers`` (the cosine's is ignored)."""
    cfg = config or WorldConfig()
    icfg = image_config or cfg.target_image
    renderer = renderer or Renderer(scene)
    nav = nav or NavGrid.from_scene(scene, cfg.robot, cfg.map.resolution_m)
    targets = scene.targets
    gcfg = icfg
    if gallery_px is not None:
        gcfg = dataclasses.replace(icfg, width_px=gallery_px, height_px=gallery_px)
    pools = [pool] * len(matchers) if isinstance(pool, int) else list(pool)
    if len(pools) != len(matchers):
        raise ConnavError(f"need one pool per similarity, got {len(pools)} for {len(matchers)}")
    if any(p != 1 and m is not None for p, m in zip(pools, matchers)):
        # Refused before anything is rendered: the feature map of one blank close-up.
        blank = np.zeros((gcfg.height_px, gcfg.width_px, 3), np.uint8)
        h, w = backbone.feature_map(blank).shape[-2:]
        for p, m in zip(pools, matchers):
            if m is not None:
                check_pool(p, int(h), int(w), gcfg.width_px, gcfg.height_px)
    views, images = target_images(targets, nav, renderer, seed, icfg)
    keep, round_images = [], []
    for i, (obj, view) in enumerate(zip(targets, views)):
        other = viewpoint_round(
            obj, view, nav, renderer, np.random.default_rng([seed, obj.id, 1]), icfg
        )
        if other is not None:
            keep.append(i)
            round_images.append(render_closeup(renderer, other, gcfg))
    if not keep:
        empty = RetrievalResult(len(targets), 0, 0.0, 0.0, np.zeros(0, dtype=np.int64))
        return [empty for _ in matchers]
    gallery = np.stack(round_images)
    erased = None
    if control:
        erased = np.stack(
            [render_closeup(renderer, views[i], icfg, hide_object=True) for i in keep]
        )
    out = []
    for matcher, p in zip(matchers, pools):
        ranks = _ranks(matcher, backbone, images[keep], gallery, p)
        erased_top1 = erased_top5 = float("nan")
        if erased is not None:
            erased_ranks = _ranks(matcher, backbone, erased, gallery, p)
            erased_top1 = float(np.mean(erased_ranks == 0))
            erased_top5 = float(np.mean(erased_ranks < 5))
        out.append(
            RetrievalResult(
                n_targets=len(targets),
                n_queries=len(keep),
                top1=float(np.mean(ranks == 0)),
                top5=float(np.mean(ranks < 5)),
                ranks=ranks,
                erased_top1=erased_top1,
                erased_top5=erased_top5,
            )
        )
    return out


def _ranks(
    matcher: CellMatcher | None,
    backbone: Backbone,
    queries: np.ndarray,
    gallery: np.ndarray,
    pool: int = 1,
) -> np.ndarray:
    """Each query's own gallery image's rank, by the head (``matcher``) or the cosine."""
    if matcher is not None:
        return similarity_ranks(head_similarities(matcher, queries, gallery, pool))
    return retrieval_ranks(backbone.embed(queries), backbone.embed(gallery))
