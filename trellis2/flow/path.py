"""The rectified-flow path of TRELLIS.2 (t = 0 is data, t = 1 is noise).

``x_t = (1 − t)·x0 + (σ + (1 − σ)·t)·ε`` with ``σ = sigma_min = 1e-5``; the model predicts the velocity
``v = dx_t/dt = (1 − σ)·ε − x0`` and is called with ``1000·t`` (:func:`model_time`), so official weights
work unchanged. Every function takes dense tensors or :class:`~trellis2.sparse.SparseTensor` states;
``t`` is a Python number (one time for the whole batch) or a (B,) tensor (one time per sample).
"""

from __future__ import annotations

from typing import Any, Union

import torch

from trellis2.flow.state import ops_for

__all__ = [
    "SIGMA_MIN",
    "TIME_SCALE",
    "diffuse",
    "velocity_target",
    "x0_from_velocity",
    "noise_from_velocity",
    "velocity_from_x0",
    "shift_time",
    "model_time",
]

SIGMA_MIN = 1e-5
"""The official ``sigma_min``: the noise level left at t = 0."""

TIME_SCALE = 1000.0
"""Models receive ``TIME_SCALE · t``."""

Time = Union[float, torch.Tensor]


def _per_sample(t: Time, like: Any):
    """``t`` as an operand of ``like``: numbers and 0-d tensors as they are, (B,) tensors per sample."""
    if isinstance(t, torch.Tensor) and t.dim() > 0:
        if t.dim() != 1:
            raise ValueError(f"t must be a number or a (B,) tensor, got shape {tuple(t.shape)}")
        return ops_for(like).per_sample(t, like)
    return t


def _noise_scale(t: Time, sigma_min: float) -> Time:
    return sigma_min + (1.0 - sigma_min) * t


def diffuse(x0: Any, t: Time, noise: Any, sigma_min: float = SIGMA_MIN) -> Any:
    """``x_t = (1 − t)·x0 + (σ + (1 − σ)·t)·ε``."""
    tt = _per_sample(t, x0)
    return x0 * (1.0 - tt) + noise * _noise_scale(tt, sigma_min)


def velocity_target(x0: Any, noise: Any, sigma_min: float = SIGMA_MIN) -> Any:
    """The training target ``v = (1 − σ)·ε − x0`` (the time derivative of :func:`diffuse`)."""
    return noise * (1.0 - sigma_min) - x0


def x0_from_velocity(x_t: Any, t: Time, v: Any, sigma_min: float = SIGMA_MIN) -> Any:
    """``x0 = (1 − σ)·x_t − (σ + (1 − σ)·t)·v``."""
    tt = _per_sample(t, x_t)
    return x_t * (1.0 - sigma_min) - v * _noise_scale(tt, sigma_min)


def noise_from_velocity(x_t: Any, t: Time, v: Any) -> Any:
    """``ε = x_t + (1 − t)·v`` (exact for this path, whatever σ)."""
    tt = _per_sample(t, x_t)
    return x_t + v * (1.0 - tt)


def velocity_from_x0(x_t: Any, t: Time, x0: Any, sigma_min: float = SIGMA_MIN) -> Any:
    """Inverse of :func:`x0_from_velocity`: ``v = ((1 − σ)·x_t − x0) / (σ + (1 − σ)·t)``."""
    tt = _per_sample(t, x_t)
    return (x_t * (1.0 - sigma_min) - x0) / _noise_scale(tt, sigma_min)


def shift_time(t, shift: float):
    """The official time shift ``t' = r·t / (1 + (r − 1)·t)`` (r > 1 moves times towards noise).

    Monotone, with fixed end points 0 and 1; ``r = 1`` is the identity. Works on numbers, NumPy arrays
    and tensors.
    """
    if shift <= 0:
        raise ValueError(f"time shift must be > 0, got {shift}")
    if shift == 1:
        return t
    return shift * t / (1 + (shift - 1) * t)


def model_time(t: float, batch_size: int, device: torch.device) -> torch.Tensor:
    """The (B,) float32 time input ``1000·t`` of a model call at time ``t`` (as the official samplers)."""
    return torch.full((batch_size,), TIME_SCALE * float(t), dtype=torch.float32, device=device)
