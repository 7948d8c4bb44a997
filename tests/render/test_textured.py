from __future__ import annotations

import math

import pytest
import torch

from trellis2.ovoxel import Material
from trellis2.render import (
    Camera,
    MaterialTextures,
    PointLights,
    TexturedMesh,
    eval_cameras,
    load_textured_mesh,
    render_textured,
    sample_texture,
)


def test_sample_texture_convention():
    # 2×2 texture: row 0 is the top of the image (v = 1 in trimesh's convention), texel centres at +0.5
    tex = torch.tensor([[[1.0], [2.0]], [[3.0], [4.0]]])
    uv = torch.tensor([[0.25, 0.75], [0.75, 0.75], [0.25, 0.25], [0.75, 0.25], [0.5, 0.75], [1.25, 0.75]])
    out = sample_texture(tex, uv)[:, 0]
    assert torch.allclose(out, torch.tensor([1.0, 2.0, 3.0, 4.0, 1.5, 1.0]))  # last: wraps (REPEAT)


def _two_planes(front_mode: str, cutoff: float = 0.5) -> TexturedMesh:
    """A front plane (x-y, z = 0.2, facing the camera on +z) over an opaque back plane (z = -0.2)."""
    quad = torch.tensor([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    verts = torch.cat([torch.cat([quad, torch.full((4, 1), 0.2)], 1), torch.cat([quad * 1.5, torch.full((4, 1), -0.2)], 1)])
    faces = torch.tensor([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    uvs = torch.cat([(quad + 0.5), (quad + 0.5)])
    # front texture: white, alpha 0.3 on its left half (u < 0.5), 0.9 on the right half
    tex = torch.ones(4, 4, 4)
    tex[:, :2, 3] = 0.3
    tex[:, 2:, 3] = 0.9
    front = Material(base_color_factor=[1.0, 1.0, 1.0, 1.0], metallic_factor=0.0, roughness_factor=1.0,
                     alpha_mode=front_mode, alpha_cutoff=cutoff)
    back = Material(base_color_factor=[0.0, 0.0, 1.0, 1.0], metallic_factor=0.0, roughness_factor=1.0)
    # float textures passed as they are (the path a texture that requires grad takes)
    textures = [MaterialTextures(tex, None), MaterialTextures(None, None)]
    return TexturedMesh(verts, faces, uvs, None, torch.tensor([0, 0, 1, 1]), [front, back], textures=textures)


@pytest.fixture(scope="module")
def top_camera():
    return Camera.from_look_at(torch.tensor([[0.0, 0.0, 10.0]]), up=torch.tensor([0.0, 1.0, 0.0]),
                               fov=math.radians(5.0), width=32)


@pytest.mark.parametrize("mode", ["OPAQUE", "MASK", "BLEND"])
def test_alpha_modes_and_depth_peeling(mode, top_camera):
    mesh = _two_planes(mode)
    out = render_textured(mesh, top_camera, ambient=1.0, antialias=False)
    rgba = out["rgba"][0]
    left, right = rgba[:, 16, 10], rgba[:, 16, 22]  # image x grows with world x here
    assert float(left[3]) == pytest.approx(1.0) and float(right[3]) == pytest.approx(1.0)
    if mode == "OPAQUE":  # white front everywhere
        assert float(left[2] - left[0]) < 0.05 and float(right[2] - right[0]) < 0.05
    elif mode == "MASK":  # alpha 0.3 is cut away (blue back plane shows), 0.9 is kept (white)
        assert float(left[2]) > 0.5 and float(left[0]) < 0.3 * float(right[0])
        assert float(right[2] - right[0]) < 0.05
    else:  # BLEND: 30 % white over blue on the left, 90 % on the right
        assert 0.2 < float(left[0]) < 0.85 and float(left[2]) > float(left[0])
        assert float(right[0]) > float(left[0])
    # only the front plane's material is reported for the nearest layer
    assert float(out["alpha"][0, 0, 16, 10]) == pytest.approx({"OPAQUE": 1.0, "MASK": 0.0, "BLEND": 0.3}[mode], abs=1e-5)


def test_duck_renders_yellow_with_texture(shared_meshes):
    duck = load_textured_mesh(shared_meshes / "Duck.glb")
    assert len(duck.materials) == 1 and duck.materials[0].base_color_texture is not None
    assert duck.uvs is not None and duck.vertex_normals is not None
    lo, hi = duck.vertices.min(0).values, duck.vertices.max(0).values
    assert float((hi - lo).max()) == pytest.approx(0.99999, abs=1e-5)
    cams = eval_cameras(96)
    lights = PointLights(cams.position[:, None] * 0.8, torch.ones(4, 1, 3))
    out = render_textured(duck, cams, lights=lights)
    rgba = out["rgba"]
    covered = rgba[:, 3] > 0.99
    assert covered.float().mean() > 0.2
    rgb = rgba[:, :3].permute(0, 2, 3, 1)[covered]
    med = rgb.median(0).values
    assert float(med[0]) > 0.6 and float(med[1]) > 0.5 and float(med[2]) < 0.35, med  # yellow
    assert float(rgb.std(0).mean()) > 0.05  # shaded and textured, not flat


def test_alpha_blend_mode_test_uses_transparency(shared_meshes):
    mesh = load_textured_mesh(shared_meshes / "AlphaBlendModeTest.glb")
    modes = {m.alpha_mode for m in mesh.materials}
    assert modes == {"OPAQUE", "MASK", "BLEND"}
    cam = eval_cameras(96, yaws_deg=(180.0,), pitch_deg=10.0)  # the front of the test board
    one = render_textured(mesh, cam, max_layers=1)["rgba"]
    many = render_textured(mesh, cam, max_layers=4)["rgba"]
    differ = (one - many).abs().amax(1) > 0.05
    assert 0.01 < float(differ.float().mean()) < 0.5  # cut-outs and blended panels reveal the board behind


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_textured_mesh(tmp_path / "missing.glb")
    with pytest.raises(ValueError):
        Material(alpha_mode="ADDITIVE")


def test_load_textured_mesh_is_load_asset_in_the_same_frame(shared_meshes):
    import numpy as np

    from trellis2.ovoxel import load_asset

    for name in ("Duck.glb", "BoxTextured.glb", "bunny.ply", "fuze.obj"):
        for z_up in (None, False):
            asset = load_asset(shared_meshes / name, z_up=z_up)
            mesh = load_textured_mesh(shared_meshes / name, z_up=z_up)
            # the very triangles of the asset (and so of its O-Voxels), corner by corner
            assert np.array_equal(mesh.vertices[mesh.faces].numpy(), asset.vertices[asset.faces]), (name, z_up)
            assert torch.equal(mesh.face_material, torch.from_numpy(asset.face_material))
            if asset.face_uvs is not None:
                assert np.array_equal(mesh.uvs[mesh.faces].numpy(), asset.face_uvs), name
            assert np.allclose(mesh.vertex_normals[mesh.faces].numpy(), asset.corner_normals), name


def test_creases_and_obj_materials_survive_the_shared_loader(shared_meshes):
    box = load_textured_mesh(shared_meshes / "BoxTextured.glb")
    assert box.vertices.shape[0] == 24          # 8 positions × 3 crease normals, as the file has them
    fuze = load_textured_mesh(shared_meshes / "fuze.obj")   # MTL: Kd × map_Kd, metallic 0, roughness 0.5
    m = fuze.materials[0]
    assert m.base_color_texture is not None and m.metallic_factor == 0.0 and m.roughness_factor == 0.5


def test_textured_mesh_from_asset_without_normals_is_flat_and_checked():
    import numpy as np

    from trellis2.ovoxel import Asset
    from trellis2.render import textured_mesh_from_asset

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    uvs = np.zeros((2, 3, 2), np.float32)
    uvs[1] = 0.5                                 # vertices 0 and 2 carry two different UVs: a seam
    asset = Asset(v, f, np.array([0, 0]), [Material(wrap=("CLAMP", "MIRROR"))], face_uvs=uvs)
    mesh = textured_mesh_from_asset(asset)
    assert mesh.vertex_normals is None and mesh.vertices.shape[0] == 6   # 4 + the seam copies of 0 and 2
    assert np.array_equal(mesh.vertices[mesh.faces].numpy(), v[f]) and mesh.materials[0].wrap == ("CLAMP", "MIRROR")
    with pytest.raises(ValueError, match="face_material"):
        textured_mesh_from_asset(Asset(v, f, np.array([0, 1]), [Material()]))


def test_sample_texture_wrap_modes():
    tex = torch.tensor([[[1.0], [2.0], [3.0], [4.0]]])      # one row, four texels
    uv = torch.tensor([[1.125, 0.5], [-0.125, 0.5], [1.375, 0.5]])
    assert torch.allclose(sample_texture(tex, uv)[:, 0], torch.tensor([1.0, 4.0, 2.0]))              # REPEAT
    assert torch.allclose(sample_texture(tex, uv, ("CLAMP", "CLAMP"))[:, 0], torch.tensor([4.0, 1.0, 4.0]))
    assert torch.allclose(sample_texture(tex, uv, ("MIRROR", "REPEAT"))[:, 0], torch.tensor([4.0, 1.0, 3.0]))
    with pytest.raises(ValueError, match="wrap"):
        Material(wrap=("REPEAT", "BORDER"))
