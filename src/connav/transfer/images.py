"""The image codec of the wire: PNG/JPEG bytes ↔ uint8 RGB arrays, and the sizes of image a
proxy accepts (at least 16 px and at most 2048 px a side, an aspect ratio within 1.5× of its
camera's). Below both :mod:`connav.transfer.messages` (which carries the bytes) and
:mod:`connav.transfer.proxy` (which decodes them)."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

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
    """PNG/JPEG bytes → uint8 RGB ``(H, W, 3)``; :class:`ImageError` if it is not one, or
    its size is refused (:func:`check_image_size`, checked before the pixels are decoded)."""
    try:
        with Image.open(io.BytesIO(data)) as im:
            check_image_size(im.size[0], im.size[1], camera_aspect)
            return np.asarray(im.convert("RGB"))
    except ImageError:
        raise
    except Exception as exc:  # PIL raises many types on garbage
        raise ImageError(f"not a PNG/JPEG image: {exc}") from None


def encode_image(rgb: np.ndarray, quality: int = 90) -> bytes:
    """uint8 RGB → JPEG bytes (a 128² view: ~3 KB, a third of its PNG)."""
    buf = io.BytesIO()
    Image.fromarray(np.asarray(rgb, dtype=np.uint8)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()
