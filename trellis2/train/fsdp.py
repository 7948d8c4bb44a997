"""The strategy side of FSDP training (Lightning's ``FSDPStrategy``, torch's FullyShardedDataParallel FSDP1 with
``use_orig_params=True``): which module classes become FSDP units, Lightning's strategy on CPU processes, and the
optimizer state of a full checkpoint gathered so that it survives on a CPU. The parameter helpers the callbacks
use are in :mod:`trellis2.callbacks.fsdp`.
"""

from __future__ import annotations

from typing import ClassVar, Protocol, runtime_checkable

import torch
from lightning.pytorch.core.optimizer import LightningOptimizer
from lightning.pytorch.strategies import FSDPStrategy
from torch.distributed.fsdp import (
    FullOptimStateDictConfig,
    FullStateDictConfig,
    FullyShardedDataParallel,
    OptimStateKeyType,
    StateDictType,
)

__all__ = [
    "BlockModel",
    "CPUFSDPStrategy",
    "block_classes",
    "full_optimizer_state",
]


@runtime_checkable
class BlockModel(Protocol):
    """A model that names its repeated blocks (e.g. :class:`~trellis2.models.dit.FlowDiT`: its ``DiTBlock``):
    under ``trainer=fsdp`` with ``blocks`` as the wrap / checkpointing policy each such block is its own FSDP
    unit and is activation-checkpointed."""

    fsdp_units: ClassVar[tuple[type[torch.nn.Module], ...]]


def block_classes(module: torch.nn.Module) -> set[type[torch.nn.Module]]:
    """The block classes that the models inside ``module`` declare (``fsdp_units``)."""
    return {unit for m in module.modules() if isinstance(m, BlockModel) for unit in m.fsdp_units}


class CPUFSDPStrategy(FSDPStrategy):
    """Lightning's FSDPStrategy on CPU processes over gloo (the CPU tests). Lightning refuses its own
    class (an exact type check) with any accelerator but CUDA, and wraps with ``device_id=None``,
    which torch's FSDP refuses on a machine without an accelerator; here the CPU is named as the
    FSDP device, the rest is Lightning's (the already-wrapped path: activation checkpointing)."""

    def _setup_model(self, model: torch.nn.Module) -> torch.nn.Module:
        if not any(isinstance(m, FullyShardedDataParallel) for m in model.modules()):
            model = FullyShardedDataParallel(
                module=model,
                cpu_offload=self.cpu_offload,
                mixed_precision=self.mixed_precision_config,
                sharding_strategy=self.sharding_strategy,
                device_id=torch.device("cpu"),
                **self.kwargs,
            )
            self.kwargs.pop("auto_wrap_policy", None)  # applied
        return super()._setup_model(model)

    def optimizer_state(self, optimizer) -> dict:
        """A full checkpoint's optimizer state gathered so that it survives on a CPU
        (:func:`full_optimizer_state`; Lightning's own gather returns, on a CPU, ``exp_avg`` overwritten by
        ``exp_avg_sq``, and a resumed run's steps then differ)."""
        if self._state_dict_type != "full":
            return super().optimizer_state(optimizer)
        if isinstance(optimizer, LightningOptimizer):
            optimizer = optimizer._optimizer
        return full_optimizer_state(self.model, optimizer, self.global_rank)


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
