"""The demo's page built in-process (not served, models not loaded): its inputs' handling of bad uploads and
sizes, the upload that clears the previous result, and the LoRA scale sliders of a pipeline with adapters."""

from __future__ import annotations

import pytest

from trellis2.app.adapter import TEXTURE_SIZES, DemoBackend
from trellis2.app.sessions import SessionDirs
from trellis2.pipelines import read_pipeline_spec, read_texturing_spec
from trellis2.pipelines.tiny import make_tiny_adapted_pipeline

gr = pytest.importorskip("gradio")
from gradio.data_classes import ImageData  # noqa: E402

from trellis2.app.ui import build_demo, image_input, lora_control_name, size_dropdown  # noqa: E402


@pytest.fixture(scope="module")
def demo(demo_pipeline_dir, tmp_path_factory):
    backend = DemoBackend.from_specs(read_pipeline_spec(demo_pipeline_dir), read_texturing_spec(demo_pipeline_dir))
    with SessionDirs(tmp_path_factory.mktemp("sessions")) as sessions:
        yield build_demo(backend, sessions)


def _by_elem_id(demo, elem_id):
    return next(b for b in demo.blocks.values() if getattr(b, "elem_id", None) == elem_id)


def test_an_unreadable_upload_is_one_line_naming_the_file(tmp_path, generated_rgba):
    broken = tmp_path / "cache" / "0123abcd" / "broken.png"
    broken.parent.mkdir(parents=True)
    broken.write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    with pytest.raises(gr.Error) as err:
        image_input(type="pil").preprocess(ImageData(path=str(broken), orig_name="broken.png"))
    message = str(err.value.message)
    assert message.startswith("broken.png: not a readable image") and "\n" not in message
    assert str(broken.parent) not in message  # not gradio's cache path
    good = tmp_path / "good.png"
    generated_rgba.save(good)
    assert image_input(type="pil").preprocess(ImageData(path=str(good), orig_name="good.png")).size == generated_rgba.size


def test_texture_sizes_are_integers_to_clients_and_their_strings_are_taken(demo):
    size = size_dropdown(TEXTURE_SIZES, value=1024)
    assert size.api_info() == {"type": "integer", "enum": list(TEXTURE_SIZES)}
    assert size.preprocess("1024") == 1024 and size.preprocess(2048) == 2048
    with pytest.raises(gr.Error):
        size.preprocess("1000")
    params = demo.get_api_info()["named_endpoints"]["/generate"]["parameters"]
    texture = next(p for p in params if p["parameter_name"] == "texture_size")
    assert texture["type"]["type"] == "integer", texture
    assert texture["parameter_default"] in TEXTURE_SIZES


@pytest.mark.parametrize("source_id, viewer_id", [("input-image", "viewer"), ("texturing-image", "texturing-viewer"),
                                                  ("texturing-mesh", "texturing-viewer"), ("more-views", "viewer"),
                                                  ("texturing-more-views", "texturing-viewer")])
def test_an_upload_clears_the_previous_result(demo, source_id, viewer_id):
    source, viewer = _by_elem_id(demo, source_id), _by_elem_id(demo, viewer_id)
    clearing = [fn for fn in demo.fns.values()
                if (source._id, "upload") in [(t[0], t[1]) for t in fn.targets] and viewer in fn.outputs]
    assert len(clearing) == 1, "an upload must clear the viewer"
    assert not clearing[0].inputs  # it runs even when the upload itself cannot be read
    model, download, info = clearing[0].fn()
    assert model is None and info is None and download.interactive is False


def test_an_adapted_pipeline_gets_a_lora_scale_slider_per_adapted_stage(demo, demo_pipeline_dir, tmp_path):
    adapted = make_tiny_adapted_pipeline(demo_pipeline_dir, tmp_path / "adapted", stages=("shape_slat",))
    backend = DemoBackend.from_specs(read_pipeline_spec(adapted))
    assert backend.defaults.lora_scales == {"shape_slat": 1.0}
    with SessionDirs(tmp_path / "sessions") as sessions:
        page = build_demo(backend, sessions)
    slider = _by_elem_id(page, "lora-scale-shape_slat")
    assert isinstance(slider, gr.Slider) and slider.value == 1.0 and slider.minimum == 0.0
    params = {p["parameter_name"] for p in page.get_api_info()["named_endpoints"]["/generate"]["parameters"]}
    assert lora_control_name("shape_slat") in params
    assert not {lora_control_name(s) for s in ("sparse_structure", "tex_slat")} & params  # not adapted: no slider
    plain = {p["parameter_name"] for p in demo.get_api_info()["named_endpoints"]["/generate"]["parameters"]}
    assert not any(p.startswith("lora_scale") for p in plain)
    assert not any(str(getattr(b, "elem_id", "")).startswith("lora-scale") for b in demo.blocks.values())


@pytest.mark.parametrize("prefix", ["", "texturing-"])
def test_more_views_are_each_preprocessed_and_an_unreadable_one_is_named(demo_pipeline_dir, tmp_path, generated_rgba,
                                                                         prefix):
    backend = DemoBackend.from_specs(read_pipeline_spec(demo_pipeline_dir), read_texturing_spec(demo_pipeline_dir))
    backend.load()  # preprocessing needs the pipeline's background remover
    with SessionDirs(tmp_path / "sessions") as sessions:
        demo = build_demo(backend, sessions)
    more, shown = _by_elem_id(demo, f"{prefix}more-views"), _by_elem_id(demo, f"{prefix}preprocessed-views")
    preprocess = next(fn for fn in demo.fns.values()
                      if (more._id, "upload") in [(t[0], t[1]) for t in fn.targets] and shown in fn.outputs)
    good, broken = tmp_path / "side.png", tmp_path / "cache" / "77aa" / "back.png"
    generated_rgba.save(good)
    broken.parent.mkdir(parents=True)
    broken.write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    views = preprocess.fn([(str(good), None), (str(good), "caption")])
    assert len(views) == 2 and all(v.mode == "RGB" and v.size[0] == v.size[1] for v in views)
    with pytest.raises(gr.Error) as err:
        preprocess.fn([(str(good), None), (str(broken), None)])
    message = str(err.value.message)
    assert message.startswith("back.png: not a readable image") and str(broken.parent) not in message
    params = {p["parameter_name"] for p in demo.get_api_info()["named_endpoints"]["/generate"]["parameters"]}
    assert {"more_views", "multi_image"} <= params
