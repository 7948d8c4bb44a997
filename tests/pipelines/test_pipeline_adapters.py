"""LoRA adapters in pipeline folders: a ``pipeline.yaml`` over a ``base`` folder with ``adapters``, the scale
(``lora_scale``, :meth:`set_lora_scale`): 0 gives the base pipeline's GLB byte for byte, 1 changes it and
matches the merged weights (``tools/merge_lora.py``'s :func:`merge_adapter`); bad entries and scales are one
clear error."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import yaml

from trellis2.models.adapters import has_adapter, merge_adapter
from trellis2.models.finetune import FinetuneError
from trellis2.models.loading import load_model
from trellis2.pipelines import (ImageTo3DPipeline, PipelineConfigError, TexturingPipeline, read_pipeline_spec,
                                read_texturing_spec)
from trellis2.pipelines.release import STAGE_FLOW_MODELS
from trellis2.pipelines.tiny import make_tiny_adapted_pipeline
from trellis2.sparse import SparseTensor

ADAPTED = "shape_slat_flow_model_512"

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _write_yaml(folder: Path, content: dict) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "pipeline.yaml").write_text(yaml.safe_dump(content))
    return folder


@pytest.fixture(scope="module")
def adapted_dir(tiny_pipeline_dir, tmp_path_factory):
    """``<tmp>/adapted/pipeline.yaml``: the tiny pipeline as base (a relative path), adapters on both shape flows."""
    torch.set_num_threads(1)
    return make_tiny_adapted_pipeline(tiny_pipeline_dir, tmp_path_factory.mktemp("lora") / "adapted")


def _glb(pipe: ImageTo3DPipeline, image, path: Path) -> bytes:
    result = pipe.run(image, pipeline_type="512", seed=1, progress=False)
    pipe.export_glb(result, path, decimation_target=5000, texture_size=64, progress=False)
    return path.read_bytes()


def test_a_yaml_over_a_base_folder_references_its_models(adapted_dir, tiny_pipeline_dir):
    spec, base = read_pipeline_spec(adapted_dir), read_pipeline_spec(tiny_pipeline_dir)
    for key in base.models:
        assert spec.model_path(key) == base.model_path(key)  # the base's files, not copies
    assert spec.conditioner_spec() == base.conditioner_spec()
    assert set(spec.adapters) == set(STAGE_FLOW_MODELS["shape_slat"])
    assert spec.adapters[ADAPTED].path == adapted_dir / "adapters" / ADAPTED
    assert spec.adapter_stages() == {"shape_slat": 1.0}
    assert {p.name for p in adapted_dir.rglob("*.safetensors")} == {"adapter_model.safetensors"}  # nothing copied


def test_scale_zero_is_the_base_glb_and_scale_one_differs(adapted_dir, tiny_pipeline, generated_image, tmp_path):
    base = _glb(tiny_pipeline, generated_image, tmp_path / "base.glb")
    zero = ImageTo3DPipeline.from_pretrained(adapted_dir, lora_scale={"shape_slat": 0})
    assert has_adapter(zero.models[ADAPTED]) and zero.lora_scales == {"shape_slat": 0.0}
    assert _glb(zero, generated_image, tmp_path / "zero.glb") == base
    zero.set_lora_scale("shape_slat", 1.0)
    one = _glb(zero, generated_image, tmp_path / "one.glb")
    assert one != base
    zero.set_lora_scale("shape_slat", 0.0)  # and back: the adapter layers off again
    assert _glb(zero, generated_image, tmp_path / "again.glb") == base
    with pytest.raises(ValueError, match="no adapter on this stage"):
        zero.set_lora_scale("tex_slat", 1.0)


def test_scale_one_matches_the_merged_weights(adapted_dir, tiny_pipeline_dir, tmp_path):
    spec = read_pipeline_spec(adapted_dir)
    base = spec.model_path(ADAPTED)
    merge_adapter(base, spec.adapters[ADAPTED].path, tmp_path / "merged" / "shape_512")
    merged_dir = _write_yaml(tmp_path / "merged", {"base": str(tiny_pipeline_dir),
                                                   "models": {ADAPTED: "shape_512"}})
    adapted = ImageTo3DPipeline.from_pretrained(adapted_dir)
    merged = ImageTo3DPipeline.from_pretrained(merged_dir)
    assert adapted.lora_scales == {"shape_slat": 1.0} and merged.lora_scales == {}
    flow, reference = adapted.models[ADAPTED], merged.models[ADAPTED]
    plain = load_model(base.with_suffix(".json"), weights=base.with_suffix(".safetensors"), strict=False).eval()
    g = torch.Generator().manual_seed(0)
    coords = torch.cat([torch.zeros(20, 1), torch.randint(0, 32, (20, 3), generator=g)], 1).int()
    x = SparseTensor(torch.randn(20, flow.in_channels, generator=g), coords)
    t, cond = torch.tensor([500.0]), torch.randn(1, 8, 64, generator=g)
    with torch.no_grad():
        out, ref, base_out = flow(x, t, cond).feats, reference(x, t, cond).feats, plain(x, t, cond).feats
    print(f"|adapted - merged| max {float((out - ref).abs().max()):.2e}, |adapted - base| max "
          f"{float((out - base_out).abs().max()):.2e}")
    assert torch.allclose(out, ref, atol=1e-5, rtol=1e-4)
    assert not torch.allclose(out, base_out, atol=1e-3)


def test_bad_entries_and_scales_are_clear_errors(adapted_dir, tiny_pipeline_dir, tmp_path):
    base = str(tiny_pipeline_dir)
    bad = _write_yaml(tmp_path / "bad", {"base": base, "adapters": {"shape_flow_512": str(adapted_dir / "adapters" / ADAPTED)}})
    with pytest.raises(PipelineConfigError, match="'shape_flow_512' is not a flow model.*shape_slat_flow_model_512"):
        read_pipeline_spec(bad)
    missing = _write_yaml(tmp_path / "missing", {"base": base, "adapters": {ADAPTED: "nowhere"}})
    with pytest.raises(PipelineConfigError, match="not an adapter folder"):
        read_pipeline_spec(missing)
    with pytest.raises(PipelineConfigError, match="lora_scale.tex_slat: no adapter on this stage.*shape_slat"):
        ImageTo3DPipeline.from_pretrained(adapted_dir, lora_scale={"tex_slat": 1.0})
    with pytest.raises(PipelineConfigError, match="lora_scale.shape_slat: -1"):
        ImageTo3DPipeline.from_pretrained(adapted_dir, lora_scale={"shape_slat": -1})
    cycle = _write_yaml(tmp_path / "cycle", {"base": "."})
    with pytest.raises(PipelineConfigError, match="cycle"):
        read_pipeline_spec(cycle)


def test_an_adapter_of_other_base_weights_is_refused(adapted_dir, tiny_pipeline_dir, tmp_path):
    """The 1024 shape flow's adapter (same architecture, trained on other weights) given to the 512 one."""
    other = adapted_dir / "adapters" / "shape_slat_flow_model_1024"
    folder = _write_yaml(tmp_path / "wrong", {"base": str(tiny_pipeline_dir), "adapters": {ADAPTED: str(other)}})
    with pytest.raises(FinetuneError, match="other base weights"):
        ImageTo3DPipeline.from_pretrained(folder)
    unchecked = _write_yaml(tmp_path / "unchecked", {"base": str(tiny_pipeline_dir), "adapters": {
        ADAPTED: {"path": str(other), "check_base": False, "scale": 0.5}}})
    assert ImageTo3DPipeline.from_pretrained(unchecked).lora_scales == {"shape_slat": 0.5}


def test_generate_takes_lora_scale_per_stage(adapted_dir, tiny_pipeline_dir, tmp_path, generated_image):
    from hydra import compose, initialize_config_dir

    from trellis2.generate import CONFIG_DIR
    from trellis2.generate.runner import run

    generated_image.save(tmp_path / "a.png")

    def generate(pipeline, out, *overrides):
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
            cfg = compose(config_name="generate", overrides=[
                f"image={tmp_path / 'a.png'}", f"pipeline={pipeline}", f"output={tmp_path / out}", "type=512",
                "threads=1", "texture_size=64", "decimation_target=5000", "preview=false", "progress=false",
                *overrides])
        return run(cfg)

    assert generate(tiny_pipeline_dir, "base") == 0
    assert generate(adapted_dir, "zero", "lora_scale.shape_slat=0") == 0
    assert generate(adapted_dir, "one") == 0
    base, zero, one = ((tmp_path / d / "a.glb").read_bytes() for d in ("base", "zero", "one"))
    assert zero == base and one != base
    assert json.loads((tmp_path / "zero" / "a.json").read_text())["lora_scale"] == {"shape_slat": 0.0}


def test_the_texturing_pipeline_over_a_base_takes_its_adapters(tiny_pipeline_dir, tmp_path):
    folder = make_tiny_adapted_pipeline(tiny_pipeline_dir, tmp_path / "tex", stages=("tex_slat",))
    spec = read_texturing_spec(folder)
    assert set(spec.adapters) == set(STAGE_FLOW_MODELS["tex_slat"])
    assert spec.extra["resolution"] == read_texturing_spec(tiny_pipeline_dir).extra["resolution"]
    texturing = TexturingPipeline.from_spec(spec, lora_scale={"tex_slat": 0.25})
    assert texturing.lora_scales == {"tex_slat": 0.25}
    with pytest.raises(PipelineConfigError, match="lora_scale.shape_slat: no adapter"):
        TexturingPipeline.from_spec(spec, lora_scale={"shape_slat": 1.0})
