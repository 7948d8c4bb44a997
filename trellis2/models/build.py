"""One way to construct any registered model: ``build(name, preset=..., **overrides)``.

A preset is a plain YAML file of constructor keyword arguments, ``conf/model_preset/<name>/<preset>.yaml``
(shipped inside the package as ``trellis2/conf``); ``<name>`` is the model's name in
:data:`trellis2.registry.MODELS`. The files are the single source of the numbers: Hydra model configs
compose them (``defaults: [/model_preset/<name>@<key>: <preset>]``), and tests, benchmarks and the
pipelines call :func:`build`, so all of them build the same module for the same preset name.
"""

from __future__ import annotations

from typing import Any, Optional

from torch import nn

from trellis2.registry import MODELS
from trellis2.utils.presets import PRESET_ROOT, UnknownPresetError, preset_kwargs, preset_names

__all__ = ["PRESET_ROOT", "UnknownPresetError", "preset_names", "preset_kwargs", "build"]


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
