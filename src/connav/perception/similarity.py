"""Similarity between a target and views: one score per view, or one per image column.

* ``view_similarity``: cosine of global (average-pooled) embeddings — the paper's measure.
* ``column_similarity``: the target's global embedding against every cell of a view's last-block
  feature map (each cell L2-normalised), max over the rows of each feature column: where in
  the view, by bearing, the target most likely is.
* ``oracle_*``: the same shapes from the ground-truth object-id image (the fraction of a
  view's, or a column's, pixels showing the target). For ablation only: it reads ground truth.
"""

from __future__ import annotations

import itertools

import numpy as np
import torch


def _unit(x: np.ndarray, axis: int) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=axis, keepdims=True), 1e-12)


def view_similarity(target_embedding: np.ndarray, view_embeddings: np.ndarray) -> np.ndarray:
    """``(N,)`` cosine similarities of a ``(C,)`` target embedding and ``(N, C)`` views."""
    return (_unit(view_embeddings, 1) @ _unit(target_embedding, 0)).astype(np.float32)


def column_similarity(
    target_embedding: np.ndarray, view_feature_maps: np.ndarray | torch.Tensor
) -> np.ndarray:
    """``(N, w)``: per feature column, the best cosine between the target embedding ``(C,)``
    and a cell of the ``(N, C, h, w)`` feature maps."""
    fm = torch.as_tensor(view_feature_maps, dtype=torch.float32)
    t = torch.as_tensor(_unit(np.asarray(target_embedding, dtype=np.float32), 0))
    cells = torch.nn.functional.normalize(fm, dim=1)
    sim = torch.einsum("nchw,c->nhw", cells, t)
    return sim.amax(dim=1).numpy().astype(np.float32)


def cell_similarity(
    target_embedding: np.ndarray, view_feature_maps: np.ndarray | torch.Tensor
) -> np.ndarray:
    """``(N, h, w)`` cosine between the target embedding ``(C,)`` and every cell of the
    ``(N, C, h, w)`` feature maps (each cell L2-normalised)."""
    fm = torch.as_tensor(view_feature_maps, dtype=torch.float32)
    t = torch.as_tensor(_unit(np.asarray(target_embedding, dtype=np.float32), 0))
    cells = torch.nn.functional.normalize(fm, dim=1)
    return torch.einsum("nchw,c->nhw", cells, t).numpy().astype(np.float32)


def oracle_cell_similarity(object_id: np.ndarray, target_id: int, h: int, w: int) -> np.ndarray:
    """``(N, h, w)`` fraction of target pixels in each block of an ``h × w`` split."""
    n, hh, ww = object_id.shape
    rows = np.linspace(0, hh, h + 1).round().astype(int)
    cols = np.linspace(0, ww, w + 1).round().astype(int)
    hit = (object_id == target_id).astype(np.float32)
    out = np.zeros((n, h, w), dtype=np.float32)
    for i in range(h):
        for j in range(w):
            out[:, i, j] = hit[:, rows[i] : rows[i + 1], cols[j] : cols[j + 1]].mean(axis=(1, 2))
    return out


def oracle_view_similarity(object_id: np.ndarray, target_id: int) -> np.ndarray:
    """``(N,)`` fraction of each ``(N, H, W)`` id image's pixels that show the target."""
    return (object_id == target_id).reshape(len(object_id), -1).mean(axis=1).astype(np.float32)


def oracle_column_similarity(object_id: np.ndarray, target_id: int, n_columns: int) -> np.ndarray:
    """``(N, n_columns)`` fraction of target pixels in each vertical strip of the id images."""
    _n, _h, w = object_id.shape
    edges = np.linspace(0, w, n_columns + 1).round().astype(int)
    hit = (object_id == target_id).astype(np.float32)
    cols = [hit[:, :, a:b].mean(axis=(1, 2)) for a, b in itertools.pairwise(edges)]
    return np.stack(cols, axis=1).astype(np.float32)
