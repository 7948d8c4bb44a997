"""GLB export: textures present when reopened, and colours survive voxels → GLB → voxels."""

import numpy as np
import trimesh

from trellis2.ovoxel import mesh_to_ovoxel
from trellis2.ovoxel.asset import load_asset
from trellis2.ovoxel.export import ovoxel_to_glb
from trellis2.ovoxel.material import voxelize_material


def test_glb_round_trip(mesh_files, tmp_path):
    asset = load_asset(mesh_files["Duck"])
    ov = mesh_to_ovoxel(asset.vertices, asset.faces, 64)
    ov.attrs.update(voxelize_material(asset, ov))
    path = tmp_path / "duck.glb"
    info = ovoxel_to_glb(ov, path, texture_size=256, simplify_to=8000)
    assert info["faces"] <= 8000 and info["texel_coverage"] > 0.3
    quality = info["mesh_quality"]  # of the written geometry: the faces of the file, its UV seams welded
    assert quality["faces"] == info["faces"] and quality["welded_vertices"] < info["vertices"]
    assert quality["components"] >= 1 and quality["degenerate_faces"] >= 0
    assert set(info["timings_s"]) == {"postprocess", "unwrap", "bake", "write", "quality"}
    scene = trimesh.load(path)
    mesh = list(scene.geometry.values())[0]
    mat = mesh.visual.material
    assert mat.baseColorTexture is not None and mat.baseColorTexture.size == (256, 256)
    assert mat.metallicRoughnessTexture is not None and mesh.visual.uv.shape == (len(mesh.vertices), 2)
    back = load_asset(path, normalize=False)
    again = voxelize_material(back, ov)
    diff = np.abs(again["base_color"].numpy().astype(int) - ov.attrs["base_color"].numpy().astype(int))
    assert np.median(diff) <= 2


def _voxel_keys(coords) -> set:
    return set(map(tuple, coords.tolist()))


def _surface_centroid(v, f):
    tri = np.asarray(v, dtype=np.float64)[f]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return (tri.mean(axis=1) * area[:, None]).sum(axis=0) / area.sum()


def test_glb_export_writes_gltf_y_up_and_reloads_onto_the_ovoxel(mesh_files, tmp_path):
    res = 32
    asset = load_asset(mesh_files["Duck"])                   # Z-up world frame
    ov = mesh_to_ovoxel(asset.vertices, asset.faces, res)
    path = tmp_path / "duck.glb"
    ovoxel_to_glb(ov, path, texture_size=64, simplify_to=2000)
    # in the file's own axes the export is Y-up like the source GLB: same surface centroid (Duck's is
    # off-centre by −0.086 in y, so a wrong or missing turn moves it far)
    raw = trimesh.load(path, force="mesh", process=False)
    source = load_asset(mesh_files["Duck"], z_up=False)
    c_out = _surface_centroid(raw.vertices, raw.faces)
    c_src = _surface_centroid(source.vertices, source.faces)
    assert np.abs(c_src).max() > 0.05 and np.allclose(c_out, c_src, atol=0.005), (c_out, c_src)
    # voxels → GLB → load_asset (default frame) → voxels coincide; file axes would not
    ref = _voxel_keys(ov.coords)
    back = load_asset(path, normalize=False)
    again = _voxel_keys(mesh_to_ovoxel(back.vertices, back.faces, res).coords)
    assert len(ref & again) / len(ref | again) > 0.95
    unturned = load_asset(path, normalize=False, z_up=False)
    wrong = _voxel_keys(mesh_to_ovoxel(unturned.vertices, unturned.faces, res).coords)
    assert len(ref & wrong) / len(ref | wrong) < 0.5


def test_glb_export_can_keep_the_ovoxel_axes(mesh_files, tmp_path):
    res = 32
    asset = load_asset(mesh_files["Duck"], z_up=False)       # file axes kept end to end
    ov = mesh_to_ovoxel(asset.vertices, asset.faces, res)
    path = tmp_path / "duck_file_axes.glb"
    ovoxel_to_glb(ov, path, texture_size=64, simplify_to=2000, z_up=False)
    back = load_asset(path, normalize=False, z_up=False)
    ref, again = _voxel_keys(ov.coords), _voxel_keys(mesh_to_ovoxel(back.vertices, back.faces, res).coords)
    assert len(ref & again) / len(ref | again) > 0.95
