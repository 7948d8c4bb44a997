"""``synthetic_vectors``: a deterministic regression data set — the data of the spine's test fixture.

Sample ``i`` is a pure function of ``(seed, i)``: ``x ~ N(0, I)`` from a generator seeded with the
index, ``y = sin(x A) B`` for fixed matrices ``A, B`` drawn from ``seed``. Nothing depends on worker
or process state, so the stream is identical for any ``num_workers`` and resumes exactly through
:class:`trellis2.recipes.resumable.ResumableDataLoader`.

DataModule contract used by the spine (``trellis2.train``):

* registered in ``DATAMODULES``; constructed with the keys of ``cfg.data`` except ``name``;
* ``setup()`` shards by ``self.trainer.global_rank`` / ``world_size`` itself (the spine sets
  ``use_distributed_sampler: false``) and every rank gets the same number of batches;
* the train loader is stateful (``state_dict``/``load_state_dict``) so resume continues the data order;
* ``batch_stats(batch) -> dict[str, int]`` gives the counts the throughput callback turns into rates
  (``samples`` here; a voxel data module reports ``voxels`` too).
"""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
import torch
from torch.utils.data import DataLoader, Dataset

from trellis2.registry import DATAMODULES
from trellis2.recipes.resumable import EpochShardSampler, ResumableDataLoader

__all__ = ["SyntheticVectors", "SyntheticVectorsDataModule"]


class SyntheticVectors(Dataset):
    """``num_samples`` pairs ``(x, y)``; ``offset`` separates train and validation index ranges."""

    def __init__(self, num_samples: int, in_dim: int, out_dim: int, seed: int, offset: int = 0, noise: float = 0.0):
        if num_samples <= 0 or in_dim <= 0 or out_dim <= 0:
            raise ValueError(f"bad sizes: num_samples={num_samples} in_dim={in_dim} out_dim={out_dim}")
        self.num_samples, self.in_dim, self.out_dim = num_samples, in_dim, out_dim
        self.seed, self.offset, self.noise = seed, offset, noise
        g = torch.Generator().manual_seed(seed)
        self.proj_in = torch.randn(in_dim, 2 * in_dim, generator=g) / in_dim**0.5
        self.proj_out = torch.randn(2 * in_dim, out_dim, generator=g) / (2 * in_dim) ** 0.5

    def __len__(self) -> int:
        return self.num_samples

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not 0 <= index < self.num_samples:
            raise IndexError(index)
        g = torch.Generator().manual_seed((self.seed + 1) * 7_919 + self.offset + index)
        x = torch.randn(self.in_dim, generator=g)
        y = torch.sin(x @ self.proj_in) @ self.proj_out
        if self.noise:
            y = y + self.noise * torch.randn(self.out_dim, generator=g)
        return {"x": x, "y": y, "index": torch.tensor(self.offset + index)}


@DATAMODULES.register("synthetic_vectors")
class SyntheticVectorsDataModule(pl.LightningDataModule):
    def __init__(
        self,
        in_dim: int = 8,
        out_dim: int = 4,
        num_train: int = 512,
        num_val: int = 64,
        batch_size: int = 16,
        seed: int = 0,
        noise: float = 0.0,
        num_workers: int = 0,
        shuffle: bool = True,
    ):
        super().__init__()
        if batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        self.in_dim, self.out_dim = in_dim, out_dim
        self.num_train, self.num_val = num_train, num_val
        self.batch_size, self.seed, self.noise = batch_size, seed, noise
        self.num_workers, self.shuffle = num_workers, shuffle
        self.rank, self.world_size = 0, 1

    def setup(self, stage: str) -> None:
        if self.trainer is not None:
            self.rank, self.world_size = self.trainer.global_rank, self.trainer.world_size
        self.train_set = SyntheticVectors(self.num_train, self.in_dim, self.out_dim, self.seed, 0, self.noise)
        self.val_set = SyntheticVectors(self.num_val, self.in_dim, self.out_dim, self.seed, self.num_train, 0.0)

    def _loader(self, dataset: SyntheticVectors, shuffle: bool, batch_size: int) -> DataLoader:
        sampler = EpochShardSampler(
            len(dataset), rank=self.rank, world_size=self.world_size, shuffle=shuffle, seed=self.seed
        )
        return ResumableDataLoader(
            dataset,
            sampler=sampler,
            batch_size=batch_size,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, self.shuffle, self.batch_size)

    def val_dataloader(self) -> DataLoader:
        per_rank = len(self.val_set) // self.world_size
        return self._loader(self.val_set, False, min(self.batch_size, per_rank))

    def batch_stats(self, batch: dict[str, Any]) -> dict[str, int]:
        return {"samples": int(batch["x"].shape[0])}
