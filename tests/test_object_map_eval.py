"""The object-map measurement on teacher-style trajectories: the geometry is held by the
oracle similarity (ground truth), which must put the best cell near the target."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from connav.eval.object_map_eval import MapScore, auc, evaluate_object_maps, evaluate_tour_maps
from connav.perception.backbones import DEFAULT_BACKBONE, make_backbone
from connav.perception.cellhead import CellMatcher

pytestmark = pytest.mark.slow


def test_auc_by_hand() -> None:
    assert auc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1])) == pytest.approx(0.75)
    assert np.isnan(auc(np.array([0.1, 0.2]), np.array([1, 1])))


def test_a_map_claims_only_with_evidence() -> None:
    score = MapScore("bearing", "head")
    # (error [m], best log-odds): right and claimed; right but without evidence; claimed far.
    for best in ((0.4, 3.0), (0.6, -0.3), (2.5, 1.0), (0.9, 0.0)):
        score.add(best)
    for best in ((0.5, -0.3), (0.2, 0.7), (4.0, 2.0), (3.0, -1.0)):
        score.add(best, erased=True)
    s = score.summary()
    assert s["targets"] == 4
    assert s["within_1m"] == pytest.approx(1 / 4)  # only the first: log-odds 0 is no claim
    assert s["median_error_m"] == pytest.approx(0.75)
    assert s["within_1m_erased"] == pytest.approx(1 / 4)
    assert s["claims_erased"] == pytest.approx(2 / 4)
    assert s["within_1m_erased_argmax"] == pytest.approx(2 / 4)


def test_oracle_bearing_map_finds_the_targets(house) -> None:  # type: ignore[no-untyped-def]
    ids = [o.id for o in house.scene.targets[:8]]
    scores = evaluate_object_maps(
        house.scene,
        make_backbone(DEFAULT_BACKBONE),
        0,
        house.config,
        configs=[("bearing", "oracle"), ("bearing", "learned")],
        target_ids=ids,
    )
    by = {(s.estimator, s.similarity): s.summary() for s in scores}
    oracle = by[("bearing", "oracle")]
    assert oracle["targets"] == 8
    assert oracle["auc"] == pytest.approx(1.0)
    # Ground-truth similarity placed by bearing and depth: the best cell lies within 1 m of
    # the target for most targets (95 % over all 106 of house 0, docs/object_map.md).
    assert oracle["within_1m"] >= 0.75, oracle
    learned = by[("bearing", "learned")]
    # The control: with the target erased from the views, the map does not find it.
    assert learned["within_1m_erased"] <= 0.25, learned


def test_default_object_map_finds_the_targets_of_a_tour(house) -> None:  # type: ignore[no-untyped-def]
    """The acceptance bar: on one teacher tour of house 0 (views at 224 px, the head trained
    on houses 1000–1011 only), the default map's best cell lies within 1 m of the target for
    ≥ 70 % of the targets the tour sees; with the target erased it mostly does not."""
    world = dataclasses.replace(
        house.config,
        camera=dataclasses.replace(house.config.camera, width_px=224, height_px=224),
    )
    matcher = CellMatcher(make_backbone(DEFAULT_BACKBONE))
    (score,) = evaluate_tour_maps(
        house.scene, matcher, 0, world, configs=[("bearing", "head")], control_targets=8
    )
    s = score.summary()
    assert s["targets"] >= 90, s
    assert s["within_1m"] >= 0.70, s
    assert len(score.errors_erased_m) == 8
    erased = float(np.mean(np.asarray(score.errors_erased_m) <= 1.0))
    first = float(np.mean(np.asarray(score.errors_m[:8]) <= 1.0))
    assert erased <= 0.25, (erased, first)
    assert first >= erased + 0.3, (erased, first)
