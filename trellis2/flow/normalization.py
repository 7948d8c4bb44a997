"""Per-channel latent normalisation: the flows learn ``(z − mean) / std`` of the VAE latents and their
samples are mapped back with ``z · std + mean``."""

from __future__ import annotations

from typing import Callable, Optional, Sequence, TypeVar, Union

import torch
from torch import nn

from trellis2.sparse import SparseTensor

__all__ = ["LatentNormalization"]

Latent = TypeVar("Latent", torch.Tensor, SparseTensor)


class LatentNormalization(nn.Module):
    """``(z − mean) / std`` per latent channel, computed in fp32, of dense latents (B, C, ...) or of the
    features (N, C) of a :class:`~trellis2.sparse.SparseTensor`; no stats: the identity.

    Args:
        channels: C, the latent channels.
        mean, std: C values each, or one for all channels; ``None``: 0 and 1.
        what: how errors name the statistics.
    """

    def __init__(self, channels: int, mean: Optional[Union[float, Sequence[float]]] = None,
                 std: Optional[Union[float, Sequence[float]]] = None, what: str = "latent_stats"):
        super().__init__()
        mean = torch.zeros(channels) if mean is None else torch.as_tensor(mean, dtype=torch.float32).flatten()
        std = torch.ones(channels) if std is None else torch.as_tensor(std, dtype=torch.float32).flatten()
        if mean.numel() not in (1, channels) or std.numel() not in (1, channels):
            raise ValueError(f"{what}: mean/std need {channels} values, one per latent channel (or a single one for "
                             f"all: 1 or {channels} values), got {mean.numel()} / {std.numel()}")
        if not bool((std > 0).all()):
            raise ValueError(f"{what}: std must be > 0")
        self.register_buffer("mean", mean.expand(channels).clone(), persistent=False)
        self.register_buffer("std", std.expand(channels).clone(), persistent=False)

    def normalize(self, z: Latent) -> Latent:
        return self._map(z, lambda f, mean, std: (f - mean) / std)

    def denormalize(self, z: Latent) -> Latent:
        return self._map(z, lambda f, mean, std: f * std + mean)

    def _map(self, z: Latent, fn: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]) -> Latent:
        f = (z.feats if isinstance(z, SparseTensor) else z).float()
        view = (1, -1) + (1,) * (f.dim() - 2)  # the channels are dim 1 of both layouts
        out = fn(f, self.mean.to(f.device).view(view), self.std.to(f.device).view(view))
        return z.replace(out) if isinstance(z, SparseTensor) else out
