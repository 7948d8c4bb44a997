"""The tiny generator trained end to end (trellis2.recipes.train_tiny) with minimal step counts: every
stage runs through the training entry, the pipeline folder it writes loads, and generating from a training
view gives a GLB with faces and the figures of the summary (the full-length run and its bounds are by hand:
``python tools/train_tiny_generator.py OUT``, docs/benchmarks.md)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from omegaconf import OmegaConf

from trellis2.models.weights import EXPORT_FORMAT
from trellis2.pipelines import ImageTo3DPipeline, read_pipeline_spec
from trellis2.pipelines.release import OFFICIAL_SAMPLER_PARAMS, STAGES
from trellis2.recipes.train_tiny import (COSINE_DECAY, SAMPLER_OVERRIDES, SYSTEM_OVERRIDES, TRAINING_STAGES,
                                          TinyGeneratorConfig, train_tiny_generator)

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_torch_thread")]


def test_minimal_chain_writes_a_loadable_pipeline_and_a_glb(tmp_path):
    cfg = TinyGeneratorConfig(num_assets=2, num_views=1, view_size=64, steps={s: 1 for s in TRAINING_STAGES},
                              sampler_steps=1, md_points=2000, eval_image_size=64, texture_size=64, progress=False)
    out = tmp_path / "run"
    summary = train_tiny_generator(out, cfg)

    assert json.loads((out / "summary.json").read_text())["verdicts"] == summary["verdicts"]
    stages = {"data", "conditioner", *TRAINING_STAGES, "encode", "export", "generate", "evaluate"}
    assert set(summary["timings"]) == stages
    assert all(t["wall_s"] > 0 and t["cpu_s"] >= 0 for t in summary["timings"].values())
    for stage in TRAINING_STAGES:  # each experiment ran its one step
        run = json.loads((out / "runs" / stage / "summary.json").read_text())
        assert run["status"] == "finished" and run["global_step"] == 1, stage
    for stage, settings in SYSTEM_OVERRIDES.items():  # the tiny recipes' system settings reached the runs
        run_cfg = OmegaConf.load(out / "runs" / stage / "config.yaml")
        assert {k: run_cfg.system[k] for k in settings} == settings, stage
    for stage in TRAINING_STAGES:  # the cosine decay spans each run's own steps; the others keep a constant rate
        scheduler = OmegaConf.load(out / "runs" / stage / "config.yaml").system.scheduler
        expected = {"name": "warmup_cosine", "total_steps": 1} if stage in COSINE_DECAY else None
        assert (None if scheduler is None else OmegaConf.to_container(scheduler)) == expected, stage

    spec = read_pipeline_spec(out / "pipeline")
    assert spec.source.endswith("pipeline.yaml") and spec.default_pipeline_type == "512"
    for key in spec.models:  # trellis2 exports, not official checkpoints
        assert json.loads(spec.model_path(key).with_suffix(".json").read_text())["format"] == EXPORT_FORMAT, key
    for stage in STAGES:  # the official sampler parameters, the tiny overrides on top (the shape flow without CFG)
        expected = {**OFFICIAL_SAMPLER_PARAMS[stage], "steps": 1, **SAMPLER_OVERRIDES.get(stage, {})}
        assert spec.samplers[stage].params == expected, stage
    assert spec.samplers["shape_slat"].params["guidance_strength"] == 1.0
    pipe = ImageTo3DPipeline.from_spec(spec)
    assert pipe.conditioner.image_size == cfg.image_size
    assert pipe.models["shape_slat_flow_model_512"] is not pipe.models["tex_slat_flow_model_512"]

    mesh = trimesh.load(out / "generated.glb", force="mesh")
    assert len(mesh.faces) > 0 and summary["generation"]["mesh"]["faces"] > 0
    md = summary["md_to_each_asset"]
    assert len(md) == 2 and all(np.isfinite(md)) and md[0] == summary["md_prompted"]
    assert summary["scvae_recon_md_prompted"] > 0 and np.isfinite(summary["base_color_psnr_db"])
    assert len(summary["base_color_psnr_per_view_db"]) == 4
    assert (out / "prompt_to_result.png").is_file()
