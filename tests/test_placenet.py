"""The learned localiser: place classifier, augmentation, ORB/RANSAC check, save/load."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
import torch

from connav.errors import ConnavError
from connav.perception.placenet import (
    OrbConfig,
    OrbVerifier,
    PlaceNetConfig,
    augment,
    load_placenet,
    train_placenet,
)
from connav.transfer.localizers import LearnedLocalizer, PlaceClasses

FAST = PlaceNetConfig(input_px=64, lr=1e-3, epochs=15, augment_copies=1, seed=3)


def _textures(n: int, seed: int, px: int = 64) -> np.ndarray:
    """Random blocky textures: distinct per image, rich in corners for ORB."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (n, px // 8, px // 8, 3), dtype=np.uint8)
    return np.stack([cv2.resize(s, (px, px), interpolation=cv2.INTER_NEAREST) for s in small])


def _dataset() -> tuple[np.ndarray, np.ndarray]:
    """Three classes: a red, a green and a blue tint over random textures, 6 views each."""
    tex = _textures(18, 0).astype(np.int32) // 3
    labels = np.repeat(np.arange(3), 6)
    tint = np.zeros((18, 1, 1, 3), np.int32)
    tint[np.arange(18), 0, 0, labels] = 160
    return np.clip(tex + tint, 0, 255).astype(np.uint8), labels


def test_augment_identity_and_shapes() -> None:
    imgs = _textures(3, 1)
    rng = np.random.default_rng(0)
    assert np.array_equal(augment(imgs, 0.0, 0.0, rng), imgs)
    out = augment(imgs, 0.2, 0.2, rng)
    assert out.shape == imgs.shape and out.dtype == np.uint8
    assert not np.array_equal(out, imgs)


def test_augment_shift_moves_pixels_by_the_drawn_amount() -> None:
    # With zoom 0 the warp is a pure translation by (tx, ty) = uniform(-s, s) * side, drawn
    # in the order scale, tx, ty: replay the draws and compare with a hand-shifted image.
    img = np.zeros((1, 40, 40, 3), np.uint8)
    img[0, 18:22, 18:22] = 255
    out = augment(img, 0.2, 0.0, np.random.default_rng(5))
    r = np.random.default_rng(5)
    r.uniform(1.0, 1.0, 1)
    tx, ty = r.uniform(-0.2, 0.2, 1)[0] * 40, r.uniform(-0.2, 0.2, 1)[0] * 40
    ys, xs = np.nonzero(out[0, :, :, 0] > 127)
    assert xs.mean() == pytest.approx(19.5 + tx, abs=0.6)
    assert ys.mean() == pytest.approx(19.5 + ty, abs=0.6)


def test_classifier_learns_places_and_is_deterministic() -> None:
    torch.set_num_threads(1)
    imgs, labels = _dataset()
    net = train_placenet(imgs, labels, FAST)
    assert net.n_classes == 3 and net.meta["train_views"] == 18
    # Views it never saw: new textures with the same tints, shifted.
    test, test_labels = _dataset()
    test = augment(np.roll(test, 5, axis=0), 0.1, 0.1, np.random.default_rng(9))
    test_labels = np.roll(test_labels, 5)
    p = net.probabilities(test)
    assert p.shape == (18, 3) and np.allclose(p.sum(axis=1), 1.0)
    assert (p.argmax(axis=1) == test_labels).mean() >= 0.9
    again = train_placenet(imgs, labels, FAST)
    assert np.array_equal(again.probabilities(test), p)


def test_save_load_round_trip_and_bad_files(tmp_path) -> None:
    imgs, labels = _dataset()
    net = train_placenet(imgs, labels, dataclasses.replace(FAST, epochs=2))
    path = tmp_path / "p.pt"
    net.save(path)
    back = load_placenet(path)
    assert back.config == net.config and back.meta == net.meta
    assert np.array_equal(back.probabilities(imgs), net.probabilities(imgs))
    with pytest.raises(ConnavError, match="not found"):
        load_placenet(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(ConnavError, match="unreadable"):
        load_placenet(tmp_path / "junk.pt")
    torch.save({"format": 99}, tmp_path / "other.pt")
    with pytest.raises(ConnavError, match="not a connav place classifier"):
        load_placenet(tmp_path / "other.pt")


def test_fine_tuning_changes_and_saves_the_backbone(tmp_path) -> None:
    imgs, labels = _dataset()
    cfg = dataclasses.replace(FAST, freeze_backbone=False, epochs=1, batch_size=9)
    net = train_placenet(imgs, labels, cfg)
    fresh = train_placenet(imgs, labels, dataclasses.replace(cfg, freeze_backbone=True, epochs=1))
    w = dict(net.backbone.model.named_parameters())
    w0 = dict(fresh.backbone.model.named_parameters())
    assert any(not torch.equal(w[k], w0[k]) for k in w)
    net.save(tmp_path / "ft.pt")
    back = load_placenet(tmp_path / "ft.pt")
    assert np.allclose(back.probabilities(imgs), net.probabilities(imgs), atol=1e-6)


def test_bad_training_input_is_refused() -> None:
    imgs, labels = _dataset()
    with pytest.raises(ConnavError, match="one label"):
        train_placenet(imgs, labels[:-1], FAST)
    with pytest.raises(ConnavError, match="uint8"):
        train_placenet(imgs.astype(np.float32), labels, FAST)
    with pytest.raises(ConnavError, match="lr"):
        PlaceNetConfig(lr=0.0)
    with pytest.raises(ConnavError, match="dropout"):
        PlaceNetConfig(dropout=1.0)


def _blobs(n: int, seed: int, px: int = 128) -> np.ndarray:
    """Smooth random colour blobs: corners everywhere, no repeated grid."""
    a = np.random.default_rng(seed).integers(0, 256, (n, px, px, 3)).astype(np.float32)
    return np.stack(
        [np.clip((cv2.GaussianBlur(x, (0, 0), 3) - 128) * 6 + 128, 0, 255) for x in a]
    ).astype(np.uint8)


def test_orb_verifier_accepts_the_same_place_rejects_another() -> None:
    tex = _blobs(3, 4)
    # Unrelated images still give ~5-12 chance inliers; 25 separates them here.
    verifier = OrbVerifier(tex[:2], np.array([0, 1]), OrbConfig(min_inliers=25))
    # The same texture seen shifted by 10 px and slightly zoomed: one homography fits.
    m = np.array([[1.05, 0.0, 10.0], [0.0, 1.05, -6.0]])
    moved = cv2.warpAffine(tex[0], m, (128, 128), borderMode=cv2.BORDER_REPLICATE)
    assert verifier.inliers(moved, 0) >= 40
    assert verifier.verify(moved, 0)
    # Against the other class's view, and for an unrelated texture: too few inliers.
    assert not verifier.verify(moved, 1)
    assert not verifier.verify(tex[2], 0)
    assert verifier.inliers(np.zeros((128, 128, 3), np.uint8), 0) == 0  # no features at all


def test_learned_localizer_answers_top_classes_or_novel() -> None:
    imgs, labels = _dataset()
    # Three places 2 m apart, six views each, heading 0.
    poses = np.column_stack([2.0 * labels + 0.5, np.full(18, 0.5), np.zeros(18)])
    loc = LearnedLocalizer.train(imgs, poses, FAST, OrbConfig(min_inliers=15))
    assert len(loc.places) == 3
    res = loc.localize(imgs[7])  # a training view of place 1: verified
    assert not res.novel
    assert len(res.hypotheses) == 3  # top-5, but only 3 places exist
    top = res.hypotheses[0]
    assert top.pose.x_m == pytest.approx(2.5) and top.pose.y_m == pytest.approx(0.5)
    assert sum(h.score for h in res.hypotheses) == pytest.approx(1.0)
    scores = [h.score for h in res.hypotheses]
    assert scores == sorted(scores, reverse=True)
    other = _blobs(1, 77, px=64)[0]  # a view of nowhere the teacher went
    assert loc.localize(other).novel
    with pytest.raises(ConnavError, match="query image"):
        loc.localize(None)
    with pytest.raises(ConnavError, match="knows 3 places"):
        LearnedLocalizer(PlaceClasses(poses[:6]), loc.classifier, None)


def test_localizer_evaluation_on_the_tiny_house(tiny) -> None:  # type: ignore[no-untyped-def]
    """The figures are fractions of the counts they say, and the effective P^E is the share of
    wrong answers among the accepted revisits."""
    from connav.eval.localizer_eval import evaluate_localizer

    torch.set_num_threads(1)
    res = evaluate_localizer(tiny.scene, config=FAST, teacher_px=64, student_px=64, max_queries=20)
    assert 0 < res.held_out <= res.teacher_views // 4 + 1  # 20 % of the half held out
    assert 0 < res.revisits <= 20 and res.novel <= 20
    assert len(res.revisit_inliers) == res.revisits == len(res.revisit_correct)
    accepted = res.revisit_inliers >= OrbConfig().min_inliers
    assert res.revisit_accepted == pytest.approx(accepted.mean())
    if accepted.any():
        right = res.revisit_correct[accepted].mean()
        assert res.effective_p_e == pytest.approx(1.0 - right)
    for v in (res.held_out_top1, res.held_out_top5, res.revisit_top1):
        assert 0.0 <= v <= 1.0
    assert res.held_out_top5 >= res.held_out_top1
    assert set(res.as_dict()) >= {"effective_p_e", "novel_rejected", "held_out_top1"}
    assert "revisit_inliers" not in res.as_dict()
