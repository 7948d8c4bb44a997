"""Loss by timestep: the official trainers log the loss in 10 equal t-bins (bin k holds
``k/10 ≤ t < (k+1)/10``; t = 1 falls in the last bin)."""

from __future__ import annotations

from typing import Optional

import torch

__all__ = ["DEFAULT_NUM_BINS", "timestep_bin_sums", "timestep_bins", "BinAccumulator"]

DEFAULT_NUM_BINS = 10


def _bin_index(t: torch.Tensor, num_bins: int) -> torch.Tensor:
    return (t.detach().float() * num_bins).floor().long().clamp_(0, num_bins - 1)


def timestep_bin_sums(t: torch.Tensor, values: torch.Tensor, num_bins: int = DEFAULT_NUM_BINS) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-bin ``(sums, counts)`` (fp32, shape (num_bins,)) of per-sample ``values`` at times ``t``.

    Runs on the values' device without synchronising it."""
    if t.shape != values.shape or t.dim() != 1:
        raise ValueError(f"t and values must both be (B,), got {tuple(t.shape)} and {tuple(values.shape)}")
    idx = _bin_index(t, num_bins).to(values.device)
    sums = torch.zeros(num_bins, device=values.device).index_add_(0, idx, values.detach().float())
    counts = torch.zeros(num_bins, device=values.device).index_add_(0, idx, torch.ones_like(sums[idx]))
    return sums, counts


def timestep_bins(t: torch.Tensor, values: torch.Tensor, num_bins: int = DEFAULT_NUM_BINS) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-bin ``(means, counts)``; empty bins have mean 0 and count 0."""
    sums, counts = timestep_bin_sums(t, values, num_bins)
    return sums / counts.clamp_min(1), counts


class BinAccumulator:
    """Running per-bin sums and counts (tensors on the values' device) between two log points."""

    def __init__(self, num_bins: int = DEFAULT_NUM_BINS):
        if num_bins < 1:
            raise ValueError(f"num_bins must be >= 1, got {num_bins}")
        self.num_bins = int(num_bins)
        self.sums: Optional[torch.Tensor] = None
        self.counts: Optional[torch.Tensor] = None

    def update(self, t: torch.Tensor, values: torch.Tensor) -> None:
        sums, counts = timestep_bin_sums(t, values, self.num_bins)
        if self.sums is None or self.sums.device != sums.device:
            self.sums, self.counts = sums, counts
        else:
            self.sums += sums
            self.counts += counts

    def reset(self) -> None:
        self.sums = self.counts = None

    def __bool__(self) -> bool:
        return self.sums is not None
