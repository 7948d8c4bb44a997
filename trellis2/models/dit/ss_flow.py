"""``ss_flow``: the dense sparse-structure flow DiT (official ``SparseStructureFlowModel``).

Input x [B, in, R, R, R] (the SS latent, R = 16) becomes R³ tokens in flatten order ``x·R² + y·R + z``
(``x.view(B, C, -1).permute(0, 2, 1)``), each embedded by ``input_layer``; 3D RoPE uses the tokens'
integer grid coordinates and is stored as the persistent buffer ``rope_phases`` [R³, head_dim/2]
(complex64), as in the official state dict. Call ``model(x, t, cond)`` with ``t`` = 1000·t [B] and
``cond`` [B, L, cond_channels]; returns [B, out, R, R, R].
"""

from __future__ import annotations

import warnings

import torch

from trellis2.models.dit.base import FlowDiT
from trellis2.models.dit.blocks import TokenBatch
from trellis2.models.dit.embed import dense_grid_coords, rope_phases
from trellis2.registry import MODELS

__all__ = ["SSFlowDiT"]


@MODELS.register("ss_flow")
class SSFlowDiT(FlowDiT):
    """Dense flow DiT on an R³ latent grid. Size arguments are required (presets hold them)."""

    def __init__(self, *, resolution: int, in_channels: int, out_channels: int, model_channels: int,
                 cond_channels: int, num_blocks: int, num_heads: int, mlp_ratio: float, **kwargs):
        if not isinstance(resolution, int) or resolution <= 0:
            raise ValueError(f"SSFlowDiT: resolution must be a positive int, got {resolution!r}")
        super().__init__(in_channels=in_channels, out_channels=out_channels, model_channels=model_channels,
                         cond_channels=cond_channels, num_blocks=num_blocks, num_heads=num_heads,
                         mlp_ratio=mlp_ratio, **kwargs)
        self.resolution = resolution
        coords = dense_grid_coords(resolution, device=self.input_layer.weight.device)
        self.register_buffer("rope_phases", rope_phases(coords, self.head_dim), persistent=True)

    def _apply(self, fn, recurse=True):
        # ``module.to(dtype)`` casts complex buffers too (bf16 would drop the phases' imaginary part):
        # the phases are a pure function of the grid, so recompute them in complex64 on their device.
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Casting complex values to real")
            super()._apply(fn, recurse)
        if self.rope_phases.dtype != torch.complex64:
            coords = dense_grid_coords(self.resolution, device=self.rope_phases.device)
            self.rope_phases = rope_phases(coords, self.head_dim)
        return self

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        R = self.resolution
        if x.dim() != 5 or x.shape[1] != self.in_channels or tuple(x.shape[2:]) != (R, R, R):
            raise ValueError(f"x must be [B, {self.in_channels}, {R}, {R}, {R}], got {tuple(x.shape)}")
        B = x.shape[0]
        self._check_cond(cond, B)
        t = self._check_t(t, B)
        L = R ** 3
        h = self.input_layer(x.reshape(B, self.in_channels, L).transpose(1, 2).reshape(B * L, self.in_channels))
        phases = self.rope_phases.repeat(B, 1) if B > 1 else self.rope_phases
        out = self.run_trunk(h, t, cond, phases, TokenBatch.dense(B, L))
        return out.view(B, L, self.out_channels).transpose(1, 2).reshape(B, self.out_channels, R, R, R)
