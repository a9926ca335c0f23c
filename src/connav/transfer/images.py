"""The image codec of the wire: PNG/JPEG/WebP bytes ↔ uint8 RGB arrays, and the sizes of image a
proxy accepts (at least 16 px and at most 2048 px a side, an aspect ratio within 1.5× of its
camera's). Below both :mod:`connav.transfer.messages` (which carries the bytes) and
:mod:`connav.transfer.proxy` (which decodes them)."""

from __future__ import annotations

import io
import re
from dataclasses import dataclass

import numpy as np
from PIL import Image, UnidentifiedImageError

from connav.errors import ConnavError

MAX_IMAGE_SIDE_PX = 2048
# Smaller than this, the backbone's 32-px stride leaves nothing to compare: the CNN would
# still give a code, and the proxy an answer worth nothing.
MIN_IMAGE_SIDE_PX = 16
# How far an image's width / height may be from the camera's, either way.
MAX_ASPECT_FACTOR = 1.5


class ImageError(ConnavError):
    """Image bytes that are no image, or one of a size a proxy refuses."""


def check_image_size(width_px: int, height_px: int, camera_aspect: float | None = None) -> None:
    """:class:`ImageError` naming what is wrong with an image of this size: a side under
    ``MIN_IMAGE_SIDE_PX`` or over ``MAX_IMAGE_SIDE_PX``, or (given ``camera_aspect``, the
    camera's width / height) an aspect ratio more than ``MAX_ASPECT_FACTOR`` off it."""
    size = f"{width_px}x{height_px} px"
    if max(width_px, height_px) > MAX_IMAGE_SIDE_PX:
        raise ImageError(f"image of {size} exceeds {MAX_IMAGE_SIDE_PX} px a side")
    if min(width_px, height_px) < MIN_IMAGE_SIDE_PX:
        raise ImageError(f"image of {size} is smaller than {MIN_IMAGE_SIDE_PX} px a side")
    if camera_aspect is not None:
        aspect = width_px / height_px
        if max(aspect / camera_aspect, camera_aspect / aspect) > MAX_ASPECT_FACTOR:
            raise ImageError(
                f"image of {size} has aspect ratio {aspect:.2f} (width / height), more than "
                f"{MAX_ASPECT_FACTOR}x off this proxy's camera's {camera_aspect:.2f}"
            )


def decode_image(data: bytes, camera_aspect: float | None = None) -> np.ndarray:
    """PNG/JPEG/WebP bytes → uint8 RGB ``(H, W, 3)``; :class:`ImageError` if it is not one, or
    its size is refused (:func:`check_image_size`, checked before the pixels are decoded)."""
    try:
        with Image.open(io.BytesIO(data)) as im:
            check_image_size(im.size[0], im.size[1], camera_aspect)
            return np.asarray(im.convert("RGB"))
    except ImageError:
        raise
    except UnidentifiedImageError:
        # PIL's own message names the buffer object by its memory address: a reply must say
        # the same for the same bytes, whichever process answers.
        raise ImageError(
            f"not a PNG/JPEG/WebP image: {len(data)} bytes of no image format this proxy reads"
        ) from None
    except Exception as exc:  # PIL raises many types on garbage
        detail = re.sub(r" at 0x[0-9a-fA-F]+", "", str(exc))
        raise ImageError(f"not a PNG/JPEG/WebP image: {detail}") from None


#: Lossy formats a query image may be sent in (the proxy reads PNG too).
IMAGE_FORMATS = ("jpeg", "webp")


@dataclass(frozen=True)
class ImageEncoding:
    """How an image goes on the wire: lossy ``fmt`` (``IMAGE_FORMATS``) at ``quality``
    (1–95), scaled (area-averaged) to ``side_px`` on its longer side when given."""

    quality: int = 90
    side_px: int | None = None
    fmt: str = "jpeg"

    def __post_init__(self) -> None:
        if self.fmt not in IMAGE_FORMATS:
            raise ImageError(
                f"unknown image format {self.fmt!r} (known: {', '.join(IMAGE_FORMATS)})"
            )
        if isinstance(self.quality, bool) or not 1 <= self.quality <= 95:
            raise ImageError(f"image quality must be in 1..95, got {self.quality!r}")
        if self.side_px is not None and not MIN_IMAGE_SIDE_PX <= self.side_px <= MAX_IMAGE_SIDE_PX:
            raise ImageError(
                f"an image side must be {MIN_IMAGE_SIDE_PX}..{MAX_IMAGE_SIDE_PX} px, "
                f"got {self.side_px}"
            )

    def encode(self, rgb: np.ndarray) -> bytes:
        return encode_image(rgb, self.quality, self.side_px, self.fmt)


def encode_image(
    rgb: np.ndarray, quality: int = 90, side_px: int | None = None, fmt: str = "jpeg"
) -> bytes:
    """uint8 RGB → JPEG (or ``fmt="webp"``) bytes. A 128² house view: JPEG quality 90
    ~4.6 KB (a third of its PNG), WebP quality 75 ~1.7 KB. With ``side_px``, the image is first
    scaled (area-averaged) so that its longer side has that many pixels."""
    if fmt not in IMAGE_FORMATS:
        raise ImageError(f"unknown image format {fmt!r} (known: {', '.join(IMAGE_FORMATS)})")
    if not 1 <= quality <= 95:
        raise ImageError(f"image quality must be in 1..95, got {quality}")
    im = Image.fromarray(np.asarray(rgb, dtype=np.uint8))
    if side_px is not None:
        if side_px < MIN_IMAGE_SIDE_PX:
            raise ImageError(f"an image side of {side_px} px is under {MIN_IMAGE_SIDE_PX} px")
        scale = side_px / max(im.size)
        size = (max(1, round(im.size[0] * scale)), max(1, round(im.size[1] * scale)))
        if min(size) < MIN_IMAGE_SIDE_PX:  # what a proxy would refuse
            raise ImageError(
                f"a {im.size[0]}x{im.size[1]} px image scaled to {side_px} px is "
                f"{size[0]}x{size[1]} px, under {MIN_IMAGE_SIDE_PX} px a side"
            )
        if size != im.size:
            im = im.resize(size, Image.Resampling.BOX)
    buf = io.BytesIO()
    if fmt == "webp":
        im.save(buf, format="WEBP", quality=quality, method=6)
    else:
        im.save(buf, format="JPEG", quality=quality)
    return buf.getvalue()
