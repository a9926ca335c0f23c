"""The reliability table of the head's scores."""

from __future__ import annotations

import math

import numpy as np
import pytest

from connav.eval.calibration import reliability, score_pairs
from connav.perception.cellhead import CellHead, CellHeadConfig, HouseSamples


def test_reliability_by_hand() -> None:
    scores = np.array([-13.0, -1.0, -0.5, 1.0, 13.0])
    shows = np.array([False, False, True, True, True])
    bins = reliability(scores, shows, np.array([-2.0, 0.0, 2.0]))
    assert [(b.score_low, b.score_high, b.pairs) for b in bins] == [
        (-math.inf, -2.0, 1),
        (-2.0, 0.0, 2),
        (0.0, 2.0, 1),
        (2.0, math.inf, 1),
    ]
    sig = lambda x: 1.0 / (1.0 + math.exp(-x))  # noqa: E731
    assert bins[1].predicted == pytest.approx((sig(-1.0) + sig(-0.5)) / 2)
    assert [b.observed for b in bins] == [0.0, 0.5, 1.0, 1.0]
    with pytest.raises(ValueError, match="shape"):
        reliability(scores, shows[:2])


def test_score_pairs_agree_with_the_head() -> None:
    rng = np.random.default_rng(0)
    head = CellHead(CellHeadConfig(in_dim=6, hidden_dim=8, out_dim=4, colour_bins=3))
    cells = rng.normal(size=(5, 6, 2, 2)).astype(np.float16)
    colours = rng.random(size=(5, 2, 2, 3)).astype(np.float16)
    labels = rng.integers(-2, 3, size=(5, 2, 2)).astype(np.int16)
    tfeat = rng.normal(size=(1, 3, 6)).astype(np.float16)
    tcol = rng.random(size=(1, 3, 3)).astype(np.float16)
    samples = HouseSamples(tfeat, {4: cells}, {4: labels}, tcol, {4: colours})
    scores, shows = score_pairs(head, samples, 4)
    keep = labels.reshape(-1) >= -1
    assert scores.shape == shows.shape == (int(keep.sum()) * 3,)
    codes = head.cell_codes(cells.astype(np.float32), colours.astype(np.float32))
    tcodes = head.target_code(
        tfeat[0].astype(np.float32)[:, :, None, None], tcol[0].astype(np.float32)
    )
    want = np.stack([head.scores(t, codes).reshape(-1)[keep] for t in tcodes], axis=1)
    np.testing.assert_allclose(scores, want.ravel(), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(
        shows.reshape(-1, 3).argmax(axis=1)[shows.reshape(-1, 3).any(1)],
        labels.reshape(-1)[keep][labels.reshape(-1)[keep] >= 0],
    )
