"""Dense occupancy grids from O-Voxel shards: the data of the sparse-structure VAE.

A sample's occupancy at ``grid``³ (64 for the SS stage) is the set of cells holding at least one of its
active voxels at the stored O-Voxel resolution R: ``unique(coords // (R / grid))`` (officially the
coords of the 1024-res shape latent, 1024/16 = 64). The ``occupancy`` data module (registered in
``DATAMODULES``) streams the prepared shards like the ``ovoxel`` one (filters, mixing, rank/worker
split, skipped-sample accounting) and yields batches

    {"occupancy": float (B, 1, G, G, G) in {0, 1}, "num_cells": (B,) occupied cells, "keys": [...], ...}

Every sample costs the same, so ``batch_size`` fixes the number of grids per batch.
"""

from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence

import torch

from ..registry import DATAMODULES
from .datamodules import ShardDataModule, sample_ovoxel
from .filters import SampleFilter

__all__ = ["occupancy_cells", "dense_occupancy", "OccupancyDecoder", "collate_occupancy", "OccupancyDataModule"]


def occupancy_cells(coords: torch.Tensor, resolution: int, grid: int) -> torch.Tensor:
    """(M, 3) int64 sorted unique cells ``coords // (resolution / grid)`` of (N, 3) voxel coords."""
    resolution, grid = int(resolution), int(grid)
    if grid <= 0 or resolution < grid or resolution % grid:
        raise ValueError(f"occupancy grid {grid} must divide the O-Voxel resolution {resolution} (and be ≤ it)")
    coords = torch.as_tensor(coords)
    if coords.dim() != 2 or coords.shape[1] != 3:
        raise ValueError(f"coords must be (N, 3), got {tuple(coords.shape)}")
    coords = coords.to(torch.int64)
    if coords.numel() and (coords.min() < 0 or coords.max() >= resolution):
        raise ValueError(f"coords outside [0, {resolution})")
    return torch.unique(torch.div(coords, resolution // grid, rounding_mode="floor"), dim=0)


def dense_occupancy(cells: Sequence[torch.Tensor], grid: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(B, 1, G, G, G) grid with 1 at each sample's (M_b, 3) cells."""
    out = torch.zeros(len(cells), 1, grid, grid, grid, dtype=dtype)
    for b, c in enumerate(cells):
        c = torch.as_tensor(c).to(torch.int64)
        out[b, 0, c[:, 0], c[:, 1], c[:, 2]] = 1
    return out


class OccupancyDecoder:
    """Raw shard sample → ``{key, cells (M, 3) int16}`` at ``grid``³ from its ``resolution`` O-Voxel (picklable)."""

    def __init__(self, resolution: int, grid: int):
        self.resolution, self.grid = int(resolution), int(grid)
        occupancy_cells(torch.zeros(0, 3), self.resolution, self.grid)  # validates the pair now

    def __call__(self, raw: Mapping[str, Any]) -> dict:
        ov = sample_ovoxel(raw, self.resolution)
        cells = occupancy_cells(ov.coords, self.resolution, self.grid)
        return {"key": raw["__key__"], "cells": cells.to(torch.int16), "grid": self.grid}


def collate_occupancy(samples: list[dict]) -> dict:
    return {
        "keys": [s["key"] for s in samples],
        "num_cells": torch.tensor([len(s["cells"]) for s in samples], dtype=torch.int64),
        "occupancy": dense_occupancy([s["cells"] for s in samples], samples[0]["grid"]),
    }


def _one(sample: Mapping) -> int:
    return 1


@DATAMODULES.register("occupancy")
class OccupancyDataModule(ShardDataModule):
    """O-Voxel shards → dense occupancy batches for the sparse-structure VAE (see the module docstring).

    Args:
        resolution: the stored O-Voxel resolution to read (any multiple of ``grid``).
        grid: occupancy grid size (the SS VAE's input, 64 in the paper).
        batch_size: grids per batch.
        min_score: drop samples scored below (unscored samples are dropped when set).
        max_sample_voxels: drop samples with more voxels at ``resolution``.
        Other arguments: see :class:`~trellis2.data.datamodules.ShardDataModule`.
    """

    collate = staticmethod(collate_occupancy)
    sample_size = staticmethod(_one)

    def __init__(self, path: Optional[str] = None, datasets: Optional[Sequence[Any]] = None, *,
                 resolution: int, grid: int, batch_size: int, min_score: Optional[float] = None,
                 max_sample_voxels: Optional[int] = None, **kwargs):
        for key in ("max_voxels", "max_batch_size"):
            if key in kwargs:
                raise ValueError(f"occupancy data: {key} does not apply (every grid costs the same); set batch_size")
        if int(batch_size) < 1:
            raise ValueError(f"occupancy data: batch_size must be ≥ 1, got {batch_size}")
        super().__init__(path, datasets, max_voxels=int(batch_size), max_batch_size=int(batch_size), **kwargs)
        self.resolution, self.grid, self.batch_size = int(resolution), int(grid), int(batch_size)
        occupancy_cells(torch.zeros(0, 3), self.resolution, self.grid)
        self._filter = SampleFilter(resolution=self.resolution, max_voxels=max_sample_voxels, min_score=min_score)

    def sample_filter(self) -> SampleFilter:
        return self._filter

    def row_size(self, row: Mapping) -> int:
        return 1

    def make_decoder(self, train: bool) -> OccupancyDecoder:
        return OccupancyDecoder(self.resolution, self.grid)

    def batch_stats(self, batch: Mapping[str, Any]) -> dict[str, int]:
        """Grids and grid cells per batch, for the throughput callback (sizes only: no device sync)."""
        shape = batch["occupancy"].shape
        return {"samples": int(shape[0]), "cells": int(shape[0] * shape[2] * shape[3] * shape[4])}
