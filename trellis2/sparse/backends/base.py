"""Backend interface and selection for sparse convolution.

A backend is a class registered in :data:`trellis2.registry.SPARSE_CONV_BACKENDS` whose instances
implement :meth:`SparseConvBackend.submanifold_conv3d`. Selection order for a module or call:

1. an explicit ``backend=`` name (``SubMConv3d(..., backend="triton")``),
2. the process default set by :func:`set_default_backend` / :func:`use_backend` (for scripts; a
   training run sets each model's backend explicitly from the config key ``sparse.backend``),
3. the environment variable ``TRELLIS2_SPARSE_BACKEND``,
4. ``"torch"``.

The backend is resolved at call time, so changing the default affects modules created earlier.
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterator, Optional

import torch

from ...registry import SPARSE_CONV_BACKENDS
from ..neighbor import NeighborMap

__all__ = [
    "SparseConvBackend",
    "ENV_VAR",
    "DEFAULT_BACKEND",
    "get_backend",
    "resolve_backend_name",
    "set_default_backend",
    "get_default_backend",
    "use_backend",
]

ENV_VAR = "TRELLIS2_SPARSE_BACKEND"
DEFAULT_BACKEND = "torch"

_default_override: Optional[str] = None


class SparseConvBackend:
    """Interface of a sparse-convolution backend."""

    name: str = "?"

    def submanifold_conv3d(
        self,
        feats: torch.Tensor,
        weight: torch.Tensor,
        bias: Optional[torch.Tensor],
        neighbor_map: NeighborMap,
    ) -> torch.Tensor:
        """``out[i] = bias + Σ_v feats[table[i, v]] @ W_v`` over present neighbours; autograd-aware.

        Args:
            feats: (N, Ci), any float dtype; the output has the same dtype.
            weight: (Co, K, K, K, Ci) — the official layout; cast to ``feats.dtype``.
            bias: (Co,) or None.
            neighbor_map: the map of the input's structure for this kernel size and dilation.
        Returns:
            (N, Co).
        """
        raise NotImplementedError


def set_default_backend(name: Optional[str]) -> None:
    """Set the process-wide default backend by registry name (``None`` restores env var / ``torch``)."""
    global _default_override
    if name is not None:
        SPARSE_CONV_BACKENDS.get(name)  # fail fast with the list of known names
    _default_override = name


def get_default_backend() -> str:
    """The name used when a module has no explicit backend."""
    if _default_override is not None:
        return _default_override
    return os.environ.get(ENV_VAR) or DEFAULT_BACKEND


@contextlib.contextmanager
def use_backend(name: str) -> Iterator[None]:
    """Temporarily set the default backend."""
    global _default_override
    previous = _default_override
    set_default_backend(name)
    try:
        yield
    finally:
        _default_override = previous


def resolve_backend_name(name: Optional[str] = None) -> str:
    return name if name is not None else get_default_backend()


def get_backend(name: Optional[str] = None) -> SparseConvBackend:
    """An instance of the backend ``name`` (default: :func:`get_default_backend`)."""
    cls = SPARSE_CONV_BACKENDS.get(resolve_backend_name(name))
    return cls() if isinstance(cls, type) else cls
