"""Transformer blocks shared by the dense and the sparse flow DiTs.

Tokens are always packed ``[N, C]`` together with their :class:`TokenBatch` (how many tokens each
sample owns): a dense [B, L, C] batch is the uniform case (every sample has L tokens), a sparse batch
the general one. Per-sample vectors (the AdaLN modulation) are broadcast over the tokens of their
sample, attention never crosses samples.

Block (AdaLN-single, ``share_mod``):

    sh1, sc1, g1, sh2, sc2, g2 = modulation + global_mod          # [B, 6C]
    x += g1 * SelfAttn(LN1(x) * (1 + sc1) + sh1)                  # LN1, LN3: no affine, eps 1e-6
    x +=      CrossAttn(LN2(x), cond)                              # LN2: affine, eps 1e-6
    x += g2 * FFN(LN3(x) * (1 + sc2) + sh2)

LayerNorms and the QK RMSNorm compute in fp32. Self-attention applies RMSNorm to q and k, then RoPE;
cross-attention applies RMSNorm to q and k (no RoPE). The FFN is Linear -> GELU(tanh) -> Linear with
hidden width ``int(C · mlp_ratio)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

from trellis2.models.attention import AttentionBackend, Segments
from trellis2.models.dit.embed import apply_rope
from trellis2.models.norms import LayerNorm32

__all__ = ["LN_EPS", "TokenBatch", "MultiHeadRMSNorm", "SelfAttention", "CrossAttention",
           "FeedForward", "DiTBlock"]

#: LayerNorm epsilon inside the blocks (official: 1e-6).
LN_EPS = 1e-6


@dataclass(frozen=True)
class TokenBatch:
    """Packed-token layout: the :class:`Segments` and, for unequal lengths, each row's sample index."""

    segments: Segments
    batch_index: Optional[torch.Tensor] = None

    @staticmethod
    def dense(batch_size: int, length: int) -> "TokenBatch":
        return TokenBatch(Segments.uniform(batch_size, length))

    @staticmethod
    def from_segments(seg: Segments, device: torch.device | str) -> "TokenBatch":
        return TokenBatch(seg, None if seg.is_uniform else seg.batch_index(device))

    def modulate(self, x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        """``x * (1 + scale[b]) + shift[b]`` for every token of sample b."""
        if self.batch_index is None:
            B = self.segments.batch_size
            return (x.view(B, -1, x.shape[-1]) * (1 + scale[:, None]) + shift[:, None]).view(x.shape)
        return x * (1 + scale[self.batch_index]) + shift[self.batch_index]

    def gate(self, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """``x * g[b]`` for every token of sample b."""
        if self.batch_index is None:
            B = self.segments.batch_size
            return (x.view(B, -1, x.shape[-1]) * g[:, None]).view(x.shape)
        return x * g[self.batch_index]


class MultiHeadRMSNorm(nn.Module):
    """``normalize(x) · gamma · sqrt(D)`` per head (fp32); ``gamma`` [H, D] starts at ones."""

    def __init__(self, head_dim: int, num_heads: int):
        super().__init__()
        self.scale = head_dim ** 0.5
        self.gamma = nn.Parameter(torch.ones(num_heads, head_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (F.normalize(x.float(), dim=-1) * self.gamma * self.scale).to(x.dtype)


class SelfAttention(nn.Module):
    def __init__(self, channels: int, num_heads: int, qk_rms_norm: bool, backend: AttentionBackend):
        super().__init__()
        if channels % num_heads:
            raise ValueError(f"channels {channels} not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = channels // num_heads
        self.backend = backend
        self.to_qkv = nn.Linear(channels, 3 * channels)
        self.qk_rms_norm = qk_rms_norm
        if qk_rms_norm:
            self.q_rms_norm = MultiHeadRMSNorm(self.head_dim, num_heads)
            self.k_rms_norm = MultiHeadRMSNorm(self.head_dim, num_heads)
        self.to_out = nn.Linear(channels, channels)

    def forward(self, x: torch.Tensor, tokens: TokenBatch, phases: Optional[torch.Tensor]) -> torch.Tensor:
        N = x.shape[0]
        q, k, v = self.to_qkv(x).view(N, 3, self.num_heads, self.head_dim).unbind(dim=1)
        if self.qk_rms_norm:
            q, k = self.q_rms_norm(q), self.k_rms_norm(k)
        if phases is not None:
            q, k = apply_rope(q, phases), apply_rope(k, phases)
        h = self.backend.varlen(q, k, v, tokens.segments, tokens.segments)
        return self.to_out(h.reshape(N, -1))


class CrossAttention(nn.Module):
    def __init__(self, channels: int, cond_channels: int, num_heads: int, qk_rms_norm: bool,
                 backend: AttentionBackend):
        super().__init__()
        if channels % num_heads:
            raise ValueError(f"channels {channels} not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = channels // num_heads
        self.backend = backend
        self.to_q = nn.Linear(channels, channels)
        self.to_kv = nn.Linear(cond_channels, 2 * channels)
        self.qk_rms_norm = qk_rms_norm
        if qk_rms_norm:
            self.q_rms_norm = MultiHeadRMSNorm(self.head_dim, num_heads)
            self.k_rms_norm = MultiHeadRMSNorm(self.head_dim, num_heads)
        self.to_out = nn.Linear(channels, channels)

    def forward(self, x: torch.Tensor, tokens: TokenBatch, cond: torch.Tensor) -> torch.Tensor:
        N = x.shape[0]
        B, L = cond.shape[:2]
        q = self.to_q(x).view(N, self.num_heads, self.head_dim)
        k, v = self.to_kv(cond).view(B, L, 2, self.num_heads, self.head_dim).unbind(dim=2)
        if self.qk_rms_norm:
            q, k = self.q_rms_norm(q), self.k_rms_norm(k)
        h = self.backend.cross(q, tokens.segments, k, v)
        return self.to_out(h.reshape(N, -1))


class FeedForward(nn.Module):
    def __init__(self, channels: int, mlp_ratio: float):
        super().__init__()
        hidden = int(channels * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(channels, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp(x)


class DiTBlock(nn.Module):
    """One modulated self-attention / cross-attention / FFN block (see the module docstring)."""

    def __init__(self, channels: int, cond_channels: int, num_heads: int, mlp_ratio: float,
                 qk_rms_norm: bool, qk_rms_norm_cross: bool, backend: AttentionBackend):
        super().__init__()
        self.channels = channels
        # Per-block offset of the shared modulation (random, as in the official init).
        self.modulation = nn.Parameter(torch.randn(6 * channels) / channels ** 0.5)
        self.norm1 = LayerNorm32(channels, eps=LN_EPS, elementwise_affine=False)
        self.norm2 = LayerNorm32(channels, eps=LN_EPS, elementwise_affine=True)
        self.norm3 = LayerNorm32(channels, eps=LN_EPS, elementwise_affine=False)
        self.self_attn = SelfAttention(channels, num_heads, qk_rms_norm, backend)
        self.cross_attn = CrossAttention(channels, cond_channels, num_heads, qk_rms_norm_cross, backend)
        self.mlp = FeedForward(channels, mlp_ratio)

    def forward(self, x: torch.Tensor, mod: torch.Tensor, cond: torch.Tensor, phases: Optional[torch.Tensor],
                tokens: TokenBatch) -> torch.Tensor:
        """``x`` [N, C] packed tokens, ``mod`` [B, 6C] shared modulation, ``cond`` [B, L, C_cond]."""
        sh1, sc1, g1, sh2, sc2, g2 = (self.modulation + mod).to(mod.dtype).chunk(6, dim=1)
        h = tokens.modulate(self.norm1(x), sh1, sc1)
        x = x + tokens.gate(self.self_attn(h, tokens, phases), g1)
        x = x + self.cross_attn(self.norm2(x), tokens, cond)
        h = tokens.modulate(self.norm3(x), sh2, sc2)
        return x + tokens.gate(self.mlp(h), g2)
