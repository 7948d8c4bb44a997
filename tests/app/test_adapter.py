"""The demo's pipeline-facing code and its session folders, without a web server."""

from __future__ import annotations

import pytest

from trellis2.app.adapter import SAMPLER_CONTROLS, DemoBackend, TexturingUnavailableError
from trellis2.app.sessions import SessionDirs
from trellis2.pipelines import ImageTo3DPipeline, TexturingPipeline
from trellis2.pipelines.release import STAGES


@pytest.fixture(scope="module")
def pipeline(demo_pipeline_dir):
    return ImageTo3DPipeline.from_pretrained(demo_pipeline_dir)


@pytest.fixture(scope="module")
def texturing(demo_pipeline_dir):
    return TexturingPipeline.from_pretrained(demo_pipeline_dir)


def test_defaults_are_the_pipelines_own(pipeline):
    pipeline.samplers["shape_slat"] = pipeline.samplers["shape_slat"].with_overrides({"rescale_t": 4.25})
    d = DemoBackend(pipeline).defaults
    assert d.pipeline_type == pipeline.default_pipeline_type
    assert set(d.samplers) == set(STAGES)
    for stage in STAGES:
        assert d.samplers[stage] == {c: pipeline.samplers[stage].params[c] for c in SAMPLER_CONTROLS}
    assert d.samplers["shape_slat"]["rescale_t"] == 4.25
    # the export defaults are export_glb's unless the command line gives them
    assert (d.texture_size, d.decimation_target) == (4096, 1_000_000)
    d = DemoBackend(pipeline, texture_size=512, decimation_target=20_000).defaults
    assert (d.texture_size, d.decimation_target) == (512, 20_000)


def test_texturing_defaults_are_the_texturing_pipelines_own(pipeline, texturing):
    assert DemoBackend(pipeline).texturing_defaults is None
    texturing.samplers["tex_slat"] = texturing.samplers["tex_slat"].with_overrides({"guidance_strength": 3.5})
    t = DemoBackend(pipeline, texturing).texturing_defaults
    assert t.samplers == {"tex_slat": {c: texturing.samplers["tex_slat"].params[c] for c in SAMPLER_CONTROLS}}
    assert t.samplers["tex_slat"]["guidance_strength"] == 3.5
    assert t.texture_size == 2048  # TexturingPipeline.run's
    assert DemoBackend(pipeline, texturing, texture_size=256).texturing_defaults.texture_size == 256


def test_bad_values_are_refused_by_name(pipeline, texturing, tmp_path, generated_rgba):
    with pytest.raises(ValueError, match="texture_size"):
        DemoBackend(pipeline, texture_size=300)
    backend = DemoBackend(pipeline)
    with pytest.raises(ValueError, match="pipeline type"):
        backend.generate(generated_rgba, tmp_path, seed=0, pipeline_type="2048", sampler_params={},
                         decimation_target=1000, texture_size=512)
    with pytest.raises(TexturingUnavailableError, match="texturing_pipeline"):
        backend.texture(tmp_path / "mesh.glb", generated_rgba, tmp_path, seed=0, sampler_params={}, texture_size=512)
    with pytest.raises(ValueError, match="mesh.fbx: a mesh must be one of"):
        DemoBackend(pipeline, texturing).texture(tmp_path / "mesh.fbx", generated_rgba, tmp_path, seed=0,
                                                 sampler_params={}, texture_size=512)


def test_preprocess_gives_the_square_conditioning_image(pipeline, generated_rgba):
    out = DemoBackend(pipeline).preprocess(generated_rgba)
    assert out.mode == "RGB" and out.size[0] == out.size[1] < generated_rgba.size[0]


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
