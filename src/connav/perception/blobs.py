"""Saving and loading the project's trained models: one torch file holding a dict with a
``format`` number, written atomically, read with ``weights_only`` and checked."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import torch

from connav.errors import ConnavError
from connav.fileio import atomic_write_many


def save_blob(
    path: str | Path, fmt: int, blob: dict[str, Any], beside: dict[Path, bytes] | None = None
) -> None:
    """Write ``{"format": fmt, **blob}`` to ``path`` all at once (no half-written file), with
    the files of ``beside`` (e.g. a training record) in the same all-or-nothing write."""
    buf = io.BytesIO()
    torch.save({"format": fmt, **blob}, buf)
    atomic_write_many({Path(path): buf.getvalue(), **(beside or {})})


def load_blob(path: str | Path, what: str, fmt: int) -> dict[str, Any]:
    """The dict saved by :func:`save_blob`; :class:`ConnavError` naming ``what`` and the file
    when it is missing, unreadable or of another format."""
    path = Path(path)
    if not path.is_file():
        raise ConnavError(f"{what} {path} not found")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a corrupt file
        raise ConnavError(f"{what} {path} is unreadable: {exc}") from exc
    if not isinstance(blob, dict) or blob.get("format") != fmt:
        raise ConnavError(f"{what} {path}: not a connav {what} (format {fmt})")
    return blob
