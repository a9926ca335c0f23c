"""Colour histograms of image blocks (the cell head's colour input)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from connav.perception.colour import (
    COLOUR_BINS,
    HUE_BINS,
    block_edges,
    cell_histograms,
    centre_histograms,
    colour_bins,
)


def test_bins_by_hand() -> None:
    # OpenCV hue (0..179): red 0, green 60, blue 120; 12 sectors of 15; two value levels.
    pixels = {
        (255, 0, 0): 0 * 2 + 1,  # bright red
        (100, 0, 0): 0 * 2 + 0,  # dark red (value 100 < 160)
        (0, 255, 0): 4 * 2 + 1,  # green: hue 60 -> sector 4
        (0, 0, 255): 8 * 2 + 1,  # blue: hue 120 -> sector 8
        (0, 0, 0): 2 * HUE_BINS + 0,  # black
        (255, 255, 255): 2 * HUE_BINS + 3,  # white
        (128, 128, 128): 2 * HUE_BINS + 2,  # grey, value 128 -> level 2
        (20, 0, 0): 2 * HUE_BINS + 0,  # too dark to have a hue
    }
    img = np.array([list(pixels)], dtype=np.uint8)[None]  # (1, 1, 8, 3)
    assert colour_bins(img)[0, 0].tolist() == list(pixels.values())


def test_cell_histograms_by_hand() -> None:
    img = np.zeros((1, 4, 4, 3), dtype=np.uint8)
    img[0, :, :2] = (255, 0, 0)  # left half bright red
    img[0, :, 2:] = (255, 255, 255)  # right half white
    img[0, 0, 3] = (0, 0, 0)  # one black pixel top right
    h = cell_histograms(img, 2, 2)
    assert h.shape == (1, 2, 2, COLOUR_BINS)
    np.testing.assert_allclose(h[0, 0, 0, 1], 1.0)  # all red
    np.testing.assert_allclose(h[0, 0, 1, 2 * HUE_BINS + 3], np.sqrt(3 / 4))  # 3 of 4 white
    np.testing.assert_allclose(h[0, 0, 1, 2 * HUE_BINS], np.sqrt(1 / 4))  # 1 black
    np.testing.assert_allclose(h[0, 1, 1, 2 * HUE_BINS + 3], 1.0)
    c = centre_histograms(img, 0.5)  # the central 2 x 2: two red, two white
    np.testing.assert_allclose(c[0, 1], np.sqrt(0.5))
    np.testing.assert_allclose(c[0, 2 * HUE_BINS + 3], np.sqrt(0.5))


@settings(max_examples=40, deadline=None)
@given(
    arrays(
        np.uint8, st.tuples(st.integers(1, 3), st.integers(2, 12), st.integers(2, 12), st.just(3))
    ),
    st.integers(1, 4),
    st.integers(1, 4),
)
def test_cells_add_up_to_the_image(images: np.ndarray, rows: int, cols: int) -> None:
    _, h, w, _ = images.shape
    hist = cell_histograms(images, rows, cols).astype(np.float64)
    sizes = np.bincount(block_edges(h, rows), minlength=rows)[:, None] * np.bincount(
        block_edges(w, cols), minlength=cols
    )
    nonempty = sizes > 0
    # Each non-empty cell's squared histogram is a distribution; pixel counts add up.
    np.testing.assert_allclose((hist**2).sum(axis=-1)[:, nonempty], 1.0, rtol=1e-5)
    counts = (hist**2 * sizes[None, :, :, None]).sum(axis=(1, 2))
    whole = centre_histograms(images, 1.0).astype(np.float64) ** 2 * (h * w)
    np.testing.assert_allclose(counts, whole, atol=1e-3)


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="RGB"):
        colour_bins(np.zeros((4, 4, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match="rows, cols"):
        cell_histograms(np.zeros((1, 4, 4, 3), dtype=np.uint8), 0, 2)
    with pytest.raises(ValueError, match="fraction"):
        centre_histograms(np.zeros((1, 4, 4, 3), dtype=np.uint8), 0.0)


def test_a_long_batch_equals_its_views_one_by_one() -> None:
    # More views than one pass takes (the histograms are built a chunk at a time), and none.
    images = np.random.default_rng(3).integers(0, 256, (70, 14, 14, 3), dtype=np.uint8)
    whole = cell_histograms(images, 7, 7)
    alone = np.concatenate([cell_histograms(images[i : i + 1], 7, 7) for i in range(70)])
    np.testing.assert_array_equal(whole, alone)
    assert cell_histograms(images[:0], 7, 7).shape == (0, 7, 7, COLOUR_BINS)
    with pytest.raises(ValueError, match="RGB"):
        cell_histograms(np.zeros((4, 4, 3), dtype=np.uint8), 2, 2)
