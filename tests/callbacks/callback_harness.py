"""A tiny in-process training run (toy system + synthetic data) for callback tests."""

from __future__ import annotations

from typing import Any, Optional

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback

from trellis2.recipes.synthetic_vectors import SyntheticVectorsDataModule
from trellis2.recipes.toy_regression import ToyRegressionSystem

MODEL = {"name": "toy_mlp", "in_dim": 8, "out_dim": 4, "width": 16, "depth": 1}


def toy_system(**kwargs: Any) -> ToyRegressionSystem:
    torch.manual_seed(0)
    kwargs.setdefault("optimizer", {"name": "AdamW", "lr": 1e-2, "weight_decay": 0.0})
    return ToyRegressionSystem(model=dict(MODEL), **kwargs)


def fit(system: pl.LightningModule, callbacks: list[Callback], tmp_path, max_steps: int = 4,
        datamodule: Optional[pl.LightningDataModule] = None, **trainer_kwargs: Any) -> pl.Trainer:
    ckpt_path = trainer_kwargs.pop("ckpt_path", None)
    trainer = pl.Trainer(
        accelerator="cpu",
        devices=1,
        max_steps=max_steps,
        callbacks=callbacks,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,
        default_root_dir=tmp_path,
        use_distributed_sampler=False,
        **trainer_kwargs,
    )
    trainer.fit(system, datamodule=datamodule or SyntheticVectorsDataModule(batch_size=8, num_train=64), ckpt_path=ckpt_path)
    return trainer


class ParamRecorder(Callback):
    """Snapshots of the trainable parameters after every optimizer step (and at fit start)."""

    def __init__(self):
        self.snapshots: list[list[torch.Tensor]] = []
        self._step = None

    def on_train_start(self, trainer, pl_module):
        self._step = trainer.global_step
        self.snapshots.append([p.detach().clone() for p in pl_module.parameters()])

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.global_step != self._step:
            self._step = trainer.global_step
            self.snapshots.append([p.detach().clone() for p in pl_module.parameters()])
