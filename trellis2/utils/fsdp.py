"""Helpers for modules wrapped by torch's FullyShardedDataParallel (FSDP1, ``use_orig_params=True``).

Under FSDP every rank holds a flat shard of each parameter (the original parameters are 1-D views of
that shard, possibly empty), and module names gain wrapper segments (``_fsdp_wrapped_module``,
``_checkpoint_wrapped_module``). These functions give the plain names and the full tensors back.
"""

from __future__ import annotations

from typing import Iterator, Optional

import torch
from torch.distributed.fsdp import (
    FullOptimStateDictConfig,
    FullStateDictConfig,
    FullyShardedDataParallel,
    OptimStateKeyType,
    StateDictType,
)

__all__ = [
    "WRAPPER_SEGMENTS",
    "clean_name",
    "fsdp_root",
    "full_parameters",
    "named_clean_parameters",
    "clip_grad_norm",
    "full_optimizer_state",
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


def full_optimizer_state(root: FullyShardedDataParallel, optimizer: torch.optim.Optimizer, rank: int) -> dict:
    """The full (unsharded) state of ``optimizer`` over ``root``'s parameters on rank 0, keyed by parameter
    id in ``root.parameters()`` order like a plain optimizer's ``state_dict()`` (what Lightning's FSDP
    strategy writes into a full checkpoint and reads back); ``{}`` on the other ranks. Collective.

    For a CPU compute device. FSDP all-gathers every state (``exp_avg``, ``exp_avg_sq``, ...) of a flat
    parameter into one reused buffer and, with ``offload_to_cpu``, "offloads" each original parameter's
    view of it with ``.cpu()``: from a GPU that is a copy, on the CPU the view itself, so the next state
    gathered overwrites the previous one (Adam's ``exp_avg`` came out equal to its ``exp_avg_sq``).
    Gathering without ``offload_to_cpu`` clones each view (the result is on the CPU either way).
    """
    with FullyShardedDataParallel.state_dict_type(
        root,
        StateDictType.FULL_STATE_DICT,
        state_dict_config=FullStateDictConfig(offload_to_cpu=False, rank0_only=True),
        optim_state_dict_config=FullOptimStateDictConfig(offload_to_cpu=False, rank0_only=True),
    ):
        state = FullyShardedDataParallel.optim_state_dict(root, optimizer)
        if rank == 0:
            state = FullyShardedDataParallel.rekey_optim_state_dict(state, OptimStateKeyType.PARAM_ID, root)
    return state
