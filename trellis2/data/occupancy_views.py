"""Occupancy grids with a prompt view: the data of the image-conditioned sparse-structure flow.

The ``occupancy_views`` data module (``DATAMODULES``) is the ``occupancy`` one (O-Voxel shards → dense
``grid``³ occupancy, see :mod:`trellis2.data.occupancy`) plus one rendered view per sample, cropped as in
official training (:func:`trellis2.render.crop.crop_view`): a uniformly random view in training, view 0 in
evaluation. Batches::

    {"occupancy": (B, 1, G, G, G), "image": (B, 3, S, S) premultiplied RGB in [0, 1], "views": (B,) view
     indices, "num_cells", "keys", ...}

Samples without views (``num_views`` 0 in the manifest) are filtered out. The SS flow system encodes the
occupancy with the frozen SS VAE encoder and the image with its conditioner.
"""

from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence

import torch

from ..registry import DATAMODULES
from .filters import SampleFilter
from .occupancy import OccupancyDataModule, OccupancyDecoder, collate_occupancy
from .views import ViewSampler

__all__ = ["OccupancyViewDecoder", "collate_occupancy_views", "OccupancyViewDataModule"]


class OccupancyViewDecoder:
    """Raw sample → the occupancy sample plus ``image`` (3, S, S) and ``view`` (picklable)."""

    def __init__(self, resolution: int, grid: int, image_size: int, random_view: bool, seed: int = 0):
        self.occupancy = OccupancyDecoder(resolution, grid)
        self.views = ViewSampler(image_size, random_view=random_view, seed=seed)

    def __call__(self, raw: Mapping[str, Any]) -> dict:
        out = self.occupancy(raw)
        out["view"], out["image"] = self.views(raw)
        return out


def collate_occupancy_views(samples: list[dict]) -> dict:
    batch = collate_occupancy(samples)
    batch["image"] = torch.stack([s["image"] for s in samples])
    batch["views"] = torch.tensor([s["view"] for s in samples], dtype=torch.int64)
    return batch


class _WithViews:
    def __init__(self, base: SampleFilter):
        self.base = base

    def __call__(self, row: Mapping) -> bool:
        return self.base(row) and int(row.get("num_views") or 0) > 0


@DATAMODULES.register("occupancy_views")
class OccupancyViewDataModule(OccupancyDataModule):
    """``occupancy`` batches plus one cropped prompt view per sample (``image_size``: crop side, 512 official)."""

    collate = staticmethod(collate_occupancy_views)

    def __init__(self, path: Optional[str] = None, datasets: Optional[Sequence[Any]] = None, *,
                 image_size: int = 512, **kwargs):
        super().__init__(path, datasets, **kwargs)
        if int(image_size) < 1:
            raise ValueError(f"occupancy_views data: image_size must be ≥ 1, got {image_size}")
        self.image_size = int(image_size)

    def sample_filter(self):
        return _WithViews(super().sample_filter())

    def make_decoder(self, train: bool) -> OccupancyViewDecoder:
        return OccupancyViewDecoder(self.resolution, self.grid, self.image_size, random_view=train, seed=self.seed)
