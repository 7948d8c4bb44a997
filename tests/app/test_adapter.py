"""The demo's pipeline-facing code and its session folders, without a web server."""

from __future__ import annotations

import pytest

import shutil
import threading
import time

from trellis2.app.adapter import SAMPLER_CONTROLS, DemoBackend, PipelinesLoadingError, TexturingUnavailableError
from trellis2.app.sessions import SessionDirs
from trellis2.pipelines import (ImageTo3DPipeline, ModelFileNotFoundError, TexturingPipeline, read_pipeline_spec,
                                read_texturing_spec)
from trellis2.pipelines.release import STAGES
from trellis2.pipelines.tiny import make_tiny_adapted_pipeline


@pytest.fixture(scope="module")
def pipeline(demo_pipeline_dir):
    return ImageTo3DPipeline.from_pretrained(demo_pipeline_dir)


@pytest.fixture(scope="module")
def texturing(demo_pipeline_dir):
    return TexturingPipeline.from_pretrained(demo_pipeline_dir)


def test_defaults_are_the_pipelines_own(pipeline):
    pipeline.samplers["shape_slat"] = pipeline.samplers["shape_slat"].with_overrides({"rescale_t": 4.25})
    d = DemoBackend.from_pipelines(pipeline).defaults
    assert d.pipeline_type == pipeline.default_pipeline_type
    assert set(d.samplers) == set(STAGES)
    for stage in STAGES:
        assert d.samplers[stage] == {c: pipeline.samplers[stage].params[c] for c in SAMPLER_CONTROLS}
    assert d.samplers["shape_slat"]["rescale_t"] == 4.25
    # the export defaults are export_glb's unless the command line gives them
    assert (d.texture_size, d.decimation_target) == (4096, 1_000_000)
    d = DemoBackend.from_pipelines(pipeline, texture_size=512, decimation_target=20_000).defaults
    assert (d.texture_size, d.decimation_target) == (512, 20_000)


def test_texturing_defaults_are_the_texturing_pipelines_own(pipeline, texturing):
    assert DemoBackend.from_pipelines(pipeline).texturing_defaults is None
    texturing.samplers["tex_slat"] = texturing.samplers["tex_slat"].with_overrides({"guidance_strength": 3.5})
    t = DemoBackend.from_pipelines(pipeline, texturing).texturing_defaults
    assert t.samplers == {"tex_slat": {c: texturing.samplers["tex_slat"].params[c] for c in SAMPLER_CONTROLS}}
    assert t.samplers["tex_slat"]["guidance_strength"] == 3.5
    assert t.texture_size == 2048  # TexturingPipeline.run's
    assert DemoBackend.from_pipelines(pipeline, texturing, texture_size=256).texturing_defaults.texture_size == 256


def test_bad_values_are_refused_by_name(pipeline, texturing, tmp_path, generated_rgba):
    with pytest.raises(ValueError, match="texture_size"):
        DemoBackend.from_pipelines(pipeline, texture_size=300)
    backend = DemoBackend.from_pipelines(pipeline)
    with pytest.raises(ValueError, match="pipeline type"):
        backend.generate(generated_rgba, tmp_path, seed=0, pipeline_type="2048", sampler_params={},
                         decimation_target=1000, texture_size=512)
    with pytest.raises(TexturingUnavailableError, match="texturing_pipeline"):
        backend.texture(tmp_path / "mesh.glb", generated_rgba, tmp_path, seed=0, sampler_params={}, texture_size=512)
    with pytest.raises(ValueError, match="multi_image must be one of"):
        backend.generate([generated_rgba, generated_rgba], tmp_path, seed=0, pipeline_type="512", sampler_params={},
                         decimation_target=1000, texture_size=512, multi_image="average")
    with pytest.raises(ValueError, match="mesh.fbx: a mesh must be one of"):
        DemoBackend.from_pipelines(pipeline, texturing).texture(tmp_path / "mesh.fbx", generated_rgba, tmp_path, seed=0,
                                                 sampler_params={}, texture_size=512)


def test_preprocess_gives_the_square_conditioning_image(pipeline, generated_rgba):
    out = DemoBackend.from_pipelines(pipeline).preprocess(generated_rgba)
    assert out.mode == "RGB" and out.size[0] == out.size[1] < generated_rgba.size[0]


def test_the_page_defaults_come_before_the_models_and_equal_the_loaded_pipelines(demo_pipeline_dir, pipeline,
                                                                                texturing, generated_rgba):
    backend = DemoBackend.from_specs(read_pipeline_spec(demo_pipeline_dir), read_texturing_spec(demo_pipeline_dir))
    assert not backend.is_loaded and backend.has_texturing
    loaded = DemoBackend.from_pipelines(ImageTo3DPipeline.from_pretrained(demo_pipeline_dir),
                                        TexturingPipeline.from_pretrained(demo_pipeline_dir))
    assert backend.defaults == loaded.defaults and backend.texturing_defaults == loaded.texturing_defaults
    with pytest.raises(PipelinesLoadingError, match="still loading"):
        backend._pipelines(timeout=0.01)
    # a request made before the load waits for it, then runs
    results = []
    waiting = threading.Thread(target=lambda: results.append(backend.preprocess(generated_rgba)))
    waiting.start()
    time.sleep(0.2)
    assert waiting.is_alive() and not results
    backend.load()
    waiting.join(timeout=60)
    assert backend.is_loaded and len(results) == 1 and results[0].size[0] == results[0].size[1]


def test_a_missing_model_file_fails_before_the_page_and_a_failed_load_is_reported(demo_pipeline_dir, tmp_path,
                                                                                  generated_rgba):
    broken = tmp_path / "pipeline"
    shutil.copytree(demo_pipeline_dir, broken)
    weights = sorted((broken / "ckpts").glob("*.safetensors"))[0]
    weights.unlink()
    with pytest.raises(ModelFileNotFoundError, match=weights.name):
        DemoBackend.from_specs(read_pipeline_spec(broken))

    def fail():
        raise ValueError("weights of the wrong model")

    spec = read_pipeline_spec(demo_pipeline_dir)
    backend = DemoBackend(fail, samplers=spec.samplers, pipeline_type=spec.default_pipeline_type)
    with pytest.raises(ValueError, match="wrong model"):
        backend.load()
    backend.load()  # once only: the failure is kept, not retried
    assert not backend.is_loaded
    with pytest.raises(PipelinesLoadingError, match="failed to load: ValueError: weights of the wrong model"):
        backend.preprocess(generated_rgba)


def test_session_folders_are_apart_and_removed(tmp_path):
    with SessionDirs(tmp_path / "sessions") as sessions:
        a, b = sessions.path("alpha1"), sessions.path("beta2")
        assert a != b and a.parent == b.parent == sessions.root
        (a / "x.glb").write_bytes(b"1")
        sessions.end("alpha1")
        assert not a.exists() and b.is_dir() and sessions.sessions() == ["beta2"]
        for bad in ("", "../escape", "a/b", "."):
            with pytest.raises(ValueError, match="session id"):
                sessions.path(bad)
        sessions.end("../escape")  # never leaves the root
        assert tmp_path.is_dir()
    assert not (tmp_path / "sessions").exists()
    own = SessionDirs()
    assert own.root.is_dir()
    own.close()
    assert not own.root.exists()


def test_the_lora_scale_of_a_request_is_the_pipelines_and_zero_is_the_base(demo_pipeline_dir, tmp_path,
                                                                           generated_rgba):
    adapted = ImageTo3DPipeline.from_pretrained(make_tiny_adapted_pipeline(demo_pipeline_dir, tmp_path / "adapted"))
    backend = DemoBackend.from_pipelines(adapted)
    assert backend.defaults.lora_scales == {"shape_slat": 1.0}
    args = dict(seed=0, pipeline_type="512", sampler_params={}, decimation_target=2000, texture_size=256,
                progress=False)
    zero = backend.generate(generated_rgba, tmp_path / "zero", lora_scale={"shape_slat": 0.0}, **args)
    assert zero.info["lora_scale"] == {"shape_slat": 0.0} and adapted.lora_scales == {"shape_slat": 0.0}
    plain = ImageTo3DPipeline.from_pretrained(demo_pipeline_dir)  # not the module's, whose samplers a test changes
    base = DemoBackend.from_pipelines(plain).generate(generated_rgba, tmp_path / "base", **args)
    assert "lora_scale" not in base.info
    assert zero.glb.read_bytes() == base.glb.read_bytes()
    with pytest.raises(ValueError, match="lora_scale.tex_slat: no adapter"):
        backend.generate(generated_rgba, tmp_path / "x", lora_scale={"tex_slat": 1.0}, **args)
