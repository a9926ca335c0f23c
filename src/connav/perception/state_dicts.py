"""Reading a torch weights file safely and checking a state dict against a model (keys,
tensor shapes, finite values), with errors that say what is wrong; the backbones load their
weights through these."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from connav.errors import ConnavError


def load_weights_file(path: Path) -> object:
    """``torch.load`` a weights file safely (``weights_only``) on CPU; ConnavError naming it."""
    if not path.exists():
        raise ConnavError(f"weights file {path} does not exist")
    if not path.is_file():
        raise ConnavError(f"weights file {path} is not a file")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types (UnpicklingError, RuntimeError, ...)
        detail = (str(exc).strip().splitlines() or [""])[0][:200]
        raise ConnavError(
            f"weights file {path} could not be read as a torch state dict "
            f"({type(exc).__name__}: {detail})"
        ) from exc


def _preview(items: list[str], limit: int = 5) -> str:
    shown = ", ".join(items[:limit])
    return shown + (f", ... ({len(items)} in all)" if len(items) > limit else "")


def checked_state_dict(
    model: nn.Module, state_dict: object, source: str, ignore_prefix: str | None = None
) -> dict[str, torch.Tensor]:
    """Check ``state_dict`` against ``model`` (keys, tensor shapes, finite values).

    Keys starting with ``ignore_prefix`` are dropped. Returns the kept entries; raises
    ConnavError starting with ``source`` and saying what is wrong.
    """
    if not isinstance(state_dict, Mapping):
        raise ConnavError(
            f"{source}: expected a state dict (mapping of parameter names to tensors), "
            f"got {type(state_dict).__name__}"
        )
    expected = model.state_dict()
    kept = {
        str(key): value
        for key, value in state_dict.items()
        if ignore_prefix is None or not str(key).startswith(ignore_prefix)
    }
    problems = []
    missing = sorted(set(expected) - set(kept))
    if missing:
        problems.append(f"missing keys {_preview(missing)}")
    unexpected = sorted(set(kept) - set(expected))
    if unexpected:
        problems.append(f"unexpected keys {_preview(unexpected)}")
    bad = []
    for key in sorted(set(kept) & set(expected)):
        value, want = kept[key], expected[key]
        if not isinstance(value, torch.Tensor):
            bad.append(f"{key} is a {type(value).__name__}, not a tensor")
        elif value.shape != want.shape:
            bad.append(f"{key} has shape {tuple(value.shape)}, expected {tuple(want.shape)}")
        elif value.is_floating_point() and not bool(torch.isfinite(value).all()):
            bad.append(f"{key} contains NaN or infinite values")
    if bad:
        problems.append(_preview(bad))
    if problems:
        raise ConnavError(f"{source} does not fit {type(model).__name__}: " + "; ".join(problems))
    return kept
