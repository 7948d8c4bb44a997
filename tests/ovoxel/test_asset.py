"""Asset loading: normalisation, merging, materials, and clear errors for bad files."""

import numpy as np
import pytest

from trellis2.ovoxel import AssetLoadError, EmptyMeshError, FaceIndexError, NonFiniteVerticesError
from trellis2.ovoxel.asset import load_asset, normalize_vertices


def test_every_shared_mesh_loads_normalised(mesh_files):
    for name, path in mesh_files.items():
        a = load_asset(path)
        v = a.vertices
        assert v.dtype == np.float32 and a.faces.dtype == np.int64 and a.faces.shape[1] == 3
        assert v.min() >= -0.5 and v.max() <= 0.5, name
        ext = v.max(axis=0) - v.min(axis=0)
        assert ext.max() == pytest.approx(0.99999, abs=1e-6), name
        assert np.allclose((v.max(axis=0) + v.min(axis=0)) / 2, 0, atol=1e-6), name
        assert a.face_material.shape == (a.num_faces,) and a.face_material.max() < len(a.materials)


def test_scene_parts_are_merged_with_materials(mesh_files):
    a = load_asset(mesh_files["AlphaBlendModeTest"])
    assert a.num_faces == 61 and a.face_uvs is not None
    modes = {m.alpha_mode for m in a.materials}
    assert modes == {"OPAQUE", "MASK", "BLEND"}
    assert any(m.base_color_texture is not None and m.base_color_texture.shape[2] == 4 for m in a.materials)
    assert load_asset(mesh_files["nested"]).num_faces == 36           # 3 scene nodes


def test_normalisation_is_the_official_float32_one():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(100, 3)) * [3, 1, 2] + 10
    out, center, scale = normalize_vertices(v)
    v32 = v.astype(np.float32)
    ext = (v32.max(0) - v32.min(0)).max()
    assert np.array_equal(center, (v32.min(0) + v32.max(0)) / np.float32(2))
    assert scale == (np.float32(1) / ext) * np.float32(0.99999)
    assert np.array_equal(out, (v32 - center.astype(np.float32)) * scale)


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_bad_files_raise_specific_errors(tmp_path):
    with pytest.raises(AssetLoadError, match="not found"):
        load_asset(tmp_path / "missing.glb")
    garbage = tmp_path / "garbage.glb"
    garbage.write_bytes(b"\x00\x01 not a gltf file" * 10)
    with pytest.raises(AssetLoadError, match="cannot read"):
        load_asset(garbage)
    with pytest.raises(AssetLoadError, match="unsupported"):
        load_asset(_write(tmp_path, "x.xyz", "1 2 3"))
    with pytest.raises(EmptyMeshError):
        load_asset(_write(tmp_path, "empty.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n"))
    with pytest.raises(NonFiniteVerticesError, match="NaN"):
        load_asset(_write(tmp_path, "nan.obj", "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n"))
    ply = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
           "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")
    with pytest.raises(FaceIndexError, match="range"):
        load_asset(_write(tmp_path, "bad.ply", ply))


def test_missing_mtl_gives_the_default_material(mesh_files):
    a = load_asset(mesh_files["quadknot"])         # references an MTL file that is not there
    assert [m.name for m in a.materials] == ["default"]
    assert np.allclose(a.materials[0].base_color_factor, [0.8, 0.8, 0.8, 1.0])
    fuze = load_asset(mesh_files["fuze"])          # MTL with map_Kd
    assert fuze.materials[0].base_color_texture is not None


def _signed_volume(v, f):
    tri = np.asarray(v, dtype=np.float64)[f]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


def test_gltf_is_turned_z_up_by_a_proper_rotation(mesh_files):
    from trellis2.ovoxel import y_up_to_z_up, z_up_to_y_up

    for name in ("Duck", "BoxTextured"):
        zup = load_asset(mesh_files[name])                       # default for glTF: Y-up → Z-up
        file_axes = load_asset(mesh_files[name], z_up=False)
        assert zup.converted_from_y_up and not file_axes.converted_from_y_up
        # normalising after the turn is bitwise the turn of the normalised file-axes mesh
        assert np.array_equal(zup.vertices, file_axes.vertices[:, [0, 2, 1]] * np.float32([1, -1, 1]))
        assert np.array_equal(zup.vertices, y_up_to_z_up(file_axes.vertices))
        assert np.array_equal(z_up_to_y_up(zup.vertices), file_axes.vertices)
        assert np.array_equal(zup.faces, file_axes.faces) and np.array_equal(zup.face_uvs, file_axes.face_uvs)
        assert np.allclose(zup.corner_normals, y_up_to_z_up(file_axes.corner_normals), atol=1e-7)
        assert [m.name for m in zup.materials] == [m.name for m in file_axes.materials]
        # windings kept: the signed volume (which a reflection would negate) is unchanged
        vol = _signed_volume(file_axes.vertices, file_axes.faces)
        assert abs(vol) > 1e-3 and _signed_volume(zup.vertices, zup.faces) == pytest.approx(vol, rel=1e-5)
    # Duck.glb's up (file +y) becomes +z: its height axis is now z
    duck_file, duck = load_asset(mesh_files["Duck"], z_up=False), load_asset(mesh_files["Duck"])
    assert np.allclose(np.ptp(duck.vertices, axis=0), np.ptp(duck_file.vertices, axis=0)[[0, 2, 1]])


def test_corner_normals_follow_the_frame_and_keep_creases(mesh_files):
    box = load_asset(mesh_files["BoxTextured"])
    assert box.vertices.shape[0] == 8 and box.corner_normals.shape == (12, 3, 3)   # welded, creases per corner
    tri = box.vertices[box.faces].astype(np.float64)
    geometric = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    geometric /= np.linalg.norm(geometric, axis=1, keepdims=True)
    assert np.allclose(np.linalg.norm(box.corner_normals, axis=2), 1.0, atol=1e-6)
    # flat faces: every corner normal is its face's outward normal, in the Z-up frame
    assert np.allclose(box.corner_normals, geometric[:, None, :], atol=1e-5)


def test_other_formats_keep_their_axes_unless_asked(mesh_files):
    from trellis2.ovoxel import y_up_to_z_up

    bunny = load_asset(mesh_files["bunny"])
    assert not bunny.converted_from_y_up
    assert np.array_equal(bunny.vertices, load_asset(mesh_files["bunny"], z_up=False).vertices)
    turned = load_asset(mesh_files["bunny"], z_up=True)
    assert turned.converted_from_y_up and np.array_equal(turned.vertices, y_up_to_z_up(bunny.vertices))
    raw = load_asset(mesh_files["bunny"], normalize=False, z_up=True)    # unnormalised: the plain turn
    raw_file = load_asset(mesh_files["bunny"], normalize=False)
    assert raw.scale == 1.0 and np.array_equal(raw.vertices, y_up_to_z_up(raw_file.vertices))
    with pytest.raises(TypeError, match="z_up"):
        load_asset(mesh_files["bunny"], z_up="y")


def test_missing_file_is_a_file_not_found_error(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_asset(tmp_path / "missing.glb")


def test_computed_normals_are_trimesh_angle_weighted_ones(mesh_files):
    import trimesh

    raw = trimesh.load(mesh_files["bunny"], process=False)           # PLY without normals
    expected = np.asarray(raw.vertex_normals)[np.asarray(raw.faces)]
    bunny = load_asset(mesh_files["bunny"])
    defined = np.linalg.norm(expected, axis=2) > 0.5     # trimesh leaves ~0 where the normals cancel
    cos = (bunny.corner_normals * expected).sum(axis=2)
    assert defined.mean() > 0.99 and cos[defined].min() > 0.9999, cos[defined].min()
    # where they cancel, the face's own normal (unit) stands in
    assert np.allclose(np.linalg.norm(bunny.corner_normals[~defined], axis=1), 1.0, atol=1e-6)
