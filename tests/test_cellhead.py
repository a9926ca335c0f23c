"""The per-cell head: labels, training, files, the shipped weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from connav.data.cellhead_data import SampleConfig, block_labels
from connav.errors import ConnavError
from connav.perception.cellhead import (
    CellHead,
    CellHeadConfig,
    CellMatcher,
    HouseSamples,
    TrainConfig,
    load_cell_head,
    train_cell_head,
)


def test_block_labels_by_hand() -> None:
    # 8 × 8 ids split 2 × 2: targets 5 and 9 (indices 0 and 1), 99 is not a target.
    ids = np.full((8, 8), -1, dtype=np.int32)
    ids[:4, :4] = 5  # block (0, 0): all target 5 → 0
    ids[0, 4:6] = 9  # block (0, 1): 2 of 16 pixels = 12.5 % of 9 → ambiguous
    ids[4:, :4] = 99  # block (1, 0): a non-target object only → background
    ids[4:8, 4:8] = 5  # block (1, 1): 9 covers 9/16, 5 the other 7/16 → 9 wins
    ids[4:7, 5:8] = 9
    labels = block_labels(ids, np.array([5, 9]), 2, 2, SampleConfig())
    assert labels.tolist() == [[0, -2], [-1, 1]]


def _synthetic_houses(rng: np.random.Generator, c: int = 16) -> list[HouseSamples]:
    """Cells showing target k carry k's feature direction plus noise; background cells a
    direction of their own."""
    houses = []
    for _ in range(2):
        k = 6
        proto = rng.normal(size=(k, c))
        bg = rng.normal(size=c)
        lab = rng.integers(-1, k, size=(40, 2, 2)).astype(np.int16)
        base = np.where(lab[..., None] >= 0, proto[np.maximum(lab, 0)], bg)
        cells = (base + 0.3 * rng.normal(size=base.shape)).transpose(0, 3, 1, 2)
        targets = proto[None] + 0.1 * rng.normal(size=(2, k, c))
        houses.append(
            HouseSamples(targets.astype(np.float16), {4: cells.astype(np.float16)}, {4: lab})
        )
    return houses


def test_training_learns_separable_cells_and_is_deterministic() -> None:
    houses = _synthetic_houses(np.random.default_rng(0))
    hc = CellHeadConfig(in_dim=16, hidden_dim=32, out_dim=8, backbone="synthetic")
    tc = TrainConfig(steps=300, views_per_step=16, lr=3e-3, seed=1)
    head = train_cell_head(houses, tc, hc)
    h = houses[0]
    codes = head.cell_codes(h.cells[4].astype(np.float32))
    tcodes = head.target_code(h.target_features[0].astype(np.float32)[:, :, None, None])
    scores = np.stack([head.scores(t, codes) for t in tcodes], axis=-1)  # (N, 2, 2, K)
    lab = h.labels[4]
    pos = lab >= 0
    assert np.mean(scores[pos].argmax(axis=1) == lab[pos]) > 0.95
    # Background cells score below 0 (below "background") for every target.
    assert np.mean(scores[~pos].max(axis=1) < 0) > 0.9
    again = train_cell_head(houses, tc, hc)
    for a, b in zip(head.state_dict().values(), again.state_dict().values()):
        assert torch.equal(a, b)


def test_save_load_round_trip(tmp_path) -> None:
    head = CellHead(CellHeadConfig(in_dim=16, hidden_dim=8, out_dim=4, backbone="x"))
    head.meta = {"seeds": [1, 2]}
    path = tmp_path / "h.pt"
    head.save(path)
    back = load_cell_head(path)
    fm = np.random.default_rng(0).normal(size=(3, 16, 2, 2)).astype(np.float32)
    # Weights are stored as float16: codes agree to that precision.
    np.testing.assert_allclose(back.cell_codes(fm), head.cell_codes(fm), atol=5e-3)
    assert back.meta == {"seeds": [1, 2]} and back.config == head.config


def test_bad_weight_files(tmp_path) -> None:
    with pytest.raises(ConnavError, match="not found"):
        load_cell_head(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(ConnavError, match="unreadable"):
        load_cell_head(bad)
    other = tmp_path / "other.pt"
    torch.save({"weights": 1}, other)
    with pytest.raises(ConnavError, match="not a connav cell head"):
        load_cell_head(other)


def test_wrong_shapes_are_refused() -> None:
    head = CellHead(CellHeadConfig(in_dim=16, hidden_dim=8, out_dim=4))
    with pytest.raises(ValueError, match=r"\(N, 16, h, w\)"):
        head.cell_codes(np.zeros((2, 15, 2, 2)))
    with pytest.raises(ValueError, match="length 4"):
        head.scores(np.zeros(3), np.zeros((1, 2, 2, 4)))


def test_shipped_head_was_trained_on_other_houses() -> None:
    head = load_cell_head()
    assert head.config.backbone == "efficientnet_lite0"
    seeds = set(head.meta["seeds"])
    assert seeds and not seeds & set(range(8)), "the evaluated houses 0-7 must stay unseen"


def test_matcher_refuses_a_head_of_another_backbone() -> None:
    class Fake:
        name = "vgg16"

    with pytest.raises(ConnavError, match="efficientnet_lite0"):
        CellMatcher(Fake(), load_cell_head())
