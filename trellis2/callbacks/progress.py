"""A progress bar over optimizer steps for step-based runs (``trainer.max_steps > 0``).

Lightning's bars count batches of the current epoch and show ``Epoch k/<max_epochs − 1>``, which reads
``Epoch 14/-2`` for a run bounded by steps (``max_epochs: -1``). This bar shows ``global_step /
max_steps`` (and the epoch in its description); epoch-based runs get Lightning's own behaviour.
"""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import TQDMProgressBar

from trellis2.registry import CALLBACKS

__all__ = ["StepProgressBar"]


@CALLBACKS.register("step_progress_bar")
class StepProgressBar(TQDMProgressBar):
    @staticmethod
    def _by_steps(trainer: pl.Trainer) -> bool:
        return trainer.max_steps is not None and trainer.max_steps > 0

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        super().on_train_start(trainer, pl_module)
        if self._by_steps(trainer):
            self._show(trainer, pl_module)

    def on_train_epoch_start(self, trainer: pl.Trainer, *args: Any) -> None:
        if not self._by_steps(trainer):
            return super().on_train_epoch_start(trainer, *args)
        self.train_progress_bar.set_description(f"step (epoch {trainer.current_epoch})")

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs, batch, batch_idx) -> None:
        if not self._by_steps(trainer):
            return super().on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)
        if self.train_progress_bar is not None and self._should_update(trainer.global_step, trainer.max_steps):
            self._show(trainer, pl_module)

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if not self._by_steps(trainer):
            return super().on_train_epoch_end(trainer, pl_module)

    def _show(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        bar = self.train_progress_bar
        bar.total = trainer.max_steps
        bar.n = trainer.global_step
        bar.set_description(f"step (epoch {trainer.current_epoch})", refresh=False)
        bar.set_postfix(self.get_metrics(trainer, pl_module), refresh=False)
        bar.refresh()
