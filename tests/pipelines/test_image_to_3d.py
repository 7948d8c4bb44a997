"""The image-to-3D pipeline on the tiny random pipeline: every type runs, seeds reproduce, the 1536
cascade's token cap lowers the resolution, the empty-occupancy fallback, GLB content."""

from __future__ import annotations

import pytest
import torch
import trimesh

from trellis2.pipelines import ImageTo3DPipeline, requantize_coords

TYPES = {"512": 512, "1024": 1024, "1024_cascade": 1024, "1536_cascade": 1536}


def _run(pipe: ImageTo3DPipeline, image, **kw):
    return pipe.run(image, progress=False, **kw)


@pytest.mark.parametrize("ptype", [pytest.param(t, marks=pytest.mark.slow) if t == "1536_cascade" else t
                                   for t in sorted(TYPES)])
def test_every_pipeline_type_runs(tiny_pipeline, generated_image, ptype, one_torch_thread):
    r = _run(tiny_pipeline, generated_image, pipeline_type=ptype, seed=0)
    print(f"{ptype}: tokens {r.info['tokens']}, faces {r.info['mesh']['faces']}, "
          f"stages {sorted(r.info['timings_s'])}")
    assert r.info["pipeline_type"] == ptype
    assert r.info["resolution"] == TYPES[ptype]  # the tiny decoder is ×16 like the release's
    assert r.ovoxel.resolution == TYPES[ptype]
    assert int(r.ovoxel.coords.max()) < TYPES[ptype]
    assert r.faces.shape[0] > 0 and r.info["tokens"]["ss_tokens"] >= 1
    assert set(r.ovoxel.attrs) == {"base_color", "metallic", "roughness", "alpha"}
    assert all(v.shape[0] == r.ovoxel.num_voxels for v in r.ovoxel.attrs.values())
    expected = {"preprocess", "condition", "sparse_structure", "shape", "shape_decode", "material",
                "material_decode", "mesh"} | ({"cascade", "shape_cascade"} if ptype.endswith("cascade") else set())
    assert set(r.info["timings_s"]) == expected
    if ptype == "1024":  # the 1024 type keeps the 64³ occupancy: as many tokens as occupied cells
        assert r.info["tokens"]["ss_tokens"] == r.info["tokens"]["ss_occupied"]
    if ptype == "512":
        assert "cond_1024" not in r.info["tokens"]


def test_same_seed_gives_identical_glb_bytes(tiny_pipeline, generated_image, tmp_path, one_torch_thread):
    paths = []
    for i, seed in enumerate((3, 3, 4)):
        r = _run(tiny_pipeline, generated_image, pipeline_type="512", seed=seed)
        paths.append(tmp_path / f"{i}.glb")
        tiny_pipeline.export_glb(r, paths[-1], decimation_target=5000, texture_size=64)
    a, b, c = (p.read_bytes() for p in paths)
    print(f"GLB sizes: {len(a)}, {len(b)}, {len(c)} bytes")
    assert a == b
    assert a != c  # the seed matters


def test_glb_has_faces_and_pbr_textures(tiny_pipeline, generated_image, tmp_path, one_torch_thread):
    r = _run(tiny_pipeline, generated_image, pipeline_type="1024_cascade", seed=0)
    path = tmp_path / "a.glb"
    tiny_pipeline.export_glb(r, path, decimation_target=2000, texture_size=128)
    mesh = trimesh.load(path, force="mesh")
    mat = mesh.visual.material
    print(f"GLB: {len(mesh.faces)} faces, textures {mat.baseColorTexture.size} / {mat.metallicRoughnessTexture.size}")
    assert 0 < len(mesh.faces) <= 2000
    assert isinstance(mat, trimesh.visual.material.PBRMaterial)
    assert mat.baseColorTexture.size == (128, 128) and mat.metallicRoughnessTexture.size == (128, 128)
    assert r.info["glb"]["faces"] == len(mesh.faces)
    q = r.info["mesh_quality"]
    assert q["faces"] == len(mesh.faces) and q["welded_vertices"] <= len(mesh.vertices)
    assert q["watertight"] == (q["boundary_edges"] == 0 and q["non_manifold_edges"] == 0)


@pytest.mark.slow
def test_1536_token_cap_lowers_the_resolution(tiny_pipeline, generated_image, one_torch_thread):
    free = _run(tiny_pipeline, generated_image, pipeline_type="1536_cascade", seed=0)
    n1536 = free.info["tokens"]["cascade_tokens"]
    assert free.info["fallbacks"]["cascade_lowered"] == [] and free.info["resolution"] == 1536
    capped = _run(tiny_pipeline, generated_image, pipeline_type="1536_cascade", seed=0, max_num_tokens=n1536)
    lowered = capped.info["fallbacks"]["cascade_lowered"]
    print(f"1536 tokens {n1536}; capped at {n1536}: lowered through {lowered} to {capped.info['resolution']} "
          f"with {capped.info['tokens']['cascade_tokens']} tokens")
    assert lowered and lowered[0] == {"resolution": 1536, "tokens": n1536}
    assert [x["resolution"] for x in lowered] == list(range(1536, capped.info["resolution"], -128))
    assert all(x["tokens"] >= n1536 for x in lowered)
    assert capped.info["tokens"]["cascade_tokens"] < n1536 or capped.info["resolution"] == 1024
    assert capped.info["resolution"] % 128 == 0 and 1024 <= capped.info["resolution"] < 1536
    floor = _run(tiny_pipeline, generated_image, pipeline_type="1536_cascade", seed=0, max_num_tokens=1)
    assert floor.info["resolution"] == 1024  # never below the 1024 floor


def test_empty_occupancy_falls_back_to_top_k(tiny_pipeline, generated_image, one_torch_thread):
    bias = tiny_pipeline.models["sparse_structure_decoder"].out_layer[-1].bias
    saved = bias.detach().clone()
    try:
        with torch.no_grad():
            bias.sub_(1e4)  # every logit < 0
        r = _run(tiny_pipeline, generated_image, pipeline_type="1024", seed=0)
    finally:
        with torch.no_grad():
            bias.copy_(saved)
    k = tiny_pipeline.ss_fallback_topk
    print(f"occupied {r.info['tokens']['ss_occupied']}, fallback {r.info['fallbacks']}")
    assert r.info["tokens"]["ss_occupied"] == 0
    assert r.info["fallbacks"]["ss_topk"] == k and r.info["tokens"]["ss_tokens"] == k


def test_sampler_overrides_reach_the_sampler(tiny_pipeline, generated_image, one_torch_thread):
    r = _run(tiny_pipeline, generated_image, pipeline_type="512", seed=0,
             sampler_params={"tex_slat": {"steps": 1, "guidance_strength": 2.0}})
    assert r.info["samplers"]["tex_slat"]["params"]["steps"] == 1
    assert r.info["samplers"]["tex_slat"]["params"]["guidance_strength"] == 2.0
    assert r.info["samplers"]["shape_slat"]["params"]["guidance_strength"] == 7.5  # official, untouched
    with pytest.raises(ValueError, match="unknown sampler parameter"):
        _run(tiny_pipeline, generated_image, sampler_params={"tex_slat": {"stepz": 1}})
    with pytest.raises(ValueError, match="unknown stage"):
        _run(tiny_pipeline, generated_image, sampler_params={"texture": {"steps": 1}})


def test_requantize_is_the_official_cascade_quantisation():
    g = torch.Generator().manual_seed(0)
    c = torch.randint(0, 512, (5000, 3), generator=g)
    q = requantize_coords(c, 512, 64)
    assert torch.equal(q, torch.unique((c // 8).int(), dim=0))  # 512³ → 64³ is c // 8
    q96 = requantize_coords(c, 512, 96)
    assert int(q96.max()) < 96 and int(q96.min()) >= 0
    assert torch.equal(q96, torch.unique(((c.float() + 0.5) / 512 * 96).int(), dim=0))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.gpu
def test_low_vram_on_cuda_keeps_models_on_the_cpu_between_stages(tiny_pipeline_dir, generated_image):
    pipe = ImageTo3DPipeline.from_pretrained(tiny_pipeline_dir, device="cuda", low_vram=True)
    r = _run(pipe, generated_image, pipeline_type="1024_cascade", seed=0)
    assert all(next(m.parameters()).device.type == "cpu" for m in pipe.models.values())
    assert r.faces.shape[0] > 0 and r.info["device"] == "cuda"
    eager = ImageTo3DPipeline.from_pretrained(tiny_pipeline_dir, device="cuda", low_vram=False)
    assert all(next(m.parameters()).device.type == "cuda" for m in eager.models.values())
    r2 = _run(eager, generated_image, pipeline_type="1024_cascade", seed=0)
    assert r2.info["tokens"] == r.info["tokens"]  # same seed, same stages: only the placement differs
