"""The released TRELLIS.2 SC-VAE weights and configurations: per-network files placed, official classes built.

Our modules use the official parameter names and shapes one-to-one (``input_layer``, ``blocks.i.j.*``,
``to_latent``, ``from_latent``, ``output_layer``; submanifold conv weights (Co, kX, kY, kZ, Ci)), so an
official encoder or decoder state dict loads directly into :class:`~.encoder.SCVAEEncoder` /
:class:`~.decoder.ShapeDecoder` / :class:`~.decoder.MaterialDecoder`. The only conversion is
placement: the release ships one ``.safetensors`` file per network (e.g.
``shape_enc_next_dc_f16c32_fp16.safetensors``), while a training system holds both networks under
the prefixes ``encoder.`` and ``decoder.``. :func:`map_official_state_dict` recognises which network a
file holds by its key set and adds the prefix; weights are stored fp16 and are cast to the target
dtype on load. One network alone loads with :func:`trellis2.models.load_model`
(``load_model({"name": "scvae_encoder", "preset": "paper"}, weights=<file>)``).

The official checkpoint configurations (``{"name": <class>, "args": {...}}``) map to our classes through
:data:`trellis2.registry.OFFICIAL_MODELS` (``trellis2.models.load_model({"name": name, "args": args})``):
``FlexiDualGridVaeEncoder`` and ``SparseUnetVaeEncoder`` → :class:`~.encoder.SCVAEEncoder`,
``FlexiDualGridVaeDecoder`` → :class:`~.decoder.ShapeDecoder`, ``SparseUnetVaeDecoder`` →
:class:`~.decoder.MaterialDecoder` (``pred_subdiv: false``, the released texture decoder) or
:class:`~.decoder.SCVAEDecoder`. Per-stage ``block_args`` give the per-stage ``use_checkpoint``; the
official ``use_fp16`` has no counterpart (parameters stay fp32, precision comes from autocast).
"""

from __future__ import annotations

from typing import Mapping

import torch
from torch import nn

from ...registry import OFFICIAL_MODELS
from .decoder import MaterialDecoder, SCVAEDecoder, ShapeDecoder
from .encoder import SCVAEEncoder

__all__ = ["map_official_state_dict", "official_stage_kwargs"]


def map_official_state_dict(
    state_dict: Mapping[str, torch.Tensor], targets: Mapping[str, nn.Module]
) -> dict[str, torch.Tensor]:
    """Prefix an un-prefixed (official, per-network) state dict for the sub-module it belongs to.

    Args:
        state_dict: official encoder or decoder weights (keys like ``blocks.0.0.conv1.weight``), or a
            state dict that already carries one of the ``targets`` prefixes (returned unchanged).
        targets: ``{prefix: module}``, e.g. ``{"encoder": system.encoder, "decoder": system.decoder}``.
    Returns:
        ``{f"{prefix}.{key}": tensor}`` for the module whose state-dict keys the file matches best
        (a file is assigned only if every one of its keys exists in that module).
    Raises:
        ValueError if no target accepts every key.
    """
    keys = set(state_dict)
    if any(k.split(".", 1)[0] in targets for k in keys):
        return dict(state_dict)
    best, best_overlap = None, -1
    for prefix, module in targets.items():
        own = set(module.state_dict().keys())
        if keys <= own and len(keys) > best_overlap:
            best, best_overlap = prefix, len(keys)
    if best is None:
        details = []
        for prefix, module in targets.items():
            extra = sorted(keys - set(module.state_dict().keys()))
            details.append(f"{prefix}: {len(extra)} unknown keys (e.g. {extra[:3]})")
        raise ValueError("the weights match none of the networks: " + "; ".join(details))
    return {f"{best}.{k}": v for k, v in state_dict.items()}


# --------------------------------------------------------------------------------------------------
# official checkpoint configurations → our modules

_BLOCK = "SparseConvNeXtBlock3d"
_RESAMPLE = {"down_block_type": "SparseResBlockS2C3d", "up_block_type": "SparseResBlockC2S3d"}
_STAGE_KEYS = {"model_channels", "latent_channels", "num_blocks", "block_type", "block_args", "use_fp16"}


def official_stage_kwargs(cls_name: str, args: Mapping, resample_key: str, extra: set) -> dict:
    """Our constructor kwargs (``model_channels``, ``latent_channels``, ``num_blocks``, ``mlp_ratio``,
    ``use_checkpoint`` per stage) from official SC-VAE args, refusing what our blocks cannot express."""
    args = dict(args)
    known = _STAGE_KEYS | {resample_key} | extra
    unknown = sorted(set(args) - known)
    if unknown:
        raise ValueError(f"{cls_name}: unsupported official args {unknown}; known: {sorted(known)}")
    missing = sorted({"model_channels", "latent_channels", "num_blocks"} - set(args))
    if missing:
        raise ValueError(f"{cls_name}: official args lack {missing}")
    n = len(args["model_channels"])
    blocks = args.get("block_type", [_BLOCK] * n)
    blocks = [blocks] * n if isinstance(blocks, str) else list(blocks)
    if any(b != _BLOCK for b in blocks):
        raise ValueError(f"{cls_name}: block_type {blocks} is not supported (only {_BLOCK})")
    resample = args.get(resample_key, [_RESAMPLE[resample_key]] * (n - 1))
    resample = [resample] * (n - 1) if isinstance(resample, str) else list(resample)
    if any(b != _RESAMPLE[resample_key] for b in resample):
        raise ValueError(f"{cls_name}: {resample_key} {resample} is not supported (only {_RESAMPLE[resample_key]})")
    block_args = [dict(a or {}) for a in args.get("block_args", [{}] * n)]
    if len(block_args) != n:
        raise ValueError(f"{cls_name}: block_args needs one entry per stage ({n}), got {len(block_args)}")
    odd = sorted({k for a in block_args for k in a} - {"use_checkpoint", "mlp_ratio"})
    if odd:
        raise ValueError(f"{cls_name}: unsupported block_args keys {odd}")
    ratios = {float(a.get("mlp_ratio", 4.0)) for a in block_args}  # 4.0: the official block default
    if len(ratios) != 1:
        raise ValueError(f"{cls_name}: per-stage mlp_ratio {sorted(ratios)} is not supported (one value for all)")
    return {
        "model_channels": [int(c) for c in args["model_channels"]],
        "latent_channels": int(args["latent_channels"]),
        "num_blocks": [int(b) for b in args["num_blocks"]],
        "mlp_ratio": ratios.pop(),
        "use_checkpoint": [bool(a.get("use_checkpoint", False)) for a in block_args],
    }


@OFFICIAL_MODELS.register("FlexiDualGridVaeEncoder")
def build_official_shape_encoder(args: Mapping) -> SCVAEEncoder:
    """The shape encoder: 6 input channels (dual vertex − 0.5, flags − 0.5), fixed by the official class."""
    return SCVAEEncoder(in_channels=6, **official_stage_kwargs("FlexiDualGridVaeEncoder", args, "down_block_type", set()))


@OFFICIAL_MODELS.register("SparseUnetVaeEncoder")
def build_official_sparse_unet_encoder(args: Mapping) -> SCVAEEncoder:
    if "in_channels" not in args:
        raise ValueError("SparseUnetVaeEncoder: official args lack ['in_channels']")
    kwargs = official_stage_kwargs("SparseUnetVaeEncoder", args, "down_block_type", {"in_channels"})
    return SCVAEEncoder(in_channels=int(args["in_channels"]), **kwargs)


@OFFICIAL_MODELS.register("FlexiDualGridVaeDecoder")
def build_official_shape_decoder(args: Mapping) -> ShapeDecoder:
    if "resolution" not in args:
        raise ValueError("FlexiDualGridVaeDecoder: official args lack ['resolution']")
    kwargs = official_stage_kwargs("FlexiDualGridVaeDecoder", args, "up_block_type", {"resolution", "voxel_margin"})
    return ShapeDecoder(resolution=int(args["resolution"]), voxel_margin=float(args.get("voxel_margin", 0.5)), **kwargs)


@OFFICIAL_MODELS.register("SparseUnetVaeDecoder")
def build_official_sparse_unet_decoder(args: Mapping) -> SCVAEDecoder:
    """``pred_subdiv: false`` (the released texture decoder) → :class:`MaterialDecoder`; otherwise a
    generic :class:`SCVAEDecoder` with subdivision heads."""
    if "out_channels" not in args:
        raise ValueError("SparseUnetVaeDecoder: official args lack ['out_channels']")
    kwargs = official_stage_kwargs("SparseUnetVaeDecoder", args, "up_block_type", {"out_channels", "pred_subdiv"})
    out = int(args["out_channels"])
    if not args.get("pred_subdiv", True):  # the official class default: predict subdivisions
        return MaterialDecoder(out_channels=out, **kwargs)
    return SCVAEDecoder(out, predict_subdivision=True, **kwargs)
