"""Close-ups of the targets as training views of the cell head: what they show, how they join
a house's samples, and their cache."""

from __future__ import annotations

import numpy as np
import pytest

from connav.data.cellhead_data import (
    CloseupSampleConfig,
    SampleConfig,
    cached_house_samples,
    closeup_samples,
    with_closeups,
)
from connav.perception.backbones import make_backbone
from connav.perception.cellhead import HouseSamples


@pytest.fixture(scope="module")
def backbone():  # type: ignore[no-untyped-def]
    return make_backbone("efficientnet_lite0")


def test_a_closeup_shows_its_object_in_its_middle(backbone) -> None:  # type: ignore[no-untyped-def]
    cfg = CloseupSampleConfig(per_target=1, sizes=(128,))
    s = closeup_samples(1000, backbone, cfg=cfg)
    cells, labels = s.cells[128], s.labels[128]
    n = len(cells)
    assert cells.shape[1:] == (1280, 4, 4) and labels.shape == (n, 4, 4)
    assert s.colours[128].shape[:3] == (n, 4, 4)
    # A close-up photographs its object from 1 m at the image centre: the 2 x 2 middle cells
    # are labelled with a target in (nearly) every one, and each close-up shows one target
    # mostly (the others in its cells are neighbours seen beside it).
    middle = labels[:, 1:3, 1:3].reshape(n, -1)
    assert np.mean((middle >= 0).any(axis=1)) > 0.9
    # Every target of the house appears as a middle label of some close-up.
    shown = set(middle[middle >= 0].tolist())
    assert len(shown) > 0.8 * s.target_features.shape[1]
    assert s.target_features.shape[0] == 0  # close-ups join views, not target images
    again = closeup_samples(1000, backbone, cfg=cfg)
    assert np.array_equal(again.cells[128], cells) and np.array_equal(again.labels[128], labels)


def test_with_closeups_appends_views_size_by_size() -> None:
    rng = np.random.default_rng(0)

    def samples(n: int, sizes: tuple[int, ...], k: int) -> HouseSamples:
        return HouseSamples(
            rng.normal(size=(k, 3, 8)).astype(np.float16),
            {s: rng.normal(size=(n, 8, 2, 2)).astype(np.float16) for s in sizes},
            {s: rng.integers(-2, 3, size=(n, 2, 2)).astype(np.int16) for s in sizes},
            rng.random((k, 3, 5)).astype(np.float16),
            {s: rng.random((n, 2, 2, 5)).astype(np.float16) for s in sizes},
        )

    house, extra = samples(4, (128, 224), 2), samples(3, (128,), 0)
    joined = with_closeups(house, extra)
    assert joined.cells[128].shape[0] == 7 and joined.cells[224].shape[0] == 4
    assert np.array_equal(joined.cells[128][4:], extra.cells[128])
    assert np.array_equal(joined.labels[128][:4], house.labels[128])
    assert np.array_equal(joined.colours[128][4:], extra.colours[128])
    assert joined.target_features is house.target_features  # the target images unchanged


def test_the_closeups_are_cached_under_their_own_key(backbone, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import connav.data.cellhead_data as data

    calls: list[str] = []
    small = HouseSamples(
        np.zeros((1, 2, 1280), np.float16),
        {128: np.zeros((2, 1280, 4, 4), np.float16)},
        {128: np.full((2, 4, 4), -1, np.int16)},
        np.zeros((1, 2, 28), np.float16),
        {128: np.zeros((2, 4, 4, 28), np.float16)},
    )
    monkeypatch.setattr(data, "house_samples", lambda *a, **k: calls.append("views") or small)
    real = data.closeup_samples
    monkeypatch.setattr(
        data, "closeup_samples", lambda *a, **k: calls.append("closeups") or real(*a, **k)
    )
    cfg = CloseupSampleConfig(per_target=1, sizes=(128,))
    (plain,) = cached_house_samples([1000], backbone, tmp_path, cfg=SampleConfig())
    (joined,) = cached_house_samples([1000], backbone, tmp_path, cfg=SampleConfig(), closeups=cfg)
    (again,) = cached_house_samples([1000], backbone, tmp_path, cfg=SampleConfig(), closeups=cfg)
    assert calls == ["views", "closeups"]  # each part rendered once, then read back
    assert len(plain.cells[128]) == 2 and len(joined.cells[128]) > 2
    assert np.array_equal(again.cells[128], joined.cells[128])
    names = sorted(p.name.split("_")[0] for p in tmp_path.iterdir())
    assert names == ["closeups", "house"]
