"""One way to construct any registered model: ``build(name, preset=..., **overrides)``.

A preset is a plain YAML file of constructor keyword arguments, ``conf/model_preset/<name>/<preset>.yaml``
(shipped inside the package as ``trellis2/conf``); ``<name>`` is the model's name in
:data:`trellis2.registry.MODELS`. The files are the single source of the numbers: Hydra model configs
compose them (``defaults: [/model_preset/<name>@<key>: <preset>]``), and tests, benchmarks and the
pipelines call :func:`build`, so all of them build the same module for the same preset name.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from omegaconf import OmegaConf
from torch import nn

from trellis2.registry import MODELS

__all__ = ["PRESET_ROOT", "UnknownPresetError", "preset_names", "preset_kwargs", "build"]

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


def build(name: str, preset: Optional[str] = None, **overrides: Any) -> nn.Module:
    """Instantiate the registered model ``name`` from ``preset`` (if given) updated by ``overrides``.

    ``build("ss_flow", preset="tiny")``, ``build("scvae_encoder", preset="paper", use_checkpoint=False)``.
    Unknown model names raise :class:`~trellis2.registry.UnknownPluginError`, unknown presets
    :class:`UnknownPresetError`, both listing the known names.
    """
    cls = MODELS.get(name)
    kwargs = {} if preset is None else preset_kwargs(name, preset)
    kwargs.update(overrides)
    return cls(**kwargs)
