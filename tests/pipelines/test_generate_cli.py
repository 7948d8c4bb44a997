"""``python -m trellis2.generate`` with the tiny random pipeline: outputs, folders with a corrupt image and
with images sharing a stem, inputs never overwritten, configuration errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import trimesh
from PIL import Image

PREVIEW = 48


def _generate(repo_root, *args, timeout=600, cwd=None):
    env = {**os.environ, "PYTHONPATH": str(repo_root) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    cmd = [sys.executable, "-m", "trellis2.generate", "threads=1", "texture_size=128", "decimation_target=20000",
           f"preview_resolution={PREVIEW}", "progress=false", *args]
    return subprocess.run(cmd, cwd=cwd or repo_root, env=env, capture_output=True, text=True, timeout=timeout)


def _check_outputs(out, name):
    glb, png, info = out / f"{name}.glb", out / f"{name}.png", out / f"{name}.json"
    mesh = trimesh.load(glb, force="mesh")
    mat = mesh.visual.material
    assert len(mesh.faces) > 0
    assert isinstance(mat, trimesh.visual.material.PBRMaterial)
    assert mat.baseColorTexture is not None and mat.metallicRoughnessTexture is not None
    assert Image.open(png).size == (4 * PREVIEW, 2 * PREVIEW)
    conditioning = Image.open(out / f"{name}_input.png")  # the preprocessed image the models saw
    assert conditioning.mode == "RGB" and conditioning.width == conditioning.height
    record = json.loads(info.read_text())
    assert record["status"] == "ok"
    assert {"sparse_structure", "shape", "shape_decode", "material", "material_decode", "mesh", "glb",
            "preview"} <= set(record["timings_s"])
    assert record["tokens"]["ss_tokens"] >= 1 and record["glb"]["faces"] == len(mesh.faces)
    assert record["mesh_quality"]["faces"] == len(mesh.faces)  # the report of the shipped mesh
    assert record["outputs"] == {"glb": f"{name}.glb", "preview": f"{name}.png", "input": f"{name}_input.png"}
    print(f"{name}: {len(mesh.faces)} faces, tokens {record['tokens']}, timings {record['timings_s']}")
    return record


@pytest.mark.slow
def test_generate_on_the_shared_prompt_image(shared_dir, tiny_pipeline_dir, tmp_path, repo_root):
    image = shared_dir / "assets" / "images" / "prompt_a.webp"
    if not image.is_file():
        pytest.skip(f"{image} not found")
    out = tmp_path / "out"
    proc = _generate(repo_root, f"image={image}", f"pipeline={tiny_pipeline_dir}", f"output={out}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    record = _check_outputs(out, "prompt_a")
    assert record["pipeline_type"] == "1024_cascade" and record["resolution"] == 1024  # the default type


def test_folder_with_a_corrupt_image_and_a_shared_stem(tiny_pipeline_dir, tmp_path, repo_root, make_image):
    images = tmp_path / "images"
    images.mkdir()
    make_image(seed=1).save(images / "good.png")
    make_image(seed=2).save(images / "good.webp")  # the same stem: its own outputs, not good.png's replaced
    (images / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    out = tmp_path / "out"
    proc = _generate(repo_root, f"image={images}", f"pipeline={tiny_pipeline_dir}", f"output={out}", "type=512",
                     "seed=5", "samplers.tex_slat.steps=1", cwd=tmp_path)
    print(proc.stdout[-500:], proc.stderr[-500:])
    assert proc.returncode == 2  # an unreadable input, as in texturing; the others still ran
    assert sorted(p.name for p in tmp_path.iterdir()) == ["images", "out"]  # no log file where it was started
    for name, source in (("good_png", "good.png"), ("good_webp", "good.webp")):
        record = _check_outputs(out, name)
        assert record["seed"] == 5 and record["samplers"]["tex_slat"]["params"]["steps"] == 1
        assert record["image"] == str(images / source)
    assert not (out / "good.glb").exists()
    broken = json.loads((out / "broken.json").read_text())
    assert broken["status"] == "failed" and "broken.png" in broken["error"]
    assert not (out / "broken.glb").exists()
    error = [line for line in proc.stderr.splitlines() if "broken.png" in line]
    assert len(error) == 1 and error[0].count(str(images / "broken.png")) == 1, proc.stderr  # the path once
    assert "Loading weights" not in proc.stderr  # progress=false: no library progress bars either


def test_an_output_folder_over_the_inputs_is_refused_before_any_work(tiny_pipeline_dir, tmp_path, capsys,
                                                                     make_image):
    from trellis2.generate.runner import run

    make_image(seed=3).save(tmp_path / "photo.png")
    before = (tmp_path / "photo.png").read_bytes()
    assert run(_compose(f"image={tmp_path}", f"pipeline={tiny_pipeline_dir}", f"output={tmp_path}")) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "photo.png" in err and "overwrite the input" in err, err
    assert (tmp_path / "photo.png").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photo.png"]


def _compose(*overrides):
    from hydra import compose, initialize_config_dir

    from trellis2.generate import CONFIG_DIR

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name="generate", overrides=list(overrides))


def test_configuration_errors_exit_2(tiny_pipeline_dir, tmp_path, capsys, make_image):
    from trellis2.generate.runner import run

    make_image().save(tmp_path / "a.png")
    out = f"output={tmp_path / 'out'}"  # not the images' folder: the preview a.png would overwrite the input
    assert run(_compose(f"image={tmp_path / 'a.png'}", f"pipeline={tmp_path / 'nowhere'}", out)) == 2
    assert "pipeline folder not found" in capsys.readouterr().err
    assert run(_compose(f"image={tmp_path / 'a.png'}", f"pipeline={tiny_pipeline_dir}", f"output={tmp_path / 'out'}",
                        "type=2048")) == 2
    assert "2048" in capsys.readouterr().err
    assert run(_compose(f"image={tmp_path / 'none'}", f"pipeline={tiny_pipeline_dir}", out)) == 2
    assert "neither a file nor a folder" in capsys.readouterr().err
    assert run(_compose(f"image={tmp_path / 'a.png'}", f"pipeline={tiny_pipeline_dir}", f"output={tmp_path / 'out'}",
                        "samplers.tex_slat.name=nope")) == 2
    assert "nope" in capsys.readouterr().err
    # bad values: one line naming the setting, before the pipeline folder is even read (it does not exist)
    for override, option in [("texture_size=1000", "texture_size"), ("decimation_target=-5", "decimation_target"),
                             ("samplers.shape_slat.steps=0", "samplers.shape_slat.steps"),
                             ("lora_scale.shape_slat=-1", "lora_scale.shape_slat")]:
        assert run(_compose(f"image={tmp_path / 'a.png'}", f"pipeline={tmp_path / 'nowhere'}",
                            f"output={tmp_path / 'out'}", override)) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"trellis2.generate: {option}: ") and len(err.splitlines()) == 1, err
    # a LoRA scale for a stage without adapters: one line naming the adapted stages, before any model loads
    assert run(_compose(f"image={tmp_path / 'a.png'}", f"pipeline={tiny_pipeline_dir}", out,
                        "lora_scale.shape_slat=0.7")) == 2
    err = capsys.readouterr().err.strip()
    assert "lora_scale.shape_slat: no adapter on this stage (this pipeline has no adapters" in err, err
    assert len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_a_repo_id_not_in_the_hugging_face_cache_exits_2_naming_the_cache(tmp_path, capsys, make_image, monkeypatch):
    from trellis2.generate.runner import run

    make_image().save(tmp_path / "a.png")
    (tmp_path / "hub").mkdir()
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.chdir(tmp_path)
    assert run(_compose(f"image={tmp_path / 'a.png'}", "pipeline=microsoft/TRELLIS.2-4B",
                        f"output={tmp_path / 'out'}")) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "hub") in err and "nothing is downloaded" in err
    assert not (tmp_path / "out").exists()
