"""trellis2.models — ``torch.nn`` modules, and :func:`load_model` / :func:`build` to get one by config,
export, official checkpoint or training checkpoint (:mod:`trellis2.models.loading`).

The built-in models register in :data:`trellis2.registry.MODELS` / ``OFFICIAL_MODELS`` when the registry
imports their modules (listed there) on its first lookup, so importing this package loads no model and no
torch: the configuration reads the presets (:mod:`trellis2.models.presets`) before torch is imported.
"""

from __future__ import annotations

from typing import Any

__all__ = ["build", "load_model"]


def __getattr__(name: str) -> Any:
    # PEP 562: load_model/build import torch, which the torch-free config check must not pay for
    if name in __all__:
        from trellis2.models import loading

        return getattr(loading, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
