"""Pipeline folders: the official layout (tiny random pipeline; the paper-size models on the meta device),
trellis2's own layout and mixes, and the errors for missing model files."""

from __future__ import annotations

import json
import logging
import os
import shutil

import pytest
import torch
import yaml
from safetensors.torch import load_file, save_file

from trellis2.models import build
from trellis2.models.conditioners import ConditionerWeightsNotFoundError
from trellis2.models.dit import SLatFlowDiT, SSFlowDiT
from trellis2.models.presets import preset_kwargs
from trellis2.models.scvae import MaterialDecoder, ShapeDecoder
from trellis2.models.ss_vae import SSVAEDecoder
from trellis2.models.weights import EXPORT_FORMAT
from trellis2.pipelines import (MODEL_KEYS, PAPER_MODEL_CONFIGS, ImageTo3DPipeline, ModelFileNotFoundError,
                                paper_pipeline_args, read_pipeline_spec)
from trellis2.pipelines.background import BiRefNetRemover, build_background_remover
from trellis2.pipelines.release import OFFICIAL_SAMPLER_PARAMS, RELEASE_PIPELINE_KEYS
from trellis2.pipelines.spec import paper_models_on_meta, read_texturing_spec, spec_from_args
from trellis2.pipelines.tiny import TINY_MODEL_CONFIGS, pipeline_configs

# official-state-dicts.json entry per model; the 1024 flows share the 512 architecture
OFFICIAL_ENTRY = {
    "sparse_structure_flow_model": "ss_flow_img_dit_1_3B_64_bf16:denoiser:SparseStructureFlowModel",
    "sparse_structure_decoder": "trellis_v1_ss_vae_conv3d_16l8_fp16:decoder:SparseStructureDecoder",
    "shape_slat_flow_model_512": "slat_flow_img2shape_dit_1_3B_512_bf16:denoiser:ElasticSLatFlowModel",
    "shape_slat_flow_model_1024": "slat_flow_img2shape_dit_1_3B_512_bf16:denoiser:ElasticSLatFlowModel",
    "shape_slat_decoder": "shape_vae_next_dc_f16c32_fp16:decoder:FlexiDualGridVaeDecoder",
    "tex_slat_flow_model_512": "slat_flow_imgshape2tex_dit_1_3B_512_bf16:denoiser:ElasticSLatFlowModel",
    "tex_slat_flow_model_1024": "slat_flow_imgshape2tex_dit_1_3B_512_bf16:denoiser:ElasticSLatFlowModel",
    "tex_slat_decoder": "tex_vae_next_dc_f16c32_fp16:decoder:SparseUnetVaeDecoder",
}


def test_paper_size_pipeline_on_meta_has_the_official_parameter_counts(design_dir):
    official = json.loads((design_dir / "official-state-dicts.json").read_text())
    spec = spec_from_args(paper_pipeline_args(), source="paper")
    assert spec.default_pipeline_type == "1024_cascade" and spec.low_vram
    assert spec.samplers["sparse_structure"].params == OFFICIAL_SAMPLER_PARAMS["sparse_structure"]
    assert spec.conditioner_spec() == {"name": "dinov3", "model": "facebook/dinov3-vitl16-pretrain-lvd1689m"}
    assert spec.remover_spec() == {"name": "birefnet", "model": "briaai/RMBG-2.0"}
    models = paper_models_on_meta(PAPER_MODEL_CONFIGS)
    assert set(models) == set(MODEL_KEYS)
    total = 0
    for key, model in models.items():
        n = sum(p.numel() for p in model.parameters())
        total += n
        print(f"{key}: {n:,} parameters")
        assert next(model.parameters()).device.type == "meta"
        assert n == official[OFFICIAL_ENTRY[key]]["num_params"], key
        theirs = official[OFFICIAL_ENTRY[key]]["state_dict"]
        ours = {k: list(v.shape) for k, v in model.state_dict().items()}
        assert set(ours) == set(theirs), key
    print(f"total: {total:,} parameters")


def test_small_pipeline_models_are_the_small_presets_and_fit_together():
    configs, encoder, vit = pipeline_configs("small")
    models = paper_models_on_meta(configs)
    flow = preset_kwargs("shape_flow", "small")
    for key in ("sparse_structure_flow_model", "shape_slat_flow_model_512", "tex_slat_flow_model_1024"):
        args = configs[key]["args"]
        assert (args["model_channels"], args["num_blocks"]) == (flow["model_channels"], flow["num_blocks"]), key
        assert args["cond_channels"] == vit["hidden_size"], key  # the conditioner feeds every flow
    assert configs["shape_slat_decoder"]["args"]["model_channels"] == preset_kwargs("scvae_shape_decoder",
                                                                                     "small")["model_channels"]
    assert encoder["args"]["model_channels"] == preset_kwargs("scvae_encoder", "small")["model_channels"]
    counts = {k: sum(p.numel() for p in m.parameters()) for k, m in models.items()}
    tiny = {k: sum(p.numel() for p in m.parameters()) for k, m in paper_models_on_meta(TINY_MODEL_CONFIGS).items()}
    assert all(counts[k] > 4 * tiny[k] for k in MODEL_KEYS), (counts, tiny)
    with pytest.raises(ValueError, match="known sizes"):
        pipeline_configs("medium")


def test_tiny_official_layout_loads(tiny_pipeline_dir, tiny_pipeline):
    cfg = json.loads((tiny_pipeline_dir / "pipeline.json").read_text())
    assert cfg["name"] == "Trellis2ImageTo3DPipeline" and set(cfg["args"]["models"]) == set(MODEL_KEYS)
    classes = {"sparse_structure_flow_model": SSFlowDiT, "sparse_structure_decoder": SSVAEDecoder,
               "shape_slat_decoder": ShapeDecoder, "tex_slat_decoder": MaterialDecoder}
    for key in MODEL_KEYS:
        model = tiny_pipeline.models[key]
        assert isinstance(model, classes.get(key, SLatFlowDiT)), key
        base = tiny_pipeline_dir / cfg["args"]["models"][key]
        assert json.loads(base.with_suffix(".json").read_text())["name"] == TINY_MODEL_CONFIGS[key]["name"]
        saved = load_file(str(base.with_suffix(".safetensors")))
        own = model.state_dict()
        assert all(torch.equal(own[k], v) for k, v in saved.items()), key
    assert tiny_pipeline.samplers["shape_slat"].name == "euler"
    assert tiny_pipeline.samplers["shape_slat"].params["guidance_rescale"] == 0.5
    assert tiny_pipeline.conditioner.num_tokens() == 1 + 4 + (64 // 16) ** 2
    # the two 512/1024 flows are distinct checkpoints
    a = tiny_pipeline.models["shape_slat_flow_model_512"].out_layer.weight
    b = tiny_pipeline.models["shape_slat_flow_model_1024"].out_layer.weight
    assert not torch.equal(a, b)


def test_tiny_pipeline_files_get_the_umask_mode(tiny_pipeline_dir):
    umask = os.umask(0)
    os.umask(umask)
    weights = sorted(tiny_pipeline_dir.rglob("*.safetensors"))
    assert len(weights) >= len(MODEL_KEYS)
    for path in [*weights, *tiny_pipeline_dir.rglob("*.json")]:  # safetensors itself writes owner-only 0600 files
        assert path.stat().st_mode & 0o777 == 0o666 & ~umask, (path, oct(path.stat().st_mode))


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def _warnings(caplog):
    return [r.getMessage() for r in caplog.records
            if r.levelno == logging.WARNING and r.name == "trellis2.pipelines.spec"]


def test_unknown_pipeline_keys_warn_naming_the_closest_known_one(tiny_pipeline_dir, tmp_path, caplog):
    assert set(paper_pipeline_args()) <= set(RELEASE_PIPELINE_KEYS)
    root = tmp_path / "typos"
    root.mkdir()
    args = json.loads((tiny_pipeline_dir / "pipeline.json").read_text())["args"]
    args["shape_slat_samplr"] = args.pop("shape_slat_sampler") | {"params": {"steps": 1}}
    args["defualt_pipeline_type"] = args.pop("default_pipeline_type")
    args["tex_slat_sampler"]["parmas"] = args["tex_slat_sampler"].pop("params")
    (root / "pipeline.json").write_text(json.dumps({"name": "Trellis2ImageTo3DPipeline", "args": args}))
    with caplog.at_level(logging.WARNING, logger="trellis2.pipelines.spec"):
        spec = read_pipeline_spec(root)
    assert spec.samplers["shape_slat"].params["steps"] == OFFICIAL_SAMPLER_PARAMS["shape_slat"]["steps"]  # ignored
    found = _warnings(caplog)
    assert len(found) == 3, found
    for key, close in (("shape_slat_samplr", "shape_slat_sampler"), ("defualt_pipeline_type", "default_pipeline_type"),
                       ("parmas", "params")):
        assert any(f"unknown key {key!r}" in m and f"did you mean {close!r}" in m and "pipeline.json" in m
                   for m in found), (key, found)


def test_release_keys_a_pipeline_does_not_use_are_known(tiny_pipeline_dir, tmp_path, caplog):
    root = _copy(tiny_pipeline_dir, tmp_path / "release")
    full = json.loads((root / "pipeline.json").read_text())["args"]
    tex = json.loads((root / "texturing_pipeline.json").read_text())
    # the release's blocks that texturing does not use: the pipeline type and the two other samplers
    unused = ("default_pipeline_type", "sparse_structure_sampler", "shape_slat_sampler")
    tex["args"].update({k: full[k] for k in unused})
    (root / "texturing_pipeline.json").write_text(json.dumps(tex))
    (root / "pipeline.yaml").write_text(yaml.safe_dump({"name": "Trellis2ImageTo3DPipeline", **full}))
    with caplog.at_level(logging.WARNING, logger="trellis2.pipelines.spec"):
        read_pipeline_spec(tiny_pipeline_dir)
        read_texturing_spec(tiny_pipeline_dir)
        read_texturing_spec(root)
        assert read_pipeline_spec(root).source.endswith("pipeline.yaml")  # args at the top level, with a name
    assert _warnings(caplog) == []


def test_own_layout_and_mixes(tiny_pipeline_dir, tmp_path):
    root = _copy(tiny_pipeline_dir, tmp_path / "own")
    args = json.loads((root / "pipeline.json").read_text())["args"]
    (root / "pipeline.json").unlink()
    # a trellis2 export (tools/export_weights.py format) replaces the official SS flow checkpoint
    torch.manual_seed(1)
    flow = build("ss_flow", preset="tiny", cond_channels=64, mlp_ratio=2.0)
    (root / "exports").mkdir()
    save_file({k: v for k, v in flow.state_dict().items() if not v.is_complex()}, str(root / "exports/ss_flow.safetensors"))
    kwargs = {"resolution": 16, "in_channels": 8, "out_channels": 8, "model_channels": 64, "cond_channels": 64,
              "num_blocks": 2, "num_heads": 2, "mlp_ratio": 2.0}
    (root / "exports/ss_flow.json").write_text(json.dumps({"format": EXPORT_FORMAT, "model": {"name": "ss_flow", **kwargs},
                                                            "weights": "ema", "global_step": 0, "source": "x.ckpt"}))
    args["models"]["sparse_structure_flow_model"] = "exports/ss_flow"
    args["shape_slat_sampler"] = {"name": "heun", "params": {"steps": 3}}  # own sampler names
    args["rembg_model"] = {"name": "none"}
    (root / "pipeline.yaml").write_text(yaml.safe_dump(args))
    spec = read_pipeline_spec(root)
    assert spec.source.endswith("pipeline.yaml")
    assert spec.samplers["shape_slat"].name == "heun" and spec.samplers["shape_slat"].params["steps"] == 3
    assert spec.samplers["shape_slat"].params["guidance_strength"] == 7.5  # official default filled in
    pipe = ImageTo3DPipeline.from_spec(spec)
    loaded = pipe.models["sparse_structure_flow_model"]
    assert torch.equal(loaded.out_layer.weight, flow.out_layer.weight)
    assert torch.equal(pipe.models["tex_slat_decoder"].output_layer.weight,
                       load_file(str(root / args["models"]["tex_slat_decoder"]) + ".safetensors")["output_layer.weight"])


def test_repo_prefixed_entry_falls_back_to_ckpts(tiny_pipeline_dir, tmp_path):
    root = _copy(tiny_pipeline_dir, tmp_path / "prefixed")
    cfg = json.loads((root / "pipeline.json").read_text())
    name = cfg["args"]["models"]["sparse_structure_decoder"].split("/")[-1]
    cfg["args"]["models"]["sparse_structure_decoder"] = f"microsoft/TRELLIS-image-large/ckpts/{name}"
    (root / "pipeline.json").write_text(json.dumps(cfg))
    spec = read_pipeline_spec(root)
    assert spec.model_path("sparse_structure_decoder") == root / "ckpts" / name


def test_missing_model_file_names_the_file(tiny_pipeline_dir, tmp_path):
    root = _copy(tiny_pipeline_dir, tmp_path / "missing")
    cfg = json.loads((root / "pipeline.json").read_text())
    weights = root / (cfg["args"]["models"]["tex_slat_decoder"] + ".safetensors")
    weights.unlink()
    with pytest.raises(ModelFileNotFoundError, match="tex_slat_decoder") as err:
        ImageTo3DPipeline.from_pretrained(root)
    assert str(weights) in str(err.value) and "put the checkpoint" in str(err.value)


def test_missing_dinov3_and_rmbg_weights_are_clear_errors(tiny_pipeline_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty_cache"))
    root = _copy(tiny_pipeline_dir, tmp_path / "gated")
    cfg = json.loads((root / "pipeline.json").read_text())
    cfg["args"]["image_cond_model"]["args"]["model_name"] = "facebook/dinov3-vitl16-pretrain-lvd1689m"
    (root / "pipeline.json").write_text(json.dumps(cfg))
    with pytest.raises(ConditionerWeightsNotFoundError, match="dinov3-vitl16") as err:
        ImageTo3DPipeline.from_pretrained(root)
    assert "models--facebook--dinov3-vitl16-pretrain-lvd1689m" in str(err.value)
    with pytest.raises(ModelFileNotFoundError, match="RMBG-2.0") as err:
        build_background_remover({"name": "birefnet", "model": "briaai/RMBG-2.0"})
    assert "config.json" in str(err.value) and "gated" in str(err.value)
    with pytest.raises(ModelFileNotFoundError, match=str(tmp_path / "rmbg")):
        BiRefNetRemover(str(tmp_path / "rmbg"))


def test_tiny_pipeline_under_the_release_file_names_loads(tiny_pipeline_dir, tmp_path):
    """The released pipeline.json's own paths (the SS decoder with its TRELLIS v1 repo prefix) resolve."""
    from trellis2.pipelines.release import PAPER_MODEL_FILES

    root = _copy(tiny_pipeline_dir, tmp_path / "release_names")
    cfg = json.loads((root / "pipeline.json").read_text())
    for key, ours in cfg["args"]["models"].items():
        release = PAPER_MODEL_FILES[key]
        for suffix in (".json", ".safetensors"):
            (root / (ours + suffix)).rename(root / (release + suffix))
        cfg["args"]["models"][key] = release
    cfg["args"]["models"]["sparse_structure_decoder"] = "microsoft/TRELLIS-image-large/ckpts/ss_dec_conv3d_16l8_fp16"
    (root / "pipeline.json").write_text(json.dumps(cfg))
    pipe = ImageTo3DPipeline.from_pretrained(root)
    for key in MODEL_KEYS:
        saved = load_file(str(root / (PAPER_MODEL_FILES[key] + ".safetensors")))
        own = pipe.models[key].state_dict()
        assert all(torch.equal(own[k], v) for k, v in saved.items()), key
