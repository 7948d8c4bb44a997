"""The texturing pipeline on the tiny random pipeline: the output GLB keeps the input's scene, vertices,
faces and UVs (xatlas UVs for a mesh without any), PBR textures with inpainted seams, seed determinism,
clear errors for bad meshes, the texturing spec and the CLI's ``mesh=`` mode."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from trellis2.models import load_model
from trellis2.ovoxel import (AssetLoadError, AssetNotFoundError, EmptyMeshError, NonFiniteVerticesError, load_asset,
                             mesh_to_ovoxel, voxelize_material, y_up_to_z_up)
from trellis2.pipelines import TexturingPipeline, load_texturing_mesh, read_texturing_spec
from trellis2.pipelines.texturing import bake_mesh, part_texture_sizes
from trellis2.pipelines.release import PAPER_SHAPE_ENCODER_CONFIG, TEXTURING_MODEL_KEYS
from trellis2.pipelines.spec import PipelineConfigError
from trellis2.ovoxel.quality import mesh_quality

TEXTURE = 64


@pytest.fixture(scope="session")
def texturing_pipeline(tiny_pipeline_dir):
    return TexturingPipeline.from_pretrained(tiny_pipeline_dir)


def _texture(pipe, mesh, image, path=None, **kw):
    result = pipe.run(mesh, image, texture_size=TEXTURE, progress=False, **kw)
    if path is not None:
        pipe.export_glb(result, path, progress=False)
    return result


def _nodes(scene: trimesh.Scene) -> dict:
    return {str(n): (scene.graph[n][0], scene.geometry[scene.graph[n][1]]) for n in scene.graph.nodes_geometry}


def _pbr(geom, size=TEXTURE):
    mat = geom.visual.material
    assert isinstance(mat, trimesh.visual.material.PBRMaterial)
    assert mat.baseColorTexture.size == (size, size) and mat.metallicRoughnessTexture.size == (size, size)
    return mat


@pytest.mark.parametrize("name", ["Duck.glb", "BoxTextured.glb", "nested.glb"])  # nested: 3 nodes, 3 transforms
def test_mesh_with_uvs_keeps_scene_vertices_faces_and_uvs(texturing_pipeline, shared_meshes, generated_image, tmp_path,
                                                          name, one_torch_thread):
    src = shared_meshes / name
    out = tmp_path / "textured.glb"
    r = _texture(texturing_pipeline, src, generated_image, out, seed=0)
    print(f"{name}: {r.info['tokens']}, coverage {r.info['mesh']['texel_coverage']}, timings {r.info['timings_s']}")
    assert r.info["mesh"]["uv_sources"] == ["mesh"] * len(r.parts)
    assert all(v.shape[0] == r.ovoxel.num_voxels for v in r.ovoxel.attrs.values())
    a, b = _nodes(trimesh.load(src, process=False)), _nodes(trimesh.load(out, process=False))
    assert set(a) == set(b) == {p.node for p in r.parts}
    # the report of the scene as shipped (parts by their transforms): the input's own geometry
    source = trimesh.load(src, force="mesh", process=False)
    assert r.info["mesh_quality"]["faces"] == len(source.faces)
    assert r.info["mesh_quality"]["components"] == mesh_quality(source.vertices, source.faces)["components"]
    sizes = {p.node: p.base_color.shape[0] for p in r.parts}
    assert max(sizes.values()) == TEXTURE  # the largest part; the others scale with their surface
    for node, (ta, ga) in a.items():
        tb, gb = b[node]
        np.testing.assert_array_equal(tb, ta)                                 # node transform
        np.testing.assert_array_equal(gb.vertices, ga.vertices)               # the same array, bit for bit
        np.testing.assert_array_equal(gb.faces, ga.faces)
        np.testing.assert_array_equal(gb.visual.uv, ga.visual.uv)             # existing UVs kept (tiling too)
        base = np.asarray(_pbr(gb, sizes[node]).baseColorTexture)
        assert base.shape[2] == 4 and base[..., :3].std() > 1.0   # voxels were sampled


def test_normalisation_is_the_documented_one_and_undoes_exactly(shared_meshes):
    src = shared_meshes / "Duck.glb"
    mesh = load_texturing_mesh(src)
    asset = load_asset(src)  # the project's loader: the same frame and normalisation as the training data
    np.testing.assert_allclose(mesh.center, asset.center, rtol=0, atol=1e-6)
    assert mesh.scale == pytest.approx(asset.scale, rel=1e-6) and mesh.converted_from_y_up
    lo, hi = mesh.normalized[0].min(0), mesh.normalized[0].max(0)
    assert (hi - lo).max() == pytest.approx(0.99999, abs=1e-6) and np.abs(lo + hi).max() < 1e-6
    part = mesh.parts[0]
    placed = trimesh.transformations.transform_points(part.vertices, part.transform)
    undone = mesh.normalized[0].astype(np.float64) / mesh.scale + mesh.center
    np.testing.assert_allclose(undone, y_up_to_z_up(placed), rtol=0, atol=1e-6 * np.ptp(placed, axis=0).max())


def test_mesh_without_uvs_gets_xatlas_uvs_and_a_base_color_texture(texturing_pipeline, shared_meshes, generated_image,
                                                                  tmp_path, one_torch_thread):
    src = shared_meshes / "monkey.glb"
    assert getattr(trimesh.load(src, force="mesh", process=False).visual, "uv", None) is None
    out = tmp_path / "monkey.glb"
    r = _texture(texturing_pipeline, src, generated_image, out, seed=0)
    assert r.info["mesh"]["uv_sources"] == ["xatlas"]
    (ta, ga), = _nodes(trimesh.load(src, process=False)).values()
    (tb, gb), = _nodes(trimesh.load(out, process=False)).values()
    np.testing.assert_array_equal(tb, ta)
    # vertices duplicated along the xatlas seams only: the very same triangles, the same positions
    np.testing.assert_array_equal(gb.vertices[gb.faces], ga.vertices[ga.faces])
    np.testing.assert_array_equal(gb.vertices, ga.vertices[r.parts[0].vertex_map])
    uv = np.asarray(gb.visual.uv)
    assert uv.shape == (len(gb.vertices), 2) and uv.min() >= 0.0 and uv.max() <= 1.0
    base = np.asarray(_pbr(gb).baseColorTexture)
    print(f"xatlas: {len(ga.vertices)} → {len(gb.vertices)} vertices, coverage {r.parts[0].coverage:.3f}")
    assert 0.2 < r.parts[0].coverage < 1.0 and base[..., :3].std() > 1.0


@pytest.mark.parametrize("name", ["Duck.glb", "BoxTextured.glb", "fuze.obj"])  # glTF; tiled UVs (u up to 6); OBJ
def test_baking_the_mesh_own_material_gives_back_its_texture(shared_meshes, name):
    """The O-Voxel of the mesh's own texture (the training data's voxelisation), baked onto the mesh's UVs,
    reproduces that texture on the UV islands: UV convention, tiling, frame and normalisation all agree."""
    import cv2

    src = shared_meshes / name
    mesh, asset = load_texturing_mesh(src), load_asset(src)
    ov = mesh_to_ovoxel(*mesh.welded(), 128)
    ov.attrs = voxelize_material(asset, ov)
    part, = bake_mesh(mesh, ov, 128)
    tex = next(m.base_color_texture for m in asset.materials if m.base_color_texture is not None)
    ref = cv2.resize(tex, (128, 128), interpolation=cv2.INTER_AREA)[..., :3].astype(np.float64)
    got, c = part.base_color[..., :3].astype(np.float64), part.covered
    err = np.abs(got[c] - ref[c]).mean()
    flipped = min(np.abs(got[c] - ref[::-1][c]).mean(), np.abs(got[c] - ref[:, ::-1][c]).mean())
    print(f"{name}: coverage {c.mean():.3f}, mean |baked − texture| {err:.2f} (flipped texture: {flipped:.2f})")
    assert part.uv_source == "mesh" and err < 12.0 and err < flipped / 3


def test_uvs_covering_no_texel_are_replaced_and_a_constant_material_bakes_constant(tmp_path):
    box = trimesh.creation.box(extents=[1.0, 0.5, 0.25])
    box.visual = trimesh.visual.TextureVisuals(uv=np.zeros((len(box.vertices), 2)))
    box.export(str(tmp_path / "flat_uvs.obj"))
    mesh = load_texturing_mesh(tmp_path / "flat_uvs.obj")
    assert mesh.parts[0].uvs is not None and not mesh.converted_from_y_up  # OBJ keeps its axes
    ov = mesh_to_ovoxel(*mesh.welded(), 32)
    n = ov.num_voxels
    ov.attrs = {"base_color": torch.tensor([[200, 40, 90]], dtype=torch.uint8).repeat(n, 1),
                "metallic": torch.full((n, 1), 30, dtype=torch.uint8), "roughness": torch.full((n, 1), 170, dtype=torch.uint8),
                "alpha": torch.full((n, 1), 255, dtype=torch.uint8)}
    part, = bake_mesh(mesh, ov, 64)
    assert part.uv_source == "xatlas" and part.covered.any()
    np.testing.assert_array_equal(part.vertices[part.faces], mesh.parts[0].vertices[mesh.parts[0].faces])
    # the sampled texels hold the constant exactly (trilinear weights renormalise over the occupied voxels),
    # the inpainted ones up to Telea's rounding
    c = part.covered
    assert (part.base_color[c] == [200, 40, 90, 255]).all() and (part.metallic_roughness[c][:, 1:] == [170, 30]).all()
    assert np.abs(part.base_color[~c].astype(int) - [200, 40, 90, 255]).max() <= 5
    assert np.abs(part.metallic_roughness[~c][:, 1:].astype(int) - [170, 30]).max() <= 5


def test_seams_are_inpainted_from_the_islands(texturing_pipeline, shared_meshes, generated_image, one_torch_thread):
    from scipy.ndimage import binary_dilation, maximum_filter, minimum_filter

    part = _texture(texturing_pipeline, shared_meshes / "Duck.glb", generated_image, seed=1).parts[0]
    covered = part.covered
    assert 0.2 < covered.mean() < 0.95
    ring = binary_dilation(covered, iterations=2) & ~covered  # the texels a bilinear lookup at a seam reads
    for img in (part.base_color, part.metallic_roughness[..., 1:]):
        for c in range(img.shape[2]):
            ch = img[..., c].astype(np.int32)
            big = np.iinfo(np.int32).max
            lo = minimum_filter(np.where(covered, ch, big), size=9)
            hi = maximum_filter(np.where(covered, ch, -1), size=9)
            # every ring texel takes its value from the island texels around it (never the unfilled 0)
            assert ((ch[ring] >= lo[ring] - 2) & (ch[ring] <= hi[ring] + 2)).all()


def test_same_seed_gives_identical_glb_bytes(texturing_pipeline, shared_meshes, generated_image, tmp_path,
                                             one_torch_thread):
    paths = []
    for i, seed in enumerate((3, 3, 4)):
        paths.append(tmp_path / f"{i}.glb")
        _texture(texturing_pipeline, shared_meshes / "BoxTextured.glb", generated_image, paths[-1], seed=seed)
    a, b, c = (p.read_bytes() for p in paths)
    assert a == b
    assert a != c  # the seed matters


def test_bad_meshes_raise_clear_errors(texturing_pipeline, tmp_path, generated_image):
    with pytest.raises(AssetNotFoundError, match="nowhere.glb"):
        texturing_pipeline.run(tmp_path / "nowhere.glb", generated_image, progress=False)
    (tmp_path / "empty.obj").write_bytes(b"")
    with pytest.raises(AssetLoadError, match="empty.obj.*0 bytes"):
        load_texturing_mesh(tmp_path / "empty.obj")
    (tmp_path / "garbage.glb").write_bytes(b"not a glb at all")
    with pytest.raises(AssetLoadError, match="garbage.glb"):
        load_texturing_mesh(tmp_path / "garbage.glb")
    (tmp_path / "mesh.fbx").write_bytes(b"x")
    with pytest.raises(AssetLoadError, match="unsupported mesh format '.fbx'"):
        load_texturing_mesh(tmp_path / "mesh.fbx")
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(EmptyMeshError, match="points.obj"):
        load_texturing_mesh(tmp_path / "points.obj")
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(NonFiniteVerticesError, match="nan.obj"):
        load_texturing_mesh(tmp_path / "nan.obj")


def test_texturing_spec_and_bad_settings(tiny_pipeline_dir, texturing_pipeline, tmp_path, generated_image,
                                         shared_meshes):
    spec = read_texturing_spec(tiny_pipeline_dir)
    assert set(TEXTURING_MODEL_KEYS) <= set(spec.models) and set(spec.samplers) == {"tex_slat"}
    assert spec.extra["resolution"] == texturing_pipeline.resolution == 64  # the tiny pipeline's lowered value
    cfg = json.loads((tiny_pipeline_dir / "texturing_pipeline.json").read_text())
    assert cfg["name"] == "Trellis2TexturingPipeline"
    del cfg["args"]["models"]["shape_slat_encoder"]
    (tmp_path / "texturing_pipeline.json").write_text(json.dumps(cfg))
    with pytest.raises(PipelineConfigError, match="shape_slat_encoder"):
        read_texturing_spec(tmp_path)
    (tmp_path / "sub").mkdir()
    with pytest.raises(FileNotFoundError, match="texturing_pipeline"):
        read_texturing_spec(tmp_path / "sub")
    mesh = shared_meshes / "BoxTextured.glb"
    with pytest.raises(ValueError, match="multiple of the shape encoder's ×16"):
        texturing_pipeline.run(mesh, generated_image, resolution=100, progress=False)
    with pytest.raises(ValueError, match="power of two"):
        texturing_pipeline.run(mesh, generated_image, texture_size=100, progress=False)
    with pytest.raises(ValueError, match="unknown stage"):
        texturing_pipeline.run(mesh, generated_image, sampler_params={"shape_slat": {"steps": 1}}, progress=False)


def test_paper_shape_encoder_has_the_official_parameters(design_dir):
    official = json.loads((design_dir / "official-state-dicts.json").read_text())
    entry = official["shape_vae_next_dc_f16c32_fp16:encoder:FlexiDualGridVaeEncoder"]
    with torch.device("meta"):
        enc = load_model(PAPER_SHAPE_ENCODER_CONFIG)
    assert sum(p.numel() for p in enc.parameters()) == entry["num_params"]
    assert {k: list(v.shape) for k, v in enc.state_dict().items()} == entry["state_dict"]


def _compose(*overrides):
    from hydra import compose, initialize_config_dir

    from trellis2.generate import CONFIG_DIR

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name="generate", overrides=list(overrides))


def _tiles(sheet_path, side):
    """The 2 × 4 tiles of a preview sheet, as (8, side, side, 3) uint8."""
    sheet = np.asarray(Image.open(sheet_path).convert("RGB"))
    assert sheet.shape == (2 * side, 4 * side, 3)
    return sheet.reshape(2, side, 4, side, 3).transpose(0, 2, 1, 3, 4).reshape(8, side, side, 3)


def test_cli_textures_a_mesh_and_reports_bad_inputs_in_one_line(tiny_pipeline_dir, shared_meshes, tmp_path, capsys,
                                                               make_image, one_torch_thread):
    from trellis2.generate.runner import run

    make_image().save(tmp_path / "a.png")
    common = [f"pipeline={tiny_pipeline_dir}", "threads=1", "progress=false", f"texture_size={TEXTURE}",
              "preview_resolution=32"]
    src = shared_meshes / "BoxTextured.glb"
    assert run(_compose(f"mesh={src}", "seed=2", "samplers.tex_slat.steps=1", f"image={tmp_path / 'a.png'}",
                        f"output={tmp_path / 'out'}", *common)) == 0
    record = json.loads((tmp_path / "out" / "BoxTextured.json").read_text())
    assert record["status"] == "ok" and record["seed"] == 2 and record["resolution"] == 64
    assert record["samplers"]["tex_slat"]["params"]["steps"] == 1
    assert {"voxelize", "shape_encode", "material", "material_decode", "bake", "glb", "preview"} <= set(record["timings_s"])
    assert record["outputs"]["input"] == "BoxTextured_input.png"
    assert Image.open(tmp_path / "out" / "BoxTextured_input.png").mode == "RGB"
    out = trimesh.load(tmp_path / "out" / "BoxTextured.glb", force="mesh", process=False)
    np.testing.assert_array_equal(out.vertices, trimesh.load(src, force="mesh", process=False).vertices)
    # the preview frames the whole (unit-cube) box in every tile: each tile's border is background only
    tiles = _tiles(tmp_path / "out" / "BoxTextured.png", 32)
    ring = np.concatenate([tiles[:, 0], tiles[:, -1], tiles[:, :, 0], tiles[:, :, -1]], axis=1)
    assert (ring >= 250).all(), f"the object touches a tile edge in tiles {sorted(set(np.nonzero(ring < 250)[0]))}"
    assert ((tiles < 250).any(axis=-1).mean(axis=(1, 2)) > 0.1).all()  # and it is there, not a speck
    capsys.readouterr()
    (tmp_path / "broken.glb").write_bytes(b"broken")
    (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "BoxTextured.glb").write_bytes(src.read_bytes())
    image, output, broken = f"image={tmp_path / 'a.png'}", f"output={tmp_path / 'out'}", str(tmp_path / "broken.png")
    for overrides, needle in [([f"mesh={tmp_path / 'broken.glb'}", image, output], "broken.glb"),
                              ([f"mesh={tmp_path / 'missing.obj'}", image, output], "missing.obj"),
                              ([f"mesh={src}", "resolution=100", image, output], "resolution"),
                              ([f"mesh={src}", f"image={broken}", output], broken),
                              ([f"mesh={mine / 'BoxTextured.glb'}", image, f"output={mine}"], "overwrite the input")]:
        assert run(_compose(*overrides, *common)) == 2
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1, err
        assert err.count(broken) <= 1, err  # a path is named once
    assert (mine / "BoxTextured.glb").read_bytes() == src.read_bytes()
    assert sorted(p.name for p in mine.iterdir()) == ["BoxTextured.glb"]


def test_part_texture_sizes_follow_the_parts_surfaces(tmp_path):
    scene = trimesh.Scene()
    for k, edge in enumerate((1.0, 0.3, 0.1, 0.01)):  # areas ∝ edge²: sizes ∝ edge, powers of two
        scene.add_geometry(trimesh.creation.box(extents=[edge] * 3), node_name=f"box{k}", geom_name=f"box{k}",
                           transform=trimesh.transformations.translation_matrix([2.0 * k, 0, 0]))
    scene.export(str(tmp_path / "boxes.glb"))
    mesh = load_texturing_mesh(tmp_path / "boxes.glb")
    sizes = dict(zip((p.node for p in mesh.parts), part_texture_sizes(mesh, 1024)))
    assert sizes == {"box0": 1024, "box1": 512, "box2": 128, "box3": 64}  # 1024·(1, 0.3, 0.1, 0.01) rounded up, ≥ 64
    assert part_texture_sizes(mesh, 32) == [32] * 4                          # never above the requested size
