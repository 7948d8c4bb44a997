"""The demo as a user's program sees it: ``python -m trellis2.app`` in a subprocess on 127.0.0.1, driven
through ``gradio_client`` (the same endpoints the page uses)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from demo_harness import FAST_STEPS, demo_process, disc_rgba

pytest.importorskip("gradio")
gradio_client = pytest.importorskip("gradio_client")


def _client(url, tmp_path, name):
    return gradio_client.Client(url, verbose=False, analytics_enabled=False, download_files=str(tmp_path / name),
                                httpx_kwargs={"timeout": 600})


@pytest.mark.timeout(900)
def test_generate_through_gradio_client(demo_pipeline_dir, tmp_path):
    image = tmp_path / "disc.png"
    disc_rgba().save(image)
    with demo_process(demo_pipeline_dir, tmp_path, "--texture-size", "256") as demo:
        print(f"demo answered after {demo.start_s:.1f} s")
        a = _client(demo.url, tmp_path, "a")
        cond = Image.open(a.predict(image=gradio_client.handle_file(str(image)), api_name="/preprocess"))
        assert cond.size[0] == cond.size[1] and cond.mode == "RGB"  # the square, premultiplied crop
        # the page is served before the models load; the first request waited for them
        log = demo.output()
        page_s = float(log.split("page ready ")[1].split(" s")[0])
        loaded_s = float(log.split("models loaded (")[1].split(" s")[0])
        print(f"page ready {page_s:.1f} s, models loaded {loaded_s:.1f} s after start")
        assert log.index("page ready") < log.index("models loaded") and page_s < loaded_s

        seed, viewer_glb, download_glb, _, info, more = a.predict(image=gradio_client.handle_file(str(image)), seed=5,
                                                                api_name="/generate")
        assert info["views"] == 1 and not more
        assert seed == 5 and info["seed"] == 5
        assert info["samplers"]["shape_slat"]["params"]["steps"] == FAST_STEPS  # the pipeline's own default
        assert info["glb"]["texture_size"] == 256  # --texture-size sets what the page starts with
        scene = trimesh.load(viewer_glb, force="scene")
        meshes = list(scene.geometry.values())
        assert meshes and sum(len(m.faces) for m in meshes) == info["glb"]["faces"] > 0
        texture = meshes[0].visual.material.baseColorTexture
        assert texture is not None and texture.size == (256, 256)
        assert download_glb["interactive"] and Path(download_glb["value"]).name == Path(viewer_glb).name

        # a second user: its own session folder; every page setting reaches the pipeline
        b = _client(demo.url, tmp_path, "b")
        seed_b, glb_b, _, _, info_b, _ = b.predict(image=gradio_client.handle_file(str(image)), seed=5,
                                               randomize_seed=True, pipeline_type="512", shape_slat__steps=1,
                                               tex_slat__guidance_strength=2.5, decimation_target=2000,
                                               api_name="/generate")
        assert info_b["seed"] == seed_b and info_b["pipeline_type"] == "512" and info_b["resolution"] == 512
        assert info_b["samplers"]["shape_slat"]["params"]["steps"] == 1
        assert info_b["samplers"]["tex_slat"]["params"]["guidance_strength"] == 2.5
        assert info_b["glb"]["faces"] <= 2000
        assert trimesh.load(glb_b, force="scene").geometry
        # several views of one object: the gallery's images condition with the first, in the chosen mode
        side = tmp_path / "side.png"
        disc_rgba().transpose(Image.Transpose.FLIP_LEFT_RIGHT).save(side)
        _, _, _, _, info_m, more_m = b.predict(image=gradio_client.handle_file(str(image)), seed=5,
                                               more_views=[{"image": gradio_client.handle_file(str(side))}],
                                               multi_image="multidiffusion", shape_slat__steps=1, texture_size=256,
                                               api_name="/generate")
        assert info_m["views"] == 2 and set(info_m["multi_image"].values()) == {"multidiffusion"}, info_m
        assert len(more_m) == 1  # the second view's conditioning image
        folders = sorted(p for p in demo.sessions_dir.iterdir() if p.is_dir())
        assert len(folders) == 2, folders
        assert all(len(list(f.glob("*.glb"))) == 1 for f in folders)

        # texturing: a box without UVs keeps its shape and gets xatlas UVs and baked textures
        box = tmp_path / "box.glb"
        trimesh.creation.box(extents=(1.0, 0.6, 0.4)).export(box)
        seed_t, glb_t, _, _, info_t, _ = a.predict(mesh=gradio_client.handle_file(str(box)),
                                                image=gradio_client.handle_file(str(image)), seed=7,
                                                texture_size=256, tex_slat__steps=1, api_name="/texture")
        assert seed_t == info_t["seed"] == 7 and info_t["samplers"]["tex_slat"]["params"]["steps"] == 1
        assert info_t["mesh"]["uv_sources"] == ["xatlas"] and info_t["glb"]["texture_sizes"] == [256]
        textured = list(trimesh.load(glb_t, force="scene").geometry.values())
        assert len(textured) == 1 and len(textured[0].faces) == 12
        assert np.allclose(textured[0].bounds, trimesh.load(box, force="mesh").bounds, atol=1e-6)
        assert textured[0].visual.material.baseColorTexture.size == (256, 256)
        proc = demo.proc
    assert proc.returncode == 0, demo.output()
    assert not demo.sessions_dir.exists()  # every session's files go with the server


@pytest.mark.timeout(600)
def test_gradio_files_go_with_the_server_and_a_corrupt_upload_is_one_line(demo_pipeline_dir, tmp_path):
    cache = tmp_path / "gradio-temp"
    image, broken = tmp_path / "disc.png", tmp_path / "broken.png"
    disc_rgba().save(image)
    broken.write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    with demo_process(demo_pipeline_dir, tmp_path, env={"GRADIO_TEMP_DIR": str(cache)}) as demo:
        client = _client(demo.url, tmp_path, "c")
        api = client.view_api(print_info=False, return_format="dict")
        params = api["named_endpoints"]["/generate"]["parameters"]
        size = next(p for p in params if p["parameter_name"] == "texture_size")
        assert size["type"]["type"] == "integer" and 1024 in size["type"]["enum"], size
        client.predict(image=gradio_client.handle_file(str(image)), api_name="/preprocess")
        assert any(p.is_file() for p in cache.rglob("*"))  # the upload and the result, for the client
        with pytest.raises(Exception) as err:
            client.predict(image=gradio_client.handle_file(str(broken)), api_name="/preprocess")
        message = str(err.value).strip()
        assert "broken.png: not a readable image" in message and "\n" not in message, message
        assert "cannot identify" not in message  # not PIL's words with gradio's cache path
        proc = demo.proc
    assert proc.returncode == 0, demo.output()
    assert not [p for p in cache.rglob("*") if p.is_file()]  # SIGTERM: gradio's files went with the server


def test_bad_pipeline_folder_exits_2_naming_it(tmp_path):
    missing = tmp_path / "no_such_pipeline"
    r = subprocess.run([sys.executable, "-m", "trellis2.app", "--pipeline", str(missing), "--port", "1"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 2, r.stderr
    assert str(missing) in r.stderr
