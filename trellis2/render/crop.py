"""The official conditioning crop of an RGBA view (training views and inference prompts alike).

1. bbox of the pixels with alpha > ``threshold`` (0 in training; the inference pipeline uses 0.8·255),
2. a square crop of side max(w, h) around the bbox centre, no margin (pixels outside the view are
   transparent black),
3. LANCZOS resize to ``size`` (512; 1024 for the 1024 fine-tune),
4. RGB premultiplied by alpha (black background) → float (3, size, size) in [0, 1].

NumPy, PIL and torch only, so the inference pipeline uses it without the training stack.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from PIL import Image

__all__ = ["EmptyViewError", "alpha_bbox", "square_crop_box", "crop_view"]


class EmptyViewError(ValueError):
    """A view has no pixel with alpha above the crop threshold (nothing to crop around)."""


def _as_rgba(image: Any) -> np.ndarray:
    arr = np.asarray(image)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] not in (3, 4):
        raise ValueError(f"a view must be uint8 (H, W, 3|4), got {arr.dtype} {arr.shape}")
    if arr.shape[2] == 3:
        arr = np.concatenate([arr, np.full(arr.shape[:2] + (1,), 255, np.uint8)], axis=2)
    return arr


def alpha_bbox(alpha: np.ndarray, threshold: float = 0.0) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)`` of the pixels with ``alpha > threshold`` (inclusive max indices)."""
    ys, xs = np.nonzero(np.asarray(alpha) > threshold)
    if len(xs) == 0:
        raise EmptyViewError(f"view has no pixel with alpha > {threshold}")
    return int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())


def square_crop_box(bbox: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
    """The official square box around a bbox: centre of the bbox, half side max(w, h) / 2 (w, h measured
    between the extreme pixel indices), corners truncated to int."""
    x0, y0, x1, y1 = bbox
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    half = max(x1 - x0, y1 - y0) / 2
    return int(cx - half), int(cy - half), int(cx + half), int(cy + half)


def crop_view(image: Any, size: int = 512, threshold: float = 0.0) -> torch.Tensor:
    """RGBA (or RGB) uint8 view → premultiplied RGB float (3, size, size) in [0, 1] (official crop)."""
    rgba = _as_rgba(image)
    box = square_crop_box(alpha_bbox(rgba[..., 3], threshold))
    img = Image.fromarray(rgba, "RGBA").crop(box)  # outside the view: transparent black
    img = img.resize((int(size), int(size)), Image.Resampling.LANCZOS)
    arr = torch.from_numpy(np.asarray(img, dtype=np.float32) / 255.0)
    return (arr[..., :3] * arr[..., 3:4]).permute(2, 0, 1).contiguous()
