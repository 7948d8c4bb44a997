"""One way to get any trellis2 model: :func:`load_model` (from a config, an export, an official checkpoint or
a training checkpoint), and :func:`build`, the constructor it calls for every ``MODELS`` config.

``load_model(source)`` branches on what ``source`` is:

* a mapping ``{"name": <MODELS name>, "preset": <preset>?, **constructor args}`` (a model config as the
  training configs write it; the preset's arguments updated by the given ones): the module, randomly
  initialised unless ``weights=`` is given;
* a mapping ``{"name": <official class>, "args": {...}}`` (an official checkpoint config): trellis2's
  equivalent module (:data:`trellis2.registry.OFFICIAL_MODELS`), whose state dict has the official keys;
* ``NAME.json`` or ``NAME.safetensors``: the JSON says which format, a trellis2 export
  (``format: trellis2.weights/1``, written by ``tools/export_weights.py``) or an official checkpoint
  (``{name, args}``); the weights are ``NAME.safetensors`` beside it unless ``weights=`` names another file;
* a training checkpoint (``.ckpt``/``.pt``/``.pth``/``.bin``, or a sharded FSDP checkpoint directory): the
  module the checkpoint exports as ``export`` (needed when it exports several), with its EMA weights when
  ``use_ema`` and the checkpoint has them.

``weights=`` (with a config) is a weights file (``.safetensors`` or a torch state dict), a training
checkpoint (the ``export`` module's tensors) or an in-memory state dict. Loaded tensors are cast to each
parameter's dtype (the release stores fp16/bf16). ``strict`` loading needs exactly the module's keys;
non-strict loading drops unknown keys and lets buffers the file lacks (derived ones, such as RoPE phases)
keep their values, but every parameter must be there. A mismatch raises :class:`WeightsMismatchError`
naming the keys.

A preset is a plain YAML file of constructor keyword arguments, ``conf/model_preset/<name>/<preset>.yaml``
(:mod:`trellis2.models.presets`); Hydra model configs compose the same files, so tests, benchmarks, the
pipelines and training build the same module for the same preset name.
"""

from __future__ import annotations

import inspect
import json
from pathlib import Path
from typing import Any, Mapping, Optional, Union

import torch
from torch import nn

from trellis2.models.presets import preset_kwargs
from trellis2.models.weights import (
    CHECKPOINT_META_KEY,
    EXPORT_FORMAT,
    TORCH_SUFFIXES,
    module_state_from_checkpoint,
    read_state_dict,
    read_weights_file,
)
from trellis2.registry import MODELS, OFFICIAL_MODELS

__all__ = ["build", "load_model", "WeightsMismatchError"]

Source = Union[str, Path, Mapping[str, Any]]
Weights = Union[str, Path, Mapping[str, torch.Tensor], None]


class WeightsMismatchError(ValueError):
    """Weights that do not fit the module; ``missing`` / ``unexpected`` / ``mismatched`` list the keys."""

    def __init__(self, message: str, missing: list[str], unexpected: list[str], mismatched: list[str]):
        super().__init__(message)
        self.missing, self.unexpected, self.mismatched = missing, unexpected, mismatched


def build(name: str, preset: Optional[str] = None, **overrides: Any) -> nn.Module:
    """Instantiate the registered model ``name`` from ``preset`` (if given) updated by ``overrides``.

    ``build("ss_flow", preset="tiny")``, ``build("scvae_encoder", preset="paper", use_checkpoint=False)``.
    Unknown model names raise :class:`~trellis2.registry.UnknownPluginError`, unknown presets
    :class:`~trellis2.models.presets.UnknownPresetError`, both listing the known names; arguments the
    constructor does not take raise ``TypeError`` showing its signature.
    """
    cls = MODELS.get(name)
    kwargs = {} if preset is None else preset_kwargs(name, preset)
    kwargs.update(overrides)
    try:
        inspect.signature(cls).bind(**kwargs)
    except TypeError as exc:
        raise TypeError(f"model {name!r}: {exc}; accepted: {inspect.signature(cls)}") from None
    return cls(**kwargs)


def load_model(source: Source, *, weights: Weights = None, export: Optional[str] = None, use_ema: bool = True,
               strict: bool = True, device: Union[str, torch.device, None] = None,
               expect: Union[type, tuple[type, ...], None] = None, what: str = "model") -> nn.Module:
    """The module ``source`` describes (see the module docstring), with its weights.

    Args:
        source: a model config mapping, an export's or official checkpoint's ``.json``/``.safetensors``,
            or a training checkpoint.
        weights: weights for a config source, or another weights file for a ``.json`` source.
        export: which exported module of a training checkpoint (``source`` or ``weights``); needed when
            the checkpoint exports more than one.
        use_ema: a training checkpoint's EMA weights where it has them (else its raw weights).
        strict: exactly the module's keys (see the module docstring for non-strict loading).
        device: move the loaded module there (default: stay on the CPU).
        expect: the class(es) the module must be an instance of (``TypeError`` otherwise).
        what: how error messages name the module (``"SS VAE decoder"``).
    """
    if isinstance(source, Mapping):
        model = _build_config(source, what)
        _check_type(model, expect, what, "the config")
        if weights is not None:
            state, origin = _weights_state(weights, export, use_ema, what)
            _load_weights(model, state, strict=strict, source=origin, what=what)
    else:
        model = _load_file(Path(source), weights, export, use_ema, strict, expect, what)
    return model if device is None else model.to(device)


def _load_weights(model: nn.Module, state: Mapping[str, torch.Tensor], *, strict: bool = True,
                 source: str = "the weights", what: str = "model", hint: str = "") -> nn.Module:
    """Copy ``state`` into ``model`` cast to its dtypes; the rules of ``strict`` are the module docstring's."""
    own = model.state_dict()
    mismatched = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
    if strict:
        missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    else:
        missing, unexpected = sorted({n for n, _ in model.named_parameters()} - set(state)), []
    if missing or unexpected or mismatched:
        shapes = [f"{k}: {tuple(state[k].shape)} vs {tuple(own[k].shape)}" for k in mismatched[:3]]
        problems = [f"{len(missing)} missing (e.g. {missing[:3]})" if missing else "",
                    f"{len(unexpected)} unexpected (e.g. {unexpected[:3]})" if unexpected else "",
                    f"{len(mismatched)} with other shapes (e.g. {shapes})" if mismatched else ""]
        raise WeightsMismatchError(
            f"{what}: {source} does not fit {type(model).__name__}: {', '.join(p for p in problems if p)}{hint}",
            missing, unexpected, mismatched)
    model.load_state_dict({k: v.to(own[k].dtype) for k, v in state.items() if k in own}, strict=False)
    return model


# --------------------------------------------------------------------------------------------------
def _build_config(config: Mapping[str, Any], what: str) -> nn.Module:
    """The module of a ``{name, preset?, **args}`` MODELS config or an official ``{name, args}`` config."""
    if not isinstance(config.get("name"), str):
        raise ValueError(f"{what}: a model config needs a 'name' key (a MODELS registry name), got {dict(config)!r}")
    if _is_official(config):
        return OFFICIAL_MODELS.get(config["name"])(dict(config["args"]))
    kwargs = {k: v for k, v in config.items() if k not in ("name", "preset")}
    return build(config["name"], config.get("preset"), **kwargs)


def _is_official(config: Mapping[str, Any]) -> bool:
    """An official checkpoint config holds its constructor arguments under ``args`` (no MODELS model takes
    an argument of that name)."""
    return isinstance(config.get("args"), Mapping) and "format" not in config


def _check_type(model: nn.Module, expect, what: str, origin: Any) -> None:
    if expect is not None and not isinstance(model, expect):
        wanted = " or ".join(c.__name__ for c in (expect if isinstance(expect, tuple) else (expect,)))
        raise TypeError(f"{what}: {origin} holds a {type(model).__name__}, not a {wanted}")


def _weights_state(weights: Union[str, Path, Mapping[str, torch.Tensor]], export: Optional[str], use_ema: bool,
                   what: str) -> tuple[Mapping[str, torch.Tensor], str]:
    """``(state dict, where it came from)`` of a ``weights=`` argument."""
    if isinstance(weights, Mapping):
        return weights, "the given state dict"
    path = Path(weights)
    if not path.exists():
        raise FileNotFoundError(f"{what} weights not found: {path}")
    checkpoint, state = read_weights_file(path)
    if checkpoint is not None:
        prefix = _export_entry(checkpoint, path, export, what)["prefix"]
        state, _ = module_state_from_checkpoint(checkpoint, prefix, use_ema=use_ema)
    return state, str(path)


def _export_entry(checkpoint: Mapping[str, Any], path: Path, export: Optional[str], what: str) -> dict[str, Any]:
    """``{"prefix", "model"}`` of the module a trellis2 training checkpoint exports as ``export``."""
    exports = (checkpoint.get(CHECKPOINT_META_KEY) or {}).get("exports") or {}
    if not exports:
        raise ValueError(f"{what}: {path} lists no exported modules (checkpoint['{CHECKPOINT_META_KEY}']"
                         "['exports']); was it written by a trellis2 TrainingSystem?")
    if export is None:
        if len(exports) > 1:
            raise ValueError(f"{what}: {path} exports {sorted(exports)}; choose one with export=")
        export = next(iter(exports))
    if export not in exports:
        raise KeyError(f"{what}: {path} exports no {export!r} (it exports {sorted(exports)})")
    return exports[export]


def _load_file(path: Path, weights: Weights, export: Optional[str], use_ema: bool, strict: bool, expect,
               what: str) -> nn.Module:
    if path.is_dir() or path.suffix in TORCH_SUFFIXES:
        if weights is not None:
            raise ValueError(f"{what}: {path} is a training checkpoint, it brings its own weights (weights= is "
                             "for a config source)")
        return _load_checkpoint(path, export, use_ema, strict, expect, what)
    if path.suffix not in (".json", ".safetensors"):
        raise ValueError(f"{what}: cannot load {path}: expected NAME.json / NAME.safetensors (an export or an "
                         f"official checkpoint) or a training checkpoint ({', '.join(TORCH_SUFFIXES)} or a "
                         "sharded checkpoint directory)")
    config_path = path.with_suffix(".json")
    weights_path = path.with_suffix(".safetensors") if weights is None else weights
    if not path.is_file():
        raise FileNotFoundError(f"{what} {'config' if path.suffix == '.json' else 'weights'} not found: {path}")
    if not config_path.is_file():
        raise FileNotFoundError(
            f"{what}: {path} has no {config_path.name} next to it (an export of tools/export_weights.py and an "
            "official checkpoint have one); bare weights need their model config or preset: "
            f"load_model({{'name': ..., 'preset': ...}}, weights={str(path)!r})")
    config = json.loads(config_path.read_text())
    if not isinstance(config, dict):
        raise ValueError(f"{what}: {config_path} is not a model config (a JSON object)")
    if "format" in config:
        if config["format"] != EXPORT_FORMAT:
            raise ValueError(f"{what}: {config_path}: unknown format {config['format']!r}, expected {EXPORT_FORMAT!r}")
        model = _build_config(config["model"], what)
    elif _is_official(config) and isinstance(config.get("name"), str):
        model = _build_config(config, what)
    else:
        raise ValueError(f"{what}: {config_path} is neither a trellis2 export (format: {EXPORT_FORMAT}) nor an "
                         "official checkpoint config ({'name': <class>, 'args': {...}})")
    _check_type(model, expect, what, config_path)
    if isinstance(weights_path, Mapping):
        state, origin = weights_path, "the given state dict"
    else:
        if not Path(weights_path).is_file():
            raise FileNotFoundError(f"{what} weights not found: {weights_path} (expected beside {config_path.name})")
        state, origin = read_state_dict(weights_path), str(weights_path)
    return _load_weights(model, state, strict=strict, source=origin, what=what,
                        hint=f"; is it the checkpoint of {config_path.name}?")


def _load_checkpoint(path: Path, export: Optional[str], use_ema: bool, strict: bool, expect, what: str) -> nn.Module:
    if not path.exists():
        raise FileNotFoundError(f"{what} checkpoint not found: {path}")
    checkpoint, _ = read_weights_file(path)
    if checkpoint is None:
        raise ValueError(f"{what}: {path} is a bare state dict, not a training checkpoint; give its model config: "
                         f"load_model({{'name': ..., 'preset': ...}}, weights={str(path)!r})")
    entry = _export_entry(checkpoint, path, export, what)
    model = _build_config(entry["model"], what)
    _check_type(model, expect, what, path)
    state, _ = module_state_from_checkpoint(checkpoint, entry["prefix"], use_ema=use_ema)
    return _load_weights(model, state, strict=strict, source=str(path), what=what)
