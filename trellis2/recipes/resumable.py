"""A data order that can be resumed exactly after a restart.

Lightning stores the state of a *stateful* train loader (one with ``state_dict``/``load_state_dict``) in
every checkpoint and hands it back on resume. Two details make the position exact:

* the loader must count batches where they are **consumed** (in the main process, as they leave the
  iterator), not where indices are drawn — worker prefetch draws indices ahead of training;
* the loader must have a length: Lightning prefetches one extra batch from loaders without one, which
  would put the count one batch ahead.

:class:`EpochShardSampler` gives every rank an equal, disjoint shard of a seeded permutation per epoch
(so every rank yields the same number of batches and DDP never waits on a missing one), and
:class:`ResumableDataLoader` counts consumed batches and restarts its sampler mid-epoch.
"""

from __future__ import annotations

from typing import Any, Iterator, Optional

import torch
from torch.utils.data import DataLoader, Sampler

__all__ = ["EpochShardSampler", "ResumableDataLoader"]


class EpochShardSampler(Sampler[int]):
    """Indices ``0..num_samples-1`` in a per-epoch seeded order, sharded round-robin over ranks.

    Each rank gets ``num_samples // world_size`` indices per epoch (the tail is dropped so every rank
    has the same count). ``set_start(k)`` makes the next iteration skip the first ``k`` indices of this
    rank's shard — the mechanism behind mid-epoch resume.
    """

    def __init__(self, num_samples: int, *, rank: int = 0, world_size: int = 1, shuffle: bool = True, seed: int = 0):
        if num_samples <= 0:
            raise ValueError(f"num_samples must be positive, got {num_samples}")
        if world_size <= 0 or not 0 <= rank < world_size:
            raise ValueError(f"need 0 <= rank < world_size, got rank={rank}, world_size={world_size}")
        if num_samples < world_size:
            raise ValueError(f"{num_samples} samples cannot be sharded over {world_size} ranks")
        self.num_samples = num_samples
        self.rank = rank
        self.world_size = world_size
        self.shuffle = shuffle
        self.seed = seed
        self.epoch = 0
        self._start = 0

    def __len__(self) -> int:
        return self.num_samples // self.world_size

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def set_start(self, start: int) -> None:
        if not 0 <= start <= len(self):
            raise ValueError(f"start {start} outside this rank's shard of {len(self)} indices")
        self._start = int(start)

    def indices(self, epoch: int) -> torch.Tensor:
        """This rank's full shard for ``epoch`` (no start offset)."""
        if self.shuffle:
            generator = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
            order = torch.randperm(self.num_samples, generator=generator)
        else:
            order = torch.arange(self.num_samples)
        return order[self.rank : len(self) * self.world_size : self.world_size]

    def __iter__(self) -> Iterator[int]:
        # a generator: epoch and start are read when the first index is drawn, not when iter() is called
        start, self._start = self._start, 0
        yield from self.indices(self.epoch)[start:].tolist()


class ResumableDataLoader(DataLoader):
    """A ``DataLoader`` over an :class:`EpochShardSampler` whose position survives a restart.

    ``state_dict()`` is ``{"epoch", "batches", "batch_size"}``: the epoch and the number of batches of it
    consumed so far. After ``load_state_dict`` the next iteration continues with the following batch.
    Requires ``batch_size`` and ``drop_last=True`` (so a position maps to a sample offset exactly).
    """

    def __init__(self, dataset: Any, *, sampler: Sampler, batch_size: int, **kwargs: Any):
        # Any other sampler (Lightning swaps in a SequentialSampler for ``overfit_batches``) still works,
        # but then the loader has no position to save: the order is the sampler's own.
        if kwargs.get("drop_last") is False:
            raise ValueError("ResumableDataLoader needs drop_last=True so positions map to sample offsets")
        kwargs["drop_last"] = True
        super().__init__(dataset, sampler=sampler, batch_size=batch_size, **kwargs)
        if len(self) == 0:
            raise ValueError(
                f"batch_size {batch_size} exceeds this rank's {len(sampler)} samples: the loader would be empty"
            )
        self._consumed = 0
        self._resume_batches: Optional[int] = None

    @property
    def resumable(self) -> bool:
        return isinstance(self.sampler, EpochShardSampler)

    def __iter__(self) -> Iterator[Any]:
        if self._resume_batches is not None:
            self._consumed, self._resume_batches = self._resume_batches, None
        else:
            self._consumed = 0
        if self.resumable:
            self.sampler.set_start(self._consumed * self.batch_size)  # type: ignore[attr-defined,operator]
        for batch in super().__iter__():
            self._consumed += 1
            yield batch

    def state_dict(self) -> dict[str, int]:
        if not self.resumable:
            return {}
        epoch = self.sampler.epoch  # type: ignore[attr-defined]
        return {"epoch": epoch, "batches": self._consumed, "batch_size": int(self.batch_size)}  # type: ignore[arg-type]

    def load_state_dict(self, state: dict[str, int]) -> None:
        if not state or not self.resumable:
            return
        if int(state["batch_size"]) != self.batch_size:
            raise ValueError(
                f"cannot resume the data position: the checkpoint used batch_size {state['batch_size']}, "
                f"this loader uses {self.batch_size}"
            )
        sampler: EpochShardSampler = self.sampler  # type: ignore[assignment]
        epoch, batches = int(state["epoch"]), int(state["batches"])
        if batches >= len(self):  # saved on the last batch of an epoch: continue with the next epoch
            epoch, batches = epoch + 1, 0
        sampler.set_epoch(epoch)
        self._resume_batches = batches
