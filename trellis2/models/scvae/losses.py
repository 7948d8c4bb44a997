"""Direct (per-voxel) losses of the SC-VAE, as pure functions (paper Eq. 6; official trainers).

All reductions are means. Binary cross-entropies run in fp32 whatever the autocast dtype (the
official code evaluates them on fp16 logits).
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F

__all__ = ["bce_fp32", "subdivision_losses", "binary_accuracy"]


def bce_fp32(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy with logits, in fp32."""
    return F.binary_cross_entropy_with_logits(logits.float(), target.float())


def subdivision_losses(logits: Sequence[torch.Tensor], targets: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """One BCE per up level between predicted child logits and ground-truth child masks (M_i, 8)."""
    if len(logits) != len(targets):
        raise ValueError(f"{len(logits)} logit levels but {len(targets)} target levels")
    out = []
    for i, (l, t) in enumerate(zip(logits, targets)):
        if l.shape != t.shape:
            raise ValueError(f"level {i}: logits {tuple(l.shape)} vs targets {tuple(t.shape)}")
        out.append(bce_fp32(l, t))
    return out


@torch.no_grad()
def binary_accuracy(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Fraction of entries where ``logits > 0`` equals the boolean target."""
    if target.numel() == 0:
        return torch.ones((), device=logits.device)
    return ((logits > 0) == target.bool()).float().mean()
