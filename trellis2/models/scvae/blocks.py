"""Building blocks of the SC-VAE (paper Table 6; official ``sparse_unet_vae.py``).

Parameter names and shapes match the official modules one-to-one (``norm``/``conv``/``mlp.0``/``mlp.2``
for the ConvNeXt block; ``norm1``/``conv1``/``conv2``/``to_subdiv`` for the resampling blocks), so the
released checkpoints load without renaming. ``norm2`` has no affine parameters and hence no entries.

The resampling blocks never look anything up behind the caller's back: a down block coarsens its input
structure (``SparseStructure.coarsen``, memoised on the structure value), an up block is told where the
children go by an explicit ``target`` — a fine :class:`~trellis2.sparse.SparseStructure` (teacher
forcing: exact rows and order of the encoder's input), an (M, 8) bool child mask, or a
:class:`~trellis2.sparse.Subdivision` — or else uses its own predicted logits ``> 0``.
"""

from __future__ import annotations

from typing import Optional, Union

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from ... import sparse as sp
from ..norms import LayerNorm32

__all__ = [
    "fp32_linear",
    "torso_dtype",
    "SparseConvNeXtBlock3d",
    "SparseResBlockS2C3d",
    "SparseResBlockC2S3d",
    "UpTarget",
]

#: What an up block may be told about the fine level: the exact fine structure, a child mask or a
#: ready refinement of the coarse structure.
UpTarget = Union[sp.SparseStructure, torch.Tensor, sp.Subdivision]


def fp32_linear(layer: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """``layer(x)`` in fp32 with autocast off: the official I/O layers (input, latent, output) stay fp32
    while the blocks run in reduced precision."""
    with torch.autocast(x.device.type, enabled=False):
        bias = None if layer.bias is None else layer.bias.float()
        return F.linear(x.float(), layer.weight.float(), bias)


def torso_dtype(device: torch.device, default: torch.dtype = torch.float32) -> torch.dtype:
    """The dtype the blocks run in: the autocast dtype when autocast is on for ``device`` (the official
    fp16 torso), else ``default``."""
    if torch.is_autocast_enabled(device.type):
        return torch.get_autocast_dtype(device.type)
    return default


def _maybe_checkpoint(enabled: bool, fn, *args):
    if enabled and torch.is_grad_enabled():
        return checkpoint(fn, *args, use_reentrant=False)
    return fn(*args)


class SparseConvNeXtBlock3d(nn.Module):
    """``x + MLP(LN(SubMConv3d(x)))`` with MLP = Linear(C → rC), SiLU, Linear(rC → C).

    The convolution is a full (not depthwise) 3×3×3 submanifold conv, as in the official code.
    """

    def __init__(self, channels: int, mlp_ratio: float = 4.0, use_checkpoint: bool = False):
        super().__init__()
        self.channels = channels
        self.use_checkpoint = use_checkpoint
        hidden = int(channels * mlp_ratio)
        self.norm = LayerNorm32(channels, elementwise_affine=True, eps=1e-6)
        self.conv = sp.SubMConv3d(channels, channels, 3)
        self.mlp = nn.Sequential(nn.Linear(channels, hidden), nn.SiLU(), nn.Linear(hidden, channels))

    def _forward(self, x: sp.SparseTensor) -> sp.SparseTensor:
        h = self.conv(x)
        return x.replace(x.feats + self.mlp(self.norm(h.feats)))

    def forward(self, x: sp.SparseTensor) -> sp.SparseTensor:
        return _maybe_checkpoint(self.use_checkpoint, self._forward, x)


class SparseResBlockS2C3d(nn.Module):
    """Residual ×2 down block (fine → coarse) by space→channel.

    ``h = S2C(conv1(SiLU(norm1(x))))`` (Ci → Co/8 channels at the fine level, packed to Co),
    ``h = conv2(SiLU(norm2(h)))`` (zero-initialised), plus the ``avg_groups`` shortcut: every output
    channel is the mean of ``8·Ci/Co`` consecutive packed channels of one child (missing children are 0).
    """

    def __init__(self, in_channels: int, out_channels: int, use_checkpoint: bool = False):
        super().__init__()
        if out_channels % 8:
            raise ValueError(f"S2C block: out_channels must be divisible by 8, got {out_channels}")
        if (8 * in_channels) % out_channels:
            raise ValueError(f"S2C block: 8·in_channels ({8 * in_channels}) must be a multiple of out_channels ({out_channels})")
        group = 8 * in_channels // out_channels
        if in_channels % group:
            raise ValueError(
                f"S2C block: the averaged channel groups ({group} channels) must not straddle children "
                f"(in_channels={in_channels}, out_channels={out_channels})"
            )
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.use_checkpoint = use_checkpoint
        self.norm1 = LayerNorm32(in_channels, elementwise_affine=True, eps=1e-6)
        self.conv1 = sp.SubMConv3d(in_channels, out_channels // 8, 3)
        self.norm2 = LayerNorm32(out_channels, elementwise_affine=False, eps=1e-6)
        self.conv2 = sp.SubMConv3d(out_channels, out_channels, 3)
        nn.init.zeros_(self.conv2.weight)
        nn.init.zeros_(self.conv2.bias)

    def shortcut(self, x: sp.SparseTensor) -> sp.SparseTensor:
        """``avg_groups(S2C(x))``, computed as ``S2C(avg_groups(x))`` (same values: groups stay in one child)."""
        group = 8 * self.in_channels // self.out_channels
        return sp.space_to_channel(sp.avg_groups(x, self.in_channels // group))

    def _forward(self, x: sp.SparseTensor) -> sp.SparseTensor:
        h = self.conv1(x.replace(F.silu(self.norm1(x.feats))))
        h = sp.space_to_channel(h)
        h = self.conv2(h.replace(F.silu(self.norm2(h.feats))))
        return h.replace(h.feats + self.shortcut(x).feats)

    def forward(self, x: sp.SparseTensor) -> sp.SparseTensor:
        return _maybe_checkpoint(self.use_checkpoint, self._forward, x)


class SparseResBlockC2S3d(nn.Module):
    """Residual ×2 up block (coarse → fine) by channel→space, with an optional subdivision head.

    ``logits = to_subdiv(x)`` (8 per voxel, one per child; only if ``predict_subdivision``),
    ``h = C2S(conv1(SiLU(norm1(x))), target)`` (Ci → 8·Co at the coarse level, unpacked to Co),
    ``h = conv2(SiLU(norm2(h)))`` (zero-initialised), plus the ``dup_groups`` shortcut: child ``k``'s
    skip is its slice ``x[k·Ci/8 : (k+1)·Ci/8]``, each channel repeated ``8·Co/Ci`` times.

    ``forward(x, target=None)`` returns ``(h, logits)``; ``logits`` is None without a head. With
    ``target=None`` the children with ``logits > 0`` are created (early pruning at inference).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        predict_subdivision: bool = True,
        use_checkpoint: bool = False,
    ):
        super().__init__()
        if in_channels % 8:
            raise ValueError(f"C2S block: in_channels must be divisible by 8, got {in_channels}")
        if out_channels % (in_channels // 8):
            raise ValueError(
                f"C2S block: out_channels ({out_channels}) must be a multiple of in_channels/8 ({in_channels // 8})"
            )
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.predict_subdivision = predict_subdivision
        self.use_checkpoint = use_checkpoint
        self.norm1 = LayerNorm32(in_channels, elementwise_affine=True, eps=1e-6)
        self.conv1 = sp.SubMConv3d(in_channels, out_channels * 8, 3)
        self.norm2 = LayerNorm32(out_channels, elementwise_affine=False, eps=1e-6)
        self.conv2 = sp.SubMConv3d(out_channels, out_channels, 3)
        nn.init.zeros_(self.conv2.weight)
        nn.init.zeros_(self.conv2.bias)
        if predict_subdivision:
            self.to_subdiv = nn.Linear(in_channels, 8)

    def subdivision_logits(self, x: sp.SparseTensor) -> Optional[torch.Tensor]:
        """(M, 8) child logits in fp32, or None for a block without a subdivision head.

        Computed in fp32 even under autocast: the hard ``> 0`` decision must not flip on rounding.
        """
        if not self.predict_subdivision:
            return None
        return fp32_linear(self.to_subdiv, x.feats)

    def _resolve_target(self, x: sp.SparseTensor, target: Optional[UpTarget], logits: Optional[torch.Tensor]):
        if target is None:
            if logits is None:
                raise ValueError(
                    "this up block has no subdivision head (predict_subdivision=False): pass the fine "
                    "structure or a child mask as its target (e.g. a SubdivisionGuide from the shape decoder)"
                )
            return x.structure.refine(logits.detach() > 0)
        if isinstance(target, sp.SparseStructure):
            return sp.subdivision_between(x.structure, target)
        if isinstance(target, sp.Subdivision):
            return target
        if isinstance(target, torch.Tensor):
            if target.dtype != torch.bool:
                raise TypeError(f"a child-mask target must be bool (threshold logits first), got {target.dtype}")
            return x.structure.refine(target)
        raise TypeError(f"unsupported up-block target {type(target).__name__}")

    def _forward(self, x: sp.SparseTensor, target: Optional[UpTarget]):
        logits = self.subdivision_logits(x)
        sub = self._resolve_target(x, target, logits)
        h = self.conv1(x.replace(F.silu(self.norm1(x.feats))))
        h = sp.channel_to_space(h, sub)
        h = self.conv2(h.replace(F.silu(self.norm2(h.feats))))
        skip = sp.dup_groups(sp.channel_to_space(x, sub), self.out_channels)
        return h.replace(h.feats + skip.feats), logits

    def forward(self, x: sp.SparseTensor, target: Optional[UpTarget] = None):
        return _maybe_checkpoint(self.use_checkpoint, self._forward, x, target)
