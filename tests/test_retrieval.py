"""Targets are distinguishable: each target image retrieves its own object among close-ups of
all targets taken 60–120° further round, with the default backbone at the default size."""

from __future__ import annotations

import numpy as np
import pytest

from connav.eval.retrieval import (
    evaluate_retrieval,
    head_similarities,
    retrieval_ranks,
    similarity_ranks,
)
from connav.perception.backbones import DEFAULT_BACKBONE, make_backbone
from connav.perception.cellhead import CellMatcher
from connav.world.houses import generate_house


def test_retrieval_ranks_by_hand() -> None:
    q = np.array([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]])
    g = np.array([[0.8, 0.6], [1.0, 0.0], [0.6, 0.8]])
    # row 0: own 0.8, beaten by 1.0 -> rank 1; row 1: own 0.0, beaten by 0.6 and 0.8 -> 2;
    # row 2: own 1.0, nothing beats it -> 0.
    assert retrieval_ranks(q, g).tolist() == [1, 2, 0]


def test_ties_count_against_the_query() -> None:
    q = np.array([[1.0, 0.0]])
    g = np.array([[1.0, 0.0]])
    assert retrieval_ranks(q, g).tolist() == [0]
    assert retrieval_ranks(np.array([[1.0, 0.0], [1.0, 0.0]]), np.ones((2, 2))).tolist() == [1, 1]


def test_similarity_ranks_by_hand() -> None:
    sim = np.array([[0.9, 0.2, 0.9], [0.5, 0.1, 0.3], [0.0, 0.4, 0.7]])
    # row 0: own 0.9 tied by 0.9 -> 1; row 1: own 0.1 beaten by 0.5 and 0.3 -> 2; row 2: 0.
    assert similarity_ranks(sim).tolist() == [1, 2, 0]


def test_head_similarity_is_each_gallery_images_best_cell() -> None:
    # Independent route: the matcher's per-cell logits of each pair, maximised over cells.
    matcher = CellMatcher(make_backbone(DEFAULT_BACKBONE))
    rng = np.random.default_rng(0)
    queries = rng.integers(0, 256, size=(2, 64, 64, 3), dtype=np.uint8)
    gallery = rng.integers(0, 256, size=(3, 96, 96, 3), dtype=np.uint8)
    sim = head_similarities(matcher, queries, gallery)
    t, c = matcher.target_code(queries), matcher.view_codes(gallery)
    assert sim.shape == (2, 3) and c.shape[1:3] == (3, 3)
    for i in range(2):
        for j in range(3):
            assert sim[i, j] == pytest.approx(
                float(matcher.scores(t[i], c[j : j + 1]).max()), abs=1e-4
            )


def test_pooled_head_similarity_is_the_best_block_of_cells() -> None:
    """``pool``: the head on every ``pool x pool`` block's mean features and mean cell
    histograms, by hand for a 3 x 3 map; pool 1 is the single cells; a block larger than the
    map is refused."""
    import torch

    from connav.errors import ConnavError
    from connav.perception.colour import cell_histograms

    matcher = CellMatcher(make_backbone(DEFAULT_BACKBONE))
    rng = np.random.default_rng(1)
    queries = rng.integers(0, 256, size=(2, 64, 64, 3), dtype=np.uint8)
    gallery = rng.integers(0, 256, size=(2, 96, 96, 3), dtype=np.uint8)
    assert np.array_equal(
        head_similarities(matcher, queries, gallery, 1),
        head_similarities(matcher, queries, gallery),
    )
    sim = head_similarities(matcher, queries, gallery, 2)
    fm = torch.as_tensor(matcher.backbone.feature_map(gallery)).numpy()  # (2, C, 3, 3)
    hist = cell_histograms(gallery, 3, 3)
    t = matcher.target_code(queries)
    for j in range(2):
        best = np.full(2, -np.inf)
        for r in range(2):
            for c in range(2):
                f = fm[j : j + 1, :, r : r + 2, c : c + 2].mean(axis=(2, 3), keepdims=True)
                h = hist[j : j + 1, r : r + 2, c : c + 2].mean(axis=(1, 2), keepdims=True)
                code = matcher.head.cell_codes(f, h)
                best = np.maximum(best, [float(matcher.scores(q, code).max()) for q in t])
        np.testing.assert_allclose(sim[:, j], best, atol=1e-4)
    with pytest.raises(ConnavError, match="pool must be"):
        head_similarities(matcher, queries, gallery, 4)


@pytest.mark.slow
def test_targets_of_a_generated_house_are_distinguishable() -> None:
    scene = generate_house(0)
    res = evaluate_retrieval(scene, make_backbone(DEFAULT_BACKBONE), seed=0, control=True)
    assert res.n_targets >= 100
    assert res.n_queries >= 100, "too few targets have a clear viewpoint 60-120 deg round"
    assert res.top1 >= 0.5, res.as_dict()
    assert res.top5 >= 0.8, res.as_dict()
    # The control: with the object erased from the target image, retrieval falls to about
    # chance (1 % top-1), so what is recognised is the object, not its room.
    assert res.erased_top1 <= 0.1, res.as_dict()


def test_one_pool_per_similarity_or_one_for_all() -> None:
    from connav.errors import ConnavError
    from connav.eval.retrieval import evaluate_retrievals
    from connav.perception.cellhead import load_cell_head

    scene = generate_house(0)
    backbone = make_backbone(DEFAULT_BACKBONE)
    with pytest.raises(ConnavError, match="one pool per similarity"):
        evaluate_retrievals(scene, backbone, 0, [None], pool=[1, 2])
    matcher = CellMatcher(backbone, load_cell_head())
    # A block larger than the gallery's feature map is refused for the head, not the cosine.
    with pytest.raises(ConnavError, match=r"pool must be .* got 5"):
        evaluate_retrievals(scene, backbone, 0, [None, matcher], gallery_px=128, pool=[9, 5])
