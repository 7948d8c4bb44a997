"""The official adaptive gradient clipper: clip the joint gradient norm at ``min(max_norm, p-th
percentile of the last ``buffer_size`` finite pre-clip norms)``.

Until the buffer is full the threshold is ``max_norm``; afterwards it is recomputed after every step
from the buffer (so it never exceeds ``max_norm``). Non-finite norms are not stored. The buffer,
its position and the threshold are checkpointed, so a resumed run clips exactly as an uninterrupted one.

Runs in ``on_before_optimizer_step``: after gradient accumulation and the DDP all-reduce, and after
the mixed-precision loss scale was removed, so every rank clips identical gradients identically. Under FSDP the gradients are sharded: the norm is
the joint one over all ranks (FSDP's ``clip_grad_norm_``).
Do not combine with ``trainer.gradient_clip_val`` (``trellis2.train`` refuses the combination).
"""

from __future__ import annotations

import math
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback

from trellis2.registry import CALLBACKS
from trellis2.callbacks.fsdp import clip_grad_norm, fsdp_root

__all__ = ["AdaptiveGradClip"]


@CALLBACKS.register("adaptive_grad_clip")
class AdaptiveGradClip(Callback):
    def __init__(self, max_norm: float = 1.0, percentile: float = 95.0, buffer_size: int = 1000, log: bool = True):
        if max_norm <= 0:
            raise ValueError(f"adaptive_grad_clip: max_norm must be positive, got {max_norm}")
        if not 0.0 < percentile <= 100.0:
            raise ValueError(f"adaptive_grad_clip: percentile must be in (0, 100], got {percentile}")
        if buffer_size < 1:
            raise ValueError(f"adaptive_grad_clip: buffer_size must be >= 1, got {buffer_size}")
        self.max_norm = float(max_norm)
        self.percentile = float(percentile)
        self.buffer_size = int(buffer_size)
        self.log = log
        self.norms = torch.zeros(self.buffer_size, dtype=torch.float64)
        self.position = 0
        self.length = 0
        self.threshold = self.max_norm
        self.last_norm = float("nan")

    def state_dict(self) -> dict[str, Any]:
        return {
            "norms": self.norms.clone(),
            "position": self.position,
            "length": self.length,
            "threshold": self.threshold,
            "max_norm": self.max_norm,
            "percentile": self.percentile,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        norms = state_dict["norms"]
        if norms.numel() != self.buffer_size:
            raise ValueError(
                f"adaptive_grad_clip: the checkpoint's buffer holds {norms.numel()} norms, this run uses "
                f"buffer_size={self.buffer_size}"
            )
        self.norms = norms.to(torch.float64).clone()
        self.position, self.length = int(state_dict["position"]), int(state_dict["length"])
        # a changed max_norm in the config takes effect, but never loosens the learned threshold
        self.threshold = min(float(state_dict["threshold"]), self.max_norm)

    def record(self, norm: float) -> None:
        """Store one pre-clip norm (ignored when non-finite) and update the threshold."""
        if not math.isfinite(norm):
            return
        self.norms[self.position] = norm
        self.position = (self.position + 1) % self.buffer_size
        self.length = min(self.length + 1, self.buffer_size)
        if self.length == self.buffer_size:
            self.threshold = min(self.max_norm, float(np.percentile(self.norms.numpy(), self.percentile)))

    def clip(self, parameters: list[torch.Tensor]) -> float:
        """Clip ``parameters``' gradients in place at the current threshold; returns the pre-clip norm."""
        grads = [p for p in parameters if p.grad is not None]
        if not grads:
            return float("nan")
        norm = float(torch.nn.utils.clip_grad_norm_(grads, self.threshold))
        self.record(norm)
        return norm

    def on_before_optimizer_step(self, trainer: pl.Trainer, pl_module: pl.LightningModule, optimizer) -> None:
        params = [p for group in optimizer.param_groups for p in group["params"]]
        root = fsdp_root(trainer.model)
        threshold = self.threshold
        if root is not None:  # sharded gradients: the joint norm over all ranks (collective)
            self.last_norm = clip_grad_norm(root, threshold)
            self.record(self.last_norm)
        elif not any(p.grad is not None for p in params):  # a skipped step
            return
        else:
            self.last_norm = self.clip(params)
        if self.log and math.isfinite(self.last_norm):
            pl_module.log_dict(
                {"train/grad_norm": self.last_norm, "train/grad_clip_threshold": threshold},
                on_step=True,
                on_epoch=False,
            )
