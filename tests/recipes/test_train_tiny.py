"""The tiny generator trained end to end (trellis2.recipes.train_tiny) with minimal step counts: every
stage runs through the training entry, the pipeline folder it writes loads, and generating from a training
view gives a GLB with faces and the figures of the summary (the full-length run and its bounds are by hand:
``python tools/train_tiny_generator.py OUT``, docs/benchmarks.md)."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import trimesh
from omegaconf import OmegaConf
from PIL import Image

from trellis2.flow.samplers import MULTI_MODES
from trellis2.models.weights import EXPORT_FORMAT
from trellis2.pipelines import ImageTo3DPipeline, read_pipeline_spec
from trellis2.pipelines.release import OFFICIAL_SAMPLER_PARAMS, STAGES
from trellis2.recipes.train_tiny import (COSINE_DECAY, SAMPLER_OVERRIDES, SYSTEM_OVERRIDES, TRAINING_STAGES,
                                          TinyGeneratorConfig, evaluate_generations, generation_table,
                                          train_tiny_generator, views_by_foreground)

pytestmark = [pytest.mark.usefixtures("one_torch_thread")]


def _png(alpha_pixels: int, side: int = 16) -> bytes:
    rgba = np.zeros((side, side, 4), np.uint8)
    rgba.reshape(-1, 4)[:alpha_pixels, 3] = 255
    buf = io.BytesIO()
    Image.fromarray(rgba, "RGBA").save(buf, format="PNG")
    return buf.getvalue()


def test_views_are_ordered_by_foreground_area_largest_first():
    raw = {"__key__": "k", "view_000.png": _png(10), "view_001.png": _png(200), "view_002.png": _png(0),
           "view_003.png": _png(200), "ovoxel.npz": b""}
    assert views_by_foreground(raw) == [1, 3, 0, 2]  # ties keep view order; the empty view comes last


@pytest.mark.slow
def test_minimal_chain_writes_a_loadable_pipeline_and_a_glb(tmp_path):
    cfg = TinyGeneratorConfig(num_assets=2, num_views=2, view_size=64, steps={s: 1 for s in TRAINING_STAGES},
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

    # every asset prompted from 1 and 2 of its views, in both modes; the main generation used the largest view
    result = evaluate_generations(out, view_counts=[1, 2], modes=MULTI_MODES, progress=False)
    rows = result["rows"]
    assert [(r["asset"], r["views"], r["mode"]) for r in rows] == [
        (a, k, m) for a in (0, 1) for k, m in ((1, "stochastic"), (2, "stochastic"), (2, "multidiffusion"))]
    assert all(np.isfinite(r["md"]) and r["recon_md"] > 0 and len(r["view_indices"]) == r["views"] for r in rows)
    assert rows[0]["md"] == pytest.approx(summary["md_prompted"])  # asset 0 from its largest view: the main run's
    assert summary["prompt_view"] == rows[0]["view_indices"][0]
    assert len(list((out / "evaluations").glob("*.glb"))) == len(rows)
    lines = generation_table(result).splitlines()
    assert len(lines) == 2 + 2 + 2 and lines[-1].startswith("| CPU s per generation")
    with pytest.raises(ValueError, match="view counts"):
        evaluate_generations(out, view_counts=[3], progress=False)
    with pytest.raises(FileNotFoundError, match="summary.json"):
        evaluate_generations(tmp_path, progress=False)
