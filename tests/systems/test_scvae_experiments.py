"""SC-VAE experiment configs: the paper numbers are what the experiments build (no training here)."""

from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf

from trellis2.models import load_model
from trellis2.models.presets import preset_kwargs
from trellis2.train.config import compose_config

PAPER = {"encoder": 354_385_392, "shape_decoder": 474_231_463, "material_decoder": 474_216_006}


def _model(experiment: str, *extra: str) -> dict:
    cfg = compose_config([f"+experiment={experiment}", *extra], output_dir="unused")
    return OmegaConf.to_container(cfg, resolve=True)


def _count(spec: dict) -> int:
    with torch.device("meta"):
        m = load_model(spec)
    return sum(p.numel() for p in m.parameters())


@pytest.mark.parametrize("experiment, decoder", [
    ("scvae_stage1", "shape_decoder"), ("scvae_stage2", "shape_decoder"),
    ("scvae_material_stage1", "material_decoder"), ("scvae_material_stage2", "material_decoder"),
])
def test_experiments_build_the_paper_model(experiment, decoder):
    cfg = _model(experiment)
    assert _count(cfg["model"]["encoder"]) == PAPER["encoder"]
    assert _count(cfg["model"]["decoder"]) == PAPER[decoder]
    assert cfg["system"]["optimizer"]["name"] == "AdamW"
    assert cfg["callbacks"]["ema"]["decay"] == 0.9999
    assert cfg["callbacks"]["grad_clip"]["name"] == "adaptive_grad_clip"


def test_stage_settings_match_the_official_recipes():
    s1, s2 = _model("scvae_stage1"), _model("scvae_stage2")
    assert s1["data"]["resolution"] == 256 and s2["data"]["resolution"] == 512
    assert s1["model"]["decoder"]["resolution"] == 256 and s2["model"]["decoder"]["resolution"] == 512
    assert s1["system"]["optimizer"]["lr"] == 1e-4 and s2["system"]["optimizer"]["lr"] == 1e-5
    assert s1["system"]["render"] is None
    r = s2["system"]["render"]
    assert (r["mask"], r["depth"], r["normal"], r["ssim"], r["lpips"], r["resolution"]) == (1.0, 10.0, 1.0, 0.2, 0.2, 1024)
    assert s2["system"]["expect_init_from"] and s2["data"]["with_mesh"]
    assert s1["system"]["loss"] == {"vertex": 1e-2, "flag": 0.1, "subdivision": 0.1, "kl": 1e-6}
    m2 = _model("scvae_material_stage2")["system"]
    assert m2["render"]["ssim"] == 0.2 and m2["render"]["lpips"] == 0.2 and m2["render"]["resolution"] == 512


def test_tiny_configs_are_the_presets():
    """conf/model_preset/*/tiny.yaml is the one place of the tiny widths: the quickstart model and every
    `debug=fast` SC-VAE setup use exactly those values."""
    q = _model("quickstart")
    assert {k: q["model"]["encoder"][k] for k in preset_kwargs("scvae_encoder", "tiny")} == preset_kwargs("scvae_encoder", "tiny")
    dec = preset_kwargs("scvae_shape_decoder", "tiny")
    assert {k: q["model"]["decoder"][k] for k in dec} == dec
    fast = _model("scvae_material_stage2", "debug=fast")
    mat = preset_kwargs("scvae_material_decoder", "tiny")
    assert {k: fast["model"]["decoder"][k] for k in mat} == mat
    assert {k: fast["model"]["encoder"][k] for k in preset_kwargs("scvae_encoder", "tiny")} == preset_kwargs("scvae_encoder", "tiny")
    assert fast["trainer"]["accelerator"] == "cpu" and fast["system"]["render"]["lpips_pretrained"] is False


@pytest.mark.slow
@pytest.mark.parametrize("experiment", ["quickstart", "scvae_material_stage2"])
def test_fast_run_writes_reconstructions(experiment, tmp_path):
    import json

    import trimesh

    from trellis2.train.run import train

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        summary = train(compose_config([f"+experiment={experiment}", "debug=fast"], output_dir=tmp_path))
    finally:
        torch.set_num_threads(previous)
    assert summary["status"] == "finished" and (tmp_path / "checkpoints" / "last.ckpt").exists()
    step_dir = tmp_path / "reconstructions" / "step00000002"
    metrics = json.loads((step_dir / "metrics.json").read_text())
    assert metrics and all(m["voxels"] > 0 for m in metrics)
    glbs = sorted(step_dir.glob("*.glb"))
    pngs = sorted(p for p in step_dir.glob("*.png") if p.name != "overview.png")
    assert len(glbs) == len(metrics) and len(pngs) == len(metrics)
    assert (step_dir / "overview.png").is_file()  # all samples in one labelled picture
    mesh = trimesh.load(glbs[0], force="mesh")
    assert len(mesh.vertices) > 0
    if experiment == "quickstart":
        assert "distance_mean_voxels" in metrics[0] and "val/flag_acc" in summary["metrics"]
    else:
        assert mesh.visual.kind == "vertex" and "val/psnr" in summary["metrics"]
