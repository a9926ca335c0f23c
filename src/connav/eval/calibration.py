"""Is the head's score a log-odds? A reliability table on a held-out house.

For every labelled cell of a house's samples (``connav.data.cellhead_data``) and every one of
the house's targets, the head's score ``s`` predicts ``sigmoid(s)`` that the cell shows that
target (the score is trained as the log-odds of "target" against "background"). Binned by
score, the observed frequency of "the cell shows it" against the mean prediction is the
reliability diagram; a calibrated score lies on the diagonal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from connav.perception.cellhead import CellHead, HouseSamples


@dataclass(frozen=True)
class ReliabilityBin:
    score_low: float
    score_high: float
    pairs: int
    predicted: float  # mean sigmoid(score)
    observed: float  # fraction of the pairs whose cell shows the target


def score_pairs(
    head: CellHead, samples: HouseSamples, size: int, variant: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Scores ``(P,)`` of every (labelled cell, target) pair at image ``size`` and whether the
    cell shows that target ``(P,)`` (ambiguous cells left out)."""
    cells = samples.cells[size].astype(np.float32)
    colours = samples.colours.get(size) if head.config.colour_bins else None
    codes = head.cell_codes(cells, None if colours is None else colours.astype(np.float32))
    tf = samples.target_features[variant].astype(np.float32)[:, :, None, None]
    tcol = None
    if head.config.colour_bins and samples.target_colours is not None:
        tcol = samples.target_colours[variant].astype(np.float32)
    tcodes = head.target_code(torch.from_numpy(tf), tcol)
    lab = samples.labels[size].reshape(-1)
    keep = lab >= -1
    c = codes.reshape(-1, codes.shape[-1])[keep]
    scores = np.stack([head.scores(t, c) for t in tcodes], axis=1)  # (cells, targets)
    shows = lab[keep][:, None] == np.arange(tcodes.shape[0])[None, :]
    return scores.ravel(), shows.ravel()


def reliability(
    scores: np.ndarray, shows: np.ndarray, edges: np.ndarray | None = None
) -> list[ReliabilityBin]:
    """Bins of ``scores`` (default edges every 2 from −12 to +12, open at both ends)."""
    s = np.asarray(scores, dtype=np.float64)
    y = np.asarray(shows, dtype=bool)
    if s.shape != y.shape:
        raise ValueError(f"scores {s.shape} and labels {y.shape} differ in shape")
    e = np.arange(-12.0, 12.1, 2.0) if edges is None else np.asarray(edges, dtype=np.float64)
    full = np.concatenate([[-np.inf], e, [np.inf]])
    which = np.searchsorted(full, s, side="right") - 1
    out = []
    for b in range(len(full) - 1):
        m = which == b
        if not m.any():
            continue
        out.append(
            ReliabilityBin(
                float(full[b]),
                float(full[b + 1]),
                int(m.sum()),
                float(np.mean(1.0 / (1.0 + np.exp(-s[m])))),
                float(np.mean(y[m])),
            )
        )
    return out
