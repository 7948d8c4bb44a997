"""Model presets: ``conf/model_preset/<name>/<preset>.yaml``, plain YAML files of constructor arguments.

Read with OmegaConf alone (no torch; importing :mod:`trellis2.models` loads no model either), so the
configuration can use them (the ``trellis2.model_preset`` resolver) before the training stack loads;
:func:`trellis2.models.build` and :func:`trellis2.models.load_model` build a model from them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

__all__ = ["PRESET_ROOT", "UnknownPresetError", "preset_names", "preset_kwargs"]

PRESET_ROOT = Path(__file__).resolve().parent.parent / "conf" / "model_preset"


class UnknownPresetError(KeyError):
    """A preset name without a file; the message lists the presets that exist."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def preset_names(name: str) -> list[str]:
    """Presets available for the registered model ``name`` (sorted; empty when it has none)."""
    folder = PRESET_ROOT / name
    return sorted(p.stem for p in folder.glob("*.yaml")) if folder.is_dir() else []


def preset_kwargs(name: str, preset: str) -> dict[str, Any]:
    """Constructor keyword arguments of ``preset`` for model ``name`` (a fresh, mutable dict)."""
    path = PRESET_ROOT / name / f"{preset}.yaml"
    if not path.is_file():
        known = ", ".join(preset_names(name)) or "(none)"
        raise UnknownPresetError(f"model {name!r} has no preset {preset!r}; known presets: {known}")
    cfg = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    if cfg is None:
        return {}
    if not isinstance(cfg, dict):
        raise ValueError(f"{path}: a preset must be a mapping of constructor arguments")
    if "name" in cfg:
        raise ValueError(f"{path}: a preset holds constructor arguments only; the folder names the model")
    return cfg
