"""Skip (and log) optimizer steps whose gradients are not finite.

A NaN/Inf loss gives NaN/Inf gradients, and after the DDP all-reduce every rank sees them, so every
rank skips the same step. A skip drops all gradients (``p.grad = None``): the optimizer then leaves the
weights *and* its moments untouched, and ``pl_module.last_step_skipped`` tells the EMA not to update.
With the fp16 preset this is also the overflow path of the dynamic loss scale: the step is skipped and
the GradScaler halves the scale (the official ``log_scale -= 1``); the run aborts if the scale falls
below ``min_loss_scale`` (official: ``log_scale < 0``) or after ``max_consecutive`` skips in a row.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback

from trellis2.registry import CALLBACKS
from trellis2.callbacks.fsdp import fsdp_root

log = logging.getLogger(__name__)

__all__ = ["SkipNonFinite", "NonFiniteTrainingError"]


class NonFiniteTrainingError(RuntimeError):
    """Training cannot recover: too many non-finite steps in a row, or the loss scale collapsed."""


@CALLBACKS.register("skip_non_finite")
class SkipNonFinite(Callback):
    def __init__(self, max_consecutive: int = 100, min_loss_scale: float = 1.0):
        if max_consecutive < 1:
            raise ValueError(f"skip_non_finite: max_consecutive must be >= 1, got {max_consecutive}")
        self.max_consecutive = int(max_consecutive)
        self.min_loss_scale = float(min_loss_scale)
        self.skipped = 0
        self.consecutive = 0

    def state_dict(self) -> dict[str, Any]:
        return {"skipped": self.skipped, "consecutive": self.consecutive}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.skipped = int(state_dict.get("skipped", 0))
        self.consecutive = int(state_dict.get("consecutive", 0))

    @staticmethod
    def gradients_finite(grads: list[torch.Tensor]) -> bool:
        return bool(torch.isfinite(torch.nn.utils.get_total_norm(grads)))

    def on_before_optimizer_step(self, trainer: pl.Trainer, pl_module: pl.LightningModule, optimizer) -> None:
        params = [p for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
        skipped = bool(params) and not self.gradients_finite([p.grad for p in params])
        if fsdp_root(trainer.model) is not None:  # sharded gradients: skip when any rank's shard is bad
            skipped = bool(trainer.strategy.reduce_boolean_decision(skipped, all=False))
        pl_module.last_step_skipped = skipped
        if skipped:
            for p in params:
                p.grad = None
            self.skipped += 1
            self.consecutive += 1
            if trainer.is_global_zero:
                log.warning(
                    "non-finite gradients at step %d: step skipped (%d in a row, %d in total)",
                    trainer.global_step,
                    self.consecutive,
                    self.skipped,
                )
            if self.consecutive >= self.max_consecutive:
                raise NonFiniteTrainingError(
                    f"{self.consecutive} consecutive steps had non-finite gradients (limit {self.max_consecutive}); "
                    "lower the learning rate or check the data"
                )
        else:
            self.consecutive = 0
        scaler = getattr(trainer.precision_plugin, "scaler", None)
        if scaler is not None and scaler.is_enabled():
            scale = float(scaler.get_scale())
            if scale < self.min_loss_scale:
                raise NonFiniteTrainingError(
                    f"the fp16 loss scale fell to {scale:g} (< {self.min_loss_scale:g}): gradients overflow "
                    "even unscaled; train in bf16 or fp32"
                )
            pl_module.log("train/loss_scale_log2", math.log2(scale), on_step=True, on_epoch=False)
        pl_module.log("train/skipped_steps", float(self.skipped), on_step=True, on_epoch=False)

    def summary(self) -> dict[str, Any]:
        return {"skipped_steps": self.skipped}
