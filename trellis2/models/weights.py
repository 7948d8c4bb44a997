"""Weight files: reading checkpoints and state dicts, tolerant partial loading with a report, and the
export format.

Export format (written by ``tools/export_weights.py``): per exported module ``NAME``,
``NAME.safetensors`` (the module's own state dict keys) and ``NAME.json``::

    {"format": "trellis2.weights/1", "model": {"name": <MODELS registry name>, ...constructor args},
     "weights": "ema" | "raw", "global_step": int, "source": <checkpoint file name>}

so :func:`trellis2.models.load_model` can rebuild the module through the ``MODELS`` registry without
the training code.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional

import torch

__all__ = [
    "ema_info",
    "normal_permissions",
    "few_ema_updates_warning",
    "EXPORT_FORMAT",
    "CHECKPOINT_META_KEY",
    "SHARDED_META_FILE",
    "EMA_STATE_KEY",
    "ADAPTERS_META_KEY",
    "LoadReport",
    "TORCH_SUFFIXES",
    "read_state_dict",
    "state_dict_from_object",
    "read_checkpoint",
    "read_weights_file",
    "load_state_dict_tolerant",
    "module_state_from_checkpoint",
    "export_checkpoint",
    "normal_permissions",
]

EXPORT_FORMAT = "trellis2.weights/1"
CHECKPOINT_META_KEY = "trellis2"  # checkpoint["trellis2"] = {"exports": {name: {"prefix", "model"}}, ...}
EMA_STATE_KEY = "ema_state_dict"  # checkpoint["ema_state_dict"] = {system state-dict key: averaged tensor}
# checkpoint["trellis2"]["adapters"] = {export name: {...}}: a `finetune=lora` checkpoint, which holds the LoRA
# adapters only (trellis2.models.adapters), not the base weights
ADAPTERS_META_KEY = "adapters"

TORCH_SUFFIXES = (".pt", ".pth", ".bin", ".ckpt")


SHARDED_META_FILE = "meta.pt"  # the non-tensor part of Lightning's sharded FSDP checkpoint directory


def _read_sharded_checkpoint(path: Path) -> dict[str, Any]:
    """Consolidate a sharded FSDP checkpoint directory (torch.distributed.checkpoint files + ``meta.pt``,
    as Lightning's FSDPStrategy writes with ``state_dict_type: sharded``) into one full checkpoint dict,
    in this process, without a process group."""
    import tempfile

    from torch.distributed.checkpoint.format_utils import dcp_to_torch_save

    meta = path / SHARDED_META_FILE
    if not meta.is_file() or not (path / ".metadata").is_file():
        raise FileNotFoundError(
            f"{path} is a directory but not a sharded FSDP checkpoint (needs .metadata and {SHARDED_META_FILE})"
        )
    checkpoint = torch.load(meta, map_location="cpu", weights_only=True)
    with tempfile.TemporaryDirectory() as tmp:
        full = Path(tmp) / "full.pt"
        dcp_to_torch_save(str(path), str(full))
        tensors = torch.load(full, map_location="cpu", weights_only=True)
    checkpoint["state_dict"] = tensors.pop("model")
    checkpoint["optimizer_states"] = [tensors[k] for k in sorted(tensors) if k.startswith("optimizer_")]
    return checkpoint


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a Lightning checkpoint written by trellis2 (tensors and primitives only: ``weights_only``).

    A file (single process, DDP, or FSDP with the full state dict) or a sharded FSDP checkpoint
    directory, consolidated here into the same full dict (parameter names without FSDP wrappers).
    """
    path = Path(path)
    if path.is_dir():
        return _read_sharded_checkpoint(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    obj = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(obj, dict) or "state_dict" not in obj:
        raise ValueError(f"{path} is not a Lightning checkpoint (no 'state_dict' entry)")
    return obj


def _load_torch_file(path: Path) -> Any:
    if path.suffix not in TORCH_SUFFIXES:
        raise ValueError(f"unsupported weights file {path}: expected .safetensors or one of {TORCH_SUFFIXES}")
    return torch.load(path, map_location="cpu", weights_only=True)


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A plain state dict from ``.safetensors`` or a torch file (``.pt``/``.pth``/``.bin``/``.ckpt``).

    A torch file holding ``{"state_dict": ...}`` (a Lightning checkpoint) yields that inner dict.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file not found: {path}")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path), device="cpu")
    return state_dict_from_object(_load_torch_file(path), path)


def state_dict_from_object(obj: Any, source: str | Path = "<object>") -> dict[str, torch.Tensor]:
    """The tensors of a loaded torch file: a state dict, or the ``state_dict`` entry of a checkpoint."""
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(f"{source} does not hold a state dict of tensors")
    return obj


def read_weights_file(path: str | Path) -> tuple[Optional[dict[str, Any]], Optional[dict[str, torch.Tensor]]]:
    """``(checkpoint, None)`` for a Lightning checkpoint (a file, or a sharded FSDP checkpoint directory),
    ``(None, state dict)`` for a weights file (``.safetensors``, or a torch file holding a state dict)."""
    path = Path(path)
    if path.is_dir():
        return _read_sharded_checkpoint(path), None
    if path.is_file() and path.suffix != ".safetensors":
        obj = _load_torch_file(path)
        if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict) and "pytorch-lightning_version" in obj:
            return obj, None
        return None, state_dict_from_object(obj, path)
    return None, read_state_dict(path)


@dataclass
class LoadReport:
    """What a tolerant load did. ``mismatched`` rows are ``(key, source shape, target shape)``."""

    loaded: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[tuple[str, list[int], list[int]]] = field(default_factory=list)
    # which weights were read: {source (export name or "system"): "ema" | "raw" | "file"}
    weights: dict[str, str] = field(default_factory=dict)
    ema_updates: Optional[int] = None  # optimizer steps the loaded EMA had averaged (None: unknown / not EMA)
    ema_decay: Optional[float] = None
    warnings: list[str] = field(default_factory=list)

    def merge(self, other: "LoadReport", prefix: str = "") -> None:
        self.weights.update(other.weights)
        self.warnings += other.warnings
        if other.ema_updates is not None:
            self.ema_updates, self.ema_decay = other.ema_updates, other.ema_decay
        self.loaded += [prefix + k for k in other.loaded]
        self.missing += [prefix + k for k in other.missing]
        self.unexpected += [prefix + k for k in other.unexpected]
        self.mismatched += [(prefix + k, s, t) for k, s, t in other.mismatched]

    @property
    def skipped(self) -> list[str]:
        return self.unexpected + [k for k, _, _ in self.mismatched]

    def to_dict(self) -> dict[str, Any]:
        return {
            "weights": dict(self.weights),
            "ema_updates": self.ema_updates,
            "ema_decay": self.ema_decay,
            "warnings": list(self.warnings),
            "loaded": len(self.loaded),
            "missing": self.missing,
            "unexpected": self.unexpected,
            "mismatched": [{"key": k, "source_shape": s, "target_shape": t} for k, s, t in self.mismatched],
        }

    def format(self, limit: int = 20) -> str:
        def listing(title: str, rows: list[str]) -> list[str]:
            if not rows:
                return []
            shown = rows[:limit] + ([f"... and {len(rows) - limit} more"] if len(rows) > limit else [])
            return [f"  {title} ({len(rows)}):"] + [f"    {r}" for r in shown]

        which = ", ".join(f"{k}: {v}" for k, v in sorted(self.weights.items())) or "?"
        lines = [f"loaded {len(self.loaded)} tensors ({which} weights)"]
        lines += [f"  warning: {w}" for w in self.warnings]
        lines += listing("mismatched shape, kept the current init", [f"{k}: {s} -> {t}" for k, s, t in self.mismatched])
        lines += listing("unexpected (not in the target, dropped)", self.unexpected)
        lines += listing("missing (not in the source, kept the current init)", self.missing)
        return "\n".join(lines)


def ema_info(checkpoint: Mapping[str, Any]) -> tuple[Optional[int], Optional[float]]:
    """``(updates, decay)`` of the EMA callback state stored in a Lightning checkpoint (``None`` if absent)."""
    for key, state in (checkpoint.get("callbacks") or {}).items():
        if str(key).startswith("EMA") and isinstance(state, Mapping) and "num_updates" in state:
            decay = state.get("decay")
            return int(state["num_updates"]), (float(decay) if decay is not None else None)
    return None, None


def few_ema_updates_warning(updates: Optional[int], decay: Optional[float]) -> Optional[str]:
    """A warning when an EMA has averaged fewer steps than its time constant ``1 / (1 − decay)``."""
    if updates is None or decay is None or decay <= 0:
        return None
    horizon = 1.0 / (1.0 - decay)
    if updates >= horizon:
        return None
    return (
        f"the EMA weights have averaged only {updates} optimizer steps at decay {decay} (time constant "
        f"{horizon:.0f} steps), so they are still close to that run's early weights; set init_from_ema=false "
        "to load the trained (raw) weights instead"
    )


def load_state_dict_tolerant(module: torch.nn.Module, state: Mapping[str, torch.Tensor]) -> LoadReport:
    """Copy every source tensor whose key and shape match; report the rest instead of failing.

    Unknown keys are dropped, shape mismatches keep the module's current values, and keys the source
    lacks keep their current values (the official fine-tuning rules).
    """
    target = module.state_dict()
    report = LoadReport()
    accepted: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        if key not in target:
            report.unexpected.append(key)
        elif tuple(value.shape) != tuple(target[key].shape):
            report.mismatched.append((key, list(value.shape), list(target[key].shape)))
        else:
            accepted[key] = value
            report.loaded.append(key)
    report.missing = [k for k in target if k not in state]
    module.load_state_dict(accepted, strict=False)
    return report


def module_state_from_checkpoint(
    checkpoint: Mapping[str, Any], prefix: str, *, use_ema: bool = True
) -> tuple[dict[str, torch.Tensor], str]:
    """State dict of one submodule (keys under ``prefix``) from a Lightning checkpoint, EMA overlaid.

    Returns ``(state, "ema" | "raw")``; EMA is used when asked for and present. A checkpoint of a
    ``finetune=lora`` run holds no base weights: ``ValueError``.
    """
    if (checkpoint.get(CHECKPOINT_META_KEY) or {}).get(ADAPTERS_META_KEY):
        raise ValueError("the checkpoint holds LoRA adapters only, not the base weights: export them with "
                         "tools/export_weights.py, or merge them into the base with tools/merge_lora.py")
    state = {k[len(prefix) :]: v for k, v in checkpoint["state_dict"].items() if k.startswith(prefix)}
    if not state:
        raise KeyError(f"the checkpoint has no tensors under {prefix!r}")
    ema = checkpoint.get(EMA_STATE_KEY) if use_ema else None
    if ema:
        covered = 0
        for key, value in ema.items():
            if key.startswith(prefix):  # keep the EMA's own precision (fp32 even for bf16-true training)
                state[key[len(prefix) :]] = value
                covered += 1
        if covered:
            return state, "ema"
    return state, "raw"


def normal_permissions(path: Path) -> None:
    """safetensors creates its files owner-only (0600); give them the mode any other file gets (0666
    less the process umask), so exported weights can be shared like the JSON next to them."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def export_checkpoint(
    checkpoint_path: str | Path,
    out_dir: str | Path,
    *,
    use_ema: bool = True,
    modules: Optional[list[str]] = None,
    dtype: Optional[torch.dtype] = None,
) -> list[Path]:
    """Write ``NAME.safetensors`` + ``NAME.json`` for each exported module of a trellis2 checkpoint."""
    from safetensors.torch import save_file

    checkpoint_path = Path(checkpoint_path)
    checkpoint = read_checkpoint(checkpoint_path)
    meta = checkpoint.get(CHECKPOINT_META_KEY) or {}
    exports: dict[str, dict[str, Any]] = meta.get("exports") or {}
    if not exports:
        raise ValueError(
            f"{checkpoint_path} lists no exportable modules (checkpoint['{CHECKPOINT_META_KEY}']['exports']); "
            "was it written by a trellis2 TrainingSystem?"
        )
    names = list(exports) if modules is None else modules
    unknown = [n for n in names if n not in exports]
    if unknown:
        raise KeyError(f"modules {unknown} are not exported by this checkpoint; it exports {sorted(exports)}")
    if use_ema and not checkpoint.get(EMA_STATE_KEY):
        raise ValueError(
            f"{checkpoint_path} holds no EMA weights (trained without the ema callback); pass use_ema=False "
            "(--raw) to export the raw weights"
        )
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for name in names:
        entry = exports[name]
        state, kind = module_state_from_checkpoint(checkpoint, entry["prefix"], use_ema=use_ema)
        if dtype is not None:
            state = {k: v.to(dtype) if v.is_floating_point() else v for k, v in state.items()}
        state = {k: v.contiguous() for k, v in state.items()}
        weights_path = out_dir / f"{name}.safetensors"
        save_file(state, str(weights_path), metadata={"format": EXPORT_FORMAT, "weights": kind})
        normal_permissions(weights_path)
        config = {
            "format": EXPORT_FORMAT,
            "model": entry["model"],
            "weights": kind,
            "global_step": int(checkpoint.get("global_step", 0)),
            "source": checkpoint_path.name,
        }
        config_path = out_dir / f"{name}.json"
        config_path.write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
        written += [weights_path, config_path]
    return written
