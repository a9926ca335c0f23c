"""Heads stacked into one (``stack_cell_heads``): the mean of the members' logits."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from tests.test_cellhead import _synthetic_houses

from connav.errors import ConnavError
from connav.perception.cellhead import (
    CellHead,
    CellHeadConfig,
    TrainConfig,
    load_cell_head,
    stack_cell_heads,
    train_cell_head,
)

SMALL = CellHeadConfig(in_dim=16, hidden_dim=8, out_dim=4, backbone="x", colour_bins=3)


def _random_head(seed: int, config: CellHeadConfig = SMALL) -> CellHead:
    torch.manual_seed(seed)
    head = CellHead(config)
    with torch.no_grad():
        head.log_scale.fill_(np.log(2.0 + seed))  # members of different scales and biases
        head.bias.fill_(1.0 + 3.0 * seed)
    return head.eval()


def _inputs(rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    fm = rng.normal(size=(5, 16, 3, 2)).astype(np.float32)
    cols = rng.random((5, 3, 2, 3)).astype(np.float32)
    tfm = rng.normal(size=(2, 16, 2, 2)).astype(np.float32)
    tcols = rng.random((2, 3)).astype(np.float32)
    return fm, cols, tfm, tcols


def _scores(head: CellHead, fm, cols, tfm, tcols) -> np.ndarray:  # type: ignore[no-untyped-def]
    cells = head.cell_codes(fm, cols)
    return np.stack([head.scores(t, cells) for t in head.target_code(tfm, tcols)])


def test_a_stack_scores_the_mean_of_its_members_logits() -> None:
    heads = [_random_head(s) for s in range(3)]
    x = _inputs(np.random.default_rng(0))
    stacked = stack_cell_heads(heads)
    want = np.mean([_scores(h, *x) for h in heads], axis=0)
    np.testing.assert_allclose(_scores(stacked, *x), want, atol=1e-5)
    assert stacked.config.members == 3
    assert (stacked.config.hidden_dim, stacked.config.out_dim) == (24, 12)
    # Codes stay unit vectors (the proxy's and the wire's assumption), three times as long.
    codes = stacked.cell_codes(x[0], x[1])
    assert codes.shape == (5, 3, 2, 12)
    np.testing.assert_allclose(np.linalg.norm(codes, axis=-1), 1.0, atol=1e-6)
    # By hand for one cell: the members' scaled cosines, less their biases, averaged.
    c = [h.cell_codes(x[0], x[1])[0, 0, 0] for h in heads]
    t = [h.target_code(x[2], x[3])[0] for h in heads]
    by_hand = np.mean([(2.0 + i) * float(c[i] @ t[i]) - (1.0 + 3.0 * i) for i in range(3)])
    assert _scores(stacked, *x)[0, 0, 0, 0] == pytest.approx(by_hand, abs=1e-5)


def test_a_stack_of_one_scores_as_its_head() -> None:
    head = _random_head(1)
    x = _inputs(np.random.default_rng(1))
    np.testing.assert_allclose(_scores(stack_cell_heads([head]), *x), _scores(head, *x), atol=1e-5)


def test_a_stack_saves_and_loads(tmp_path) -> None:  # type: ignore[no-untyped-def]
    stacked = stack_cell_heads([_random_head(s) for s in range(2)])
    path = tmp_path / "stack.pt"
    stacked.save(path)
    back = load_cell_head(path)
    assert back.config == stacked.config and back.meta == stacked.meta
    x = _inputs(np.random.default_rng(2))
    # float16 weights: the logits agree to that precision.
    np.testing.assert_allclose(_scores(back, *x), _scores(stacked, *x), atol=2e-2)


def test_trained_members_stack_into_their_mean_and_still_rank() -> None:
    houses = _synthetic_houses(np.random.default_rng(0))
    hc = CellHeadConfig(in_dim=16, hidden_dim=32, out_dim=8, backbone="synthetic", colour_bins=0)
    members = [
        train_cell_head(houses, TrainConfig(steps=200, views_per_step=16, lr=3e-3, seed=s), hc)
        for s in (1, 2)
    ]
    stacked = stack_cell_heads(members)
    h = houses[1]
    fm = h.cells[4].astype(np.float32)
    tf = h.target_features[0].astype(np.float32)[:, :, None, None]
    want = np.mean([_scores(m, fm, None, tf, None) for m in members], axis=0)
    np.testing.assert_allclose(_scores(stacked, fm, None, tf, None), want, atol=1e-4)
    pos = h.labels[4] >= 0
    top = _scores(stacked, fm, None, tf, None).argmax(axis=0)  # the best target per cell
    assert np.mean(top[pos] == h.labels[4][pos]) > 0.95


def test_bad_stacks_are_refused() -> None:
    with pytest.raises(ConnavError, match="at least one head"):
        stack_cell_heads([])
    other = dataclasses.replace(SMALL, hidden_dim=16)
    with pytest.raises(ConnavError, match="share one configuration"):
        stack_cell_heads([_random_head(0), _random_head(1, other)])
    twice = stack_cell_heads([_random_head(0), _random_head(1)])
    with pytest.raises(ConnavError, match="not stacked ones"):
        stack_cell_heads([twice, twice])


@pytest.mark.parametrize("members", [0, -1, True, 2.0])
def test_bad_member_counts_are_refused(members: object) -> None:
    with pytest.raises(ConnavError, match="members must be an integer"):
        CellHeadConfig(members=members)  # type: ignore[arg-type]


def test_dimensions_that_do_not_split_are_refused(tmp_path) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ConnavError, match="divisible by 3"):
        CellHeadConfig(hidden_dim=256, out_dim=128, members=3)
    # A file whose configuration says so is refused by name.
    path = tmp_path / "odd.pt"
    _random_head(0).save(path)
    blob = torch.load(path, weights_only=True)
    blob["config"]["members"] = 3
    torch.save(blob, path)
    with pytest.raises(ConnavError, match=r"odd\.pt do not fit the head: .*divisible by 3"):
        load_cell_head(path)


def test_training_takes_one_member_at_a_time() -> None:
    houses = _synthetic_houses(np.random.default_rng(0))
    hc = CellHeadConfig(in_dim=16, hidden_dim=32, out_dim=8, colour_bins=0, members=2)
    with pytest.raises(ConnavError, match="train each member, then stack"):
        train_cell_head(houses, TrainConfig(steps=1), hc)


def test_train_and_record_refuses_bad_members_before_rendering(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from connav.data.cellhead_data import SampleConfig
    from connav.eval.head_training import train_and_record

    args = (tmp_path / "h.pt", [1000], SampleConfig(), TrainConfig(), tmp_path / "cache")
    with pytest.raises(ConnavError, match="members must be an integer"):
        train_and_record(*args, members=0)
    stacked = CellHeadConfig(hidden_dim=512, out_dim=256, members=2)
    with pytest.raises(ConnavError, match="one member"):
        train_and_record(*args, head=stacked, members=2)
    assert not list(tmp_path.iterdir())  # nothing rendered, nothing written
