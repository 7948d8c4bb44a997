"""``TrainingSystem``: the LightningModule every trellis2 system subclasses.

Contract between the spine (``trellis2.train``) and a system:

* **Construction.** The system is registered in ``SYSTEMS`` and built as
  ``System(model=<cfg.model as a dict>, **<cfg.system without "name">)``; every value is a plain
  Python container (no OmegaConf objects). ``self.model_config`` holds the model config. A system
  builds its modules with :func:`trellis2.models.load_model` (``{"name": <MODELS name>, **kwargs}``); a system with
  several models (an encoder and a decoder) receives ``model: {encoder: {...}, decoder: {...}}``.
  All constructor arguments are saved as hyper-parameters in every checkpoint.
* **Optimiser.** ``optimizer: {name: <OPTIMIZERS name>, **kwargs}`` (default AdamW, lr 1e-4, no
  weight decay: the official setup) over :meth:`optimizer_parameters`; ``scheduler`` is ``null``
  (official: none) or ``{name: <LR_SCHEDULERS name>, **kwargs}`` (built-in: ``warmup_constant``,
  ``warmup_cosine``; :mod:`trellis2.systems.optim`), stepped per optimizer step.
* **Kernels.** The spine calls :meth:`set_sparse_backend` with the run's ``sparse.backend`` (and
  ``sparse.per_model``) after construction; the choice is stored on each convolution layer.
* **EMA / clipping / non-finite steps** are callbacks (``trellis2.callbacks``). The system chooses what
  the EMA averages (:meth:`ema_parameters`); ``last_step_skipped`` is set by ``skip_non_finite``.
* **Exports.** :meth:`exportable_modules` names the modules that ``tools/export_weights.py`` writes
  (``{"model": (self.model, self.model_config)}`` by default); their key prefixes and configs are stored
  in ``checkpoint["trellis2"]["exports"]``.
* **init_from.** :meth:`load_initial_weights` loads weights only — shape-tolerant, with a report — from
  a trellis2 checkpoint or from per-module weight files; override :meth:`convert_init_state_dict` to
  rename keys of foreign checkpoints (e.g. the official release) before loading.
* **Gradient checkpointing.** ``grad_checkpointing: true/false`` calls ``set_grad_checkpointing`` on
  every exported module that has it (``null`` leaves the model config's choice alone).
* **Fine-tuning.** The spine calls :meth:`add_adapters` for ``finetune=lora`` (after ``init_from``): LoRA adapters
  on every exported module, everything else frozen; a checkpoint then holds the adapters only (with the hash of
  the base weights, checked on resume), and ``strict_loading`` is off (the base comes from ``init_from``).
* **Randomness.** Lightning does not checkpoint global RNG state, so a system that needs randomness in
  ``training_step`` should draw it from :meth:`step_generator`, which depends only on
  ``(seed, global_step, rank)`` and therefore resumes exactly.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Mapping, Optional, Union

import lightning.pytorch as pl
import torch
from torch import nn

from trellis2.models.adapters import add_lora, base_hash, check_resume, check_targets, checkpoint_adapters
from trellis2.models.finetune import check_finetune
from trellis2.models.weights import (
    ADAPTERS_META_KEY,
    CHECKPOINT_META_KEY,
    EMA_STATE_KEY,
    LoadReport,
    ema_info,
    few_ema_updates_warning,
    load_state_dict_tolerant,
    module_state_from_checkpoint,
    read_weights_file,
)
from trellis2.sparse.nn import set_conv_backend
from trellis2.systems.optim import build_optimizer, build_scheduler

__all__ = ["TrainingSystem", "build_optimizer", "build_scheduler"]

InitSource = Union[str, Path, Mapping[str, Union[str, Path]]]

class TrainingSystem(pl.LightningModule):
    def __init__(
        self,
        model: Mapping[str, Any],
        optimizer: Optional[Mapping[str, Any]] = None,
        scheduler: Optional[Mapping[str, Any]] = None,
        grad_checkpointing: Optional[bool] = None,
        seed: int = 0,
    ):
        super().__init__()
        if not isinstance(model, Mapping):
            raise TypeError(f"model must be a mapping (the model config), got {type(model).__name__}")
        self.save_hyperparameters()  # collects the subclass's constructor arguments too
        self.model_config: dict[str, Any] = dict(model)
        self.optimizer_config = None if optimizer is None else dict(optimizer)
        self.scheduler_config = None if scheduler is None else dict(scheduler)
        self.grad_checkpointing = grad_checkpointing
        self.seed = int(seed)
        self.last_step_skipped = False
        # {export name: {"prefix", "keys", "base_hash", "stage", **the finetune=lora spec}} (add_adapters)
        self.adapters: dict[str, dict[str, Any]] = {}

    # --- models ----------------------------------------------------------------------------------
    def exportable_modules(self) -> dict[str, tuple[nn.Module, Mapping[str, Any]]]:
        """``{export name: (module, model config)}``; the default exports ``self.model``."""
        model = getattr(self, "model", None)
        if not isinstance(model, nn.Module):
            raise NotImplementedError(f"{type(self).__name__} has no `self.model`; override exportable_modules()")
        return {"model": (model, self.model_config)}

    def _module_prefix(self, module: nn.Module) -> str:
        for name, candidate in self.named_modules():
            if candidate is module:
                return f"{name}." if name else ""
        raise ValueError("exported module is not a submodule of the system")

    # --- optimisation ----------------------------------------------------------------------------
    def optimizer_parameters(self) -> Iterable:
        """Parameters (or parameter groups) handed to the optimizer: all trainable ones by default."""
        return [p for p in self.parameters() if p.requires_grad]

    def ema_parameters(self) -> Iterable[tuple[str, nn.Parameter]]:
        """Named parameters the EMA callback averages: all trainable ones by default."""
        return [(n, p) for n, p in self.named_parameters() if p.requires_grad]

    def configure_optimizers(self):
        optimizer = build_optimizer(self.optimizer_parameters(), self.optimizer_config)
        scheduler = build_scheduler(optimizer, self.scheduler_config)
        if scheduler is None:
            return optimizer
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def set_sparse_backend(self, default: Optional[str], per_module: Optional[Mapping[str, str]] = None) -> dict[str, int]:
        """Use the sparse-convolution backend ``default`` (a registry name) in every exported module,
        ``per_module[name]`` in the module exported as ``name``. Returns the layers set per module."""
        per_module = dict(per_module or {})
        exports = self.exportable_modules()
        unknown = [name for name in per_module if name not in exports]
        if unknown:
            raise KeyError(f"sparse backend for {unknown}, but {type(self).__name__} exports {sorted(exports)}")
        return {name: set_conv_backend(module, per_module.get(name, default)) for name, (module, _) in exports.items()}

    def step_generator(self, device: Optional[torch.device] = None) -> torch.Generator:
        """A generator seeded by ``(seed, global_step, global_rank)``: resume-exact randomness."""
        device = device or self.device
        seed = (self.seed * 1_000_003 + self.global_step) * 4099 + self.global_rank
        return torch.Generator(device=device).manual_seed(seed % (2**63))

    def setup(self, stage: str) -> None:
        if self.grad_checkpointing is None:
            return
        switched = 0
        for module, _ in self.exportable_modules().values():
            if hasattr(module, "set_grad_checkpointing"):
                module.set_grad_checkpointing(bool(self.grad_checkpointing))
                switched += 1
        if self.grad_checkpointing and not switched:
            raise ValueError(f"grad_checkpointing=true but no module of {type(self).__name__} supports it")

    # --- fine-tuning -----------------------------------------------------------------------------
    def add_adapters(self, spec: Mapping[str, Any], stage: Optional[str] = None) -> dict[str, str]:
        """LoRA adapters (``spec``: a ``finetune=lora`` config) on every exported module; every other parameter
        of the system is frozen. Call it after the base weights are loaded (``init_from``) and before training.
        Raises :class:`~trellis2.models.finetune.FinetuneError` (before changing anything) when a target
        matches no layer. Returns ``{export name: hash of its base weights}``."""
        spec = check_finetune(spec)
        exports = self.exportable_modules()
        for name, (module, _) in exports.items():
            check_targets(module, spec["targets"], f"`{name}`")
        self.requires_grad_(False)
        for name, (module, _) in exports.items():
            prefix, digest = self._module_prefix(module), base_hash(module)
            keys = add_lora(module, spec, f"`{name}`")
            self.adapters[name] = {"prefix": prefix, "keys": {prefix + k: v for k, v in keys.items()},
                                   "base_hash": digest, "stage": stage,
                                   **{k: v for k, v in spec.items() if k != "mode"}}
        self.strict_loading = False  # the checkpoints hold the adapters only (checked in on_load_checkpoint)
        return {name: entry["base_hash"] for name, entry in self.adapters.items()}

    # --- checkpoints -----------------------------------------------------------------------------
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        exports = {
            name: {"prefix": self._module_prefix(module), "model": dict(config)}
            for name, (module, config) in self.exportable_modules().items()
        }
        checkpoint[CHECKPOINT_META_KEY] = {"exports": exports, "system": type(self).__name__}
        if self.adapters:  # the adapters only: the frozen base is init_from's
            keep = {key for entry in self.adapters.values() for key in entry["keys"]}
            if checkpoint.get("state_dict") is not None:
                checkpoint["state_dict"] = {k: v for k, v in checkpoint["state_dict"].items() if k in keep}
            checkpoint[CHECKPOINT_META_KEY][ADAPTERS_META_KEY] = {
                name: {**entry, "keys": dict(entry["keys"]), "targets": list(entry["targets"])}
                for name, entry in self.adapters.items()}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """A resume continues the same adapters on the same base (FSDP loads the tensors before this hook and
        leaves no ``state_dict`` here; the hash and key checks hold for every strategy)."""
        saved = checkpoint_adapters(checkpoint)
        if saved or self.adapters:
            check_resume(saved, self.adapters, checkpoint.get("state_dict"))

    # --- init_from -------------------------------------------------------------------------------
    def convert_init_state_dict(self, module_name: Optional[str], state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Rename/convert source keys before loading. ``module_name`` is ``None`` for a whole system.

        Override to read foreign checkpoints (e.g. map official TRELLIS.2 names onto this model's).
        """
        return state

    def load_initial_weights(self, source: InitSource, *, use_ema: bool = True) -> LoadReport:
        """Load weights only (no optimizer/step), tolerating unknown keys and shape mismatches.

        ``source`` is a trellis2 checkpoint path (whole system, EMA weights when ``use_ema`` and
        present), a single weights file (``.safetensors``/``.pt``) for the ``model`` export, or a
        mapping ``{export name: path}`` (each path a weights file or a trellis2 checkpoint).
        """
        if isinstance(source, Mapping):
            return self._load_modules(dict(source), use_ema)
        path = Path(source)
        checkpoint, _ = _read_init_file(path)
        if checkpoint is None:
            return self._load_modules({"model": path}, use_ema)
        state = dict(checkpoint["state_dict"])
        ema = checkpoint.get(EMA_STATE_KEY) if use_ema else None
        if ema:
            state.update({k: v.to(state[k].dtype) if k in state else v for k, v in ema.items()})
        report = load_state_dict_tolerant(self, self.convert_init_state_dict(None, state))
        _note_weights(report, "system", checkpoint, "ema" if ema else "raw")
        return report

    def _load_modules(self, sources: dict[str, Union[str, Path]], use_ema: bool) -> LoadReport:
        exports = self.exportable_modules()
        unknown = [name for name in sources if name not in exports]
        if unknown:
            raise KeyError(f"init_from names {unknown}, but {type(self).__name__} exports {sorted(exports)}")
        report = LoadReport()
        for name, file in sources.items():
            module = exports[name][0]
            checkpoint, state = _read_init_file(Path(file))
            which = "file"
            if checkpoint is not None:
                saved = (checkpoint.get(CHECKPOINT_META_KEY) or {}).get("exports", {}).get(name, {})
                state, which = module_state_from_checkpoint(checkpoint, saved.get("prefix", f"{name}."), use_ema=use_ema)
            assert state is not None
            part = load_state_dict_tolerant(module, self.convert_init_state_dict(name, state))
            _note_weights(part, name, checkpoint, which)
            report.merge(part, prefix=f"{name}.")
        return report


def _note_weights(report: LoadReport, source: str, checkpoint: Optional[Mapping[str, Any]], which: str) -> None:
    """Record which weights ``source`` gave (``ema`` / ``raw`` / ``file``) and warn about a young EMA."""
    report.weights[source] = which
    if which == "ema" and checkpoint is not None:
        report.ema_updates, report.ema_decay = ema_info(checkpoint)
        warning = few_ema_updates_warning(report.ema_updates, report.ema_decay)
        if warning and warning not in report.warnings:
            report.warnings.append(warning)


def _read_init_file(path: Path) -> tuple[Optional[dict[str, Any]], Optional[dict[str, torch.Tensor]]]:
    """``(checkpoint, None)`` for a Lightning checkpoint, ``(None, state dict)`` for a weights file."""
    if not path.exists():
        raise FileNotFoundError(f"init_from: file not found: {path}")
    return read_weights_file(path)
