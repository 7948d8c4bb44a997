"""``toy_mlp``: a residual MLP — the model of the training spine's test fixture (``toy_regression``).

Small but complete: it honours the model contract the spine relies on (constructed from its config
keys, optional gradient checkpointing through ``set_grad_checkpointing``).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from trellis2.registry import MODELS

__all__ = ["ToyMLP"]


class _ResidualBlock(nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, 2 * width)
        self.fc2 = nn.Linear(2 * width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc2(torch.nn.functional.gelu(self.fc1(self.norm(x))))


@MODELS.register("toy_mlp")
class ToyMLP(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, width: int = 64, depth: int = 2, grad_checkpointing: bool = False):
        super().__init__()
        if min(in_dim, out_dim, width) <= 0 or depth < 0:
            raise ValueError(f"toy_mlp: bad sizes in_dim={in_dim} out_dim={out_dim} width={width} depth={depth}")
        self.stem = nn.Linear(in_dim, width)
        self.blocks = nn.ModuleList(_ResidualBlock(width) for _ in range(depth))
        self.head = nn.Linear(width, out_dim)
        self.grad_checkpointing = grad_checkpointing

    def set_grad_checkpointing(self, enabled: bool) -> None:
        self.grad_checkpointing = bool(enabled)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.stem(x)
        for block in self.blocks:
            if self.grad_checkpointing and self.training and torch.is_grad_enabled():
                h = checkpoint(block, h, use_reentrant=False)
            else:
                h = block(h)
        return self.head(h)
