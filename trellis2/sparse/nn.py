"""Sparse ``torch.nn`` modules operating on :class:`~trellis2.sparse.tensor.SparseTensor`.

- :class:`SubMConv3d` — submanifold 3D convolution; computes exactly
  ``F.conv3d(dense, weight.permute(0, 4, 1, 2, 3), padding=dilation·(K//2), dilation=dilation)`` at the
  active sites, dense axes ``(x, y, z) = coords[:, 1:4]``, never mixing batch elements. Parameters
  ``weight`` (Co, kX, kY, kZ, Ci) and ``bias`` (Co) sit directly on the module (the official
  state-dict names and layout, so official checkpoints load without permutes).
- :class:`Linear`, :class:`LayerNorm` (per voxel), :class:`GroupNorm` (per sample), activations
  (:class:`SiLU`, :class:`GELU`, :class:`ReLU`, :class:`Activation`).
- :class:`SpaceToChannel`, :class:`ChannelToSpace` — module forms of :mod:`trellis2.sparse.spatial`.

The convolution backend is a registry name (``"torch"``, ``"triton"``, or a plugin), given per module
or resolved at call time from the process default / ``TRELLIS2_SPARSE_BACKEND``
(see :mod:`trellis2.sparse.backends.base`).
"""

from __future__ import annotations

import math
from typing import Callable, Optional

import torch
import torch.nn.functional as F
from torch import nn

from ..registry import SPARSE_CONV_BACKENDS
from .backends.base import get_backend
from .spatial import channel_to_space, space_to_channel
from .tensor import SparseTensor

__all__ = [
    "set_conv_backend",
    "submanifold_conv3d",
    "SubMConv3d",
    "Linear",
    "LayerNorm",
    "GroupNorm",
    "Activation",
    "SiLU",
    "GELU",
    "ReLU",
    "SpaceToChannel",
    "ChannelToSpace",
]


def submanifold_conv3d(
    x: SparseTensor,
    weight: torch.Tensor,
    bias: Optional[torch.Tensor] = None,
    dilation: int = 1,
    backend: Optional[str] = None,
) -> SparseTensor:
    """Functional submanifold convolution; ``weight`` (Co, K, K, K, Ci), K odd."""
    if not isinstance(x, SparseTensor):
        raise TypeError(f"submanifold_conv3d takes a SparseTensor, got {type(x).__name__}")
    if weight.dim() != 5 or not (weight.shape[1] == weight.shape[2] == weight.shape[3]):
        raise ValueError(f"weight must be (Co, K, K, K, Ci), got {tuple(weight.shape)}")
    nmap = x.structure.neighbor_map(weight.shape[1], dilation)
    out = get_backend(backend).submanifold_conv3d(x.feats, weight, bias, nmap)
    return x.replace(out)


def set_conv_backend(module: nn.Module, backend: Optional[str]) -> int:
    """Give every :class:`SubMConv3d` inside ``module`` the backend ``backend`` (a registry name, checked
    here; ``None``: the process default at call time). Returns the number of layers set."""
    if backend is not None:
        SPARSE_CONV_BACKENDS.get(backend)  # fail fast with the list of known names
    layers = [m for m in module.modules() if isinstance(m, SubMConv3d)]
    for layer in layers:
        layer.backend = backend
    return len(layers)


class SubMConv3d(nn.Module):
    """Submanifold 3D convolution with stride 1 (output sites = input sites).

    Args:
        in_channels, out_channels: Ci, Co.
        kernel_size: odd K (3 in the SC-VAE).
        dilation: neighbour spacing.
        bias: add a learnable bias.
        backend: registry name; ``None`` follows the process default at call time.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        dilation: int = 1,
        bias: bool = True,
        backend: Optional[str] = None,
        device=None,
        dtype=None,
    ):
        super().__init__()
        if isinstance(kernel_size, (tuple, list)):
            if len(set(kernel_size)) != 1:
                raise ValueError(f"only cubic kernels are supported, got {kernel_size}")
            kernel_size = kernel_size[0]
        if kernel_size < 1 or kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd and >= 1, got {kernel_size}")
        if dilation < 1:
            raise ValueError(f"dilation must be >= 1, got {dilation}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = int(kernel_size)
        self.dilation = int(dilation)
        self.backend = backend
        k = self.kernel_size
        factory = {"device": device, "dtype": dtype}
        self.weight = nn.Parameter(torch.empty(out_channels, k, k, k, in_channels, **factory))
        self.bias = nn.Parameter(torch.empty(out_channels, **factory)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # nn.Conv3d's init on the (Co, Ci, K, K, K) view, then stored as (Co, K, K, K, Ci).
        k = self.kernel_size
        w = torch.empty(self.out_channels, self.in_channels, k, k, k, device=self.weight.device, dtype=self.weight.dtype)
        nn.init.kaiming_uniform_(w, a=math.sqrt(5))
        with torch.no_grad():
            self.weight.copy_(w.permute(0, 2, 3, 4, 1))
            if self.bias is not None:
                fan_in = self.in_channels * k**3
                bound = 1 / math.sqrt(fan_in) if fan_in > 0 else 0
                nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.feats.dim() != 2 or x.feats.shape[1] != self.in_channels:
            raise ValueError(f"SubMConv3d expects (N, {self.in_channels}) feats, got {tuple(x.feats.shape)}")
        return submanifold_conv3d(x, self.weight, self.bias, self.dilation, self.backend)

    def extra_repr(self) -> str:
        s = f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}"
        if self.dilation != 1:
            s += f", dilation={self.dilation}"
        if self.bias is None:
            s += ", bias=False"
        if self.backend is not None:
            s += f", backend={self.backend!r}"
        return s


class Linear(nn.Linear):
    """Per-voxel ``nn.Linear`` (state-dict names ``weight``/``bias``)."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))


class LayerNorm(nn.LayerNorm):
    """Per-voxel layer norm over the channels.

    Args:
        normalized_shape: C.
        eps: as ``nn.LayerNorm`` (the SC-VAE uses 1e-6).
        elementwise_affine: learnable scale/shift.
        upcast: compute in fp32 and cast back (the official ``LayerNorm32``).
    """

    def __init__(self, normalized_shape, eps: float = 1e-5, elementwise_affine: bool = True, upcast: bool = False, **kwargs):
        super().__init__(normalized_shape, eps=eps, elementwise_affine=elementwise_affine, **kwargs)
        self.upcast = upcast

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        f = x.feats
        if self.upcast and f.dtype != torch.float32:
            w = None if self.weight is None else self.weight.float()
            b = None if self.bias is None else self.bias.float()
            out = F.layer_norm(f.float(), self.normalized_shape, w, b, self.eps).to(f.dtype)
        else:
            out = super().forward(f)
        return x.replace(out)


class GroupNorm(nn.GroupNorm):
    """Group norm with statistics per batch element and group (over that sample's voxels).

    Computed in fp32; an empty sample yields no rows and does not affect the others.
    """

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        f = x.feats
        n, c = f.shape[0], f.shape[1]
        if c != self.num_channels:
            raise ValueError(f"GroupNorm expects {self.num_channels} channels, got {c}")
        g = self.num_groups
        xf = f.float().reshape(n, g, c // g)
        counts = x.structure.counts.to(f.device)
        denom = (counts.clamp(min=1) * (c // g)).float().view(-1, 1)
        if n:
            mean = torch.segment_reduce(xf.sum(dim=2), "sum", lengths=counts, unsafe=True) / denom  # (B, G)
            centred = xf - mean.index_select(0, x.batch_index).unsqueeze(-1)
            var = torch.segment_reduce((centred * centred).sum(dim=2), "sum", lengths=counts, unsafe=True) / denom
            out = centred * torch.rsqrt(var + self.eps).index_select(0, x.batch_index).unsqueeze(-1)
        else:
            out = xf
        out = out.reshape(n, c)
        if self.affine:
            out = out * self.weight.float() + self.bias.float()
        return x.replace(out.to(f.dtype))


class Activation(nn.Module):
    """Applies ``fn`` to the features."""

    def __init__(self, fn: Callable[[torch.Tensor], torch.Tensor]):
        super().__init__()
        self.fn = fn

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(self.fn(x.feats))


class SiLU(nn.SiLU):
    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))


class GELU(nn.GELU):
    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))


class ReLU(nn.ReLU):
    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))


class SpaceToChannel(nn.Module):
    """Module form of :func:`~trellis2.sparse.spatial.space_to_channel`."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        return space_to_channel(x)


class ChannelToSpace(nn.Module):
    """Module form of :func:`~trellis2.sparse.spatial.channel_to_space`."""

    def forward(self, x: SparseTensor, child_mask=None, *, fine=None) -> SparseTensor:
        return channel_to_space(x, child_mask, fine=fine)
