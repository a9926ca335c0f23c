"""The sparse map codec: exact round trip up to the uint8 quantisation; every malformed field
refused with a message naming it."""

from __future__ import annotations

import cbor2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from connav.geometry import GridSpec
from connav.mapping.codec import CodecError, SparseMap, decode_map, encode_map, sparsify

GRID = GridSpec(-3.0, -2.0, 0.1, 60, 80)


@st.composite
def sparse_maps(draw: st.DrawFn) -> SparseMap:
    rows = draw(st.integers(1, 300))
    cols = draw(st.integers(1, 300))
    n = draw(st.integers(0, min(rows * cols, 400)))
    idx = draw(st.lists(st.integers(0, rows * cols - 1), min_size=n, max_size=n, unique=True))
    vals = draw(st.lists(st.floats(0.0, 1.0), min_size=len(idx), max_size=len(idx)))
    grid = GridSpec(draw(st.floats(-1e4, 1e4)), draw(st.floats(-1e4, 1e4)), 0.1, rows, cols)
    return SparseMap(grid, np.sort(np.array(idx, dtype=np.int64)), np.array(vals, np.float32))


@settings(max_examples=200, deadline=None)
@given(sparse_maps())
def test_round_trip_is_exact_up_to_quantisation(sm: SparseMap) -> None:
    wire = cbor2.loads(cbor2.dumps(encode_map(sm)))
    back = decode_map(wire)
    assert back.grid == sm.grid
    np.testing.assert_array_equal(back.indices, sm.indices)
    assert np.all(np.abs(back.values - sm.values) <= 1 / 510 + 1e-7)


def test_sparsify_keeps_the_top_cells_above_the_threshold() -> None:
    v = np.zeros(GRID.shape, dtype=np.float32)
    v[10, 10], v[20, 30], v[5, 70], v[59, 79] = 0.9, 0.7, 0.55, 0.95
    v[0, 0] = 0.4  # below the threshold
    sm = sparsify(v, GRID, top_k=3, threshold=0.5)
    # The three largest, in index order: (10, 10), (20, 30), (59, 79); 0.55 is dropped.
    assert sm.indices.tolist() == [10 * 80 + 10, 20 * 80 + 30, 59 * 80 + 79]
    np.testing.assert_allclose(sm.values, [0.9, 0.7, 0.95])
    dense = decode_map(encode_map(sm)).dense()
    assert dense[10, 10] == pytest.approx(0.9, abs=1 / 510 + 1e-6) and dense[5, 70] == 0


def test_a_top_256_map_is_small() -> None:
    rng = np.random.default_rng(0)
    v = np.zeros(GRID.shape, dtype=np.float32)
    blob = rng.integers(0, GRID.rows * GRID.cols, size=256)
    v.ravel()[blob] = rng.uniform(0.5, 1, size=256)
    wire = cbor2.dumps(encode_map(sparsify(v, GRID)))
    assert len(wire) < 800  # 256 × (1–2 index bytes + 1 value byte) plus the header


def _good() -> dict:
    v = np.zeros(GRID.shape, dtype=np.float32)
    v[3, 4] = 0.8
    return encode_map(sparsify(v, GRID))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d.pop("z"), "lacks z"),
        (lambda d: d.update(grid=[0, 0, 0.1, 10]), "grid must be"),
        (lambda d: d.update(grid=[0, float("nan"), 0.1, 10, 10]), "origin_y_m must be a finite"),
        (lambda d: d.update(grid=[0, 0, -0.1, 10, 10]), "resolution_m must be in"),
        (lambda d: d.update(grid=[0, 0, 0.1, 0, 10]), "rows must be a positive"),
        (lambda d: d.update(grid=[0, 0, 0.1, 10**4, 10**4]), "exceeds"),
        (lambda d: d.update(n=-1), "cell count"),
        (lambda d: d.update(n=True), "cell count"),
        (lambda d: d.update(w=3), "index width"),
        (lambda d: d.update(z="text"), "must be bytes"),
        (lambda d: d.update(z=b"\x00garbage"), "does not decompress"),
        (lambda d: d.update(n=2), "expected 4"),
        (lambda d: d.update(grid=[0, 0, 0.1, 2, 2]), "outside the 2×2 grid"),
    ],
)
def test_malformed_maps_are_refused(change, message) -> None:  # type: ignore[no-untyped-def]
    d = _good()
    change(d)
    with pytest.raises(CodecError, match=message):
        decode_map(d)


def test_not_a_mapping() -> None:
    with pytest.raises(CodecError, match="must be a mapping"):
        decode_map([1, 2])
