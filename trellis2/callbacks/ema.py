"""Exponential moving average of the trainable parameters (official rate 0.9999).

With ``warmup: true`` (the default) update ``n`` (counted from 0) uses the effective decay
``min(decay, (1 + n) / (10 + n))``, so the average follows the weights closely early on and is
meaningful after a short run; ``warmup: false`` uses ``decay`` from the first update (the official code).

The shadow copy is kept in fp32 on the parameters' device, updated after every optimizer step that
was not skipped (``pl_module.last_step_skipped``, set by ``skip_non_finite``), and saved in the
checkpoint as ``checkpoint["ema_state_dict"]`` keyed like the system's ``state_dict`` — the format
``tools/export_weights.py`` reads. Which parameters are averaged is the system's choice:
``pl_module.ema_parameters()`` (all trainable parameters by default).

Under FSDP each rank averages its own shard of the parameters; the checkpoint still holds the full
averaged tensors under the plain parameter names (gathered on save, sharded again on resume).

Deviation from the official code: the EMA is kept on every rank instead of rank 0 only, so evaluation
with EMA weights behaves the same on all ranks (memory: one fp32 copy of the parameters per process).
"""

from __future__ import annotations

import contextlib
from typing import Any, Iterator, Optional

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback

from trellis2.registry import CALLBACKS
from trellis2.callbacks.fsdp import clean_name, fsdp_root, full_parameters, named_clean_parameters
from trellis2.models.weights import EMA_STATE_KEY

__all__ = ["EMA"]


def _ema_named_parameters(pl_module: pl.LightningModule) -> dict[str, torch.nn.Parameter]:
    if hasattr(pl_module, "ema_parameters"):
        return dict(pl_module.ema_parameters())
    return {n: p for n, p in pl_module.named_parameters() if p.requires_grad}


@CALLBACKS.register("ema")
class EMA(Callback):
    def __init__(self, decay: float = 0.9999, evaluate_with_ema: bool = False, warmup: bool = True):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"ema: decay must be in [0, 1), got {decay}")
        self.decay = float(decay)
        self.warmup = bool(warmup)
        self.evaluate_with_ema = evaluate_with_ema
        self.num_updates = 0
        self._names: list[str] = []
        self._params: list[torch.nn.Parameter] = []
        self._shadow: list[torch.Tensor] = []
        self._last_step: Optional[int] = None
        self._loaded: Optional[dict[str, torch.Tensor]] = None
        self._swapped = False

    # --- state -----------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {"decay": self.decay, "warmup": self.warmup, "num_updates": self.num_updates, "last_step": self._last_step}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.num_updates = int(state_dict.get("num_updates", 0))
        self._last_step = state_dict.get("last_step")

    def on_save_checkpoint(self, trainer: pl.Trainer, pl_module: pl.LightningModule, checkpoint: dict) -> None:
        root = fsdp_root(trainer.model)
        if self._shadow and root is not None:
            checkpoint[EMA_STATE_KEY] = self._gather_full(root, pl_module)
        elif self._shadow:
            checkpoint[EMA_STATE_KEY] = dict(zip(self._names, self._shadow))
        elif self._loaded is not None:  # saved before fit started (e.g. right after restore)
            checkpoint[EMA_STATE_KEY] = self._loaded

    def on_load_checkpoint(self, trainer: pl.Trainer, pl_module: pl.LightningModule, checkpoint: dict) -> None:
        self._loaded = checkpoint.get(EMA_STATE_KEY)
        if self._shadow and self._loaded is not None:  # FSDP restores after on_fit_start
            self._shadow = self._shadow_from(self._loaded, trainer, pl_module)
            self._loaded = None

    @torch.no_grad()
    def _gather_full(self, root, pl_module: pl.LightningModule) -> dict[str, torch.Tensor]:
        """The full averaged tensors from the shards (collective: all ranks call it)."""
        self._swap()
        try:
            with full_parameters(root):
                full = dict(named_clean_parameters(pl_module))
                return {n: full[n].detach().to("cpu", torch.float32).clone() for n in self._names}
        finally:
            self._swap()

    @torch.no_grad()
    def _shadow_from(self, loaded: dict, trainer: pl.Trainer, pl_module: pl.LightningModule) -> list[torch.Tensor]:
        missing = [n for n in self._names if n not in loaded]
        if missing:
            raise KeyError(f"ema: the checkpoint's EMA lacks {len(missing)} parameters, e.g. {missing[:5]}")
        root = fsdp_root(trainer.model)
        if root is None:
            return [loaded[n].to(p.device, torch.float32).clone() for n, p in zip(self._names, self._params)]
        # FSDP: write the full EMA into the parameters, keep each rank's shard of it, restore the weights
        current = [p.detach().clone() for p in self._params]
        with full_parameters(root, writeback=True):
            full = dict(named_clean_parameters(pl_module))
            for n in self._names:
                full[n].copy_(loaded[n].to(full[n].device, full[n].dtype))
        shadow = [p.detach().to(torch.float32).clone() for p in self._params]
        for p, c in zip(self._params, current):
            p.copy_(c)
        return shadow

    # --- lifecycle -------------------------------------------------------------------------------
    def on_fit_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        named = _ema_named_parameters(pl_module)
        if not named:
            raise ValueError("ema: the system has no trainable parameters to average")
        self._names, self._params = [clean_name(n) for n in named], list(named.values())
        if self._loaded is not None:
            self._shadow = self._shadow_from(self._loaded, trainer, pl_module)
            self._loaded = None
        else:  # start from the current weights (after init_from), as the official fine-tuning does
            self._shadow = [p.detach().to(torch.float32).clone() for p in self._params]

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        # the step counter is restored after on_fit_start; a batch only counts once it has stepped past it
        self._last_step = trainer.global_step

    @torch.no_grad()
    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        if step == self._last_step:  # gradient accumulation: no optimizer step on this batch
            return
        self._last_step = step
        if getattr(pl_module, "last_step_skipped", False):
            return
        self.update()

    def effective_decay(self, num_updates: Optional[int] = None) -> float:
        """The decay of update ``num_updates`` (default: the next one)."""
        n = self.num_updates if num_updates is None else int(num_updates)
        return min(self.decay, (1.0 + n) / (10.0 + n)) if self.warmup else self.decay

    @torch.no_grad()
    def update(self) -> None:
        current = [p.detach() if p.dtype == torch.float32 else p.detach().float() for p in self._params]
        torch._foreach_lerp_(self._shadow, current, 1.0 - self.effective_decay())
        self.num_updates += 1

    def summary(self) -> dict[str, Any]:
        return {"ema_updates": self.num_updates, "ema_decay": self.decay}

    # --- evaluation with EMA weights ---------------------------------------------------------------
    @torch.no_grad()
    def _swap(self) -> None:
        for p, s in zip(self._params, self._shadow):
            tmp = p.detach().clone()
            p.copy_(s.to(p.dtype))
            s.copy_(tmp.to(torch.float32))
        self._swapped = not self._swapped

    @contextlib.contextmanager
    def average_weights(self) -> Iterator[None]:
        """Temporarily load the EMA weights into the model (exact swap: restored afterwards)."""
        if not self._shadow:
            raise RuntimeError("ema: no averaged weights yet (fit has not started)")
        self._swap()
        try:
            yield
        finally:
            self._swap()

    def on_validation_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self.evaluate_with_ema and self._shadow and not self._swapped:
            self._swap()

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self._swapped:
            self._swap()

    def on_exception(self, trainer: pl.Trainer, pl_module: pl.LightningModule, exception: BaseException) -> None:
        if self._swapped:
            self._swap()
