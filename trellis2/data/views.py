"""Prompt-view transforms: a rendered RGBA view → the conditioning image of the flows.

The official training crop is :func:`trellis2.render.crop.crop_view` (bbox of alpha > threshold, square,
LANCZOS resize, premultiplied RGB). :class:`ViewSampler` picks one view of a shard sample (uniformly at random in training) and applies it.
"""

from __future__ import annotations

import random
from typing import Any, Mapping, Optional

import torch

from trellis2.render.crop import EmptyViewError, alpha_bbox, crop_view, square_crop_box

from . import format as fmt

__all__ = ["EmptyViewError", "alpha_bbox", "square_crop_box", "crop_view", "ViewSampler"]


class ViewSampler:
    """Raw shard sample → ``(view index, cropped image)`` (picklable, for DataLoader workers).

    ``random_view``: a uniformly random view (training); else view 0 (evaluation). The random view is a
    function of ``(seed, sample key, epoch)`` only (``__key__``, ``__epoch__`` of the raw sample), so a
    resumed run, any worker count and any sample order pick the same views.
    """

    def __init__(self, size: int = 512, random_view: bool = True, threshold: float = 0.0, seed: int = 0):
        self.size, self.random_view, self.threshold = int(size), bool(random_view), float(threshold)
        self.seed = int(seed)

    def pick(self, num_views: int, raw: Mapping[str, Any]) -> int:
        if num_views < 1:
            raise KeyError("sample has no prompt views")
        if not self.random_view:
            return 0
        rng = random.Random(f"{self.seed}/{raw.get('__key__', '')}/{raw.get('__epoch__', 0)}")
        return rng.randrange(num_views)

    def __call__(self, raw: Mapping[str, Any], index: Optional[int] = None) -> tuple[int, torch.Tensor]:
        views = fmt.view_fields(raw)
        i = self.pick(len(views), raw) if index is None else int(index)
        if not 0 <= i < len(views):
            raise IndexError(f"view {i} requested, sample has {len(views)} views")
        return i, crop_view(fmt.decode_image(raw[views[i]]), self.size, self.threshold)
