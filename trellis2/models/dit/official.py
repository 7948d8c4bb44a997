"""Official TRELLIS.2 flow-model configurations -> trellis2 flow DiTs.

Registered in :data:`trellis2.registry.OFFICIAL_MODELS` for ``SparseStructureFlowModel``,
``SLatFlowModel`` and ``ElasticSLatFlowModel`` (the elastic variant only adds training-memory control,
which every :class:`~trellis2.models.dit.base.FlowDiT` has). The official ``args`` of
``ckpts/<x>.json`` map one to one; options the release never uses (``pe_mode`` other than ``rope``,
``share_mod=False``) are refused with a clear error rather than built differently.
"""

from __future__ import annotations

from typing import Any

from torch import nn

from trellis2.models.dit.slat_flow import SLatFlowDiT
from trellis2.models.dit.ss_flow import SSFlowDiT
from trellis2.registry import OFFICIAL_MODELS

__all__ = ["official_flow_kwargs"]

_COMMON = {"in_channels", "out_channels", "model_channels", "cond_channels", "num_blocks", "num_heads",
           "num_head_channels", "mlp_ratio", "pe_mode", "share_mod", "initialization", "qk_rms_norm",
           "qk_rms_norm_cross", "use_checkpoint", "use_fp16", "dtype", "resolution", "rope_freq"}


def official_flow_kwargs(cls_name: str, args: dict[str, Any], *, keep_resolution: bool) -> dict[str, Any]:
    """Constructor keyword arguments of our flow DiT for the official ``args`` of ``cls_name``."""
    unknown = sorted(set(args) - _COMMON)
    if unknown:
        raise ValueError(f"{cls_name}: unsupported official args {unknown}; known: {sorted(_COMMON)}")
    if args.get("pe_mode", "ape") != "rope":
        raise ValueError(f"{cls_name}: only pe_mode='rope' is supported (the released models), got "
                         f"{args.get('pe_mode', 'ape')!r}")
    if not args.get("share_mod", False):
        raise ValueError(f"{cls_name}: only share_mod=True (AdaLN-single, the released models) is supported")
    if tuple(args.get("rope_freq", (1.0, 10000.0))) != (1.0, 10000.0):
        raise ValueError(f"{cls_name}: only rope_freq (1.0, 10000.0) is supported, got {args['rope_freq']!r}")
    C = args["model_channels"]
    num_heads = args.get("num_heads") or C // args.get("num_head_channels", 64)
    kwargs: dict[str, Any] = dict(
        in_channels=args["in_channels"], out_channels=args["out_channels"], model_channels=C,
        cond_channels=args["cond_channels"], num_blocks=args["num_blocks"], num_heads=num_heads,
        mlp_ratio=args.get("mlp_ratio", 4.0), qk_rms_norm=bool(args.get("qk_rms_norm", False)),
        qk_rms_norm_cross=bool(args.get("qk_rms_norm_cross", False)),
        initialization=args.get("initialization", "vanilla"))
    if args.get("use_checkpoint", False):
        kwargs["checkpoint_blocks"] = args["num_blocks"]
    if keep_resolution:
        kwargs["resolution"] = args["resolution"]
    return kwargs


@OFFICIAL_MODELS.register("SparseStructureFlowModel")
def build_sparse_structure_flow(args: dict[str, Any]) -> nn.Module:
    return SSFlowDiT(**official_flow_kwargs("SparseStructureFlowModel", args, keep_resolution=True))


@OFFICIAL_MODELS.register("SLatFlowModel")
def build_slat_flow(args: dict[str, Any]) -> nn.Module:
    return SLatFlowDiT(**official_flow_kwargs("SLatFlowModel", args, keep_resolution=False))


@OFFICIAL_MODELS.register("ElasticSLatFlowModel")
def build_elastic_slat_flow(args: dict[str, Any]) -> nn.Module:
    return SLatFlowDiT(**official_flow_kwargs("ElasticSLatFlowModel", args, keep_resolution=False))
