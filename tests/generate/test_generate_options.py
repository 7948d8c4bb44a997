"""The checks ``python -m trellis2.generate`` makes before any model loads: output names, inputs never
overwritten, setting values and command-line keys."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from trellis2.generate import CONFIG_DIR
from trellis2.generate.options import (OptionError, check_command_line, check_inputs_kept, check_options,
                                       output_files, output_names)

CONFIG_FILE = CONFIG_DIR / "generate.yaml"


def _compose(*overrides):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name="generate", overrides=["image=a.png", "pipeline=p", *overrides])


def test_inputs_sharing_a_stem_get_distinct_output_names():
    names = output_names([Path("d/x.png"), Path("d/x.webp"), Path("d/y.png"), Path("d/x_png.jpg")])
    assert names[:3] == ["x_png", "x_webp", "y"]
    assert len({n.casefold() for n in names}) == 4  # x_png.jpg's own stem does not take x.png's name
    assert output_names([Path("a.png"), Path("A.PNG")]) != ["a", "A"]  # one file on a case-insensitive disk
    assert output_names([Path("a.png"), Path("b.png")]) == ["a", "b"]  # distinct stems keep their names


def test_an_output_over_an_input_is_refused_and_another_folder_is_fine(tmp_path):
    photo = tmp_path / "photo.png"
    photo.write_bytes(b"input")
    with pytest.raises(OptionError, match=r"^output: .*photo\.png.*overwrite the input"):
        check_inputs_kept(tmp_path, ["photo"], [photo])
    out = tmp_path / "out"
    out.mkdir()
    conditioning = out / "photo_input.png"  # an input named as photo.png's conditioning image, in the output
    with pytest.raises(OptionError, match="would overwrite the input .*photo_input.png"):
        check_inputs_kept(out, ["photo", "photo_input"], [photo, conditioning])
    check_inputs_kept(tmp_path / "elsewhere", ["photo"], [photo])
    assert {p.name for p in output_files(tmp_path, "photo")} == {"photo.glb", "photo.png", "photo.json",
                                                                 "photo_input.png"}


def test_the_conditioning_image_of_every_view_is_an_output_too(tmp_path):
    out = tmp_path / "out"
    front, second = tmp_path / "front.png", out / "front_input_2.png"  # a view named as a conditioning image
    assert {p.name for p in output_files(out, "front", views=3)} >= {"front_input_2.png", "front_input_3.png"}
    check_inputs_kept(out, ["front"], [front, second], [1])  # one view: no front_input_2.png is written
    with pytest.raises(OptionError, match="front_input_2.png"):  # two views: the second's image would overwrite it
        check_inputs_kept(out, ["front"], [front, second], [2])


@pytest.mark.parametrize("override, option", [
    ("texture_size=1000", "texture_size"),
    ("texture_size=4", "texture_size"),
    ("decimation_target=-5", "decimation_target"),
    ("samplers.shape_slat.steps=0", "samplers.shape_slat.steps"),
    ("samplers.tex_slat.guidance_interval=[0.9,0.1]", "samplers.tex_slat.guidance_interval"),
    ("samplers.sparse_structure.rescale_t=0", "samplers.sparse_structure.rescale_t"),
    ("preview_resolution=0", "preview_resolution"),
    ("precision=fp16", "precision"),
    ("device=gpu", "device"),
    ("device=cuda", "device"),
    ("lora_scale.shape_slat=-0.5", "lora_scale.shape_slat"),
    ("lora_scale.tex_slat=strong", "lora_scale.tex_slat"),
    ("lora_scale.sparse_structure=true", "lora_scale.sparse_structure"),
])
def test_a_bad_value_names_its_setting(override, option):
    with pytest.raises(OptionError) as err:
        check_options(_compose(override), cuda_devices=0)
    assert str(err.value).startswith(f"{option}: "), err.value
    assert "\n" not in str(err.value)


def test_good_values_pass_and_cuda_needs_a_device():
    check_options(_compose(), cuda_devices=0)
    check_options(_compose("texture_size=1024", "decimation_target=5000", "samplers.shape_slat.steps=1",
                           "device=cpu", "lora_scale.shape_slat=0", "lora_scale.tex_slat=0.7"), cuda_devices=0)
    check_options(_compose("device=cuda"), cuda_devices=1)
    with pytest.raises(OptionError, match="^device: cuda:1 .*1 CUDA device"):
        check_options(_compose("device=cuda:1"), cuda_devices=1)
    with pytest.raises(OptionError, match="CUDA is not available"):
        check_options(_compose("device=cuda"), cuda_devices=0)


def test_a_misspelled_key_names_the_closest_setting():
    with pytest.raises(OptionError, match=r"^texure_size: not a setting \(did you mean 'texture_size'"):
        check_command_line(["image=a.png", "texure_size=512"], CONFIG_FILE)
    with pytest.raises(OptionError, match="'samplers.shape_slat.steps'"):
        check_command_line(["samplers.shape_slat.step=3"], CONFIG_FILE)
    with pytest.raises(OptionError, match="^bogus_key_xyz: not a setting"):
        check_command_line(["+bogus_key_xyz=1"], CONFIG_FILE)
    with pytest.raises(OptionError, match=r"^lora_scale.shape: not a setting \(did you mean 'lora_scale.shape_slat'"):
        check_command_line(["lora_scale.shape=0.7"], CONFIG_FILE)
    check_command_line(["image=a.png", "samplers.tex_slat.steps=2", "hydra.run.dir=.", "--cfg", "job",
                        "background_remover=rembg", "++threads=1"], CONFIG_FILE)


def test_a_folder_lists_its_images_but_those_an_earlier_run_wrote_there(tmp_path, capsys):
    import json

    from trellis2.generate.runner import list_images

    for name in ("photo.webp", "photo.png", "photo_input.png", "other.png", "notes.json"):
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "notes.json").write_text("[1, 2]")  # a json that is not a record: ignored
    assert [p.name for p in list_images(tmp_path)] == ["other.png", "photo.png", "photo.webp", "photo_input.png"]
    record = {"status": "ok", "outputs": {"glb": "photo.glb", "preview": "photo.png", "input": ["photo_input.png"]}}
    (tmp_path / "photo.json").write_text(json.dumps(record))
    assert [p.name for p in list_images(tmp_path)] == ["other.png", "photo.webp"]  # a second run: the same inputs
    assert "skipping 2 file(s)" in capsys.readouterr().err
