"""``shape_flow`` / ``material_flow``: the sparse structured-latent flow DiT (official
``ElasticSLatFlowModel`` / ``SLatFlowModel``).

``model(x, t, cond, concat_cond=None)``: ``x`` is a :class:`~trellis2.sparse.SparseTensor` of latent
features [N, C] at coords (batch, x, y, z); ``t`` = 1000·t [B]; ``cond`` [B, L, cond_channels] image
tokens; ``concat_cond`` (material flow) a SparseTensor on the same voxels whose channels are appended
to x's (``in_channels`` counts both: 32 noisy texture + 32 normalised shape = 64). Returns a
SparseTensor on the same voxels with ``out_channels`` features.

Every token attends to the tokens of its own sample (variable-length attention) with 3D RoPE on the
latent coordinates, so the model is equivariant to permutations of a sample's tokens and invariant to
a global shift of its coordinates (a model trained at 1024 runs at 1536). Training memory is elastic
(see :mod:`trellis2.models.dit.elastic`).
"""

from __future__ import annotations

from typing import Optional

import torch

from trellis2.models.attention import Segments
from trellis2.models.dit.base import FlowDiT
from trellis2.models.dit.blocks import TokenBatch
from trellis2.models.dit.embed import rope_phases
from trellis2.registry import MODELS
from trellis2.sparse import SparseTensor

__all__ = ["SLatFlowDiT"]


@MODELS.register("shape_flow")
@MODELS.register("material_flow")
class SLatFlowDiT(FlowDiT):
    """Sparse flow DiT. Size arguments are required (presets hold them)."""

    def __init__(self, *, in_channels: int, out_channels: int, model_channels: int, cond_channels: int,
                 num_blocks: int, num_heads: int, mlp_ratio: float, **kwargs):
        super().__init__(in_channels=in_channels, out_channels=out_channels, model_channels=model_channels,
                         cond_channels=cond_channels, num_blocks=num_blocks, num_heads=num_heads,
                         mlp_ratio=mlp_ratio, **kwargs)

    def forward(self, x: SparseTensor, t: torch.Tensor, cond: torch.Tensor,
                concat_cond: Optional[SparseTensor] = None) -> SparseTensor:
        if not isinstance(x, SparseTensor):
            raise TypeError(f"x must be a SparseTensor, got {type(x).__name__}")
        feats = x.feats
        if concat_cond is not None:
            if not isinstance(concat_cond, SparseTensor):
                raise TypeError(f"concat_cond must be a SparseTensor, got {type(concat_cond).__name__}")
            if not concat_cond.structure.same_as(x.structure):
                raise ValueError("concat_cond must lie on the same voxels as x")
            feats = torch.cat([feats, concat_cond.feats.to(feats.dtype)], dim=-1)
        if feats.dim() != 2 or feats.shape[1] != self.in_channels:
            extra = "" if concat_cond is not None else " (the material flow needs concat_cond)"
            raise ValueError(f"x (+ concat_cond) must have {self.in_channels} channels, got "
                             f"{feats.shape[1] if feats.dim() == 2 else tuple(feats.shape)}{extra}")
        B = x.batch_size
        self._check_cond(cond, B)
        t = self._check_t(t, B)
        seg = Segments.from_offsets(x.offsets)
        tokens = TokenBatch.from_segments(seg, feats.device)
        phases = rope_phases(x.coords[:, 1:], self.head_dim)
        h = self.input_layer(feats)
        out = self.run_trunk(h, t, cond, phases, tokens)
        return x.replace(out)
