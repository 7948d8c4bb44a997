"""Losses shared by the model families, as pure functions."""

from __future__ import annotations

import torch

__all__ = ["kl_divergence"]


def kl_divergence(mean: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """``0.5·mean(μ² + e^lv − lv − 1)`` — KL of a diagonal Gaussian posterior to the unit Gaussian, averaged
    over all elements (voxels or cells, and channels), in fp32."""
    mean, logvar = mean.float(), logvar.float()
    return 0.5 * torch.mean(mean.square() + logvar.exp() - logvar - 1.0)
