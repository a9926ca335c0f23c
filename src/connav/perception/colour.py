"""Colour histograms of image blocks: what a colour-invariant CNN feature leaves out.

ImageNet features are trained to ignore colour (colour jitter is one of their augmentations),
yet a magenta chair and a navy chair differ mostly by colour. The cell head therefore reads,
beside each feature cell, the colour histogram of the image block under it, and, beside the
target image's pooled features, the histogram of the image's central part (a target photo is
centred on its object).

Bins (HSV, OpenCV's ranges): a pixel is *chromatic* when its saturation is >= 64 and its value
>= 48; chromatic pixels fall into ``HUE_BINS`` hue sectors x 2 value levels (below / from 160),
the others into 4 grey levels by value. A histogram is normalised to sum 1 and square-rooted
(the Hellinger map, so that a dot product of two compares them like the Bhattacharyya
coefficient).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

HUE_BINS = 12
GREY_BINS = 4
#: Length of one histogram.
COLOUR_BINS = 2 * HUE_BINS + GREY_BINS
_CHUNK = 32  # views per pass in cell_histograms


def _rgb_batch(images: NDArray[np.uint8]) -> NDArray[np.uint8]:
    imgs = np.ascontiguousarray(images, dtype=np.uint8)
    if imgs.ndim != 4 or imgs.shape[-1] != 3:
        raise ValueError(f"images must be uint8 RGB (N, H, W, 3), got shape {imgs.shape}")
    return imgs


def colour_bins(images: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """The bin ``0 .. COLOUR_BINS - 1`` of each pixel of uint8 RGB ``(N, H, W, 3)``."""
    imgs = _rgb_batch(images)
    n, h, w, _ = imgs.shape
    if n == 0:
        return np.zeros((0, h, w), dtype=np.uint8)
    # cvtColor works per pixel: the batch goes through as one tall image.
    hsv = cv2.cvtColor(imgs.reshape(n * h, w, 3), cv2.COLOR_RGB2HSV).reshape(n, h, w, 3)
    hue, sat, val = hsv[..., 0], hsv[..., 1], hsv[..., 2]  # hue 0..179
    # All in uint8 (every bin < 2 * HUE_BINS + GREY_BINS): a batch of 224 px views is tens
    # of millions of pixels, and int64 temporaries made this cost as much as a CNN pass.
    chromatic = (sat >= 64) & (val >= 48)
    chrom_bin = hue // (180 // HUE_BINS) * 2 + (val >= 160)
    grey_bin = 2 * HUE_BINS + np.minimum(val // 64, GREY_BINS - 1)
    return np.where(chromatic, chrom_bin, grey_bin)


def _normalised(counts: np.ndarray) -> NDArray[np.float32]:
    total = counts.sum(axis=-1, keepdims=True)
    return np.sqrt(counts / np.maximum(total, 1)).astype(np.float32)


def block_edges(size: int, blocks: int) -> NDArray[np.int64]:
    """Which of ``blocks`` equal blocks each of ``size`` pixels falls in (rounded edges)."""
    inner = np.linspace(0, size, blocks + 1).round()[1:-1]
    return np.searchsorted(inner, np.arange(size), side="right").astype(np.int64)


def cell_histograms(images: NDArray[np.uint8], rows: int, cols: int) -> NDArray[np.float32]:
    """``(N, rows, cols, COLOUR_BINS)`` histograms of the image split into ``rows x cols``
    blocks (the feature map's cells)."""
    if rows < 1 or cols < 1:
        raise ValueError(f"need rows, cols >= 1, got {rows}, {cols}")
    images = _rgb_batch(images)
    n, h, w = images.shape[:3]
    block = (block_edges(h, rows)[:, None] * cols + block_edges(w, cols)[None, :]) * COLOUR_BINS
    cells = rows * cols * COLOUR_BINS
    counts = np.zeros((n, cells), dtype=np.int64)
    # A chunk of views at a time keeps the per-pixel keys in cache (a tour is 1,000+ views).
    for a in range(0, max(n, 1), _CHUNK):
        bins = colour_bins(images[a : a + _CHUNK])
        m = len(bins)
        key = (np.arange(m)[:, None, None] * cells + block[None]) + bins
        counts[a : a + m] = np.bincount(key.ravel(), minlength=m * cells).reshape(m, cells)
    return _normalised(counts.reshape(n, rows, cols, COLOUR_BINS).astype(np.float64))


def centre_histograms(images: NDArray[np.uint8], fraction: float = 0.5) -> NDArray[np.float32]:
    """``(N, COLOUR_BINS)`` histograms of each image's central ``fraction`` (of each side)."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    bins = colour_bins(images)
    n, h, w = bins.shape
    dh, dw = int(round(h * (1 - fraction) / 2)), int(round(w * (1 - fraction) / 2))
    centre = bins[:, dh : h - dh or None, dw : w - dw or None].reshape(n, -1)
    key = np.arange(n)[:, None] * COLOUR_BINS + centre
    counts = np.bincount(key.ravel(), minlength=n * COLOUR_BINS).reshape(n, COLOUR_BINS)
    return _normalised(counts.astype(np.float64))
