"""Messages: round trips, and every malformed message refused with a MessageError."""

from __future__ import annotations

import io

import cbor2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from connav.geometry import GridSpec
from connav.mapping.codec import sparsify
from connav.transfer.messages import (
    MAX_MESSAGE_BYTES,
    ErrorReply,
    LocalizeQuery,
    LocalizeReply,
    MessageError,
    ObjectMapQuery,
    ObjectMapReply,
    decode,
    encode,
)


def test_round_trips() -> None:
    code = np.linspace(-1, 1, 128).astype(np.float32)
    q = decode(encode(ObjectMapQuery(7, code=code)))
    assert isinstance(q, ObjectMapQuery) and q.request_id == 7 and q.code is not None
    np.testing.assert_allclose(q.code, code, atol=1e-3)  # float16 on the wire
    # CBOR by hand: map head 1, "v" 2+1, "id" 3+1, "kind" 5 + 17, "code" 5 + 3 + 256, "dim" 4 + 2.
    assert len(encode(ObjectMapQuery(7, code=code))) == 300
    img = decode(encode(ObjectMapQuery(8, image=b"\x89PNG...")))
    assert isinstance(img, ObjectMapQuery) and img.image == b"\x89PNG..."
    grid = GridSpec(0.0, 0.0, 0.1, 20, 30)
    v = np.zeros(grid.shape, np.float32)
    v[4, 5] = 0.9
    m = decode(encode(ObjectMapReply(9, sparsify(v, grid))))
    assert isinstance(m, ObjectMapReply) and m.map.indices.tolist() == [4 * 30 + 5]
    loc = decode(encode(LocalizeReply(3, ((1.0, 2.0, 0.5, 0.6), (1.5, 2.0, 0.5, 0.4)))))
    assert isinstance(loc, LocalizeReply) and not loc.novel and loc.hypotheses[1][0] == 1.5
    novel = decode(encode(LocalizeReply(4, ())))
    assert isinstance(novel, LocalizeReply) and novel.novel
    assert decode(encode(LocalizeQuery(5, b"jpeg"))) == LocalizeQuery(5, b"jpeg")
    assert decode(encode(ErrorReply(6, "bad"))) == ErrorReply(6, "bad")


def _raw(**d: object) -> bytes:
    base: dict[str, object] = {"v": 1, "id": 1, "kind": "localize_query", "png": b"x"}
    base.update(d)
    return cbor2.dumps({k: v for k, v in base.items() if v is not None})


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"\xff\x00garbage", "not CBOR"),
        (cbor2.dumps([1, 2]), "must be a CBOR map"),
        (_raw(v=3), r"unsupported version 3 \(this side speaks 1 and 2\)"),
        (_raw(v=1.0), "unsupported version 1.0"),
        (_raw(v=True), "unsupported version"),
        (_raw(kind="dump_history"), "unknown kind 'dump_history'"),
        (_raw(id=-1), "'id' must be an integer"),
        (_raw(png=b""), "'png' must be non-empty bytes"),
        (_raw(kind="object_map_query", png=None), "exactly one of 'code' and 'png'"),
        (_raw(kind="object_map_query", png=None, code=b"\x00" * 6, dim=4), "expected 8"),
        (_raw(kind="object_map_query", png=None, code=b"\x00\x7c" * 4, dim=4), "non-finite"),
        (_raw(kind="object_map", map={"grid": [0, 0, 0.1, 2, 2]}), "field 'map': map lacks"),
        (_raw(kind="localize", hyps=[[0, 0, 0]], novel=False), r"\[x_m, y_m, yaw_rad, score\]"),
        (_raw(kind="localize", hyps=[[0, 0, float("inf"), 1]], novel=False), "non-finite"),
        (_raw(kind="localize", hyps=[], novel=False), "'novel' must be true exactly"),
        (_raw(kind="error"), "'error' must be text"),
        (b"\x00" * (MAX_MESSAGE_BYTES + 1), "exceeds"),
    ],
)
def test_malformed(data: bytes, message: str) -> None:
    with pytest.raises(MessageError, match=message):
        decode(data)


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_only_ever_raise_message_error(data: bytes) -> None:
    try:
        decode(data)
    except MessageError:
        pass


@settings(max_examples=300, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(["v", "id", "kind", "png", "code", "dim", "hyps", "novel", "map", "error",
                         "form", "k", "view", "peak", "mass_near", "cells", "place", "text"]),
        st.one_of(st.integers(-5, 5), st.binary(max_size=8), st.text(max_size=8), st.none(),
                  st.lists(st.floats(allow_nan=True), max_size=5), st.booleans()),
    )
)  # fmt: skip
def test_random_maps_only_ever_raise_message_error(d: dict[str, object]) -> None:
    try:
        decode(cbor2.dumps(d))
    except MessageError:
        pass


def test_image_codec_refuses_tiny_huge_and_out_of_shape_images() -> None:
    from connav.transfer.images import ImageError, check_image_size, decode_image, encode_image

    rgb = np.zeros((48, 64, 3), np.uint8)
    assert decode_image(encode_image(rgb), camera_aspect=1.0).shape == (48, 64, 3)  # 1.33: ok
    check_image_size(16, 16)
    check_image_size(2048, 2048)
    for size, words in (
        ((15, 64), "image of 15x64 px is smaller than 16 px a side"),
        ((2049, 2000), "exceeds 2048 px a side"),
    ):
        with pytest.raises(ImageError, match=words):
            check_image_size(*size)
    with pytest.raises(
        ImageError, match=r"aspect ratio 0\.50 .* 1\.5x off this proxy's camera's 1\.00"
    ):
        check_image_size(32, 64, camera_aspect=1.0)
    check_image_size(32, 64, camera_aspect=0.5)  # the camera's own shape
    with pytest.raises(ImageError, match="not a PNG/JPEG/WebP image"):
        decode_image(b"not an image")
    # The same bytes give the same words, free of any object's address, so a served reply
    # equals the in-process one; a PNG cut short still says what went wrong.
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    png = buf.getvalue()
    for garbage, words in ((b"\x00", "1 bytes of no image format"), (png[:60], "PNG/JPEG")):
        texts = []
        for _ in range(2):
            with pytest.raises(ImageError, match=words) as err:
                decode_image(garbage)
            texts.append(str(err.value))
        assert texts[0] == texts[1] and "0x" not in texts[0]


@given(
    st.integers(16, 200),
    st.integers(16, 200),
    st.sampled_from([None, 16, 33, 96]),
    st.sampled_from(["jpeg", "webp"]),
    st.integers(1, 95),
)
@settings(max_examples=30, deadline=None)
def test_image_encodings_round_trip_to_their_size(
    w: int, h: int, side: int | None, fmt: str, quality: int
) -> None:
    """An encoded view decodes to the size asked (its longer side scaled to ``side_px``,
    the aspect kept to a pixel) in the format named; flat colours survive lossy coding."""
    from connav.transfer.images import ImageEncoding, ImageError, decode_image

    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:, : w // 2] = (200, 40, 40)
    rgb[:, w // 2 :] = (30, 160, 220)
    enc = ImageEncoding(quality, side, fmt)
    if side is not None and round(min(w, h) * side / max(w, h)) < 16:
        with pytest.raises(ImageError, match="under 16 px a side"):
            enc.encode(rgb)  # the encoder refuses what a proxy would
        return
    data = enc.encode(rgb)
    assert data[:4] == (b"RIFF" if fmt == "webp" else b"\xff\xd8\xff\xe0")
    out = decode_image(data)
    if side is None:
        assert out.shape == rgb.shape
    else:
        scale = side / max(w, h)
        assert max(out.shape[:2]) == side
        assert abs(out.shape[1] - w * scale) <= 1 and abs(out.shape[0] - h * scale) <= 1
    # The middle of each half keeps its colour (to coding noise).
    mid = out[out.shape[0] // 2]
    assert np.abs(mid[1].astype(int) - (200, 40, 40)).max() < 60 or quality < 10


def test_bad_image_encodings_are_refused() -> None:
    from connav.transfer.images import ImageEncoding, ImageError

    for kwargs, words in (
        ({"fmt": "gif"}, "unknown image format 'gif'"),
        ({"quality": 0}, "quality must be in 1..95"),
        ({"quality": 96}, "quality must be in 1..95"),
        ({"side_px": 8}, "an image side must be 16..2048 px"),
    ):
        with pytest.raises(ImageError, match=words):
            ImageEncoding(**kwargs)  # type: ignore[arg-type]
