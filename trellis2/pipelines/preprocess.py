"""Inference image preprocessing (official): keep a real alpha, otherwise remove the background; crop the
square around the bbox of ``alpha > 0.8`` (the training crop's box rule, :mod:`trellis2.data.views`);
premultiply by alpha (black background)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Union

import numpy as np
from PIL import Image, UnidentifiedImageError

from trellis2.render.crop import EmptyViewError, alpha_bbox, square_crop_box
from trellis2.pipelines.background import BackgroundRemover

__all__ = ["ImageReadError", "ALPHA_THRESHOLD", "MIN_IMAGE_SIDE", "read_image", "has_real_alpha",
           "preprocess_image"]

log = logging.getLogger(__name__)

ALPHA_THRESHOLD = 0.8  # of 255: the inference crop (training uses alpha > 0)
MIN_IMAGE_SIDE = 64  # px: smaller images are warned about (the conditioner sees the crop at 512 px and more)


class ImageReadError(ValueError):
    """An input image is missing, unreadable or has no foreground."""


def read_image(path: Union[str, Path]) -> Image.Image:
    """Open an image file fully (so a truncated file fails here, naming the file); an image with a side
    under :data:`MIN_IMAGE_SIDE` pixels is read with a warning (it gives a poor result)."""
    path = Path(path)
    if not path.is_file():
        raise ImageReadError(f"image not found: {path}")
    try:
        with Image.open(path) as img:
            img.load()
            image = img.copy()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        detail = str(exc).replace(repr(str(path)), "").replace(str(path), "").strip(" :")  # the path once
        raise ImageReadError(f"{path}: not a readable image ({type(exc).__name__}: {detail})") from exc
    if min(image.size) < MIN_IMAGE_SIDE:
        log.warning("%s: a tiny image (%d×%d px, under %d px a side): the object's crop is enlarged many times "
                    "for the conditioner, expect a poor result", path, *image.size, MIN_IMAGE_SIDE)
    return image


def has_real_alpha(image: Image.Image) -> bool:
    """RGBA (or LA / palette with transparency) whose alpha is not everywhere 255."""
    if image.mode not in ("RGBA", "LA") and not (image.mode == "P" and "transparency" in image.info):
        return False
    alpha = np.asarray(image.convert("RGBA"))[..., 3]
    return bool((alpha < 255).any())


def preprocess_image(image: Image.Image, remover: BackgroundRemover) -> Image.Image:
    """The conditioning image: premultiplied RGB, square crop around the object (not resized)."""
    if has_real_alpha(image):
        rgba = image.convert("RGBA")
    else:
        rgba = remover(image.convert("RGB"))
    arr = np.asarray(rgba, dtype=np.uint8)
    try:
        box = square_crop_box(alpha_bbox(arr[..., 3], ALPHA_THRESHOLD * 255))
    except EmptyViewError as exc:
        raise ImageReadError(f"the image has no foreground (no pixel with alpha > {ALPHA_THRESHOLD}·255)") from exc
    crop = np.asarray(rgba.crop(box), dtype=np.float32) / 255.0  # outside the image: transparent black
    rgb = crop[..., :3] * crop[..., 3:4]
    return Image.fromarray(np.round(rgb * 255.0).astype(np.uint8), "RGB")
