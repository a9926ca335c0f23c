"""The sparse wire format of an object map: a few hundred bytes instead of a dense grid.

A map (values in [0, 1] on a ``GridSpec``) is sent as its ``top_k`` highest cells among those
at or above ``threshold``:

* values quantised to uint8, ``q = round(v · 255)`` (error ≤ 1/510);
* cell indices (row-major, ``row · cols + col``) sorted and delta-coded: the gaps
  ``i_k − i_{k−1} − 1`` (the first against −1) as the narrowest of uint8 / uint16 / uint32 that
  holds them, little-endian;
* ``gaps ‖ q`` compressed with zstd (level 19), next to the grid spec and the cell count.

:func:`encode_map` gives a CBOR-ready dict, :func:`decode_map` checks every field (types,
sizes, finite grid, indices inside the grid) and raises :class:`CodecError` naming what is wrong.
Cells left out decode as absent (no information), not as zero probability.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import zstandard

from connav.errors import ConnavError, is_int, is_number
from connav.geometry import GridSpec

MAX_CELLS = 4_000_000  # a 200 m × 200 m map at 0.1 m
MAX_SENT = 65_536
_WIDTHS: dict[int, str] = {1: "<u1", 2: "<u2", 4: "<u4"}
_MAX_GAP = {1: 2**8 - 1, 2: 2**16 - 1, 4: 2**32 - 1}


class CodecError(ConnavError):
    """A map on the wire that does not decode."""


@dataclass(frozen=True)
class SparseMap:
    """Cells ``indices`` (sorted linear indices) of ``grid`` with ``values`` in [0, 1]."""

    grid: GridSpec
    indices: np.ndarray
    values: np.ndarray

    def dense(self, fill: float = 0.0) -> np.ndarray:
        """The ``grid.shape`` float32 map, ``fill`` where no cell was sent."""
        out = np.full(self.grid.rows * self.grid.cols, fill, dtype=np.float32)
        out[self.indices] = self.values
        return out.reshape(self.grid.shape)


def sparsify(
    values: np.ndarray,
    grid: GridSpec,
    top_k: int = 256,
    threshold: float = 0.5,
    mask: np.ndarray | None = None,
) -> SparseMap:
    """The ``top_k`` largest cells of ``values`` (``grid.shape``) at or above ``threshold``
    (and, with ``mask``, of ``grid.shape``, among its True cells only); ties broken by the
    lower index, so the choice is deterministic."""
    v = np.asarray(values, dtype=np.float32)
    if v.shape != grid.shape:
        raise ValueError(f"values {v.shape} do not match the grid {grid.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("map values must be finite")
    flat = v.ravel()
    keep = flat >= threshold
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != grid.shape:
            raise ValueError(f"mask {m.shape} does not match the grid {grid.shape}")
        keep &= m.ravel()
    cand = np.nonzero(keep)[0]
    if len(cand) > top_k:
        order = np.lexsort((cand, -flat[cand]))[:top_k]
        cand = cand[order]
    idx = np.sort(cand).astype(np.int64)
    return SparseMap(grid, idx, np.clip(flat[idx], 0.0, 1.0))


def encode_map(sm: SparseMap) -> dict[str, Any]:
    g = sm.grid
    idx = np.asarray(sm.indices, dtype=np.int64)
    gaps = np.diff(idx, prepend=-1) - 1
    width = next(w for w in _WIDTHS if gaps.size == 0 or int(gaps.max()) <= _MAX_GAP[w])
    q = np.round(np.clip(sm.values, 0.0, 1.0) * 255.0).astype(np.uint8)
    payload = gaps.astype(_WIDTHS[width]).tobytes() + q.tobytes()
    return {
        "grid": [float(g.origin_x_m), float(g.origin_y_m), float(g.resolution_m), g.rows, g.cols],
        "n": int(len(idx)),
        "w": width,
        "z": zstandard.ZstdCompressor(level=19).compress(payload),
    }


def _grid_of(raw: Any) -> GridSpec:
    if not (isinstance(raw, list) and len(raw) == 5):
        raise CodecError("map grid must be [origin_x_m, origin_y_m, resolution_m, rows, cols]")
    ox, oy, res, rows, cols = raw
    for name, v in (("origin_x_m", ox), ("origin_y_m", oy), ("resolution_m", res)):
        if not is_number(v) or not math.isfinite(v):
            raise CodecError(f"map grid {name} must be a finite number, got {v!r}")
    if not 0 < res <= 100:
        raise CodecError(f"map grid resolution_m must be in (0, 100], got {res}")
    for name, v in (("rows", rows), ("cols", cols)):
        if not is_int(v) or v < 1:
            raise CodecError(f"map grid {name} must be a positive integer, got {v!r}")
    if rows * cols > MAX_CELLS:
        raise CodecError(f"map grid of {rows}×{cols} cells exceeds {MAX_CELLS}")
    return GridSpec(float(ox), float(oy), float(res), int(rows), int(cols))


def decode_map(d: Any) -> SparseMap:
    """Inverse of :func:`encode_map`; raises :class:`CodecError` on anything malformed."""
    if not isinstance(d, dict):
        raise CodecError(f"map must be a mapping, got {type(d).__name__}")
    missing = {"grid", "n", "w", "z"} - set(d)
    if missing:
        raise CodecError(f"map lacks {', '.join(sorted(missing))}")
    grid = _grid_of(d["grid"])
    n, width, blob = d["n"], d["w"], d["z"]
    if not is_int(n) or not 0 <= n <= MAX_SENT:
        raise CodecError(f"map cell count n must be an integer in 0..{MAX_SENT}, got {n!r}")
    if width not in _WIDTHS or isinstance(width, bool):
        raise CodecError(f"map index width w must be 1, 2 or 4, got {width!r}")
    if not isinstance(blob, bytes):
        raise CodecError("map payload z must be bytes")
    expected = n * (width + 1)
    try:
        payload = zstandard.ZstdDecompressor().decompress(blob, max_output_size=expected + 1)
    except zstandard.ZstdError as exc:
        raise CodecError(f"map payload does not decompress: {exc}") from None
    if len(payload) != expected:
        raise CodecError(
            f"map payload holds {len(payload)} bytes, expected {expected} for {n} cells"
        )
    gaps = np.frombuffer(payload[: n * width], dtype=_WIDTHS[width]).astype(np.int64)
    q = np.frombuffer(payload[n * width :], dtype=np.uint8)
    idx = np.cumsum(gaps + 1) - 1
    if n and idx[-1] >= grid.rows * grid.cols:
        raise CodecError(
            f"map cell index {int(idx[-1])} is outside the {grid.rows}×{grid.cols} grid"
        )
    return SparseMap(grid, idx, (q.astype(np.float32) / 255.0))
