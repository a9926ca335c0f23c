"""The paper's place classifier and its "novel place" check.

A teacher's views are binned into place classes (1 m grid × 45°,
:class:`connav.transfer.localizers.PlaceClasses`); :class:`PlaceNet` classifies a view into
one of them: backbone → global average pooling → FC 1024, ReLU → dropout 0.5 → FC to the
classes → softmax. Training follows the paper (Adam, learning rate 3e-5, 5 epochs, batch 32,
random shift and zoom of up to 20 %) unless the config says otherwise.

``freeze_backbone=True`` (the default here, for speed on a CPU) keeps the ImageNet backbone
fixed: the pooled features of ``augment_copies`` augmented copies of each view are computed
once and only the two FC layers are trained. ``False`` fine-tunes the backbone too, as the
paper does, with fresh augmentation every batch.

The classifier always names a known class; the (N+1)-th answer, ``novel``, comes from
post-verification (:class:`OrbVerifier`): ORB features of the query are matched to those of
the training views of the top class and a homography is fitted with RANSAC; too few inliers
→ novel.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn

from connav.errors import ConnavError, is_int
from connav.perception.backbones import Backbone, make_backbone
from connav.perception.blobs import load_blob, save_blob

_FORMAT = 1


@dataclass(frozen=True)
class PlaceNetConfig:
    """Architecture and training. Defaults: the paper's, with a frozen backbone."""

    backbone: str = "efficientnet_lite0"
    input_px: int = 224  # views are resized to this side before the backbone
    hidden_dim: int = 1024
    dropout: float = 0.5
    lr: float = 3e-5
    epochs: int = 5
    batch_size: int = 32
    shift: float = 0.2  # max translation, fraction of the image side
    zoom: float = 0.2  # max relative scale change
    freeze_backbone: bool = True
    augment_copies: int = 4  # frozen backbone: augmented copies per view (plus the view)
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("input_px", "hidden_dim", "epochs", "batch_size"):
            v = getattr(self, name)
            if not is_int(v) or v < 1:
                raise ConnavError(f"PlaceNetConfig.{name} must be an int >= 1, got {v!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConnavError(f"PlaceNetConfig.dropout must be in [0, 1), got {self.dropout!r}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ConnavError(f"PlaceNetConfig.lr must be > 0, got {self.lr!r}")
        for name in ("shift", "zoom"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ConnavError(f"PlaceNetConfig.{name} must be in [0, 1), got {v!r}")
        if self.augment_copies < 0:
            raise ConnavError(
                f"PlaceNetConfig.augment_copies must be >= 0, got {self.augment_copies!r}"
            )


#: A faster-learning setting for the frozen backbone: the paper's 3e-5 for 5 epochs is meant
#: for fine-tuning a pretrained network; a head trained from scratch needs more steps. Chosen
#: on the validation house (docs/transfer.md), never on the evaluated one.
FROZEN_FAST = PlaceNetConfig(lr=1e-3, epochs=30, augment_copies=1)

#: Named training settings (``connav localizer-eval --setting``).
PLACENET_SETTINGS = {"paper": PlaceNetConfig(), "fast": FROZEN_FAST}


def augment(images: np.ndarray, shift: float, zoom: float, rng: np.random.Generator) -> np.ndarray:
    """Random shift (up to ``shift`` of the side, each axis) and zoom (scale in
    ``[1 − zoom, 1 + zoom]``) about the centre; borders replicate. uint8 ``(N, H, W, 3)``."""
    n, h, w = images.shape[:3]
    scale = np.asarray(rng.uniform(1.0 - zoom, 1.0 + zoom, n))
    tx = np.asarray(rng.uniform(-shift, shift, n)) * w
    ty = np.asarray(rng.uniform(-shift, shift, n)) * h
    out = np.empty_like(images)
    for i in range(n):  # one cv2 call per image: ~0.1 ms each
        m = np.array(
            [
                [scale[i], 0.0, (1 - scale[i]) * w / 2 + tx[i]],
                [0.0, scale[i], (1 - scale[i]) * h / 2 + ty[i]],
            ]
        )
        out[i] = cv2.warpAffine(images[i], m, (w, h), borderMode=cv2.BORDER_REPLICATE)
    return out


class PlaceNet(nn.Module):
    """FC 1024 → ReLU → dropout → FC ``n_classes`` on the backbone's pooled features."""

    def __init__(self, n_classes: int, config: PlaceNetConfig | None = None) -> None:
        super().__init__()
        if n_classes < 1:
            raise ConnavError(f"a place classifier needs >= 1 class, got {n_classes}")
        self.config = config or PlaceNetConfig()
        self.n_classes = n_classes
        self.backbone: Backbone = make_backbone(self.config.backbone)
        self.head = nn.Sequential(
            nn.Linear(self.backbone.feature_dim, self.config.hidden_dim),
            nn.ReLU(),
            nn.Dropout(self.config.dropout),
            nn.Linear(self.config.hidden_dim, n_classes),
        )
        self.meta: dict[str, Any] = {}

    # ------------------------------------------------------------------ features
    def _resized(self, images: np.ndarray) -> np.ndarray:
        s = self.config.input_px
        if images.shape[1:3] == (s, s):
            return images
        return np.stack([cv2.resize(im, (s, s), interpolation=cv2.INTER_AREA) for im in images])

    def pooled(self, images: np.ndarray) -> torch.Tensor:
        """uint8 ``(N, H, W, 3)`` → ``(N, C)`` globally average-pooled backbone features."""
        fm = self.backbone.feature_map(self._resized(np.asarray(images, dtype=np.uint8)))
        return fm.mean(dim=(2, 3))

    def _pooled_grad(self, images: np.ndarray) -> torch.Tensor:
        x = self.backbone._preprocess(self._resized(images))
        return self.backbone._features(x).mean(dim=(2, 3))

    # ------------------------------------------------------------------ inference
    def probabilities(self, images: np.ndarray) -> np.ndarray:
        """uint8 ``(N, H, W, 3)`` or one ``(H, W, 3)`` → ``(N, n_classes)`` softmax."""
        a = np.asarray(images)
        if a.ndim == 3:
            a = a[None]
        self.eval()
        with torch.inference_mode():
            return torch.softmax(self.head(self.pooled(a)), dim=1).numpy().astype(np.float64)

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> None:
        state = {"head": {k: v.detach().clone() for k, v in self.head.state_dict().items()}}
        if not self.config.freeze_backbone:
            state["backbone"] = {
                k: v.detach().clone() for k, v in self.backbone.model.state_dict().items()
            }
        save_blob(
            path,
            _FORMAT,
            {
                "config": asdict(self.config),
                "n_classes": self.n_classes,
                "meta": self.meta,
                "state": state,
            },
        )


def load_placenet(path: str | Path) -> PlaceNet:
    """Load a classifier saved by :meth:`PlaceNet.save`."""
    blob = load_blob(path, "place classifier", _FORMAT)
    try:
        net = PlaceNet(int(blob["n_classes"]), PlaceNetConfig(**blob["config"]))
        net.head.load_state_dict(blob["state"]["head"], strict=True)
        if "backbone" in blob["state"]:
            net.backbone.model.load_state_dict(blob["state"]["backbone"], strict=True)
    except (TypeError, KeyError, RuntimeError) as exc:
        raise ConnavError(f"place classifier {path} does not fit: {exc}") from exc
    net.meta = dict(blob.get("meta", {}))
    return net.eval()


def train_placenet(
    images: np.ndarray, labels: Sequence[int] | np.ndarray, config: PlaceNetConfig | None = None
) -> PlaceNet:
    """Train on uint8 views ``(N, H, W, 3)`` with place labels ``0 .. C−1`` (seeded)."""
    cfg = config or PlaceNetConfig()
    y = np.asarray(labels, dtype=np.int64)
    imgs = np.asarray(images)
    if imgs.ndim != 4 or imgs.dtype != np.uint8 or imgs.shape[-1] != 3:
        raise ConnavError(f"training views must be uint8 (N, H, W, 3), got {imgs.shape}")
    if y.shape != (len(imgs),) or len(y) == 0 or y.min() < 0:
        raise ConnavError(f"need one label >= 0 per view, got {y.shape} for {len(imgs)} views")
    rng = np.random.default_rng([cfg.seed, 0x91])
    torch.manual_seed(int(rng.integers(2**31)))
    net = PlaceNet(int(y.max()) + 1, cfg)
    feats = targets = torch.zeros(0)
    if cfg.freeze_backbone:
        copies = [imgs] + [
            augment(imgs, cfg.shift, cfg.zoom, rng) for _ in range(cfg.augment_copies)
        ]
        feats = torch.cat([net.pooled(c) for c in copies])
        targets = torch.from_numpy(np.tile(y, len(copies)))
        params = list(net.head.parameters())
    else:
        net.backbone.model.requires_grad_(True)
        params = list(net.head.parameters()) + list(net.backbone.model.parameters())
    opt = torch.optim.Adam(params, lr=cfg.lr)
    loss_fn = nn.CrossEntropyLoss()
    n = len(feats) if cfg.freeze_backbone else len(imgs)
    losses = []
    for _epoch in range(cfg.epochs):
        net.train()
        order = rng.permutation(n)
        total = 0.0
        for start in range(0, n, cfg.batch_size):
            idx = order[start : start + cfg.batch_size]
            if cfg.freeze_backbone:
                logits = net.head(feats[idx])
                target = targets[idx]
            else:
                batch = augment(imgs[idx], cfg.shift, cfg.zoom, rng)
                net.backbone.model.train()
                logits = net.head(net._pooled_grad(batch))
                target = torch.from_numpy(y[idx])
            loss = loss_fn(logits, target)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        losses.append(round(total / n, 4))
    net.backbone.model.requires_grad_(False)
    net.backbone.model.eval()
    net.meta = {"train_views": len(imgs), "epoch_loss": losses}
    return net.eval()


# ---------------------------------------------------------------------------- verification
@dataclass(frozen=True)
class OrbConfig:
    """ORB + RANSAC post-verification. Tuned for flat-shaded renders (low FAST threshold);
    ``min_inliers`` chosen on the validation house (docs/transfer.md)."""

    image_px: int = 256  # both images are resized to this side (the design: >= 256)
    n_features: int = 500
    fast_threshold: int = 5
    ratio: float = 0.8  # Lowe's ratio test
    ransac_px: float = 4.0
    min_inliers: int = 20
    max_references: int = 8  # training views of the top class compared (spread over it)


class OrbVerifier:
    """Does a query view show the same place as any of a class's training views?"""

    def __init__(
        self, images: np.ndarray, labels: np.ndarray, config: OrbConfig | None = None
    ) -> None:
        self.config = config or OrbConfig()
        c = self.config
        self._orb = cv2.ORB.create(
            c.n_features, fastThreshold=c.fast_threshold, edgeThreshold=11, patchSize=11
        )
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        labels = np.asarray(labels, dtype=np.int64)
        self._refs: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
        for k in np.unique(labels).tolist():
            idx = np.flatnonzero(labels == k)
            pick = idx[np.linspace(0, len(idx) - 1, min(len(idx), c.max_references)).astype(int)]
            feats = [self._features(images[i]) for i in pick.tolist()]
            self._refs[k] = [f for f in feats if f is not None]

    def _features(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        s = self.config.image_px
        gray = cv2.cvtColor(np.asarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2GRAY)
        if gray.shape != (s, s):
            gray = cv2.resize(gray, (s, s), interpolation=cv2.INTER_LINEAR)
        kps, desc = self._orb.detectAndCompute(gray, None)
        if desc is None or len(kps) < 4:
            return None
        return np.array([k.pt for k in kps], dtype=np.float32), desc

    def inliers(self, rgb: np.ndarray, place: int) -> int:
        """The most RANSAC homography inliers between ``rgb`` and a training view of ``place``."""
        q = self._features(rgb)
        if q is None:
            return 0
        best = 0
        for pts, desc in self._refs.get(place, []):
            pairs = self._matcher.knnMatch(q[1], desc, k=2)
            good = [
                p[0]
                for p in pairs
                if len(p) == 2 and p[0].distance < self.config.ratio * p[1].distance
            ]
            if len(good) < 4:
                continue
            src = q[0][[g.queryIdx for g in good]]
            dst = pts[[g.trainIdx for g in good]]
            _h, mask = cv2.findHomography(src, dst, cv2.RANSAC, self.config.ransac_px)
            if mask is not None:
                best = max(best, int(mask.sum()))
        return best

    def verify(self, rgb: np.ndarray, place: int) -> bool:
        return self.inliers(rgb, place) >= self.config.min_inliers
