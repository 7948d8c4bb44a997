"""Check that data-parallel replicas ended training with identical parameters.

At the end of training (and with ``every_n_steps``, periodically) it computes, per parameter, the
element-wise max minus min over ranks, and raises if the largest difference exceeds ``atol``. It
communicates one parameter at a time, so its memory cost is one extra copy of the largest tensor.
Under FSDP the parameters are sharded, not replicated: the check is skipped (``max_abs_diff`` None).
"""

from __future__ import annotations

from typing import Any, Optional

import lightning.pytorch as pl
import torch
import torch.distributed as dist
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities import rank_zero_info

from trellis2.registry import CALLBACKS
from trellis2.callbacks.fsdp import fsdp_root

__all__ = ["ReplicaCheck", "ReplicaDivergenceError", "replica_max_abs_diff"]


class ReplicaDivergenceError(RuntimeError):
    pass


@torch.no_grad()
def replica_max_abs_diff(module: torch.nn.Module) -> float:
    """Largest element-wise difference of ``module``'s parameters across ranks (0.0 without DDP)."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return 0.0
    worst = torch.zeros((), dtype=torch.float64)
    for p in module.parameters():
        high = p.detach().clone()
        low = p.detach().clone()
        dist.all_reduce(high, op=dist.ReduceOp.MAX)
        dist.all_reduce(low, op=dist.ReduceOp.MIN)
        worst = torch.maximum(worst, (high - low).abs().max().double().cpu())
    return float(worst)


@CALLBACKS.register("replica_check")
class ReplicaCheck(Callback):
    def __init__(self, atol: float = 0.0, every_n_steps: Optional[int] = None):
        self.atol = float(atol)
        self.every_n_steps = every_n_steps
        self.max_abs_diff: Optional[float] = None
        self.world_size = 1

    def _check(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.world_size = trainer.world_size
        if fsdp_root(trainer.model) is not None:  # each rank holds its own shard: there are no replicas
            self.max_abs_diff = None
            return
        self.max_abs_diff = replica_max_abs_diff(pl_module)
        rank_zero_info(f"replica check over {trainer.world_size} ranks: max |difference| = {self.max_abs_diff:g}")
        if self.max_abs_diff > self.atol:
            raise ReplicaDivergenceError(
                f"parameters differ across ranks by up to {self.max_abs_diff:g} (> atol {self.atol:g}) at step "
                f"{trainer.global_step}"
            )

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs, batch, batch_idx) -> None:
        if self.every_n_steps and trainer.global_step and trainer.global_step % self.every_n_steps == 0:
            self._check(trainer, pl_module)

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._check(trainer, pl_module)

    def summary(self) -> dict[str, Any]:
        return {"replica_max_abs_diff": self.max_abs_diff, "replica_world_size": self.world_size}
