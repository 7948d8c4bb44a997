"""Parameter helpers for modules wrapped by torch's FullyShardedDataParallel (FSDP1, ``use_orig_params=True``),
for the callbacks that work on parameters (EMA, gradient clipping, the finiteness and replica checks).

Under FSDP every rank holds a flat shard of each parameter (the original parameters are 1-D views of
that shard, possibly empty), and module names gain wrapper segments (``_fsdp_wrapped_module``,
``_checkpoint_wrapped_module``). These functions give the plain names and the full tensors back. The
strategy side (the CPU strategy, the optimizer state of a full checkpoint) is in :mod:`trellis2.train.fsdp`.
"""

from __future__ import annotations

from typing import Iterator, Optional

import torch
from torch.distributed.fsdp import FullyShardedDataParallel

__all__ = [
    "WRAPPER_SEGMENTS",
    "clean_name",
    "fsdp_root",
    "full_parameters",
    "named_clean_parameters",
    "clip_grad_norm",
]

WRAPPER_SEGMENTS = ("_fsdp_wrapped_module", "_checkpoint_wrapped_module")


def clean_name(name: str) -> str:
    """``model._fsdp_wrapped_module.blocks.0._checkpoint_wrapped_module.mlp.weight`` -> ``model.blocks.0.mlp.weight``."""
    return ".".join(part for part in name.split(".") if part not in WRAPPER_SEGMENTS)


def fsdp_root(module: Optional[torch.nn.Module]) -> Optional[FullyShardedDataParallel]:
    """``module`` itself when it is an FSDP wrapper (the trainer's ``model`` under FSDP), else None."""
    return module if isinstance(module, FullyShardedDataParallel) else None


def full_parameters(root: FullyShardedDataParallel, *, writeback: bool = False):
    """Context manager: inside it the parameters of ``root``'s modules are full tensors.

    Collective: every rank must enter it. With ``writeback`` what is written into the full tensors is
    kept in the shards afterwards.
    """
    return FullyShardedDataParallel.summon_full_params(root, writeback=writeback, rank0_only=False)


def named_clean_parameters(module: torch.nn.Module) -> Iterator[tuple[str, torch.nn.Parameter]]:
    for name, p in module.named_parameters():
        yield clean_name(name), p


def clip_grad_norm(root: FullyShardedDataParallel, max_norm: float) -> float:
    """Clip the sharded gradients at ``max_norm`` by their joint norm over all ranks; returns that norm."""
    return float(root.clip_grad_norm_(max_norm))
