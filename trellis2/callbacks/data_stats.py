"""``data_stats``: the shard data module's skip counters in the training log."""

from __future__ import annotations

from lightning.pytorch import Callback

from trellis2.data.datamodules import ShardDataModule
from trellis2.registry import CALLBACKS

__all__ = ["DataStatsLogger"]


@CALLBACKS.register("data_stats")
class DataStatsLogger(Callback):
    """Logs the DataModule's skip counters (``data/skipped_samples``, ``data/shard_errors``) each step."""

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        dm = getattr(trainer, "datamodule", None)
        if isinstance(dm, ShardDataModule):
            pl_module.log("data/skipped_samples", float(dm.skipped_samples), on_step=True, prog_bar=False)
            pl_module.log("data/shard_errors", float(dm.shard_errors), on_step=True, prog_bar=False)
