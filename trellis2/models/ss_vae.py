"""Sparse-structure VAE: the dense 3D-convolution VAE of the sparse-structure (SS) stage.

It compresses a 64³ occupancy grid into an 8×16³ latent and back (official TRELLIS v1
``SparseStructureEncoder`` / ``SparseStructureDecoder``, reused frozen by TRELLIS.2; checkpoints
``ss_{enc,dec}_conv3d_16l8_fp16``). Registered in :data:`trellis2.registry.MODELS` as ``ss_vae_encoder``
and ``ss_vae_decoder``; the sizes live in the presets ``conf/model_preset/ss_vae_{encoder,decoder}/``
(``paper``: 59,298,192 + 73,671,201 parameters; ``small``; ``tiny`` for CPUs), built with
:func:`trellis2.models.build`.

Layout (tensors NCDHW = (B, C, X, Y, Z)), with the official parameter names:

* encoder: ``input_layer`` Conv3d(in → channels[0], 3); ``blocks``: per level ``num_res_blocks``
  :class:`ResBlock3d` then, between levels, a :class:`Downsample3d` (Conv3d k2 s2 to the next width);
  ``middle_block`` (``num_res_blocks_middle`` ResBlocks); ``out_layer`` = channel LayerNorm, SiLU,
  Conv3d(→ 2·latent, 3) giving mean and log-variance;
* decoder (mirror): ``input_layer`` Conv3d(latent → channels[0], 3); ``middle_block``; ``blocks``: per
  level ResBlocks then, between levels, an :class:`Upsample3d` (Conv3d to 8× the next width, then
  :func:`pixel_shuffle_3d`); ``out_layer`` = LayerNorm, SiLU, Conv3d(→ out, 3) giving occupancy
  logits (occupied = ``logit > 0``).

ResBlock: ``x + conv2(SiLU(LN(conv1(SiLU(LN(x))))))`` with ``conv2`` zero-initialised. The channel
LayerNorms (eps 1e-5, affine) compute in fp32. Activations are kept channels-last (NDHWC storage, the
same NCDHW shapes): oneDNN's 3D convolutions are several times faster on CPUs in that layout. The official ``use_fp16`` flag (fp16 weights in the
blocks) has no counterpart here: parameters stay fp32 and reduced precision comes from the trainer's
autocast preset.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from trellis2.models.norms import LayerNorm32
from trellis2.registry import MODELS, OFFICIAL_MODELS

__all__ = [
    "ChannelLayerNorm3d",
    "ResBlock3d",
    "Downsample3d",
    "Upsample3d",
    "pixel_shuffle_3d",
    "SSEncoderOutput",
    "SSVAEEncoder",
    "SSVAEDecoder",
    "build_official_encoder",
    "build_official_decoder",
]


def pixel_shuffle_3d(x: torch.Tensor, scale: int) -> torch.Tensor:
    """(B, C·s³, X, Y, Z) → (B, C, s·X, s·Y, s·Z); channel ``c·s³ + i·s² + j·s + k`` becomes the
    sub-voxel (i, j, k) of output channel c (the official channel-first order)."""
    b, c, nx, ny, nz = x.shape
    s = int(scale)
    if c % (s**3):
        raise ValueError(f"pixel_shuffle_3d: {c} channels are not divisible by scale³ = {s**3}")
    out = x.reshape(b, c // s**3, s, s, s, nx, ny, nz)
    out = out.permute(0, 1, 5, 2, 6, 3, 7, 4)
    return out.reshape(b, c // s**3, nx * s, ny * s, nz * s)


def _channels_last(x: torch.Tensor) -> torch.Tensor:
    # NDHWC storage: several times faster 3D convolutions on CPUs (oneDNN), and the layout GPUs prefer
    return x.contiguous(memory_format=torch.channels_last_3d)


class ChannelLayerNorm3d(LayerNorm32):
    """LayerNorm over the channel axis of an NCDHW tensor, computed in fp32, returned in the input dtype."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x.permute(0, 2, 3, 4, 1)).permute(0, 4, 1, 2, 3)


class ResBlock3d(nn.Module):
    """``x + conv2(SiLU(norm2(conv1(SiLU(norm1(x))))))``; ``conv2`` starts at zero (identity block)."""

    def __init__(self, channels: int):
        super().__init__()
        self.norm1 = ChannelLayerNorm3d(channels)
        self.norm2 = ChannelLayerNorm3d(channels)
        self.conv1 = nn.Conv3d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv3d(channels, channels, 3, padding=1)
        nn.init.zeros_(self.conv2.weight)
        nn.init.zeros_(self.conv2.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(F.silu(self.norm2(h)))
        return h + x


class Downsample3d(nn.Module):
    """×2 down: Conv3d(k 2, stride 2)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Conv3d(in_channels, out_channels, 2, stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class Upsample3d(nn.Module):
    """×2 up: Conv3d(in → 8·out, 3) then :func:`pixel_shuffle_3d`."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Conv3d(in_channels, out_channels * 8, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _channels_last(pixel_shuffle_3d(self.conv(x), 2))


def _run(block: nn.Module, x: torch.Tensor, use_checkpoint: bool) -> torch.Tensor:
    if use_checkpoint and torch.is_grad_enabled() and isinstance(block, ResBlock3d):
        return checkpoint(block, x, use_reentrant=False)
    return block(x)


def _check_sizes(channels: Sequence[int], num_res_blocks: int, num_res_blocks_middle: int) -> list[int]:
    channels = [int(c) for c in channels]
    if not channels or any(c <= 0 for c in channels):
        raise ValueError(f"channels must be a non-empty list of positive widths, got {channels}")
    if int(num_res_blocks) < 0 or int(num_res_blocks_middle) < 0:
        raise ValueError(f"num_res_blocks ({num_res_blocks}) and num_res_blocks_middle "
                         f"({num_res_blocks_middle}) must be ≥ 0")
    return channels


class SSEncoderOutput(NamedTuple):
    """``latent`` (the posterior sample when asked, else the mean), ``mean`` and ``logvar``, each
    (B, latent_channels, X/f, Y/f, Z/f) with f = :attr:`SSVAEEncoder.downsample_factor`."""

    latent: torch.Tensor
    mean: torch.Tensor
    logvar: torch.Tensor


@MODELS.register("ss_vae_encoder")
class SSVAEEncoder(nn.Module):
    """Dense occupancy (B, in_channels, R, R, R) → posterior over (B, latent, R/f, R/f, R/f).

    Args:
        in_channels: input channels (1: occupancy).
        latent_channels: latent width (paper: 8).
        channels: width per level, fine → coarse (paper: 32, 128, 512); f = 2^(levels − 1).
        num_res_blocks: ResBlocks per level (paper: 2).
        num_res_blocks_middle: ResBlocks after the last level (paper: 2).
        use_checkpoint: gradient checkpointing of every ResBlock.
    """

    def __init__(self, in_channels: int, latent_channels: int, channels: Sequence[int], num_res_blocks: int,
                 num_res_blocks_middle: int, use_checkpoint: bool = False):
        super().__init__()
        channels = _check_sizes(channels, num_res_blocks, num_res_blocks_middle)
        self.in_channels = int(in_channels)
        self.latent_channels = int(latent_channels)
        self.channels = channels
        self.use_checkpoint = bool(use_checkpoint)
        self.input_layer = nn.Conv3d(self.in_channels, channels[0], 3, padding=1)
        self.blocks = nn.ModuleList()
        for i, c in enumerate(channels):
            self.blocks.extend(ResBlock3d(c) for _ in range(int(num_res_blocks)))
            if i < len(channels) - 1:
                self.blocks.append(Downsample3d(c, channels[i + 1]))
        self.middle_block = nn.Sequential(*(ResBlock3d(channels[-1]) for _ in range(int(num_res_blocks_middle))))
        self.out_layer = nn.Sequential(
            ChannelLayerNorm3d(channels[-1]), nn.SiLU(), nn.Conv3d(channels[-1], 2 * self.latent_channels, 3, padding=1)
        )

    @property
    def downsample_factor(self) -> int:
        return 2 ** (len(self.channels) - 1)

    def set_grad_checkpointing(self, enabled: bool) -> None:
        self.use_checkpoint = bool(enabled)

    def forward(self, x: torch.Tensor, sample_posterior: bool = False,
                generator: Optional[torch.Generator] = None) -> SSEncoderOutput:
        """Encode ``x``; ``sample_posterior`` draws ``mean + exp(logvar / 2)·ε`` (with ``generator``)."""
        if x.dim() != 5 or x.shape[1] != self.in_channels:
            raise ValueError(f"the SS encoder takes (B, {self.in_channels}, X, Y, Z), got {tuple(x.shape)}")
        f = self.downsample_factor
        if any(s % f for s in x.shape[2:]):
            raise ValueError(f"the SS encoder needs grid sizes divisible by {f}, got {tuple(x.shape[2:])}")
        h = self.input_layer(_channels_last(x.to(self.input_layer.weight.dtype)))
        for block in self.blocks:
            h = _run(block, h, self.use_checkpoint)
        for block in self.middle_block:
            h = _run(block, h, self.use_checkpoint)
        mean, logvar = (t.contiguous() for t in self.out_layer(h).float().chunk(2, dim=1))
        if sample_posterior:
            noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
            latent = mean + torch.exp(0.5 * logvar) * noise
        else:
            latent = mean
        return SSEncoderOutput(latent, mean, logvar)


@MODELS.register("ss_vae_decoder")
class SSVAEDecoder(nn.Module):
    """Latent (B, latent, r, r, r) → occupancy logits (B, out_channels, f·r, f·r, f·r).

    Args:
        out_channels: output channels (1: occupancy logits).
        latent_channels: latent width (paper: 8).
        channels: width per level, coarse → fine (paper: 512, 128, 32).
        num_res_blocks: ResBlocks per level (paper: 2).
        num_res_blocks_middle: ResBlocks before the first level (paper: 2).
        use_checkpoint: gradient checkpointing of every ResBlock.
    """

    def __init__(self, out_channels: int, latent_channels: int, channels: Sequence[int], num_res_blocks: int,
                 num_res_blocks_middle: int, use_checkpoint: bool = False):
        super().__init__()
        channels = _check_sizes(channels, num_res_blocks, num_res_blocks_middle)
        self.out_channels = int(out_channels)
        self.latent_channels = int(latent_channels)
        self.channels = channels
        self.use_checkpoint = bool(use_checkpoint)
        self.input_layer = nn.Conv3d(self.latent_channels, channels[0], 3, padding=1)
        self.middle_block = nn.Sequential(*(ResBlock3d(channels[0]) for _ in range(int(num_res_blocks_middle))))
        self.blocks = nn.ModuleList()
        for i, c in enumerate(channels):
            self.blocks.extend(ResBlock3d(c) for _ in range(int(num_res_blocks)))
            if i < len(channels) - 1:
                self.blocks.append(Upsample3d(c, channels[i + 1]))
        self.out_layer = nn.Sequential(
            ChannelLayerNorm3d(channels[-1]), nn.SiLU(), nn.Conv3d(channels[-1], self.out_channels, 3, padding=1)
        )

    @property
    def upsample_factor(self) -> int:
        return 2 ** (len(self.channels) - 1)

    def set_grad_checkpointing(self, enabled: bool) -> None:
        self.use_checkpoint = bool(enabled)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        if z.dim() != 5 or z.shape[1] != self.latent_channels:
            raise ValueError(f"the SS decoder takes (B, {self.latent_channels}, X, Y, Z), got {tuple(z.shape)}")
        h = self.input_layer(_channels_last(z.to(self.input_layer.weight.dtype)))
        for block in self.middle_block:
            h = _run(block, h, self.use_checkpoint)
        for block in self.blocks:
            h = _run(block, h, self.use_checkpoint)
        return self.out_layer(h).float().contiguous()


# --------------------------------------------------------------------------------------------------
# official checkpoint configurations → our modules


def _official_sizes(cls_name: str, args: dict, io_key: str) -> dict:
    """Constructor kwargs from official ``SparseStructure{Encoder,Decoder}`` args (unknown keys refused)."""
    known = {io_key, "latent_channels", "num_res_blocks", "channels", "num_res_blocks_middle", "norm_type", "use_fp16"}
    unknown = sorted(set(args) - known)
    if unknown:
        raise ValueError(f"{cls_name}: unsupported official args {unknown}; known: {sorted(known)}")
    missing = sorted({io_key, "latent_channels", "num_res_blocks", "channels"} - set(args))
    if missing:
        raise ValueError(f"{cls_name}: official args lack {missing}")
    norm = args.get("norm_type", "layer")  # the official class default
    if norm != "layer":
        raise ValueError(f"{cls_name}: norm_type {norm!r} is not supported (the released checkpoints use 'layer')")
    return {
        io_key: int(args[io_key]),
        "latent_channels": int(args["latent_channels"]),
        "channels": [int(c) for c in args["channels"]],
        "num_res_blocks": int(args["num_res_blocks"]),
        "num_res_blocks_middle": int(args.get("num_res_blocks_middle", 2)),  # the official class default
    }


@OFFICIAL_MODELS.register("SparseStructureEncoder")
def build_official_encoder(args: dict) -> SSVAEEncoder:
    """:class:`SSVAEEncoder` for the official ``SparseStructureEncoder`` args (``use_fp16`` ignored)."""
    return SSVAEEncoder(**_official_sizes("SparseStructureEncoder", dict(args), "in_channels"))


@OFFICIAL_MODELS.register("SparseStructureDecoder")
def build_official_decoder(args: dict) -> SSVAEDecoder:
    """:class:`SSVAEDecoder` for the official ``SparseStructureDecoder`` args (``use_fp16`` ignored)."""
    return SSVAEDecoder(**_official_sizes("SparseStructureDecoder", dict(args), "out_channels"))
