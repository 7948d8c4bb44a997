"""Training-time samplers ``t ~ p(t)`` (registry ``TIMESTEP_SAMPLERS``).

* ``uniform``: ``t ~ U(0, 1)`` (official shape and texture flows);
* ``logit_normal(mean, std)``: ``t = sigmoid(N(mean, std))`` (official class default (0, 1); the SS flow
  uses (1, 1): median 0.731, mean ≈ 0.697). No clipping.

Each takes an optional ``shift`` r, applied as the sampling grid's shift ``t' = r·t / (1 + (r − 1)·t)``
(:func:`~trellis2.flow.path.shift_time`; r = 1, the default and the official training setting, is no
shift). Call a sampler as ``sampler(n, generator=..., device=...)`` for a (n,) float32 tensor in [0, 1].
"""

from __future__ import annotations

from typing import Any, Mapping, Optional, Union

import torch

from trellis2.flow.path import shift_time
from trellis2.registry import TIMESTEP_SAMPLERS

__all__ = ["TimestepSampler", "UniformTimesteps", "LogitNormalTimesteps", "build_timestep_sampler"]


class TimestepSampler:
    """Base class: draws on the generator's device, then applies the shift."""

    def __init__(self, shift: float = 1.0):
        if shift <= 0:
            raise ValueError(f"{type(self).__name__}: shift must be > 0, got {shift}")
        self.shift = float(shift)

    def _draw(self, n: int, generator: Optional[torch.Generator], device: torch.device) -> torch.Tensor:
        raise NotImplementedError

    def __call__(
        self, n: int, generator: Optional[torch.Generator] = None, device: Optional[torch.device] = None
    ) -> torch.Tensor:
        draw_device = generator.device if generator is not None else torch.device(device or "cpu")
        t = shift_time(self._draw(int(n), generator, draw_device), self.shift)
        return t.to(device=device or draw_device, dtype=torch.float32)

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v}" for k, v in vars(self).items())
        return f"{type(self).__name__}({args})"


@TIMESTEP_SAMPLERS.register("uniform")
class UniformTimesteps(TimestepSampler):
    def _draw(self, n, generator, device):
        return torch.rand(n, generator=generator, device=device, dtype=torch.float64)


@TIMESTEP_SAMPLERS.register("logit_normal")
class LogitNormalTimesteps(TimestepSampler):
    def __init__(self, mean: float = 0.0, std: float = 1.0, shift: float = 1.0):
        super().__init__(shift)
        if std <= 0:
            raise ValueError(f"logit_normal: std must be > 0, got {std}")
        self.mean = float(mean)
        self.std = float(std)

    def _draw(self, n, generator, device):
        z = torch.randn(n, generator=generator, device=device, dtype=torch.float64)
        return torch.sigmoid(z * self.std + self.mean)


def build_timestep_sampler(spec: Union[str, Mapping[str, Any]]) -> TimestepSampler:
    """``"uniform"`` or ``{name: logit_normal, mean: 1.0, std: 1.0, shift: 1.0}``."""
    if isinstance(spec, str):
        spec = {"name": spec}
    if not isinstance(spec, Mapping) or "name" not in spec:
        raise ValueError(f"timestep_sampler must be a name or a mapping with a 'name' key, got {spec!r}")
    kwargs = {k: v for k, v in spec.items() if k != "name"}
    cls = TIMESTEP_SAMPLERS.get(spec["name"])
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise TypeError(f"timestep_sampler {spec['name']!r}: {exc}") from None
