"""The Python API as the official TRELLIS.2 example scripts write it, on the tiny pipeline: ``from_pretrained`` of a
Hugging Face repo id (a cache built here), ``cuda()`` / ``to()``, ``run(image, ...)[0]``, the mesh fields the
official export reads and the GLB export; the official keywords' list convention (``num_samples``,
``return_latent``) against trellis2's single-result call."""

from __future__ import annotations

import pytest
import torch
import trimesh
from PIL import Image

from trellis2.pipelines import GenerationResult, ImageTo3DPipeline, Trellis2ImageTo3DPipeline
from trellis2.pipelines.release import OFFICIAL_RUN_SEED

FAST_STEPS = 2  # the tiny test pipeline's steps (conftest)
PARAMS = {"steps": FAST_STEPS, "guidance_strength": 7.5, "guidance_rescale": 0.7, "rescale_t": 5.0}


def _same(a: GenerationResult, b: GenerationResult) -> bool:
    return (torch.equal(a.ovoxel.coords, b.ovoxel.coords) and torch.equal(a.vertices, b.vertices)
            and all(torch.equal(a.ovoxel.attrs[k], b.ovoxel.attrs[k]) for k in a.ovoxel.attrs))


def test_official_example_calling_code(make_hf_cache, monkeypatch, tmp_path, tiny_pipeline_dir, generated_image,
                                       one_torch_thread):
    """The official example.py's calls, in its order, with only the paths changed (and a smaller texture)."""
    make_hf_cache(tmp_path / "hub", tiny_pipeline_dir)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.chdir(tmp_path)
    generated_image.save(tmp_path / "T.png")

    pipeline = Trellis2ImageTo3DPipeline.from_pretrained("microsoft/TRELLIS.2-4B")
    if torch.cuda.is_available():
        pipeline.cuda()
    else:
        assert pipeline.to("cpu") is pipeline

    image = Image.open(tmp_path / "T.png")
    mesh = pipeline.run(image)[0]
    mesh.simplify(16777216)  # nvdiffrast limit (a no-op at this size)

    # what the official o_voxel.postprocess.to_glb is given
    assert mesh.vertices.shape[1] == 3 and mesh.faces.shape[1] == 3 and mesh.faces.shape[0] > 0
    assert mesh.attrs.shape == (mesh.coords.shape[0], 6) and mesh.coords.shape[1] == 3
    assert 0.0 <= float(mesh.attrs.min()) and float(mesh.attrs.max()) <= 1.0
    assert mesh.voxel_size == pytest.approx(1.0 / mesh.ovoxel.resolution)
    assert mesh.origin.tolist() == [-0.5, -0.5, -0.5]
    # the vertices lie in the grid that coords index (to a voxel: dual vertices may sit on a voxel's border)
    lo, hi = mesh.vertices.min(0).values, mesh.vertices.max(0).values
    assert bool((lo >= -0.5 - mesh.voxel_size).all()) and bool((hi <= 0.5 + mesh.voxel_size).all())
    base = (mesh.attrs[:, mesh.layout["base_color"]] * 255).round().to(torch.uint8)
    assert torch.equal(base, mesh.ovoxel.attrs["base_color"])
    assert torch.equal((mesh.attrs[:, mesh.layout["roughness"]] * 255).round().to(torch.uint8),
                       mesh.ovoxel.attrs["roughness"])
    assert mesh.info["seed"] == OFFICIAL_RUN_SEED  # the official run's default seed
    assert mesh.info["pipeline_type"] == "1024_cascade"

    pipeline.export_glb(mesh, "sample.glb", decimation_target=1000000, texture_size=64)
    glb = trimesh.load(tmp_path / "sample.glb", force="mesh")
    print(f"example: {mesh.info['mesh']}, GLB {len(glb.faces)} faces")
    assert len(glb.faces) > 0


def test_official_keywords_give_a_list_equal_to_the_single_call(tiny_pipeline, generated_image, one_torch_thread):
    official = tiny_pipeline.run(
        generated_image, seed=7, pipeline_type="512", sparse_structure_sampler_params=PARAMS,
        shape_slat_sampler_params={"steps": FAST_STEPS, "guidance_strength": 5.0},
        tex_slat_sampler_params={"steps": FAST_STEPS}, preprocess_image=True, num_samples=1, return_latent=False,
        progress=False)
    own = tiny_pipeline.run(generated_image, seed=7, pipeline_type="512", progress=False,
                            sampler_params={"sparse_structure": PARAMS,
                                            "shape_slat": {"steps": FAST_STEPS, "guidance_strength": 5.0},
                                            "tex_slat": {"steps": FAST_STEPS}})
    assert isinstance(official, list) and len(official) == 1 and isinstance(own, GenerationResult)
    assert _same(official[0], own)
    assert official[0].info["samplers"]["shape_slat"]["params"]["guidance_strength"] == 5.0


def test_num_samples_are_the_runs_of_consecutive_seeds(tiny_pipeline, generated_image, one_torch_thread):
    results, (shape_slat, tex_slat, res) = tiny_pipeline.run(generated_image, seed=3, num_samples=2,
                                                             pipeline_type="512", return_latent=True, progress=False)
    assert len(results) == 2 and [r.info["seed"] for r in results] == [3, 4]
    assert not _same(results[0], results[1])  # different noise
    assert _same(results[1], tiny_pipeline.run(generated_image, seed=4, pipeline_type="512", progress=False))
    # latents: the samples batched, texture on the shape's voxels, at the result's resolution
    assert shape_slat.batch_size == 2 and tex_slat.batch_size == 2 and res == 512
    assert torch.equal(shape_slat.coords, tex_slat.coords)
    assert shape_slat.num_channels == 32 and tex_slat.num_channels == 32
    assert [int(n) for n in torch.bincount(shape_slat.coords[:, 0].long())] == \
        [r.info["tokens"]["ss_tokens"] for r in results]


def test_spellings_cannot_be_mixed(tiny_pipeline, generated_image):
    with pytest.raises(ValueError, match="sampler_params"):
        tiny_pipeline.run(generated_image, sampler_params={"shape_slat": {"steps": 1}},
                          shape_slat_sampler_params={"steps": 1})
    with pytest.raises(ValueError, match="preprocess"):
        tiny_pipeline.run(generated_image, preprocess=True, preprocess_image=True)
    with pytest.raises(ValueError, match="num_samples"):
        tiny_pipeline.run(generated_image, num_samples=0)


def test_to_moves_every_model_and_returns_the_pipeline(tiny_pipeline_dir, monkeypatch):
    pipe = ImageTo3DPipeline.from_pretrained(tiny_pipeline_dir)
    modules = {id(m): m for m in (*pipe.models.values(), pipe.conditioner)}
    moved = []
    for m in modules.values():
        real = m.to
        monkeypatch.setattr(m, "to", lambda *a, _m=m, _real=real, **k: (moved.append((id(_m), a)), _real(*a, **k))[1])
    assert pipe.to("cpu") is pipe and pipe.device == torch.device("cpu")
    assert {i for i, _ in moved} == set(modules)  # every model and the conditioner
    assert all(a == (torch.device("cpu"),) for _, a in moved)
    assert pipe.cpu() is pipe


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_moves_every_model(tiny_pipeline_dir, generated_image):
    pipe = ImageTo3DPipeline.from_pretrained(tiny_pipeline_dir, low_vram=False)
    assert pipe.cuda() is pipe and pipe.device.type == "cuda"
    assert all(p.is_cuda for m in (*pipe.models.values(), pipe.conditioner) for p in m.parameters())
    r = pipe.run(generated_image, pipeline_type="512", progress=False)
    assert r.faces.shape[0] > 0
    low = ImageTo3DPipeline.from_pretrained(tiny_pipeline_dir, low_vram=True).cuda()
    assert low.low_vram and all(not p.is_cuda for m in low.models.values() for p in m.parameters())
    assert not low.cpu().low_vram  # low_vram applies on CUDA only
