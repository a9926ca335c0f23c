"""A small per-cell embedding head on a frozen backbone: *where* in a view is the target?

The backbone's last-block feature map has one 1280-d vector per image cell (4 × 4 at 128 px,
7 × 7 at 224 px for EfficientNet-Lite0). Two small MLP towers (1280 + 28 → 256 → 128, ReLU)
map

* each **view cell** — its features and the colour histogram of the image block under it
  (``connav.perception.colour``) — to a unit vector ``c`` (``CellHead.cell_codes``), and
* the **target image** — its globally average-pooled features and the colour histogram of
  its centre — to a unit vector ``t`` (``CellHead.target_code``),

and a cell's score is the logit ``scale · ⟨c, t⟩ − bias``: trained so that
``softmax([scores of all targets…, 0])`` classifies a cell as showing one of a house's targets
or the background. The score of one target alone is therefore the log-odds of "this cell shows
the target" against "this cell shows background".

ImageNet features are trained to ignore colour, and look-alikes in a house differ mostly by
it (a magenta chair, a navy chair): the histograms enter each tower's first layer times
``colour_scale`` (``colour_bins`` 0: features only, the first shipped head's design).

Heads of one configuration trained with different seeds can be stacked into one
(:func:`stack_cell_heads`): its score is the mean of theirs.

Training (:func:`train_cell_head`) uses only renders of houses of *other* seeds than those
evaluated (see ``connav.data.cellhead_data`` and ``connav head train``); the backbone stays
frozen, so features are computed once and cached. The weights the package ships are loaded
by :func:`load_cell_head` with no argument; their training record lies beside them
(``DEFAULT_RECORD_FILE``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from connav.errors import ConnavError, is_int
from connav.perception.blobs import load_blob, save_blob
from connav.perception.colour import COLOUR_BINS, cell_histograms, centre_histograms

#: The file the package ships, trained for the default backbone, and its training record.
DEFAULT_HEAD_FILE = "cell_head_efficientnet_lite0.pt"
DEFAULT_RECORD_FILE = "cell_head_efficientnet_lite0.json"
#: The heads the package ships, by name: ``colour`` (the default), ``closeups`` (trained on
#: close-ups of the targets as views beside the robot views: better retrieval, not better
#: maps on the evaluated houses, ``docs/object_map.md``), ``blocks`` (the same close-ups
#: learnt at blocks of cells: retrieval by blocks above both bars, a weaker own-map search
#: on the validation houses), ``ensemble`` (three heads of the default recipe, trained with
#: three seeds and stacked: their logits averaged, ``stack_cell_heads``; its codes are three
#: times as long) and ``features``, the first head (features only), which the paper's preset
#: keeps so that its published rows still hold.
SHIPPED_HEADS = {
    "colour": DEFAULT_HEAD_FILE,
    "closeups": "cell_head_efficientnet_lite0_closeups.pt",
    "blocks": "cell_head_efficientnet_lite0_blocks.pt",
    "ensemble": "cell_head_efficientnet_lite0_ensemble.pt",
    "features": "cell_head_efficientnet_lite0_features.pt",
}
DEFAULT_HEAD = "colour"
_FORMAT = 1


#: Cells per block of :meth:`CellHead.scores_columns` (of 512 to 8,192 measured, 4,096 and
#: 8,192 the fastest for one target and for eight).
SCORE_BLOCK_CELLS = 4096


@dataclass(frozen=True)
class CellHeadConfig:
    in_dim: int = 1280  # backbone channels
    hidden_dim: int = 256
    out_dim: int = 128
    backbone: str = "efficientnet_lite0"
    colour_bins: int = COLOUR_BINS  # 0: no colour input
    colour_scale: float = 16.0  # the histograms' weight against the features at the input
    #: Heads stacked into one (:func:`stack_cell_heads`): ``hidden_dim`` and ``out_dim`` are
    #: the members' sums, each member's part of a code is a unit vector of its own, and a
    #: score is the mean of the members' logits.
    members: int = 1

    def __post_init__(self) -> None:
        m = self.members
        if not is_int(m) or m < 1:
            raise ConnavError(f"a cell head's members must be an integer >= 1, got {m!r}")
        if self.hidden_dim % m or self.out_dim % m:
            raise ConnavError(
                f"a head of {m} members needs hidden_dim and out_dim divisible by {m}, got "
                f"{self.hidden_dim} and {self.out_dim}"
            )


def _tower(cfg: CellHeadConfig) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(cfg.in_dim + cfg.colour_bins, cfg.hidden_dim),
        nn.ReLU(),
        nn.Linear(cfg.hidden_dim, cfg.out_dim),
    )


def check_pool(pool: int, h: int, w: int, width_px: int, height_px: int) -> None:
    """Refuse a ``pool`` that is not a whole number of cells within an ``h × w`` feature map
    (that of a ``width_px × height_px`` image), naming the bound."""
    if not is_int(pool) or not 1 <= pool <= min(h, w):
        raise ConnavError(
            f"pool must be an integer in [1, {min(h, w)}] cells (a {width_px} x {height_px} px "
            f"image's feature map is {h} x {w} cells), got {pool!r}"
        )


def block_means(
    feature_maps: torch.Tensor, colours: np.ndarray | None, pool: int
) -> tuple[torch.Tensor, np.ndarray | None]:
    """The mean features ``(N, C, h', w')`` and mean cell histograms ``(N, h', w', bins)`` of
    every block of ``pool × pool`` cells (stride one cell, ``h' = h - pool + 1``) of feature
    maps ``(N, C, h, w)`` and their cells' histograms ``(N, h, w, bins)`` (or None): what the
    head reads to score a block as it scores one cell. ``pool`` 1 returns them as they are."""
    if pool == 1 or colours is None:
        return (feature_maps if pool == 1 else F.avg_pool2d(feature_maps, pool, stride=1)), colours
    hist = torch.as_tensor(colours).permute(0, 3, 1, 2)
    pooled = F.avg_pool2d(hist, pool, stride=1).permute(0, 2, 3, 1).numpy()
    return F.avg_pool2d(feature_maps, pool, stride=1), pooled


class CellHead(nn.Module):
    """Two towers and a learned logit scale and bias (see the module docstring)."""

    member_weights: torch.Tensor  # a buffer, only for a head of several members

    def __init__(self, config: CellHeadConfig | None = None) -> None:
        super().__init__()
        self.config = config or CellHeadConfig()
        self.cell = _tower(self.config)
        self.target = _tower(self.config)
        self.log_scale = nn.Parameter(torch.tensor(math.log(10.0)))
        self.bias = nn.Parameter(torch.tensor(5.0))
        if self.config.members > 1:
            # Each member's unit code times sqrt(its scale / (members · scale)): the dot
            # product times ``scale`` is then the mean of the members' scaled cosines.
            m = self.config.members
            self.register_buffer("member_weights", torch.full((m,), 1.0 / math.sqrt(m)))
        self.meta: dict[str, Any] = {}  # how it was trained, saved with the weights

    def _codes_of(
        self, tower: nn.Module, x: torch.Tensor, colours: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Unit codes of features ``(..., in_dim)`` and their histograms ``(..., bins)``."""
        if self.config.colour_bins:
            assert colours is not None
            x = torch.cat([x, colours * self.config.colour_scale], dim=-1)
        y = tower(x)
        m = self.config.members
        if m == 1:
            return F.normalize(y, dim=-1)
        parts = F.normalize(y.unflatten(-1, (m, -1)), dim=-1)
        return (parts * self.member_weights[:, None]).flatten(-2)

    def cell_codes(
        self, feature_maps: torch.Tensor | np.ndarray, colours: np.ndarray | None = None
    ) -> np.ndarray:
        """``(N, C, h, w)`` backbone feature maps (and, for a head with ``colour_bins``, the
        ``(N, h, w, bins)`` histograms of their cells' image blocks) → ``(N, h, w, D)``
        float32 unit codes."""
        fm = self._check(feature_maps, 4, "feature maps")
        col = self._colours(colours, (fm.shape[0], fm.shape[2], fm.shape[3]), "cell")
        with torch.inference_mode():
            codes = self._codes_of(self.cell, fm.permute(0, 2, 3, 1), col)
            return codes.numpy().astype(np.float32)

    def target_code(
        self, feature_maps: torch.Tensor | np.ndarray, colours: np.ndarray | None = None
    ) -> np.ndarray:
        """``(N, C, h, w)`` feature maps of target images (and ``(N, bins)`` histograms of
        their centres) → ``(N, D)`` float32 unit codes."""
        fm = self._check(feature_maps, 4, "feature maps")
        col = self._colours(colours, (fm.shape[0],), "target")
        with torch.inference_mode():
            codes = self._codes_of(self.target, fm.mean(dim=(2, 3)), col)
            return codes.numpy().astype(np.float32)

    def _colours(
        self, colours: np.ndarray | None, lead: tuple[int, ...], what: str
    ) -> torch.Tensor | None:
        bins = self.config.colour_bins
        if not bins:
            return None
        want = (*lead, bins)
        if colours is None or tuple(np.shape(colours)) != want:
            got = None if colours is None else tuple(np.shape(colours))
            raise ValueError(f"this head needs {what} colour histograms of shape {want}, got {got}")
        return torch.as_tensor(np.asarray(colours, dtype=np.float32))

    def scores(self, target_code: np.ndarray, cell_codes: np.ndarray) -> np.ndarray:
        """``(N, h, w)`` float32 logits of one target code ``(D,)`` against cell codes
        ``(N, h, w, D)``: log-odds of "the cell shows the target" against background."""
        t = np.asarray(target_code, dtype=np.float32)
        c = np.asarray(cell_codes, dtype=np.float32)
        if t.shape != (self.config.out_dim,) or c.shape[-1:] != (self.config.out_dim,):
            raise ValueError(
                f"codes must have length {self.config.out_dim}: target {t.shape}, cells {c.shape}"
            )
        scale = float(self.log_scale.detach().exp())
        return (scale * (c @ t) - float(self.bias.detach())).astype(np.float32)

    def scores_columns(self, target_codes: np.ndarray, columns: np.ndarray) -> np.ndarray:
        """``(B, N)`` float32 logits of ``B`` target codes ``(B, D)`` against ``N`` cell codes
        held as the columns of a ``(D, N)`` matrix (the proxy's layout): :meth:`scores` of
        each target to float rounding.

        Each target gets its own matrix-vector products, one per block of
        ``SCORE_BLOCK_CELLS`` columns, so its row is the same bit for bit whatever else is in
        the batch and however the columns are split at a block boundary (the served proxy
        relies on both). The target code times the ``(D, N)`` matrix is BLAS's untransposed
        product, which streams the matrix and runs along the cells: on the AMD EPYC with AVX2,
        one BLAS thread, a 1,000-view history's 49,000 cells, one target took 0.6-0.7 ms so
        against 1.2 ms for the ``(N, D)`` matrix times the code (a dot product per cell), and
        eight 3.8-4.2 ms against 5.2-5.6 ms in blocks of 1,024 (alternating runs). A matrix
        product of all ``B`` at once is faster still (2.7 ms for eight random codes) but sums
        in an order that depends on ``B``."""
        t = np.asarray(target_codes, dtype=np.float32)
        c = np.asarray(columns, dtype=np.float32)
        if t.ndim != 2 or c.ndim != 2:
            raise ValueError(
                f"target codes must be (B, D) and cells (D, N), got {t.shape}, {c.shape}"
            )
        if t.shape[1] != self.config.out_dim or len(c) != self.config.out_dim:
            raise ValueError(
                f"codes must have length {self.config.out_dim}: targets {t.shape}, cells {c.shape}"
            )
        out = np.empty((len(t), c.shape[1]), dtype=np.float32)
        step = SCORE_BLOCK_CELLS
        for a in range(0, c.shape[1], step):
            block = c[:, a : a + step]
            for b in range(len(t)):
                np.matmul(t[b], block, out=out[b, a : a + step])
        # The same float32 operations as scores' scale * (c @ t) - bias.
        out *= float(self.log_scale.detach().exp())
        out -= float(self.bias.detach())
        return out

    def _check(self, x: torch.Tensor | np.ndarray, ndim: int, what: str) -> torch.Tensor:
        t = torch.as_tensor(x, dtype=torch.float32)
        if t.ndim != ndim or t.shape[1] != self.config.in_dim:
            raise ValueError(
                f"{what} must be (N, {self.config.in_dim}, h, w), got {tuple(t.shape)}"
            )
        return t

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path, record: dict[str, Any] | None = None) -> None:
        """Write the weights (float16) and ``meta``; with ``record``, also a JSON training
        record beside them (``path`` with the suffix ``.json``), in one all-or-nothing write."""
        beside = None
        if record is not None:
            text = json.dumps(record, indent=2, sort_keys=True) + "\n"
            beside = {Path(path).with_suffix(".json"): text.encode()}
        save_blob(
            path,
            _FORMAT,
            {
                "config": asdict(self.config),
                "meta": self.meta,
                "state_dict": {
                    k: v.detach().to(torch.float16) for k, v in self.state_dict().items()
                },
            },
            beside,
        )


def load_cell_head(path: str | Path | None = None, *, name: str = DEFAULT_HEAD) -> CellHead:
    """Load a head saved by :meth:`CellHead.save`; ``None`` loads the shipped head ``name``
    (``SHIPPED_HEADS``)."""
    if path is None:
        if name not in SHIPPED_HEADS:
            raise ConnavError(f"unknown cell head {name!r} (shipped: {', '.join(SHIPPED_HEADS)})")
        ref = resources.files("connav.perception").joinpath("weights", SHIPPED_HEADS[name])
        with resources.as_file(ref) as p:
            return load_cell_head(p)
    blob = load_blob(path, "cell head weights", _FORMAT)
    try:
        # Files written before the colour input have none.
        config = {"colour_bins": 0, **blob["config"]}
        head = CellHead(CellHeadConfig(**config))
        head.load_state_dict({k: v.float() for k, v in blob["state_dict"].items()}, strict=True)
    except (TypeError, KeyError, RuntimeError, ConnavError) as exc:
        raise ConnavError(f"cell head weights {path} do not fit the head: {exc}") from exc
    head.meta = dict(blob.get("meta", {}))
    return head.eval().requires_grad_(False)


def stack_cell_heads(heads: Sequence[CellHead]) -> CellHead:
    """One head whose scores are the mean of ``heads``' logits, cell for cell (an ensemble of
    heads trained alike with different seeds: their mistakes differ, their mean errs less).

    The members' towers sit side by side: the first layers stacked (they read the same
    input), the second block-diagonal; each member's code part is its unit code times
    ``sqrt(s_i / (M · s))``, with ``s`` the members' mean logit scale and the bias their
    mean, so ``s · ⟨c, t⟩ − bias`` is the mean of ``s_i · ⟨c_i, t_i⟩ − b_i``. Codes stay unit
    vectors, ``M`` times as long."""
    if not heads:
        raise ConnavError("stack_cell_heads needs at least one head")
    first = heads[0].config
    if first.members != 1:
        raise ConnavError("stack_cell_heads stacks single heads, not stacked ones")
    for h in heads[1:]:
        if h.config != first:
            raise ConnavError(
                f"heads to stack must share one configuration: {asdict(first)} and "
                f"{asdict(h.config)}"
            )
    m = len(heads)
    cfg = CellHeadConfig(
        **{
            **asdict(first),
            "hidden_dim": first.hidden_dim * m,
            "out_dim": first.out_dim * m,
            "members": m,
        }
    )
    out = CellHead(cfg)
    scales = torch.stack([h.log_scale.detach().exp() for h in heads])
    hid, dim = first.hidden_dim, first.out_dim
    with torch.no_grad():
        for name in ("cell", "target"):
            big = getattr(out, name)
            big[2].weight.zero_()
            for i, h in enumerate(heads):
                small = getattr(h, name)
                big[0].weight[i * hid : (i + 1) * hid] = small[0].weight
                big[0].bias[i * hid : (i + 1) * hid] = small[0].bias
                big[2].weight[i * dim : (i + 1) * dim, i * hid : (i + 1) * hid] = small[2].weight
                big[2].bias[i * dim : (i + 1) * dim] = small[2].bias
        out.log_scale.copy_(scales.mean().log())
        out.bias.copy_(torch.stack([h.bias.detach() for h in heads]).mean())
        if m > 1:
            out.member_weights.copy_((scales / (m * scales.mean())).sqrt())
    out.meta = {"members": [h.meta for h in heads]}
    return out.eval().requires_grad_(False)


# ---------------------------------------------------------------------------- training
@dataclass
class HouseSamples:
    """Frozen-backbone features of one training house.

    ``target_features``: ``(V, K, C)`` pooled features of each of the house's ``K`` targets,
    from ``V`` different close-up viewpoints. ``cells[size]``: ``(N, C, h, w)`` view feature
    maps (float16) at that image size; ``labels[size]``: ``(N, h, w)`` int16, the target index
    a cell shows, ``-1`` background, ``-2`` ambiguous (left out of the loss).
    ``target_colours`` ``(V, K, bins)`` and ``colours[size]`` ``(N, h, w, bins)``: the colour
    histograms of the close-ups' centres and of the views' cells (a head with
    ``colour_bins`` needs them).
    """

    target_features: np.ndarray
    cells: dict[int, np.ndarray]
    labels: dict[int, np.ndarray]
    target_colours: np.ndarray | None = None
    colours: dict[int, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 3000
    views_per_step: int = 48
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0


def train_cell_head(
    houses: Sequence[HouseSamples],
    config: TrainConfig | None = None,
    head_config: CellHeadConfig | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> CellHead:
    """Train a head, contrastively within each house: every labelled cell is classified among
    that house's targets plus background (cross-entropy, positives and background weighted
    equally in total). Deterministic for a seed (``torch.manual_seed`` + a numpy Generator)."""
    cfg = config or TrainConfig()
    if not houses:
        raise ConnavError("train_cell_head needs at least one house of samples")
    if head_config is not None and head_config.members != 1:
        raise ConnavError("train_cell_head trains one head: train each member, then stack them")
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(int(rng.integers(2**31)))
    head = CellHead(head_config)
    bins = head.config.colour_bins
    if bins and any(h.target_colours is None or set(h.colours) != set(h.cells) for h in houses):
        raise ConnavError("a head with colour input needs the samples' colour histograms")
    head.train()
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    sizes = sorted({s for h in houses for s in h.cells})
    for step in range(cfg.steps):
        house = houses[int(rng.integers(len(houses)))]
        size = sizes[int(rng.integers(len(sizes)))]
        if size not in house.cells:
            continue
        n = len(house.cells[size])
        idx = rng.choice(n, size=min(cfg.views_per_step, n), replace=False)
        fm = torch.from_numpy(house.cells[size][idx].astype(np.float32))
        lab = torch.from_numpy(house.labels[size][idx].astype(np.int64)).reshape(-1)
        cells = fm.permute(0, 2, 3, 1).reshape(-1, fm.shape[1])
        col = None
        if bins:
            col = torch.from_numpy(house.colours[size][idx].astype(np.float32)).reshape(-1, bins)
        keep = lab >= -1
        cells, lab = cells[keep], lab[keep]
        if len(lab) == 0:
            continue
        variant = int(rng.integers(house.target_features.shape[0]))
        tf = torch.from_numpy(house.target_features[variant].astype(np.float32))
        tcol = None
        if bins:
            col = col[keep] if col is not None else None
            assert house.target_colours is not None
            tcol = torch.from_numpy(house.target_colours[variant].astype(np.float32))
        c = head._codes_of(head.cell, cells, col)
        t = head._codes_of(head.target, tf, tcol)
        logits = head.log_scale.exp() * (c @ t.T) - head.bias
        full = torch.cat([logits, torch.zeros(len(c), 1)], dim=1)
        k = tf.shape[0]
        target = torch.where(lab < 0, torch.full_like(lab, k), lab)
        per_cell = F.cross_entropy(full, target, reduction="none")
        pos = lab >= 0
        loss = per_cell[~pos].mean() if bool((~pos).any()) else torch.zeros(())
        if bool(pos.any()):
            loss = loss + per_cell[pos].mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if progress is not None:
            progress(step, float(loss.detach()))
    head.meta = {"train": asdict(cfg), "houses": len(houses), "sizes": sizes}
    return head.eval().requires_grad_(False)


class CellMatcher:
    """A backbone and a head: target images → codes, views → per-cell codes → scores.

    ``target_code`` is what a student sends to a teacher's proxy (``out_dim`` floats);
    ``view_codes`` is what the proxy caches per history view.
    """

    def __init__(self, backbone: Any, head: CellHead | None = None) -> None:
        self.backbone = backbone
        self.head = head if head is not None else load_cell_head()
        want = self.head.config.backbone
        if getattr(backbone, "name", want) != want:
            raise ConnavError(
                f"the cell head was trained on {want!r} features, not {backbone.name!r}"
            )

    def target_code(self, images: np.ndarray) -> np.ndarray:
        """``(N, D)`` codes of uint8 RGB target images ``(N, H, W, 3)``."""
        return self.target_codes_of(self.backbone.feature_map(images), images)

    def view_codes(self, images: np.ndarray) -> np.ndarray:
        """``(N, h, w, D)`` per-cell codes of uint8 RGB views ``(N, H, W, 3)`` (or one view)."""
        return self.view_codes_of(self.backbone.feature_map(images), images)

    def target_codes_of(self, feature_maps: torch.Tensor, images: np.ndarray) -> np.ndarray:
        """:meth:`target_code` of images whose backbone features are already computed."""
        colours = None
        if self.head.config.colour_bins:
            colours = centre_histograms(_batch(images))
        return self.head.target_code(feature_maps, colours)

    def view_codes_of(self, feature_maps: torch.Tensor, images: np.ndarray) -> np.ndarray:
        """:meth:`view_codes` of views whose backbone features are already computed."""
        colours = None
        if self.head.config.colour_bins:
            h, w = feature_maps.shape[-2:]
            colours = cell_histograms(_batch(images), int(h), int(w))
        return self.head.cell_codes(feature_maps, colours)

    def scores(self, target_code: np.ndarray, view_codes: np.ndarray) -> np.ndarray:
        """``(N, h, w)`` logits, see :meth:`CellHead.scores`."""
        return self.head.scores(target_code, view_codes)

    def scores_columns(self, target_codes: np.ndarray, columns: np.ndarray) -> np.ndarray:
        """``(B, N)`` logits of cell codes held as columns, see :meth:`CellHead.scores_columns`."""
        return self.head.scores_columns(target_codes, columns)


def _batch(images: np.ndarray) -> np.ndarray:
    """One ``(H, W, 3)`` image as a batch of one; a batch as it is."""
    a = np.asarray(images)
    return a[None] if a.ndim == 3 else a
