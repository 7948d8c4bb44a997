"""A complete random-weight image-to-3D pipeline in the official release layout, at CPU size (tests, demos).

:func:`make_tiny_pipeline` writes ``pipeline.json`` (official keys and sampler blocks), ``ckpts/<x>.json`` +
``ckpts/<x>.safetensors`` for the eight models (official class names and argument names, tiny sizes) and a
tiny random DINOv3 ViT (``save_pretrained``) as the conditioner; and, for mesh texturing,
``texturing_pipeline.json`` (as the release's) over the shape encoder ``ckpts/shape_slat_encoder_tiny`` and
the same texture flows, texture decoder and conditioner, with the O-Voxel ``resolution`` lowered from the
release's 1024 (``texturing_resolution``) to keep CPU runs short. :func:`make_tiny_adapted_pipeline` writes a
``pipeline.yaml`` over such a folder (``base``) with random LoRA adapters on some stages' flows. Its outputs carry no meaning; it exercises
every stage end to end.

The random weights are shaped so the stages stay small and non-degenerate (documented, not hidden):

* weights that the official init zeroes (the flows' output and AdaLN layers, the decoders' second convs)
  get small random values, so every model depends on its inputs (a fresh flow predicts exactly 0, a fresh
  SC-VAE decoder outputs constants);
* the SS decoder's last bias is set so a fraction ``ss_occupancy`` of the 64³ cells of a decoded N(0, 1)
  latent is occupied;
* each up block's subdivision bias of the shape decoder is set so a fraction ``subdivision_keep`` of the
  children is kept at every ×2 level (16× voxels over the 4 levels at the default 0.5), and its edge-flag
  biases so that half of the edges are crossed.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Union

import torch
import transformers
import yaml
from safetensors.torch import save_file
from torch import nn

from trellis2.models.adapters import add_lora, base_hash, write_adapter
from trellis2.models.finetune import check_finetune
from trellis2.models.loading import load_model
from trellis2.models.presets import preset_kwargs
from trellis2.models.weights import normal_permissions
from trellis2.pipelines.release import (MODEL_KEYS, OFFICIAL_SAMPLER_PARAMS, OFFICIAL_SIGMA_MIN, STAGE_FLOW_MODELS,
                                        STAGES, TEXTURING_MODEL_KEYS, TEXTURING_STAGES, release_model_configs)
from trellis2.pipelines.spec import TEXTURING_FILES, model_files, read_pipeline_spec
from trellis2.sparse import SparseTensor

__all__ = ["SIZES", "TINY_MODEL_CONFIGS", "TINY_SHAPE_ENCODER_CONFIG", "TINY_CONDITIONER", "pipeline_configs",
           "make_tiny_pipeline", "TINY_LORA", "make_tiny_adapted_pipeline"]

TINY_LORA = {"mode": "lora", "rank": 2, "alpha": 4, "dropout": 0.0, "targets": ["attention", "mlp"]}
"""The LoRA settings of :func:`make_tiny_adapted_pipeline`'s adapters."""

_COND = 64  # conditioner width = the flows' cond_channels
SIZES = ("tiny", "small")
"""``tiny``: the CPU test size below. ``small``: the flows, SS decoder and SC-VAE decoders at the ``small``
model presets of ``conf/model_preset`` (width 384 × 8 blocks flows, conditioned on a width-1024 ViT as the
release's DINOv3-L), the same official layout — for timing the pipeline at a size between tiny and paper."""


def _flow(**extra: Any) -> dict[str, Any]:
    return {"model_channels": 64, "cond_channels": _COND, "num_blocks": 2, "num_heads": 2, "mlp_ratio": 2.0,
            "pe_mode": "rope", "share_mod": True, "initialization": "scaled", "qk_rms_norm": True,
            "qk_rms_norm_cross": True, **extra}


_SC = {"model_channels": [64, 32, 16, 8, 8], "latent_channels": 32, "num_blocks": [1, 1, 1, 1, 0],
       "block_type": ["SparseConvNeXtBlock3d"] * 5, "up_block_type": ["SparseResBlockC2S3d"] * 4}

TINY_MODEL_CONFIGS: dict[str, dict[str, Any]] = release_model_configs(
    _flow, {"num_res_blocks": 1, "num_res_blocks_middle": 1, "channels": [32, 16, 8]}, _SC)

TINY_SHAPE_ENCODER_CONFIG = {"name": "FlexiDualGridVaeEncoder", "args": {
    "model_channels": _SC["model_channels"][::-1], "latent_channels": 32, "num_blocks": [0, 1, 1, 1, 1],
    "block_type": ["SparseConvNeXtBlock3d"] * 5, "down_block_type": ["SparseResBlockS2C3d"] * 4}}
"""The shape SC-VAE encoder of texturing (the decoder's stages mirrored, as the release's)."""

TINY_CONDITIONER = {"hidden_size": _COND, "num_hidden_layers": 2, "num_attention_heads": 2, "intermediate_size": 128,
                    "patch_size": 16, "num_register_tokens": 4, "image_size": 64}

_FLOW_PRESETS = {"sparse_structure_flow_model": "ss_flow", "shape_slat_flow_model_512": "shape_flow",
                 "shape_slat_flow_model_1024": "shape_flow", "tex_slat_flow_model_512": "material_flow",
                 "tex_slat_flow_model_1024": "material_flow"}
_FLOW_SIZE_KEYS = ("model_channels", "cond_channels", "num_blocks", "num_heads", "mlp_ratio")


def pipeline_configs(size: str = "tiny") -> tuple[dict[str, dict[str, Any]], dict[str, Any], dict[str, Any]]:
    """``(model configs by MODEL_KEYS, shape encoder config, conditioner ViT config)`` of a pipeline ``size``."""
    if size == "tiny":
        return TINY_MODEL_CONFIGS, TINY_SHAPE_ENCODER_CONFIG, TINY_CONDITIONER
    if size != "small":
        raise ValueError(f"pipeline size {size!r}: known sizes {list(SIZES)}")
    configs = {k: {"name": c["name"], "args": dict(c["args"])} for k, c in TINY_MODEL_CONFIGS.items()}
    for key, preset in _FLOW_PRESETS.items():
        small = preset_kwargs(preset, "small")
        configs[key]["args"].update({k: small[k] for k in _FLOW_SIZE_KEYS})
    ss_dec = preset_kwargs("ss_vae_decoder", "small")
    configs["sparse_structure_decoder"]["args"].update(
        {k: ss_dec[k] for k in ("channels", "num_res_blocks", "num_res_blocks_middle")})
    for key, preset in (("shape_slat_decoder", "scvae_shape_decoder"), ("tex_slat_decoder", "scvae_material_decoder")):
        dec = preset_kwargs(preset, "small")
        configs[key]["args"].update({k: dec[k] for k in ("model_channels", "num_blocks")})
    enc = preset_kwargs("scvae_encoder", "small")
    encoder = {"name": TINY_SHAPE_ENCODER_CONFIG["name"],
               "args": {**TINY_SHAPE_ENCODER_CONFIG["args"], **{k: enc[k] for k in ("model_channels", "num_blocks")}}}
    cond = configs["sparse_structure_flow_model"]["args"]["cond_channels"]
    vit = {**TINY_CONDITIONER, "hidden_size": cond, "num_attention_heads": 16, "intermediate_size": 4 * cond}
    return configs, encoder, vit


def _fill_zero_weights(model: nn.Module, gen: torch.Generator, std: float = 0.02) -> None:
    """Small random values for the weight matrices / kernels that the official init zeroes."""
    for p in model.parameters():
        if p.dim() >= 2 and not bool(p.any()):
            p.copy_(torch.randn(p.shape, generator=gen) * std)


def _randomize_flow(model: nn.Module, gen: torch.Generator, std: float = 0.02) -> None:
    _fill_zero_weights(model, gen, std)
    model.out_layer.bias.copy_(torch.randn(model.out_layer.bias.shape, generator=gen) * std)


def _calibrate_ss_decoder(dec: nn.Module, gen: torch.Generator, occupancy: float) -> None:
    z = torch.randn(1, dec.latent_channels, 16, 16, 16, generator=gen)
    logits = dec(z).flatten()
    conv = dec.out_layer[-1]
    conv.bias.sub_(torch.quantile(logits, 1.0 - occupancy))


def _calibrate_shape_decoder(dec: nn.Module, gen: torch.Generator, keep: float, num_latents: int = 40) -> None:
    cells = torch.randperm(32 ** 3, generator=gen)[:num_latents]
    coords = torch.stack([cells // 1024, (cells // 32) % 32, cells % 32], 1)
    z = SparseTensor(torch.randn(num_latents, dec.latent_channels, generator=gen),
                     torch.cat([torch.zeros(num_latents, 1, dtype=torch.int64), coords], 1).int())
    ups = [b for stage in dec.blocks for b in stage if getattr(b, "to_subdiv", None) is not None]
    for level, block in enumerate(ups):
        logits = dec(z, num_levels=level + 1).subdivision_logits[level].flatten()
        block.to_subdiv.bias.sub_(torch.quantile(logits, 1.0 - keep))
    flags = dec(z).out.feats[:, 3:6]  # the edge-flag logits: half of the edges crossed
    dec.output_layer.bias[3:6] -= flags.median(dim=0).values


def _save(model: nn.Module, config: dict, base: Path) -> None:
    base.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.contiguous() for k, v in model.state_dict().items() if not v.is_complex()}
    save_file(state, str(base.with_suffix(".safetensors")))
    normal_permissions(base.with_suffix(".safetensors"))
    base.with_suffix(".json").write_text(json.dumps(config, indent=2) + "\n")


@torch.no_grad()
def make_tiny_pipeline(out_dir: Union[str, Path], *, seed: int = 0, ss_occupancy: float = 0.0004,
                       subdivision_keep: float = 0.5, steps: int = 12, texturing_resolution: int = 64,
                       size: str = "tiny") -> Path:
    """Write the tiny random pipeline to ``out_dir`` (official layout); returns the folder.

    ``size``: ``tiny`` or ``small`` (:data:`SIZES`).
    ``steps``: sampling steps of every stage (the other sampler parameters are the official ones). The
    complex RoPE buffer of the SS flow is not stored (it is recomputed; loading is non-strict, as official).
    ``texturing_resolution``: the O-Voxel resolution of ``texturing_pipeline.json`` (a multiple of 16).
    """
    model_configs, encoder_config, vit_config = pipeline_configs(size)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    gen = torch.Generator().manual_seed(int(seed))
    models: dict[str, str] = {}
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        for key in MODEL_KEYS:
            cfg = model_configs[key]
            model = load_model(cfg).eval()
            if "flow" in key:
                _randomize_flow(model, gen)
            else:
                _fill_zero_weights(model, gen)
            if key == "sparse_structure_decoder":
                _calibrate_ss_decoder(model, gen, ss_occupancy)
            elif key == "shape_slat_decoder":
                _calibrate_shape_decoder(model, gen, subdivision_keep)
            name = f"ckpts/{key}_{size}"
            _save(model, cfg, out / name)
            models[key] = name
        vit = transformers.DINOv3ViTModel(transformers.DINOv3ViTConfig(**vit_config)).eval()
    vit.save_pretrained(str(out / "ckpts" / f"dinov3_{size}"))
    for weights in (out / "ckpts" / f"dinov3_{size}").glob("*.safetensors"):
        normal_permissions(weights)
    norm = {k: {"mean": (torch.randn(32, generator=gen) * 0.1).tolist(),
                "std": (0.75 + 0.5 * torch.rand(32, generator=gen)).tolist()} for k in ("shape", "tex")}
    args = {
        "models": models,
        **{f"{s}_sampler": {"name": "FlowEulerGuidanceIntervalSampler", "args": {"sigma_min": OFFICIAL_SIGMA_MIN},
                            "params": {**OFFICIAL_SAMPLER_PARAMS[s], "steps": int(steps)}} for s in STAGES},
        "shape_slat_normalization": norm["shape"],
        "tex_slat_normalization": norm["tex"],
        "image_cond_model": {"name": "DinoV3FeatureExtractor",
                             "args": {"model_name": f"ckpts/dinov3_{size}", "image_size": vit_config["image_size"]}},
        "rembg_model": {"name": "none", "args": {}},
        "default_pipeline_type": "1024_cascade",
        "low_vram": True,
    }
    (out / "pipeline.json").write_text(json.dumps({"name": "Trellis2ImageTo3DPipeline", "args": args}, indent=2) + "\n")
    # the shape encoder after everything else (its own generator), so the image-to-3D models stay as they were
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed) + 1)
        cfg = encoder_config
        encoder = load_model(cfg).eval()
        _fill_zero_weights(encoder, torch.Generator().manual_seed(int(seed) + 1))
        _save(encoder, cfg, out / "ckpts" / f"shape_slat_encoder_{size}")
    models["shape_slat_encoder"] = f"ckpts/shape_slat_encoder_{size}"
    tex_args = {**{k: v for k, v in args.items() if k not in ("models", "default_pipeline_type")
                   and not (k.endswith("_sampler") and k[:-len("_sampler")] not in TEXTURING_STAGES)},
                "models": {k: models[k] for k in TEXTURING_MODEL_KEYS}, "resolution": int(texturing_resolution)}
    (out / "texturing_pipeline.json").write_text(
        json.dumps({"name": "Trellis2TexturingPipeline", "args": tex_args}, indent=2) + "\n")
    return out


@torch.no_grad()
def make_tiny_adapted_pipeline(base_dir: Union[str, Path], out_dir: Union[str, Path], *,
                               stages: tuple = ("shape_slat",), seed: int = 0, std: float = 0.3) -> Path:
    """``out_dir/pipeline.yaml`` over the pipeline folder ``base_dir`` (``base``, a path relative to
    ``out_dir``: referenced, not copied) with a LoRA adapter (:data:`TINY_LORA`, A and B random with ``std``,
    the base hash recorded) on each flow model of ``stages``, in ``out_dir/adapters/<model>/``; and, when the
    base has a texturing pipeline, ``texturing_pipeline.yaml`` over it with the texture flows' adapters."""
    base_dir, out = Path(base_dir), Path(out_dir)
    spec = read_pipeline_spec(base_dir)
    lora = check_finetune(TINY_LORA)
    gen = torch.Generator().manual_seed(int(seed))
    adapters = {}
    for stage in stages:
        for key in STAGE_FLOW_MODELS[stage]:
            config, weights = model_files(spec, key)
            model = load_model(config, weights=weights, strict=False)
            digest = base_hash(model)
            keys = add_lora(model, lora, what=key)
            params = dict(model.named_parameters())
            state = {k: torch.randn(params[n].shape, generator=gen) * std for n, k in keys.items()}
            write_adapter(out / "adapters" / key, state, lora,
                          {"base_hash": digest, "stage": stage, "module": key, "weights": "random"})
            adapters[key] = {"path": f"adapters/{key}", "scale": 1.0}
    base = os.path.relpath(base_dir.resolve(), out.resolve())
    (out / "pipeline.yaml").write_text(yaml.safe_dump({"base": base, "adapters": adapters}, sort_keys=False))
    if any((base_dir / name).is_file() for name in TEXTURING_FILES):
        texturing = {k: v for k, v in adapters.items() if k in TEXTURING_MODEL_KEYS}
        (out / TEXTURING_FILES[0]).write_text(yaml.safe_dump({"base": base, "adapters": texturing}, sort_keys=False))
    return out
