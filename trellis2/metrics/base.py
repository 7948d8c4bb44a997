"""The base of the per-asset metrics: one accumulator class and the mesh-list normalisation that
:mod:`.modules` and :mod:`.render_metrics` share."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor
from torchmetrics import Metric

__all__ = ["AssetMeanMetric", "mesh_list"]


def mesh_list(meshes) -> list:
    """One mesh ``(vertices, faces)`` / object with ``.vertices``, or a sequence of them → list."""
    if isinstance(meshes, tuple) and len(meshes) == 2 and hasattr(meshes[0], "shape") and meshes[0].ndim == 2:
        return [meshes]
    if hasattr(meshes, "vertices") and hasattr(meshes, "faces"):
        return [meshes]
    return list(meshes)


class AssetMeanMetric(Metric):
    """Sums of named per-asset values and a count; ``compute`` returns ``{key: sum / count}``."""

    keys: tuple[str, ...] = ()
    full_state_update = False
    higher_is_better = None
    is_differentiable = False

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        for key in self.keys:
            self.add_state(f"sum_{key}", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", default=torch.tensor(0, dtype=torch.int64), dist_reduce_fx="sum")

    def _add(self, values: dict[str, float | Tensor]) -> None:
        for key in self.keys:
            state = getattr(self, f"sum_{key}")
            setattr(self, f"sum_{key}", state + torch.as_tensor(values[key], dtype=torch.float64, device=state.device).sum())
        n = torch.as_tensor(values[self.keys[0]]).numel()
        self.count = self.count + n

    def compute(self) -> dict[str, Tensor]:
        if int(self.count) == 0:
            raise RuntimeError(f"{type(self).__name__}.compute() called before any update()")
        return {self.output_name(key): getattr(self, f"sum_{key}") / self.count for key in self.keys}

    def output_name(self, key: str) -> str:
        return key
