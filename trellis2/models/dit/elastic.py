"""Elastic activation memory: checkpoint the first k blocks, k chosen per batch from its token count.

A *memory ratio* r in [0, 1] is the fraction of the activation memory a step may keep; a model of L
blocks meets it by checkpointing the first ``k = min(ceil((1 - r)·L) + 1, L)`` blocks (r = 1 means
k = 0), whose exact ratio is ``1 - (k - 1)/L`` (:func:`checkpoint_blocks_for_ratio`,
:func:`ratio_of_checkpoint_blocks`).

:class:`LinearMemoryController` picks r for a batch of N tokens from a fitted memory model

    peak = a · (N · r) + b,       r = ((target_ratio · budget - b) / a) / N,  clipped to [0, max_ratio]

refitted (least squares) every ``refit_every`` observations over a buffer of the last ``buffer_size``
(tokens·ratio, peak) pairs; each refit raises ``max_ratio`` by 0.1 (up to 1). Before the first fit r is
drawn uniformly from [0, max_ratio] with the controller's own generator, which explores the memory
curve. The model calls :meth:`~LinearMemoryController.checkpoint_blocks` in its training forward and
exposes its choice (``last_checkpoint_blocks``, ``last_memory_ratio``); the training step measures
the peak memory (:meth:`~LinearMemoryController.measure`) and reports it with
:meth:`~LinearMemoryController.observe`.

:class:`SavedTensorMeter` counts the bytes autograd saves for backward (distinct storages), the
activation memory that checkpointing removes; it works on every device and is the CPU stand-in for
``torch.cuda.max_memory_allocated``.
"""

from __future__ import annotations

import math
import random
from collections import deque
from contextlib import contextmanager
from typing import Iterator, Optional

import torch

__all__ = ["checkpoint_blocks_for_ratio", "ratio_of_checkpoint_blocks", "SavedTensorMeter",
           "LinearMemoryController"]


def checkpoint_blocks_for_ratio(ratio: float, num_blocks: int) -> int:
    """Blocks to checkpoint so that a fraction ``ratio`` of the activations is kept."""
    if not 0.0 <= ratio <= 1.0:
        raise ValueError(f"memory ratio must be in [0, 1], got {ratio}")
    if ratio >= 1.0:
        return 0
    return min(math.ceil((1.0 - ratio) * num_blocks) + 1, num_blocks)


def ratio_of_checkpoint_blocks(k: int, num_blocks: int) -> float:
    """Exact memory ratio when the first ``k`` of ``num_blocks`` blocks are checkpointed."""
    if not 0 <= k <= num_blocks:
        raise ValueError(f"checkpointed blocks must be in [0, {num_blocks}], got {k}")
    return 1.0 if k == 0 else 1.0 - (k - 1) / num_blocks


class SavedTensorMeter:
    """Bytes of the tensors autograd saves for backward inside the ``with`` block.

    Each storage is counted once (views of one buffer share it); parameters are not activations and
    are left out. ``bytes`` is the total saved by the forward pass, ``peak`` equals it (saved tensors
    are only released by backward, which runs after the block).
    """

    def __init__(self, exclude: tuple[torch.Tensor, ...] = ()):
        self._seen: set[int] = set()
        self._exclude = {t.untyped_storage().data_ptr() for t in exclude if t.device.type != "meta"}
        self.bytes = 0

    @property
    def peak(self) -> int:
        return self.bytes

    def _pack(self, t: torch.Tensor) -> torch.Tensor:
        if t.device.type != "meta":
            st = t.untyped_storage()
            key = st.data_ptr()
            if key not in self._seen and key not in self._exclude:
                self._seen.add(key)
                self.bytes += st.nbytes()
        return t

    @contextmanager
    def track(self) -> Iterator["SavedTensorMeter"]:
        with torch.autograd.graph.saved_tensors_hooks(self._pack, lambda t: t):
            yield self


class LinearMemoryController:
    """Chooses the memory ratio of each batch from a linear memory model fitted online (see module doc).

    Args:
        budget_bytes: memory available to a step (e.g. the GPU's total memory).
        target_ratio: fraction of the budget the model's peak should reach (official 0.75).
        max_ratio_start: the cap on r until the first refit (official 0.5; 0.25 for the 1024 fine-tune).
        buffer_size: observations kept for the fit.
        refit_every: observations between refits.
        seed: seed of the generator of the exploration ratios.
    """

    def __init__(self, budget_bytes: float, *, target_ratio: float = 0.75, max_ratio_start: float = 0.5,
                 buffer_size: int = 1000, refit_every: int = 500, seed: int = 0):
        if budget_bytes <= 0:
            raise ValueError(f"budget_bytes must be > 0, got {budget_bytes}")
        if not 0 < target_ratio <= 1 or not 0 <= max_ratio_start <= 1:
            raise ValueError(f"target_ratio {target_ratio} / max_ratio_start {max_ratio_start} outside (0, 1]")
        if refit_every < 1 or buffer_size < 2:
            raise ValueError(f"refit_every {refit_every} must be >= 1 and buffer_size {buffer_size} >= 2")
        self.budget_bytes = float(budget_bytes)
        self.target_ratio = float(target_ratio)
        self.max_ratio = float(max_ratio_start)
        self.refit_every = int(refit_every)
        self.slope: Optional[float] = None  # bytes per (token x ratio)
        self.intercept: float = 0.0
        self.steps = 0
        self._x: deque[float] = deque(maxlen=buffer_size)
        self._y: deque[float] = deque(maxlen=buffer_size)
        self._rng = random.Random(seed)

    def ratio(self, num_tokens: int) -> float:
        """Memory ratio for a batch of ``num_tokens`` tokens."""
        if self.slope is None or self.slope <= 0 or num_tokens <= 0:
            r = self._rng.random() * self.max_ratio if self.slope is None else self.max_ratio
        else:
            r = (self.target_ratio * self.budget_bytes - self.intercept) / self.slope / num_tokens
        return max(0.0, min(self.max_ratio, r))

    def checkpoint_blocks(self, num_tokens: int, num_blocks: int) -> int:
        """How many leading blocks to checkpoint for this batch."""
        return checkpoint_blocks_for_ratio(self.ratio(num_tokens), num_blocks)

    def observe(self, num_tokens: int, ratio: float, peak_bytes: float) -> None:
        """Record a step's token count, exact memory ratio and measured peak; refit when due."""
        self._x.append(float(num_tokens) * float(ratio))
        self._y.append(float(peak_bytes))
        self.steps += 1
        if self.steps % self.refit_every == 0:
            self.max_ratio = min(1.0, self.max_ratio + 0.1)
            self._fit()

    def _fit(self) -> None:
        x = torch.tensor(list(self._x), dtype=torch.float64)
        y = torch.tensor(list(self._y), dtype=torch.float64)
        if x.numel() < 2 or float(x.std()) == 0.0:
            return
        xm, ym = x.mean(), y.mean()
        slope = float(((x - xm) * (y - ym)).sum() / ((x - xm) ** 2).sum())
        self.slope, self.intercept = slope, float(ym - slope * xm)

    @staticmethod
    @contextmanager
    def measure(device: torch.device | str) -> Iterator[dict]:
        """Peak memory of the enclosed step: CUDA's peak allocation on a GPU, saved-activation bytes
        (:class:`SavedTensorMeter`) elsewhere. Yields a dict whose ``"peak_bytes"`` is set on exit."""
        device = torch.device(device)
        out: dict = {"peak_bytes": 0}
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
            yield out
            out["peak_bytes"] = torch.cuda.max_memory_allocated(device)
        else:
            meter = SavedTensorMeter()
            with meter.track():
                yield out
            out["peak_bytes"] = meter.peak
