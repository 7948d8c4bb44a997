"""Facts of the official TRELLIS.2 image-to-3D release (``microsoft/TRELLIS.2-4B``).

* :data:`MODEL_KEYS` — the eight model entries of ``pipeline.json`` (``args.models``).
* :data:`STAGES` / :data:`OFFICIAL_SAMPLER_PARAMS` — the three sampler blocks and their released
  ``params`` (Euler with a guidance interval, σ = 1e-5). These are the pipeline's defaults: a pipeline
  file's own ``params`` replace them, per-call overrides replace those.
* :data:`PIPELINE_TYPES`, :data:`DEFAULT_PIPELINE_TYPE`, :data:`MAX_NUM_TOKENS` (the 1536 cascade cap).
* :data:`RELEASE_PIPELINE_KEYS` — the ``args`` keys of the released pipeline files (a pipeline file's key
  outside them and trellis2's own is reported as unknown).
* :data:`PAPER_MODEL_CONFIGS` — each released checkpoint's ``ckpts/<x>.json`` (``{name, args}``), so a
  paper-size pipeline can be built (e.g. on the meta device) without the weights. The two ``*_1024`` flows
  share the architecture of the ``*_512`` ones (only their weights differ). :func:`release_model_configs`
  gives that layout at other sizes (the tiny pipeline's).
* :data:`TEXTURING_MODEL_KEYS` / :data:`TEXTURING_STAGES` — the models and sampler block of the release's
  ``texturing_pipeline.json`` (mesh + image → PBR textures): the shape SC-VAE encoder
  (:data:`PAPER_SHAPE_ENCODER_CONFIG`, ``ckpts/shape_enc_next_dc_f16c32_fp16``), the two texture flows and the
  texture decoder; :data:`TEXTURING_RESOLUTION` is its O-Voxel resolution.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

__all__ = [
    "MODEL_KEYS",
    "STAGES",
    "STAGE_FLOW_MODELS",
    "OFFICIAL_SAMPLER_NAMES",
    "OFFICIAL_SAMPLER_PARAMS",
    "OFFICIAL_SIGMA_MIN",
    "OFFICIAL_RUN_SEED",
    "PBR_ATTR_LAYOUT",
    "PIPELINE_TYPES",
    "DEFAULT_PIPELINE_TYPE",
    "MAX_NUM_TOKENS",
    "CASCADE_STEP",
    "RELEASE_PIPELINE_KEYS",
    "PAPER_MODEL_FILES",
    "PAPER_MODEL_CONFIGS",
    "release_model_configs",
    "paper_pipeline_args",
    "TEXTURING_MODEL_KEYS",
    "TEXTURING_STAGES",
    "TEXTURING_RESOLUTION",
    "PAPER_SHAPE_ENCODER_FILE",
    "PAPER_SHAPE_ENCODER_CONFIG",
]

MODEL_KEYS = (
    "sparse_structure_flow_model",
    "sparse_structure_decoder",
    "shape_slat_flow_model_512",
    "shape_slat_flow_model_1024",
    "shape_slat_decoder",
    "tex_slat_flow_model_512",
    "tex_slat_flow_model_1024",
    "tex_slat_decoder",
)

STAGES = ("sparse_structure", "shape_slat", "tex_slat")
"""Sampler blocks: ``pipeline.json`` keys ``<stage>_sampler``."""

STAGE_FLOW_MODELS = {
    "sparse_structure": ("sparse_structure_flow_model",),
    "shape_slat": ("shape_slat_flow_model_512", "shape_slat_flow_model_1024"),
    "tex_slat": ("tex_slat_flow_model_512", "tex_slat_flow_model_1024"),
}
"""The flow models each stage samples with (what ``lora_scale.<stage>`` scales the adapters of)."""

TEXTURING_MODEL_KEYS = (
    "shape_slat_encoder",
    "tex_slat_flow_model_512",
    "tex_slat_flow_model_1024",
    "tex_slat_decoder",
)
"""Model entries of ``texturing_pipeline.json`` (``args.models``)."""

TEXTURING_STAGES = ("tex_slat",)
"""The texturing pipeline's one sampler block."""

TEXTURING_RESOLUTION = 1024
"""O-Voxel resolution of the given mesh (the official texturing pipeline's)."""

OFFICIAL_SIGMA_MIN = 1e-5

OFFICIAL_RUN_SEED = 42
"""The official ``Trellis2ImageTo3DPipeline.run``'s default seed."""

PBR_ATTR_LAYOUT = {"base_color": slice(0, 3), "metallic": slice(3, 4), "roughness": slice(4, 5), "alpha": slice(5, 6)}
"""Channels of the official ``MeshWithVoxel.attrs`` (the material decoder's output order)."""

OFFICIAL_SAMPLER_NAMES = {
    "FlowEulerSampler": "euler",
    "FlowEulerCfgSampler": "euler",
    "FlowEulerGuidanceIntervalSampler": "euler",
}
"""Official sampler class → ``FLOW_SAMPLERS`` name (one Euler implementation covers all three)."""

OFFICIAL_SAMPLER_PARAMS: dict[str, dict[str, Any]] = {
    "sparse_structure": {"steps": 12, "guidance_strength": 7.5, "guidance_rescale": 0.7,
                         "guidance_interval": [0.6, 1.0], "rescale_t": 5.0},
    "shape_slat": {"steps": 12, "guidance_strength": 7.5, "guidance_rescale": 0.5,
                   "guidance_interval": [0.6, 1.0], "rescale_t": 3.0},
    "tex_slat": {"steps": 12, "guidance_strength": 1.0, "guidance_rescale": 0.0,
                 "guidance_interval": [0.6, 0.9], "rescale_t": 3.0},
}

RELEASE_PIPELINE_KEYS = ("models", *(f"{s}_sampler" for s in STAGES), "shape_slat_normalization",
                         "tex_slat_normalization", "image_cond_model", "rembg_model", "default_pipeline_type",
                         "low_vram")
"""The ``args`` keys of the released ``pipeline.json`` (and of ``texturing_pipeline.json``, which shares its
blocks): known to both readers, also where one does not use a key (texturing samples ``tex_slat`` only and
has no pipeline type)."""

PIPELINE_TYPES = ("512", "1024", "1024_cascade", "1536_cascade")
DEFAULT_PIPELINE_TYPE = "1024_cascade"
MAX_NUM_TOKENS = 49152
CASCADE_STEP = 128  # the 1536 cascade lowers its resolution by this much while the cap is exceeded

# Released checkpoint names (``ckpts/<name>``); the SS decoder comes from the TRELLIS v1 release.
PAPER_MODEL_FILES = {
    "sparse_structure_flow_model": "ckpts/ss_flow_img_dit_1_3B_64_bf16",
    "sparse_structure_decoder": "ckpts/ss_dec_conv3d_16l8_fp16",
    "shape_slat_flow_model_512": "ckpts/slat_flow_img2shape_dit_1_3B_512_bf16",
    "shape_slat_flow_model_1024": "ckpts/slat_flow_img2shape_dit_1_3B_1024_bf16",
    "shape_slat_decoder": "ckpts/shape_dec_next_dc_f16c32_fp16",
    "tex_slat_flow_model_512": "ckpts/slat_flow_imgshape2tex_dit_1_3B_512_bf16",
    "tex_slat_flow_model_1024": "ckpts/slat_flow_imgshape2tex_dit_1_3B_1024_bf16",
    "tex_slat_decoder": "ckpts/tex_dec_next_dc_f16c32_fp16",
}


def _flow_args(**extra: Any) -> dict[str, Any]:
    return {"model_channels": 1536, "cond_channels": 1024, "num_blocks": 30, "num_heads": 12, "mlp_ratio": 5.3334,
            "pe_mode": "rope", "share_mod": True, "initialization": "scaled", "qk_rms_norm": True,
            "qk_rms_norm_cross": True, "use_fp16": True, **extra}


_CNX = ["SparseConvNeXtBlock3d"] * 5
_SC_DEC = {"model_channels": [1024, 512, 256, 128, 64], "latent_channels": 32, "num_blocks": [4, 16, 8, 4, 0],
           "block_type": _CNX, "up_block_type": ["SparseResBlockC2S3d"] * 4,
           "block_args": [{"use_checkpoint": False}] * 3 + [{"use_checkpoint": True}] * 2, "use_fp16": True}


def release_model_configs(flow_args: Callable[..., dict[str, Any]], ss_decoder_args: Mapping[str, Any],
                          sc_decoder_args: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """The ``{name, args}`` of every :data:`MODEL_KEYS` model in the release's layout (official class names,
    resolutions and latent channels) at the given sizes: ``flow_args(resolution=, in_channels=,
    out_channels=)`` the flow DiTs' args, ``ss_decoder_args`` the SS decoder's, ``sc_decoder_args`` those the
    two SC-VAE decoders share."""
    def flow(name: str, resolution: int, in_channels: int, out_channels: int) -> dict[str, Any]:
        return {"name": name, "args": flow_args(resolution=resolution, in_channels=in_channels,
                                                out_channels=out_channels)}

    return {
        "sparse_structure_flow_model": flow("SparseStructureFlowModel", 16, 8, 8),
        "sparse_structure_decoder": {"name": "SparseStructureDecoder", "args": {
            "out_channels": 1, "latent_channels": 8, **ss_decoder_args}},
        "shape_slat_flow_model_512": flow("ElasticSLatFlowModel", 32, 32, 32),
        "shape_slat_flow_model_1024": flow("ElasticSLatFlowModel", 64, 32, 32),
        "shape_slat_decoder": {"name": "FlexiDualGridVaeDecoder", "args": {"resolution": 256, **sc_decoder_args}},
        "tex_slat_flow_model_512": flow("ElasticSLatFlowModel", 32, 64, 32),
        "tex_slat_flow_model_1024": flow("ElasticSLatFlowModel", 64, 64, 32),
        "tex_slat_decoder": {"name": "SparseUnetVaeDecoder", "args": {"out_channels": 6, "pred_subdiv": False,
                                                                      **sc_decoder_args}},
    }


PAPER_MODEL_CONFIGS: dict[str, dict[str, Any]] = release_model_configs(
    _flow_args, {"num_res_blocks": 2, "num_res_blocks_middle": 2, "channels": [512, 128, 32], "use_fp16": True},
    _SC_DEC)


PAPER_SHAPE_ENCODER_FILE = "ckpts/shape_enc_next_dc_f16c32_fp16"
PAPER_SHAPE_ENCODER_CONFIG: dict[str, Any] = {"name": "FlexiDualGridVaeEncoder", "args": {
    "model_channels": [64, 128, 256, 512, 1024], "latent_channels": 32, "num_blocks": [0, 4, 8, 16, 4],
    "block_type": _CNX, "down_block_type": ["SparseResBlockS2C3d"] * 4,
    "block_args": [{"use_checkpoint": True}] * 2 + [{"use_checkpoint": False}] * 3, "use_fp16": True}}
"""The released shape SC-VAE encoder (``ckpts/shape_enc_next_dc_f16c32_fp16.json``), used by texturing."""


def paper_pipeline_args() -> dict[str, Any]:
    """The ``args`` block of the released ``pipeline.json`` without the two normalisation blocks (whose 32
    values per vector ship with the release only): models, samplers, conditioner, background remover."""
    samplers = {f"{s}_sampler": {"name": "FlowEulerGuidanceIntervalSampler", "args": {"sigma_min": OFFICIAL_SIGMA_MIN},
                                 "params": dict(OFFICIAL_SAMPLER_PARAMS[s])} for s in STAGES}
    return {
        "models": dict(PAPER_MODEL_FILES),
        **samplers,
        "image_cond_model": {"name": "DinoV3FeatureExtractor",
                             "args": {"model_name": "facebook/dinov3-vitl16-pretrain-lvd1689m"}},  # 512 px: the default
        "rembg_model": {"name": "BiRefNet", "args": {"model_name": "briaai/RMBG-2.0"}},
        "default_pipeline_type": DEFAULT_PIPELINE_TYPE,
        "low_vram": True,
    }
