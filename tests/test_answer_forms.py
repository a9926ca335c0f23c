"""The version-2 messages (bids, answer forms, answers in words): round trips, refusals that
name the field, the version rule, the peak finder, the text's writer and reader, the prior
map of what was read, and the proxy's answers on the tiny scene's proxy."""

from __future__ import annotations

import copy
import math
from typing import Any

import cbor2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.special import expit

from conftest import tiny_proxy
from connav.geometry import SE2, GridSpec
from connav.mapping.codec import MAX_CELLS, encode_map, sparsify
from connav.mapping.peaks import find_peaks, peak_table
from connav.mapping.summary import summarize
from connav.transfer.messages import (
    KIND_VERSION,
    MAP_FORMS,
    MAX_PEAKS,
    MAX_TEXT_CHARS,
    BidQuery,
    BidReply,
    ErrorReply,
    LocalizeQuery,
    LocalizeReply,
    MessageError,
    ObjectMapQuery,
    ObjectMapReply,
    TextReply,
    decode,
    encode,
)
from connav.transfer.proxy import encode_image
from connav.transfer.transport import InProcessTransport, TeacherClient
from connav.transfer.verbal import (
    DEFAULT_P,
    NOT_RECOGNISED,
    NOT_SEEN,
    Guess,
    describe,
    parse,
    prior,
)

codes = st.lists(st.floats(-60000, 60000, allow_nan=False, width=16), min_size=1, max_size=32).map(
    lambda v: np.array(v, dtype=np.float32)
)
images = st.binary(min_size=1, max_size=64)
ids = st.integers(0, 2**63 - 1)


# ---------------------------------------------------------------------------- round trips
@st.composite
def map_queries(draw: st.DrawFn) -> ObjectMapQuery:
    form = draw(st.sampled_from([None, *MAP_FORMS]))
    target = draw(st.one_of(codes.map(lambda c: {"code": c}), images.map(lambda b: {"image": b})))
    k = draw(st.integers(1, MAX_PEAKS)) if form == "peaks" else None
    view = draw(images) if form == "text" else None
    return ObjectMapQuery(draw(ids), form=form, k=k, view=view, **target)


@st.composite
def bids(draw: st.DrawFn) -> BidReply:
    cells = draw(st.integers(0, MAX_CELLS))
    place = draw(st.none() | st.floats(allow_nan=False, allow_infinity=False))
    if cells == 0:
        return BidReply(draw(ids), 0.0, 0.0, 0, place)
    unit = st.floats(0.5, 1.0)
    return BidReply(draw(ids), draw(unit), draw(st.floats(1e-9, 1.0)), cells, place)


@settings(max_examples=300, deadline=None)
@given(map_queries())
def test_object_map_queries_round_trip(q: ObjectMapQuery) -> None:
    out = decode(encode(q))
    assert isinstance(out, ObjectMapQuery)
    assert (out.request_id, out.image, out.form, out.k, out.view) == (
        q.request_id,
        q.image,
        q.form,
        q.k,
        q.view,
    )
    if q.code is not None:
        assert out.code is not None
        np.testing.assert_array_equal(out.code, q.code)  # float16 values survive exactly
    assert cbor2.loads(encode(q))["v"] == (1 if q.form is None else 2)


@settings(max_examples=200, deadline=None)
@given(ids, codes, st.none() | images)
def test_bid_queries_round_trip(rid: int, code: np.ndarray, view: bytes | None) -> None:
    out = decode(encode(BidQuery(rid, code, view)))
    assert isinstance(out, BidQuery) and out.request_id == rid and out.image == view
    np.testing.assert_array_equal(out.code, code)


@settings(max_examples=200, deadline=None)
@given(bids())
def test_bids_round_trip(bid: BidReply) -> None:
    assert decode(encode(bid)) == bid


@settings(max_examples=200, deadline=None)
@given(ids, st.text(min_size=1, max_size=MAX_TEXT_CHARS))
def test_texts_round_trip(rid: int, text: str) -> None:
    assert decode(encode(TextReply(rid, text))) == TextReply(rid, text)


# ---------------------------------------------------------------------------- versions
def test_version_1_kinds_keep_their_bytes_and_new_ones_are_version_2() -> None:
    """The encodings below were made by the version-1 encoder (before bids and forms)."""
    known = [
        (
            LocalizeQuery(5, b"jpeg"),
            "a461760162696405646b696e646e6c6f63616c697a655f717565727963706e67446a706567",
        ),
        (ErrorReply(6, "bad"), "a461760162696406646b696e64656572726f72656572726f7263626164"),
        (
            ObjectMapQuery(7, code=np.array([1.0, -2.0], np.float32)),
            "a561760162696407646b696e64706f626a6563745f6d61705f717565727964636f646544003c00c0"
            "6364696d02",
        ),
        (
            ObjectMapQuery(8, image=b"png"),
            "a461760162696408646b696e64706f626a6563745f6d61705f717565727963706e6743706e67",
        ),
        (
            LocalizeReply(3, ((1.0, 2.0, 0.5, 0.25),)),
            "a561760162696403646b696e64686c6f63616c697a6564687970738184fb3ff0000000000000fb40"
            "00000000000000fb3fe0000000000000fb3fd0000000000000656e6f76656cf4",
        ),
        (
            LocalizeReply(4, ()),
            "a561760162696404646b696e64686c6f63616c697a65646879707380656e6f76656cf5",
        ),
    ]
    for msg, hex_bytes in known:
        assert encode(msg).hex() == hex_bytes
    grid = GridSpec(0.0, 0.0, 0.1, 20, 30)
    v = np.zeros(grid.shape, np.float32)
    v[4, 5] = 0.9
    sm = sparsify(v, grid)
    version_1 = cbor2.dumps({"v": 1, "id": 9, "kind": "object_map", "map": encode_map(sm)})
    assert encode(ObjectMapReply(9, sm)) == version_1
    for msg in (
        BidQuery(1, np.ones(4, np.float32)),
        BidReply(2, 0.0, 0.0, 0, None),
        TextReply(3, "hi"),
        ObjectMapQuery(4, code=np.ones(4, np.float32), form="sparse"),
    ):
        assert cbor2.loads(encode(msg))["v"] == 2
    assert {k for k, v in KIND_VERSION.items() if v == 2} == {"bid_query", "bid", "text"}


def _with(msg: Any, **changes: Any) -> bytes:
    d = cbor2.loads(encode(msg))
    d.update(changes)
    return cbor2.dumps({k: v for k, v in d.items() if v is not None})


def test_versions_each_kind_accepts() -> None:
    # A version-1 kind decodes from version 1 and from version 2.
    for v in (1, 2):
        assert decode(_with(LocalizeQuery(5, b"jpeg"), v=v)) == LocalizeQuery(5, b"jpeg")
    # A version-2 kind, or a version-2 field, with version 1 is refused.
    code = np.ones(4, np.float32)
    for msg, words in (
        (BidQuery(1, code), "unsupported version 1 for kind 'bid_query'"),
        (BidReply(2, 0.0, 0.0, 0, None), "unsupported version 1 for kind 'bid'"),
        (TextReply(3, "hi"), "unsupported version 1 for kind 'text'"),
        (ObjectMapQuery(4, code=code, form="dense"), "field 'form' needs version 2"),
    ):
        with pytest.raises(MessageError, match=words):
            decode(_with(msg, v=1))
    with pytest.raises(MessageError, match="field 'k' needs version 2"):
        decode(_with(ObjectMapQuery(4, code=code), k=3))
    for v in (0, 3, 2.0, True):
        with pytest.raises(MessageError, match=r"unsupported version .* speaks 1 and 2"):
            decode(_with(TextReply(3, "hi"), v=v))


# ---------------------------------------------------------------------------- refusals
CODE = np.ones(4, np.float32)
BID = BidReply(1, 0.9, 0.5, 10, 0.4)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (_with(ObjectMapQuery(1, code=CODE, form="sparse"), form="heatmap"), "field 'form' must be one of"),
        (_with(ObjectMapQuery(1, code=CODE, form="sparse"), form=3), "field 'form' must be one of"),
        (_with(ObjectMapQuery(1, code=CODE, form="peaks", k=3), k=0), r"field 'k' must be an integer in 1\.\.64"),
        (_with(ObjectMapQuery(1, code=CODE, form="peaks", k=3), k=65), r"field 'k' must be an integer in 1\.\.64"),
        (_with(ObjectMapQuery(1, code=CODE, form="peaks", k=3), k=True), "field 'k' must be an integer"),
        (_with(ObjectMapQuery(1, code=CODE, form="peaks", k=3), k=None), "field 'k' must be an integer"),
        (_with(ObjectMapQuery(1, code=CODE, form="dense"), k=3), "field 'k' goes only with the form 'peaks'"),
        (_with(ObjectMapQuery(1, code=CODE, form="text", view=b"v"), k=3), "field 'k' goes only with"),
        (_with(ObjectMapQuery(1, code=CODE, form="text", view=b"v"), view=b""), "field 'view' must be non-empty bytes"),
        (_with(ObjectMapQuery(1, code=CODE, form="text", view=b"v"), view="v"), "field 'view' must be non-empty bytes"),
        (_with(ObjectMapQuery(1, code=CODE, form="peaks", k=2), view=b"v"), "field 'view' goes only with the form 'text'"),
        (_with(BidQuery(1, CODE), code=None), "field 'dim' must be|field 'code' must be"),
        (_with(BidQuery(1, CODE), code=b"\x00" * 6), "field 'code' holds 6 bytes, expected 8"),
        (_with(BidQuery(1, CODE), code=b"\x00\x7c" * 4), "field 'code' has non-finite values"),
        (_with(BidQuery(1, CODE, b"v"), png=b""), "field 'png' must be non-empty bytes"),
        (_with(BID, peak=1.5), r"field 'peak' must be in \[0, 1\]"),
        (_with(BID, peak=-0.1), r"field 'peak' must be in \[0, 1\]"),
        (_with(BID, peak=float("nan")), "field 'peak' must be a finite number"),
        (_with(BID, peak="0.9"), "field 'peak' must be a finite number"),
        (_with(BID, mass_near=float("inf")), "field 'mass_near' must be a finite number"),
        (_with(BID, mass_near=2), r"field 'mass_near' must be in \[0, 1\]"),
        (_with(BID, mass_near=None), "field 'mass_near' must be a finite number"),
        (_with(BID, cells=-1), "field 'cells' must be an integer"),
        (_with(BID, cells=1.5), "field 'cells' must be an integer"),
        (_with(BID, cells=MAX_CELLS + 1), "field 'cells' must be an integer"),
        (_with(BID, place=float("nan")), "field 'place' must be a finite number"),
        (_with(BID, place="here"), "field 'place' must be a finite number"),
        (_with(BID, place=[0.4]), "field 'place' must be a finite number"),
        (cbor2.dumps({**cbor2.loads(encode(BID)), "place": True}), "field 'place' must be a finite number"),
        (cbor2.dumps({k: v for k, v in cbor2.loads(encode(BID)).items() if k != "place"}), "field 'place' must be null or a finite number"),
        (_with(BID, cells=0), "fields 'peak' and 'mass_near' must be 0 when 'cells' is 0"),
        (_with(BID, peak=0.3), "field 'peak' must be >= 0.5"),
        (_with(BID, mass_near=0.0), "'mass_near' > 0"),
        (_with(TextReply(1, "hi"), text="x" * (MAX_TEXT_CHARS + 1)), "field 'text' must be text of 1..300 characters"),
        (_with(TextReply(1, "hi"), text=""), "field 'text' must be text"),
        (_with(TextReply(1, "hi"), text=b"hi"), "field 'text' must be text"),
        (_with(TextReply(1, "hi"), text=None), "field 'text' must be text"),
    ],
)  # fmt: skip
def test_malformed_new_messages_are_refused_naming_the_field(data: bytes, message: str) -> None:
    with pytest.raises(MessageError, match=message):
        decode(data)


def test_the_encoder_refuses_what_no_peer_would_accept() -> None:
    for msg in (
        ObjectMapQuery(1, code=CODE, form="heatmap"),
        ObjectMapQuery(1, code=CODE, form="peaks"),  # no k
        ObjectMapQuery(1, code=CODE, form="peaks", k=65),
        ObjectMapQuery(1, code=CODE, form="dense", k=3),
        ObjectMapQuery(1, code=CODE, form="text"),  # no view
        ObjectMapQuery(1, code=CODE, k=3),  # k without a form
        BidReply(1, 1.5, 0.5, 3, None),
        BidReply(1, 0.9, 0.5, 3, math.inf),
        TextReply(1, "x" * (MAX_TEXT_CHARS + 1)),
        TextReply(1, ""),
    ):
        with pytest.raises(ValueError):
            encode(msg)


VALID = [
    encode(BidQuery(1, CODE, b"view")),
    encode(BID),
    encode(BidReply(2, 0.0, 0.0, 0, None)),
    encode(TextReply(3, NOT_SEEN)),
    encode(ObjectMapQuery(4, code=CODE, form="peaks", k=5)),
    encode(ObjectMapQuery(5, image=b"target", form="text", view=b"view")),
    encode(ObjectMapQuery(6, code=CODE, form="dense")),
]
NEW_FIELDS = ("form", "k", "view", "peak", "mass_near", "cells", "place", "text")
KNOWN = ("v", "kind", "id", "code", "dim", "png", "map", "hyps", "novel", "error", *NEW_FIELDS)
values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**64), 2**64)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=400)
    | st.binary(max_size=16),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3),
    max_leaves=8,
)  # fmt: skip


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    which=st.integers(0, len(VALID) - 1),
    key=st.sampled_from(KNOWN) | st.text(max_size=5),
    value=values,
    delete=st.booleans(),
)
def test_mutated_new_messages_decode_or_name_what_is_wrong(
    which: int, key: str, value: Any, delete: bool
) -> None:
    d = cbor2.loads(VALID[which])
    if delete:
        d.pop(key, None)
    else:
        d[key] = value
    try:
        decode(cbor2.dumps(d))
    except MessageError as exc:
        words = str(exc)
        assert "version" in words or "kind" in words or any(f"'{f}'" in words for f in KNOWN)


# ---------------------------------------------------------------------------- peaks
def _blob(grid: GridSpec, x_m: float, y_m: float, p: float, sigma_m: float = 0.2) -> np.ndarray:
    gx, gy = grid.cell_centres()
    return (p * np.exp(-((gx - x_m) ** 2 + (gy - y_m) ** 2) / (2 * sigma_m**2))).astype(np.float32)


def test_two_blobs_and_a_shoulder_give_the_two_peaks() -> None:
    grid = GridSpec(0.0, 0.0, 0.1, 40, 60)
    # Peaks at cell centres (1.55, 2.05) and (3.55, 2.05): 2 m apart; a shoulder 0.5 m right
    # of the first, above the second peak but below the first.
    a = _blob(grid, 1.55, 2.05, 0.9)
    shoulder = _blob(grid, 2.05, 2.05, 0.85)
    b = _blob(grid, 3.55, 2.05, 0.8)
    prob = np.maximum(np.maximum(a, shoulder), b)
    cell_a, cell_shoulder, cell_b = 20 * 60 + 15, 20 * 60 + 20, 20 * 60 + 35
    assert find_peaks(prob, grid, 5).tolist() == [cell_a, cell_b]
    assert find_peaks(prob, grid, 1).tolist() == [cell_a]
    # Closer peaks allowed: the shoulder is a peak of its own at 0.5 m.
    assert find_peaks(prob, grid, 5, min_separation_m=0.4).tolist() == [
        cell_a,
        cell_shoulder,
        cell_b,
    ]
    table = peak_table(prob, grid, find_peaks(prob, grid, 5))
    np.testing.assert_allclose(table, [[1.55, 2.05, 0.9], [3.55, 2.05, 0.8]], atol=1e-6)
    assert find_peaks(np.zeros(grid.shape, np.float32), grid, 3).size == 0
    assert find_peaks(prob * 0.5, grid, 3).size == 0  # nothing at 0.5 or more
    for bad in ({"k": 0}, {"k": 2.5}, {"min_separation_m": -1.0}):
        with pytest.raises(ValueError):
            find_peaks(prob, grid, **{"k": 2, **bad})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="do not match the grid"):
        find_peaks(prob[:-1], grid, 2)


@settings(max_examples=200, deadline=None)
@given(
    st.integers(1, 25),
    st.integers(1, 25),
    st.integers(1, 12),
    st.sampled_from([0.05, 0.1, 0.25]),
    st.sampled_from([0.0, 0.3, 1.0, 1.7]),
    st.integers(0, 2**32 - 1),
)
def test_peaks_are_separated_sorted_and_maximal(
    rows: int, cols: int, k: int, res: float, sep: float, seed: int
) -> None:
    grid = GridSpec(-1.0, 2.0, res, rows, cols)
    rng = np.random.default_rng(seed)
    prob = rng.random(grid.shape).astype(np.float32)
    prob[rng.random(grid.shape) < 0.3] = 0.5  # ties at the threshold
    cells = find_peaks(prob, grid, k, sep)
    flat = prob.ravel()
    xy = peak_table(prob, grid, cells)[:, :2]
    assert len(cells) <= k and len(set(cells.tolist())) == len(cells)
    assert np.all(flat[cells] >= 0.5)
    assert np.all(np.diff(flat[cells]) <= 0)  # best first
    for i in range(len(cells)):
        for j in range(i):
            assert math.dist(xy[i], xy[j]) >= sep - 1e-9
    if len(cells) < k:  # every other candidate is within the separation of a better peak
        all_xy = peak_table(prob, grid, np.arange(flat.size))[:, :2]
        for c in np.flatnonzero(flat >= 0.5):
            near = [
                p for p in cells.tolist() if math.dist(all_xy[p], all_xy[c]) < sep - 1e-9 + 1e-12
            ]
            assert c in cells or any(flat[p] >= flat[c] for p in near)


# ---------------------------------------------------------------------------- text
@settings(max_examples=300, deadline=None)
@given(
    st.floats(-50, 50),
    st.floats(-50, 50),
    st.floats(-math.pi, math.pi),
    st.lists(
        st.tuples(st.floats(-60, 60), st.floats(-60, 60), st.floats(0, 1)), min_size=1, max_size=4
    ),
)
def test_describe_then_parse_recovers_each_offset(
    x: float, y: float, yaw: float, peaks: list[tuple[float, float, float]]
) -> None:
    pose = SE2(x, y, yaw)
    table = np.array(peaks)
    text = describe(table, pose)
    assert len(text) <= MAX_TEXT_CHARS
    guesses = parse(text)
    local = pose.inverse().apply(table[:, :2])
    assert len(guesses) == len(peaks)
    for g, (ahead, left), p in zip(guesses, local, table[:, 2]):
        assert abs(g.ahead_m - ahead) <= 0.05 + 1e-9
        assert abs(g.left_m - left) <= 0.05 + 1e-9
        assert abs(g.p - p) <= 0.005 + 1e-9


def test_describe_writes_the_documented_sentence() -> None:
    # The view at (1, 2) facing +y: teacher (3.4, 3.1) is 1.1 m ahead and 2.4 m to the right.
    pose = SE2(1.0, 2.0, math.pi / 2)
    text = describe(np.array([[3.4, 3.1, 0.93], [0.7, -3.1, 0.712]]), pose)
    assert text == (
        "Most likely 1.1 m ahead and 2.4 m to the right of the view you sent (p 0.93). "
        "Second guess 5.1 m behind and 0.3 m to the left (p 0.71)."
    )
    # A part that rounds to 0.0 m is left out; both: "0.0 m ahead".
    assert describe(np.array([[1.02, 4.0, 0.5]]), pose).startswith("Most likely 2.0 m ahead of")
    assert describe(np.array([[1.0, 2.0, 1.0]]), pose).startswith("Most likely 0.0 m ahead of")
    assert describe(np.zeros((0, 3)), pose) == NOT_SEEN
    for bad in (np.zeros((5, 3)), np.zeros((2, 2)), np.array([[0.0, 0.0, 1.5]])):
        with pytest.raises(ValueError):
            describe(bad, pose)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("about 3 m ahead", [(3.0, 0.0, DEFAULT_P)]),
        ("2.5 metres behind and 1 m to the right", [(-2.5, -1.0, DEFAULT_P)]),
        ("1.2 m to the left", [(0.0, 1.2, DEFAULT_P)]),
        ("straight ahead 4 m", [(4.0, 0.0, DEFAULT_P)]),
        ("ahead 2 m, left 0.5 m", [(2.0, 0.5, DEFAULT_P)]),
        ("It is 2,5 m ahead.", [(2.5, 0.0, DEFAULT_P)]),
        ("3.0 meters forward, 50 cm to the right, 80% sure", [(3.0, -0.5, 0.8)]),
        ("Half a metre to the left; or two meters behind", [(0.0, 0.5, DEFAULT_P), (-2.0, 0.0, DEFAULT_P)]),
        ("2 m ahead or 3 m behind (p=0.4)", [(2.0, 0.0, DEFAULT_P), (-3.0, 0.0, 0.4)]),
        ("p: 0.6, 10 ft behind you", [(-3.048, 0.0, 0.6)]),
        ("Left: 1.5m. Then 3m in front, probability of 0.35!", [(0.0, 1.5, DEFAULT_P), (3.0, 0.0, 0.35)]),
        ("a metre to the right of the door", [(0.0, -1.0, DEFAULT_P)]),
        ("The mug is on your left, about 2 m away.", [(0.0, 2.0, DEFAULT_P)]),
        ("-2 m ahead", [(-2.0, 0.0, DEFAULT_P)]),
        ("Most likely 2.4 m ahead and 1.1 m to the left of the view you sent (p 0.93). "
         "Second guess 5.1 m behind and 0.3 m to the right (p 0.71).",
         [(2.4, 1.1, 0.93), (-5.1, -0.3, 0.71)]),
        ("The mug is in the kitchen.", []),  # no distance
        ("Turn left at the door.", []),  # a direction, no distance
        ("It is 3 m away", []),  # a distance, no direction
        ("Room 2 is to the left", []),  # "is" does not join a number to a direction
        ("obj0002 left of 3x4 shelf", []),  # numbers inside words are not distances
        ("5000 m ahead", []),  # over 1000 m
        (NOT_SEEN, []),
        (NOT_RECOGNISED, []),
        ("", []),
    ],
)  # fmt: skip
def test_parse_reads_hand_written_english(
    text: str, expected: list[tuple[float, float, float]]
) -> None:
    got = [(g.ahead_m, g.left_m, g.p) for g in parse(text)]
    assert len(got) == len(expected)
    for g, e in zip(got, expected):
        np.testing.assert_allclose(g, e, atol=1e-9)


words = st.sampled_from(
    "m metres cm ft a half one 2 0.5 2,5 1,250 -3 . , ; : ! ? % p p= probability of to the "
    "left right ahead behind back in front straight by about is".split()
)


@settings(max_examples=1000, deadline=None)
@given(st.text() | st.lists(words | st.text(max_size=3), max_size=30).map(" ".join))
def test_parse_takes_any_text(text: str) -> None:
    guesses = parse(text)
    assert isinstance(guesses, list)
    for g in guesses:
        assert isinstance(g, Guess) and 0 <= g.p <= 1
        assert abs(g.ahead_m) <= 1000 and abs(g.left_m) <= 1000
    with pytest.raises(TypeError):
        parse(b"3 m ahead")  # type: ignore[arg-type]


def test_prior_puts_each_guess_where_the_view_was_taken_from() -> None:
    grid = GridSpec(0.0, 0.0, 0.1, 50, 60)
    # The view at (1.05, 2.05) facing +y (yaw 90°): 1 m ahead and 0.5 m left of it is
    # (1.05 - 0.5, 2.05 + 1.0) = (0.55, 3.05): column 5, row 30.
    pose = SE2(1.05, 2.05, math.pi / 2)
    out = prior([Guess(1.0, 0.5, 0.9), Guess(-1.0, -2.0, 0.6)], pose, grid)
    assert out.shape == grid.shape and out.dtype == np.float32
    assert np.unravel_index(int(np.argmax(out)), grid.shape) == (30, 5)
    assert out[30, 5] == pytest.approx(0.9, abs=1e-6)
    # The second: (1.05 + 2.0, 2.05 - 1.0) = (3.05, 1.05): column 30, row 10, its own peak.
    assert out[10, 30] == pytest.approx(0.6, abs=1e-6)
    # One sigma (0.5 m) from the first along x: p · exp(-1/2).
    assert out[30, 10] == pytest.approx(0.9 * math.exp(-0.5), abs=1e-6)
    assert not prior([], pose, grid).any()
    with pytest.raises(ValueError, match="sigma_m"):
        prior([Guess(1.0, 0.5)], pose, grid, sigma_m=0.0)
    with pytest.raises(ValueError, match="p must be in"):
        Guess(1.0, 0.5, 1.5)


# ---------------------------------------------------------------------------- the proxy
@pytest.fixture(scope="module")
def proxy(tiny):  # type: ignore[no-untyped-def]
    return tiny_proxy(tiny)


def _code(proxy: Any, view: int = 3) -> np.ndarray:
    """A target code as the proxy reads it off the wire (float16 values)."""
    code = proxy.matcher.target_code(proxy.history.rgb[view : view + 1])[0]
    return code.astype(np.float16).astype(np.float32)


def _prob(proxy: Any, code: np.ndarray) -> np.ndarray:
    unit = code / np.linalg.norm(code)
    return proxy.answers.probabilities(unit[None].astype(np.float32))[0]


def test_the_bid_matches_the_map_computed_another_way(proxy) -> None:  # type: ignore[no-untyped-def]
    code = _code(proxy)
    prob = _prob(proxy, code)
    grid = proxy.grid
    above = [
        (r, c, float(prob[r, c]))
        for r in range(grid.rows)
        for c in range(grid.cols)
        if prob[r, c] >= 0.5
    ]
    assert above  # the tiny proxy has seen this target
    best = max(above, key=lambda t: t[2])  # the first maximum in row-major order
    near = sum(p for r, c, p in above if math.hypot(r - best[0], c - best[1]) * 0.1 <= 1.0 + 1e-9)
    bid = proxy.bid(code)
    assert bid.cells == len(above)
    assert bid.peak == pytest.approx(best[2], abs=1e-7)
    assert bid.mass_near == pytest.approx(near / sum(p for *_, p in above), rel=1e-9)
    assert bid.place is None
    assert summarize(np.zeros(grid.shape), grid) == summarize(prob * 0.4, grid)
    # Over the wire, with the student's view: the localiser's best score.
    transport = InProcessTransport(proxy)
    client = TeacherClient(transport)
    view = proxy.history.rgb[1]
    wired = client.bid(code, view)
    assert wired is not None and wired.request_id == 1
    assert (wired.peak, wired.mass_near, wired.cells) == (bid.peak, bid.mass_near, bid.cells)
    assert wired.place == pytest.approx(proxy.localizer.localize(view).hypotheses[0].score)
    assert transport.bytes_up > 2 * 128 and transport.bytes_down < 100
    no_loc = copy.copy(proxy)
    no_loc.localizer = None
    assert no_loc.bid(code, view).place is None
    # A code of the wrong length is refused naming it.
    refused = decode(proxy.handle(encode(BidQuery(9, np.ones(7, np.float32)))))
    assert isinstance(refused, ErrorReply) and "target code has 7 values" in refused.error


def test_the_map_forms(proxy) -> None:  # type: ignore[no-untyped-def]
    code = _code(proxy)
    prob = _prob(proxy, code)
    transport = InProcessTransport(proxy)
    client = TeacherClient(transport)
    # sparse: the version-1 reply, byte for byte.
    v1 = proxy.handle(encode(ObjectMapQuery(1, code=code)))
    assert client.object_map(code) is not None and transport.bytes_down == len(v1)
    assert proxy.handle(encode(ObjectMapQuery(1, code=code, form="sparse"))) == v1
    # dense: the whole map, every covered cell with its probability (below 0.5 too), the
    # full path's log-odds; where the sparse path sums a cell (it can reach even odds) the
    # same probability, and the cells at p >= 0.5 are the same cells.
    dense = client.object_map(code, "dense")
    assert dense is not None
    unit = (code / np.linalg.norm(code)).astype(np.float32)
    sims = proxy.matcher.scores(unit, proxy.codes)
    lo, covered = proxy.answers.views.logodds(sims)
    assert dense.indices.tolist() == np.flatnonzero(covered.ravel()).tolist()
    np.testing.assert_allclose(dense.values, expit(lo.ravel()[dense.indices]), atol=1 / 510)
    assert np.count_nonzero(dense.values < 0.5) > np.count_nonzero(dense.values >= 0.5) > 0
    reach = np.flatnonzero(prob.ravel() > 0)
    np.testing.assert_allclose(
        dense.dense()[np.unravel_index(reach, prob.shape)], prob.ravel()[reach], atol=1 / 510
    )
    high = dense.indices[dense.values >= 0.5]
    assert set(high.tolist()) <= set(np.flatnonzero(prob.ravel() >= 0.5 - 1 / 510).tolist())
    assert transport.bytes_down > 2 * len(v1)
    # peaks: the peak finder's cells, sorted as the codec sends them.
    for k in (1, 2, 64):
        peaks = client.object_map(code, "peaks", k)
        assert peaks is not None
        assert peaks.indices.tolist() == sorted(find_peaks(prob, proxy.grid, k).tolist())
    default = client.object_map(code, "peaks")
    assert default is not None and len(default.indices) <= 8
    with pytest.raises(ValueError):
        client.object_map(code, "text")
    with pytest.raises(ValueError):
        client.object_map(code, "dense", k=3)
    assert client.errors == []


def test_the_text_form_end_to_end(proxy) -> None:  # type: ignore[no-untyped-def]
    code = _code(proxy)
    prob = _prob(proxy, code)
    # The tiny proxy's synthetic localiser answers the history's first pose, the teacher
    # frame's origin facing +x: a peak at (x, y) is x m ahead and y m to the left.
    assert proxy.localizer.localize(None).hypotheses[0].pose == SE2(0.0, 0.0, 0.0)
    (x1, y1, p1), (x2, y2, p2) = peak_table(prob, proxy.grid, find_peaks(prob, proxy.grid, 2))
    assert min(abs(x1), abs(y1), abs(x2), abs(y2)) >= 0.05  # no part rounds to 0.0 m

    def where(x: float, y: float) -> str:
        ahead = f"{abs(x):.1f} m {'ahead' if x > 0 else 'behind'}"
        return f"{ahead} and {abs(y):.1f} m to the {'left' if y > 0 else 'right'}"

    expected = (
        f"Most likely {where(x1, y1)} of the view you sent (p {p1:.2f}). "
        f"Second guess {where(x2, y2)} (p {p2:.2f})."
    )
    transport = InProcessTransport(proxy)
    client = TeacherClient(transport)
    text = client.describe(code, proxy.history.rgb[1])
    assert text == expected
    assert transport.bytes_down < 200
    # No localiser: the view is not recognised; a map with no cell at 0.5: not seen.
    no_loc = copy.copy(proxy)
    no_loc.localizer = None
    assert (
        TeacherClient(InProcessTransport(no_loc)).describe(code, proxy.history.rgb[1])
        == NOT_RECOGNISED
    )
    empty = copy.copy(proxy)
    empty.answers = copy.copy(proxy.answers)
    empty.answers.probabilities = lambda codes: [np.zeros(proxy.grid.shape, np.float32)]  # type: ignore[method-assign]
    assert TeacherClient(InProcessTransport(empty)).describe(code, proxy.history.rgb[1]) == NOT_SEEN
    # A view that is not an image gets an error reply, and the client None.
    bad = decode(proxy.handle(encode(ObjectMapQuery(5, code=code, form="text", view=b"no"))))
    assert isinstance(bad, ErrorReply) and "not a PNG/JPEG/WebP image" in bad.error
    assert encode_image(proxy.history.rgb[1])  # the client's default encoding decodes there


def test_a_batch_answers_each_form_as_one_request_does(proxy) -> None:  # type: ignore[no-untyped-def]
    """Only the sparse queries are answered together: every other form as alone."""
    code = _code(proxy)
    requests = [
        encode(ObjectMapQuery(1, code=code)),
        encode(ObjectMapQuery(2, code=code, form="peaks", k=2)),
        encode(ObjectMapQuery(3, code=code, form="dense")),
        encode(ObjectMapQuery(4, code=code, form="text", view=encode_image(proxy.history.rgb[1]))),
    ]
    assert proxy.handle_many(requests) == [proxy.handle(r) for r in requests]


def test_both_ends_refuse_a_form_that_is_not_a_map(proxy) -> None:  # type: ignore[no-untyped-def]
    from connav.transfer.transport import InProcessTransport, TeacherClient

    code = _code(proxy)
    client = TeacherClient(InProcessTransport(proxy))
    for form, k, what in (("text", None, "is not a map"), ("bogus", None, "is not a map"),
                          ("dense", 3, "k goes only with the form 'peaks'")):  # fmt: skip
        with pytest.raises(MessageError, match=what):
            proxy.object_map(code, form, k)
        with pytest.raises(ValueError, match=what):
            client.object_map(code, form, k)
    assert client.transport.bytes_up == 0  # refused before anything was sent
