"""Close-ups learnt at blocks of cells: the labels of a block of cells, the block means the
head reads, close-ups padded into a house's views, and the refusals."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from connav.data.cellhead_data import (
    CloseupSampleConfig,
    SampleConfig,
    block_labels,
    closeup_samples,
    with_closeups,
)
from connav.errors import ConnavError
from connav.perception.backbones import make_backbone
from connav.perception.cellhead import HouseSamples, block_means
from connav.perception.colour import block_edges

LABELS = SampleConfig()  # a target >= 20 % of a block: its label; < 2 % targets: background


def test_block_labels_by_hand() -> None:
    # An 8 x 8 object-id image in 4 x 4 cells of 2 x 2 px: object 5 fills the top-left 2 x 2
    # cells, object 9 one pixel of the bottom-right cell, object 3 (not a target) a column.
    obj = np.full((8, 8), -1)
    obj[0:4, 0:4] = 5
    obj[6, 6] = 9
    obj[:, 4] = 3
    ids = np.array([5, 9])
    cells = block_labels(obj, ids, 4, 4, LABELS)
    expect_cells = np.full((4, 4), -1)
    expect_cells[0:2, 0:2] = 0
    expect_cells[3, 3] = 1  # 1 px of 4: 25 % >= 20 %
    assert np.array_equal(cells, expect_cells)
    # Blocks of 2 x 2 cells (16 px): (0, 0) all object 5; (0, 1), (1, 0) half of it; (1, 1)
    # a quarter; (2, 2) holds object 9 on 1 px of 16 (6 %: neither 20 % nor under 2 %).
    blocks = block_labels(obj, ids, 4, 4, LABELS, pool=2)
    assert np.array_equal(blocks, [[0, 0, -1], [0, 0, -1], [-1, -1, -2]])
    # One block of every cell is the whole image read as one cell.
    assert np.array_equal(
        block_labels(obj, ids, 4, 4, LABELS, pool=4), block_labels(obj, ids, 1, 1, LABELS)
    )


@settings(max_examples=60, deadline=None)
@given(
    size=st.integers(6, 40),
    cells=st.integers(1, 6),
    pool=st.integers(1, 6),
    seed=st.integers(0, 2**16),
)
def test_block_labels_against_counting_each_block(
    size: int, cells: int, pool: int, seed: int
) -> None:
    pool = min(pool, cells)
    rng = np.random.default_rng(seed)
    obj = rng.integers(-1, 4, size=(size, size))
    obj[rng.random((size, size)) < 0.6] = -1
    ids = np.array([0, 2])
    got = block_labels(obj, ids, cells, cells, LABELS, pool)
    edge = block_edges(size, cells)
    n = cells - pool + 1
    assert got.shape == (n, n)
    for r in range(n):
        for c in range(n):
            rows = (edge >= r) & (edge < r + pool)
            cols = (edge >= c) & (edge < c + pool)
            block = obj[np.ix_(rows, cols)]
            frac = np.array([np.mean(block == t) for t in ids])
            if frac.max() >= LABELS.min_fraction:
                expect = int(frac.argmax())
            elif frac.sum() < LABELS.max_background_fraction:
                expect = -1
            else:
                expect = -2
            assert got[r, c] == expect


def test_block_means_by_hand() -> None:
    fm = torch.arange(2 * 1 * 3 * 3, dtype=torch.float32).reshape(2, 1, 3, 3)
    hist = np.arange(2 * 3 * 3 * 2, dtype=np.float32).reshape(2, 3, 3, 2)
    mean_fm, mean_hist = block_means(fm, hist, 2)
    assert mean_fm.shape == (2, 1, 2, 2) and mean_hist is not None
    assert float(mean_fm[0, 0, 0, 0]) == (0 + 1 + 3 + 4) / 4
    assert float(mean_fm[1, 0, 1, 1]) == (13 + 14 + 16 + 17) / 4
    assert mean_hist.shape == (2, 2, 2, 2)
    assert np.allclose(mean_hist[0, 0, 1], hist[0, 0:2, 1:3].mean(axis=(0, 1)))
    same_fm, same_hist = block_means(fm, hist, 1)
    assert same_fm is fm and same_hist is hist
    features_only, none = block_means(fm, None, 3)
    assert none is None and float(features_only[0, 0, 0, 0]) == 4.0


def test_with_closeups_pads_blocks_into_the_views_grid() -> None:
    rng = np.random.default_rng(1)
    house = HouseSamples(
        rng.normal(size=(2, 3, 8)).astype(np.float16),
        {128: rng.normal(size=(4, 8, 4, 4)).astype(np.float16)},
        {128: rng.integers(-2, 3, size=(4, 4, 4)).astype(np.int16)},
        rng.random((2, 3, 5)).astype(np.float16),
        {128: rng.random((4, 4, 4, 5)).astype(np.float16)},
    )
    blocks = HouseSamples(
        np.zeros((0, 3, 8), np.float16),
        {128: rng.normal(size=(3, 8, 3, 3)).astype(np.float16)},
        {128: rng.integers(-1, 3, size=(3, 3, 3)).astype(np.int16)},
        None,
        {128: rng.random((3, 3, 3, 5)).astype(np.float16)},
    )
    joined = with_closeups(house, blocks)
    assert joined.cells[128].shape == (7, 8, 4, 4)
    assert np.array_equal(joined.cells[128][4:, :, :3, :3], blocks.cells[128])
    assert np.array_equal(joined.labels[128][4:, :3, :3], blocks.labels[128])
    assert np.array_equal(joined.colours[128][4:, :3, :3], blocks.colours[128])
    # The padding: no features, no colour, and labelled ambiguous, so the loss leaves it out.
    assert not joined.cells[128][4:, :, 3, :].any() and not joined.cells[128][4:, :, :, 3].any()
    assert (joined.labels[128][4:, 3, :] == -2).all() and (joined.labels[128][4:, :, 3] == -2).all()
    assert not joined.colours[128][4:, 3].any()
    assert np.array_equal(joined.cells[128][:4], house.cells[128])


@pytest.fixture(scope="module")
def backbone():  # type: ignore[no-untyped-def]
    return make_backbone("efficientnet_lite0")


def test_closeups_at_blocks_are_the_block_means_of_their_cells(backbone) -> None:  # type: ignore[no-untyped-def]
    cells = closeup_samples(1000, backbone, cfg=CloseupSampleConfig(per_target=1, sizes=(128,)))
    blocks = closeup_samples(
        1000, backbone, cfg=CloseupSampleConfig(per_target=1, sizes=(128,), pools=(2,))
    )
    n = len(cells.cells[128])
    assert blocks.cells[128].shape == (n, 1280, 3, 3) and blocks.labels[128].shape == (n, 3, 3)
    # The same renders: each block's features are the mean of its 2 x 2 cells' (to float16).
    fm = torch.from_numpy(cells.cells[128].astype(np.float32))
    means = torch.nn.functional.avg_pool2d(fm, 2, stride=1).numpy()
    assert np.allclose(blocks.cells[128].astype(np.float32), means, atol=2e-2)
    col = cells.colours[128].astype(np.float32)
    assert np.allclose(blocks.colours[128][:, 1, 1], col[:, 1:3, 1:3].mean(axis=(1, 2)), atol=2e-3)
    # The middle block of a close-up is its object's (it fills the image's centre).
    assert np.mean(blocks.labels[128][:, 1, 1] >= 0) > 0.9


@pytest.mark.parametrize(
    "sizes, pools",
    [((128, 224), (2,)), ((128,), (0,)), ((128,), (1.5,)), ((128,), (True,))],
)
def test_closeup_pools_are_checked(sizes: tuple[int, ...], pools: tuple[int, ...]) -> None:
    with pytest.raises(ConnavError, match="pool"):
        CloseupSampleConfig(per_target=1, sizes=sizes, pools=pools)


def test_a_block_larger_than_the_view_is_refused_before_rendering(  # type: ignore[no-untyped-def]
    backbone, monkeypatch
) -> None:
    import connav.data.cellhead_data as data

    def no_house(*args: object) -> None:
        raise AssertionError("the house was built before the block size was checked")

    monkeypatch.setattr(data, "_house", no_house)
    match = r"in \[1, 4\] cells \(a 128 x 128 px image's feature map is 4 x 4 cells\), got 5"
    with pytest.raises(ConnavError, match=match):
        closeup_samples(
            1000, backbone, cfg=CloseupSampleConfig(per_target=1, sizes=(128,), pools=(5,))
        )
