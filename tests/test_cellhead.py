"""The per-cell head: labels, training, files, the shipped weights."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from connav.data.cellhead_data import SampleConfig, block_labels
from connav.errors import ConnavError
from connav.perception.cellhead import (
    DEFAULT_HEAD,
    DEFAULT_RECORD_FILE,
    SHIPPED_HEADS,
    CellHead,
    CellHeadConfig,
    CellMatcher,
    HouseSamples,
    TrainConfig,
    load_cell_head,
    train_cell_head,
)

VALIDATION_HOUSES = {2000, 2001}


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
    hc = CellHeadConfig(in_dim=16, hidden_dim=32, out_dim=8, backbone="synthetic", colour_bins=0)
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
    head = CellHead(CellHeadConfig(in_dim=16, hidden_dim=8, out_dim=4, backbone="x", colour_bins=0))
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
    head = CellHead(CellHeadConfig(in_dim=16, hidden_dim=8, out_dim=4, colour_bins=0))
    with pytest.raises(ValueError, match=r"\(N, 16, h, w\)"):
        head.cell_codes(np.zeros((2, 15, 2, 2)))
    with pytest.raises(ValueError, match="length 4"):
        head.scores(np.zeros(3), np.zeros((1, 2, 2, 4)))


def test_colour_separates_what_the_features_cannot() -> None:
    # Two targets whose cells carry the same features and differ only in their colour
    # histograms (one bin each): a head without colour cannot tell them apart, one with can.
    rng = np.random.default_rng(0)
    c, bins, k = 8, 4, 2
    houses = []
    for _ in range(2):
        lab = rng.integers(-1, k, size=(40, 2, 2)).astype(np.int16)
        feat = np.where(lab[..., None] >= 0, 1.0, -1.0) * np.ones(c) + 0.1 * rng.normal(
            size=(*lab.shape, c)
        )
        col = np.zeros((*lab.shape, bins))
        col[..., 0] = lab == 0
        col[..., 1] = lab == 1
        col[..., 3] = lab < 0
        tfeat = np.ones((1, k, c))
        tcol = np.eye(bins)[None, :k]
        houses.append(
            HouseSamples(
                tfeat.astype(np.float16),
                {4: feat.transpose(0, 3, 1, 2).astype(np.float16)},
                {4: lab},
                tcol.astype(np.float16),
                {4: col.astype(np.float16)},
            )
        )
    tc = TrainConfig(steps=300, views_per_step=16, lr=3e-3, seed=1)
    h = houses[0]
    fm, lab = h.cells[4].astype(np.float32), h.labels[4]
    pos = lab >= 0
    accuracy = {}
    for use in (0, bins):
        hc = CellHeadConfig(in_dim=c, hidden_dim=16, out_dim=8, backbone="x", colour_bins=use)
        head = train_cell_head(houses, tc, hc)
        cols = h.colours[4].astype(np.float32) if use else None
        tcols = h.target_colours[0].astype(np.float32) if use else None  # type: ignore[index]
        codes = head.cell_codes(fm, cols)
        tcodes = head.target_code(h.target_features[0].astype(np.float32)[:, :, None, None], tcols)
        scores = np.stack([head.scores(t, codes) for t in tcodes], axis=-1)
        accuracy[use] = float(np.mean(scores[pos].argmax(axis=1) == lab[pos]))
    assert accuracy[bins] > 0.95 and accuracy[0] < 0.75
    with pytest.raises(ValueError, match="colour histograms"):
        head.cell_codes(fm)
    with pytest.raises(ConnavError, match="colour"):
        bare = [HouseSamples(x.target_features, x.cells, x.labels) for x in houses]
        train_cell_head(
            bare, tc, CellHeadConfig(in_dim=c, hidden_dim=16, out_dim=8, colour_bins=bins)
        )


def test_shipped_head_was_trained_on_other_houses() -> None:
    head = load_cell_head()
    assert head.config.backbone == "efficientnet_lite0"
    seeds = set(head.meta["seeds"])
    assert seeds and not seeds & set(range(8)), "the evaluated houses 0-7 must stay unseen"
    assert not seeds & VALIDATION_HOUSES, "the validation houses must stay unseen"


@pytest.mark.parametrize("name", ["colour", "closeups", "blocks", "ensemble"])
def test_shipped_head_has_its_training_record_beside_it(name: str) -> None:
    from importlib import resources

    record_file = SHIPPED_HEADS[name].replace(".pt", ".json")
    if name == DEFAULT_HEAD:
        assert record_file == DEFAULT_RECORD_FILE
    ref = resources.files("connav.perception").joinpath("weights", record_file)
    record = json.loads(ref.read_text())
    head = load_cell_head(name=name)
    assert not set(record["seeds"]) & (set(range(8)) | VALIDATION_HOUSES)
    assert record["seeds"] == head.meta["seeds"]
    assert record == head.meta["record"]  # the file and the weights tell the same story
    # Records written before heads could be stacked name no members: one.
    assert {"members": 1, **record["head"]} == dataclasses.asdict(head.config)
    assert record["sample"]["variants"] >= 1 and record["train"]["steps"] >= 1
    # The ensemble is three heads of the default recipe; the others are one head each.
    assert record.get("members", 1) == head.config.members == (3 if name == "ensemble" else 1)
    # The close-ups heads say how many close-ups a target gave as views, and the blocks head
    # at which blocks of cells they were learnt; the colour head had none.
    closeups = record.get("closeups") or {}
    assert closeups.get("per_target", 0) == (0 if name in ("colour", "ensemble") else 2)
    assert tuple(closeups.get("pools") or ()) == ((2, 3) if name == "blocks" else ())
    val = record["validation"]
    assert val["house"] in VALIDATION_HOUSES and val["targets"] >= 20
    assert 0.0 <= val["within_1m_start"] <= 1.0 and 0.0 <= val["within_1m_start_goal"] <= 1.0
    bins = record["reliability"]["bins"]
    assert record["reliability"]["house"] in VALIDATION_HOUSES and set(bins) == {"128", "224"}
    for rows in bins.values():
        assert sum(r["pairs"] for r in rows) > 1000
        assert all(0.0 <= r["observed"] <= 1.0 for r in rows)


def test_training_refuses_the_validation_houses(tmp_path) -> None:
    from connav.eval.head_training import train_and_record

    for seeds, match in (([1000, 2000], "validation"), ([2001], "validation")):
        with pytest.raises(ConnavError, match=match):
            train_and_record(
                tmp_path / "h.pt", seeds, SampleConfig(), TrainConfig(), tmp_path / "cache"
            )
    with pytest.raises(ConnavError, match=r"\.pt"):
        train_and_record(tmp_path / "h.bin", [1000], SampleConfig(), TrainConfig(), tmp_path)
    assert not list(tmp_path.iterdir())  # nothing written


def test_matcher_refuses_a_head_of_another_backbone() -> None:
    class Fake:
        name = "vgg16"

    with pytest.raises(ConnavError, match="efficientnet_lite0"):
        CellMatcher(Fake(), load_cell_head())


def test_the_shipped_heads_by_name() -> None:
    from connav.agent import AgentConfig
    from connav.eval.runner import preset

    assert load_cell_head(name="colour").config.colour_bins > 0
    assert load_cell_head(name="closeups").config.colour_bins > 0
    assert load_cell_head(name="blocks").config.colour_bins > 0
    ensemble = load_cell_head(name="ensemble")
    assert ensemble.config.colour_bins > 0 and ensemble.config.out_dim == 3 * 128
    first = load_cell_head(name="features")
    assert first.config.colour_bins == 0 and not set(first.meta["seeds"]) & set(range(8))
    with pytest.raises(ConnavError, match="unknown cell head"):
        load_cell_head(name="nope")
    with pytest.raises(ConnavError, match="cell_head"):
        AgentConfig(cell_head="nope")
    # The paper's preset keeps the head its published rows were run with.
    assert preset("paper").agent.cell_head == "features"
    assert preset("search").agent.cell_head == "colour"


def test_scores_of_many_targets_are_each_target_s_scores() -> None:
    """Cell codes as the columns of a ``(D, N)`` matrix: each target's row is :meth:`scores`
    of that target to float rounding; shapes checked."""
    head = CellHead(CellHeadConfig(in_dim=16, hidden_dim=8, out_dim=4, colour_bins=0))
    rng = np.random.default_rng(3)
    cells = rng.standard_normal((5, 3, 2, 4)).astype(np.float32)
    targets = rng.standard_normal((6, 4)).astype(np.float32)
    many = head.scores_columns(targets, cells.reshape(-1, 4).T)
    assert many.shape == (6, 30) and many.dtype == np.float32
    for t, got in zip(targets, many, strict=True):
        np.testing.assert_allclose(got, head.scores(t, cells).ravel(), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match=r"\(B, D\)"):
        head.scores_columns(targets[0], cells.reshape(-1, 4).T)
    with pytest.raises(ValueError, match="length 4"):
        head.scores_columns(np.zeros((2, 3)), np.zeros((3, 7)))
    with pytest.raises(ValueError, match="length 4"):
        head.scores_columns(targets, cells.reshape(-1, 4))  # (N, D): the wrong side


def test_scores_of_a_target_do_not_depend_on_the_batch_or_a_split(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Over cells that fill several blocks and a partial last one, with the shipped block
    size and a small one: a target's row of :meth:`scores_columns` is the same bit for bit
    alone, in any batch, and over the cells split at a block boundary; and equals the dot
    products in float64 to float32 rounding."""
    from connav.perception import cellhead

    head = CellHead(CellHeadConfig(in_dim=16, hidden_dim=8, out_dim=128, colour_bins=0))
    with torch.no_grad():
        head.log_scale.fill_(math.log(7.3))
        head.bias.fill_(1.7)
    rng = np.random.default_rng(11)
    n = 3 * cellhead.SCORE_BLOCK_CELLS + 77
    cells = rng.standard_normal((128, n)).astype(np.float32)
    cells /= np.linalg.norm(cells, axis=0, keepdims=True)
    targets = rng.standard_normal((5, 128)).astype(np.float32)
    targets /= np.linalg.norm(targets, axis=1, keepdims=True)
    scale = float(head.log_scale.detach().exp())
    exact = scale * (targets.astype(np.float64) @ cells.astype(np.float64)) - 1.7
    for block in (cellhead.SCORE_BLOCK_CELLS, 64):
        monkeypatch.setattr(cellhead, "SCORE_BLOCK_CELLS", block)
        many = head.scores_columns(targets, cells)
        assert many.shape == (5, n)
        np.testing.assert_allclose(many, exact, rtol=0, atol=1e-5)
        cut = 2 * block
        halves = np.concatenate(
            [
                head.scores_columns(targets, cells[:, :cut]),
                head.scores_columns(targets, cells[:, cut:]),
            ],
            axis=1,
        )
        assert np.array_equal(halves, many)
        for k in range(len(targets)):
            assert np.array_equal(head.scores_columns(targets[k : k + 1], cells)[0], many[k])
            assert np.array_equal(head.scores_columns(targets[k:][::-1], cells)[-1], many[k])
