"""Building trellis2 modules from the official TRELLIS.2 checkpoint configurations.

An official checkpoint is ``ckpts/<x>.json`` (``{"name": <official class>, "args": {...}}``) beside
``ckpts/<x>.safetensors``. :func:`build_official` maps the official class name to trellis2's equivalent
module through :data:`trellis2.registry.OFFICIAL_MODELS`: each entry is a function ``args -> nn.Module``
registered by the module family that implements the class (``@OFFICIAL_MODELS.register("SparseStructureFlowModel")``).
The built module's ``state_dict`` has the official keys and shapes, so ``load_state_dict(official)``
works as is, and its forward takes the official call.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Union

import torch
from safetensors.torch import load_file
from torch import nn

from trellis2.registry import OFFICIAL_MODELS

__all__ = ["build_official", "read_official_config", "load_official"]


def build_official(name: str, args: Mapping[str, Any]) -> nn.Module:
    """trellis2's module for the official class ``name`` constructed with the official ``args``."""
    return OFFICIAL_MODELS.get(name)(dict(args))


def read_official_config(path: Union[str, Path]) -> tuple[str, dict[str, Any]]:
    """``(name, args)`` of an official checkpoint config ``<x>.json``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"official model config not found: {path}")
    with open(path) as f:
        cfg = json.load(f)
    if not isinstance(cfg, dict) or "name" not in cfg or not isinstance(cfg.get("args", {}), dict):
        raise ValueError(f"{path}: an official model config is {{'name': <class>, 'args': {{...}}}}")
    return cfg["name"], dict(cfg.get("args", {}))


def load_official(config_path: Union[str, Path], *, weights: Union[str, Path, None] = None,
                  device: Union[str, torch.device] = "cpu", strict: bool = True) -> nn.Module:
    """Build the module of ``<x>.json`` and load ``<x>.safetensors`` beside it (or ``weights``).

    Weights are cast to each parameter's dtype on load (the release stores fp16/bf16).
    """
    config_path = Path(config_path)
    name, args = read_official_config(config_path)
    weights = Path(weights) if weights is not None else config_path.with_suffix(".safetensors")
    if not weights.is_file():
        raise FileNotFoundError(f"official weights not found: {weights} (expected beside {config_path.name})")
    model = build_official(name, args)
    state = load_file(str(weights), device=str(device))
    own = model.state_dict()
    state = {k: v.to(own[k].dtype) if k in own else v for k, v in state.items()}
    model.load_state_dict(state, strict=strict)
    return model.to(device)
