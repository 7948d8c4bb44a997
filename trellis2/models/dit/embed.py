"""Timestep embedding and 3D rotary position phases of the flow DiTs.

- :func:`timestep_sinusoid`: ``[cos(t·f_i) | sin(t·f_i)]`` with ``f_i = exp(-ln(1e4)·i/half)``; the
  models receive ``1000·t`` (t = 0 data, t = 1 noise).
- :class:`TimestepEmbedder`: sinusoid(256) -> Linear -> SiLU -> Linear (parameters ``mlp.0``, ``mlp.2``).
- :func:`rope_phases`: per token, one complex phase per pair of head channels. A head of D channels
  has D/2 pairs; each of the three axes takes ``D // 6`` frequencies ``1/1e4^(i/(D//6))``, laid out
  axis-major ``[x·f | y·f | z·f]``, and the remaining pairs get the identity phase 1+0j.
- :func:`apply_rope`: rotates adjacent channel pairs (2j, 2j+1) of q or k by the phases (in fp32).

RoPE only ever enters through ``q·k``, so the attention logits depend on coordinate differences only:
a global shift of a sample's coordinates leaves the model's output unchanged.
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["TIMESTEP_FREQUENCY_DIM", "ROPE_THETA", "timestep_sinusoid", "TimestepEmbedder", "rope_phases",
           "apply_rope", "dense_grid_coords"]

#: Width of the sinusoidal timestep features (official: 256).
TIMESTEP_FREQUENCY_DIM = 256
#: Base of the timestep and RoPE frequencies.
ROPE_THETA = 10000.0


def timestep_sinusoid(t: torch.Tensor, dim: int, max_period: float = ROPE_THETA) -> torch.Tensor:
    """[B] timesteps -> [B, dim] fp32 features ``[cos | sin]`` (zero-padded when ``dim`` is odd)."""
    if t.dim() != 1:
        raise ValueError(f"timesteps must be a 1-D [B] tensor, got shape {tuple(t.shape)}")
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb


class TimestepEmbedder(nn.Module):
    """``MLP(sinusoid(t))``: [B] -> [B, channels]."""

    def __init__(self, channels: int, frequency_dim: int = TIMESTEP_FREQUENCY_DIM):
        super().__init__()
        self.frequency_dim = frequency_dim
        self.mlp = nn.Sequential(nn.Linear(frequency_dim, channels), nn.SiLU(), nn.Linear(channels, channels))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        emb = timestep_sinusoid(t, self.frequency_dim)
        return self.mlp(emb.to(self.mlp[0].weight.dtype))


def rope_phases(coords: torch.Tensor, head_dim: int, theta: float = ROPE_THETA) -> torch.Tensor:
    """[N, 3] integer (or float) coordinates -> [N, head_dim // 2] complex64 phases."""
    if coords.dim() != 2 or coords.shape[1] != 3:
        raise ValueError(f"RoPE coordinates must be [N, 3], got shape {tuple(coords.shape)}")
    if head_dim % 2:
        raise ValueError(f"RoPE needs an even head dimension, got {head_dim}")
    pairs = head_dim // 2
    freq_dim = head_dim // 6
    freqs = 1.0 / theta ** (torch.arange(freq_dim, dtype=torch.float32, device=coords.device) / freq_dim)
    angles = (coords.float()[:, :, None] * freqs).reshape(coords.shape[0], 3 * freq_dim)
    phases = torch.polar(torch.ones_like(angles), angles)
    if 3 * freq_dim < pairs:
        pad = torch.ones(coords.shape[0], pairs - 3 * freq_dim, dtype=phases.dtype, device=coords.device)
        phases = torch.cat([phases, pad], dim=-1)
    return phases


def apply_rope(x: torch.Tensor, phases: torch.Tensor) -> torch.Tensor:
    """Rotate ``x`` [N, H, D] by ``phases`` [N, D/2] (shared by all heads); returns ``x.dtype``."""
    xc = torch.view_as_complex(x.float().reshape(*x.shape[:-1], -1, 2))
    out = torch.view_as_real(xc * phases[:, None, :]).reshape(x.shape)
    return out.to(x.dtype)


def dense_grid_coords(resolution: int, device: torch.device | str | None = None) -> torch.Tensor:
    """[R³, 3] int64 ``(x, y, z)`` of a dense grid in flatten order ``x·R² + y·R + z``."""
    r = torch.arange(resolution, device=device)
    return torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(-1, 3)
