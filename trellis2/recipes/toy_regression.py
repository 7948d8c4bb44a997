"""``toy_regression``: the training spine's test fixture — an MLP (``toy_mlp``) fitting the fixed
synthetic function of the ``synthetic_vectors`` data module with an MSE loss.

It is a real, minimal :class:`~trellis2.systems.base.TrainingSystem` (not a 3D model): experiments,
resume, multi-node, export and fine-tuning are tested through it.
"""

from __future__ import annotations

from typing import Any, Mapping, Optional

import torch
import torch.nn.functional as F

from trellis2.models.loading import load_model
from trellis2.registry import SYSTEMS
from trellis2.systems.base import TrainingSystem

__all__ = ["ToyRegressionSystem"]


@SYSTEMS.register("toy_regression")
class ToyRegressionSystem(TrainingSystem):
    def __init__(
        self,
        model: Mapping[str, Any],
        optimizer: Optional[Mapping[str, Any]] = None,
        scheduler: Optional[Mapping[str, Any]] = None,
        grad_checkpointing: Optional[bool] = None,
        seed: int = 0,
        loss: str = "mse",
    ):
        super().__init__(model, optimizer, scheduler, grad_checkpointing, seed)
        if loss not in ("mse", "l1"):
            raise ValueError(f"toy_regression: loss must be 'mse' or 'l1', got {loss!r}")
        self.loss_name = loss
        self.model = load_model(self.model_config)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x)

    def _loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        pred = self.model(batch["x"])
        return F.mse_loss(pred, batch["y"]) if self.loss_name == "mse" else F.l1_loss(pred, batch["y"])

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        loss = self._loss(batch)
        self.log("train/loss", loss, on_step=True, on_epoch=False, prog_bar=True, batch_size=batch["x"].shape[0])
        return loss

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        loss = self._loss(batch)
        self.log("val/loss", loss, on_step=False, on_epoch=True, sync_dist=True, batch_size=batch["x"].shape[0])
