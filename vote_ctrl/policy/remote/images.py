"""Images as remote policies expect them: uint8 ``[H, W, 3]`` at the server's size.

:func:`resize_with_pad` is openpi's client-side rule (their ``image_tools.resize_with_pad``, a
PIL re-implementation of ``tf.image.resize_with_pad``): scale the image to fit inside
``height x width`` keeping its aspect ratio (bilinear), then centre it on black. A 640x480
camera frame sent to a 224x224 server keeps its geometry instead of being squashed.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from PIL import Image

Uint8Image = npt.NDArray[np.uint8]


class ImageError(ValueError):
    """An image that is not uint8 (or [0, 1] float) ``[H, W, 3]``."""


def as_uint8_rgb(image: object, what: str = "image") -> Uint8Image:
    """``image`` as uint8 ``[H, W, 3]``: float images in [0, 1] are scaled by 255 (openpi's
    ``convert_to_uint8``); anything else raises ImageError naming ``what``."""
    if not isinstance(image, np.ndarray):
        raise ImageError(f"{what}: expected an array, got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 1 or image.shape[1] < 1:
        raise ImageError(f"{what}: expected [H, W, 3], got shape {list(image.shape)}")
    if image.dtype == np.uint8:
        return image
    if np.issubdtype(image.dtype, np.floating):
        if not np.isfinite(image).all():
            raise ImageError(f"{what}: non-finite pixel values")
        return (255 * np.clip(image, 0.0, 1.0)).astype(np.uint8)
    raise ImageError(f"{what}: expected uint8 (or float in [0, 1]), got dtype {image.dtype}")


def resize_with_pad(image: Uint8Image, height: int, width: int) -> Uint8Image:
    """``image`` (uint8 ``[H, W, 3]``) fitted into ``height x width`` px without distortion:
    resized by the larger of the two ratios (bilinear) and centred on zeros. Returned as is when
    it already has that size."""
    h, w = image.shape[:2]
    if (h, w) == (height, width):
        return image
    ratio = max(w / width, h / height)
    new_h, new_w = max(1, int(h / ratio)), max(1, int(w / ratio))
    resized = Image.fromarray(image).resize((new_w, new_h), resample=Image.Resampling.BILINEAR)
    out = Image.new(resized.mode, (width, height), 0)
    out.paste(resized, (max(0, int((width - new_w) / 2)), max(0, int((height - new_h) / 2))))
    return np.asarray(out, dtype=np.uint8)
