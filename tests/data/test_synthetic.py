import hashlib
import json

import numpy as np
import trimesh

from trellis2.data.synthetic import ASSET_KINDS, make_asset, write_synthetic_assets


def test_assets_are_deterministic_by_seed_and_index():
    a = make_asset(3, 5)
    b = make_asset(3, 5)
    assert a.glb == b.glb
    assert make_asset(3, 6).glb != a.glb
    assert make_asset(4, 5).glb != a.glb


def test_generate_writes_loadable_pbr_glbs(tmp_path):
    paths = write_synthetic_assets(tmp_path, num=len(ASSET_KINDS) * 2, seed=0, progress=False)
    info = json.loads((tmp_path / "assets.json").read_text())
    assert len(paths) == len(info["assets"]) == 2 * len(ASSET_KINDS)
    kinds, modes = set(), set()
    any_texture = any_mr = False
    for p, meta in zip(paths, info["assets"]):
        assert hashlib.sha256(p.read_bytes()).hexdigest() == meta["sha256"]
        scene = trimesh.load(p, force="scene")
        assert len(scene.geometry) == meta["num_parts"]
        assert sum(len(g.faces) for g in scene.geometry.values()) == meta["num_faces"]
        for g in scene.geometry.values():
            assert np.isfinite(g.vertices).all()
            mat = g.visual.material
            modes.add(mat.alphaMode or "OPAQUE")
            any_texture |= mat.baseColorTexture is not None
            any_mr |= mat.metallicRoughnessTexture is not None
            assert g.visual.uv is not None and len(g.visual.uv) == len(g.vertices)
        kinds.add(meta["kind"])
    assert kinds == set(ASSET_KINDS)
    assert {"OPAQUE", "MASK", "BLEND"} <= modes
    assert any_texture and any_mr


def _boundary_edges(mesh):
    edges = np.sort(mesh.edges, axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return int((counts == 1).sum())


def test_kinds_cover_open_nested_and_thin_geometry():
    open_found = nested_found = thin_found = False
    for i in range(40):
        a = make_asset(0, i)
        scene = trimesh.load(trimesh.util.wrap_as_stream(a.glb), file_type="glb", force="scene")
        meshes = [g.copy() for g in scene.dump()]
        if a.kind == "open_surface":
            m = trimesh.util.concatenate(meshes)
            m.merge_vertices(merge_tex=True, merge_norm=True)
            open_found |= _boundary_edges(m) > 0
        if a.kind == "nested_shells":
            radii = sorted(np.linalg.norm(m.vertices - m.vertices.mean(0), axis=1).mean() for m in meshes)
            nested_found |= len(radii) == 2 and radii[0] < 0.8 * radii[1]
        if a.kind == "thin_parts":
            ext = min(m.extents.min() for m in meshes)
            thin_found |= ext < 0.03
    assert open_found and nested_found and thin_found


def test_no_masked_material_is_cut_away_whole():
    """A MASK material whose alpha never reaches its cutoff renders as nothing: the part (or the whole asset)
    is missing from every view while its geometry stays in the O-Voxel."""
    masked = 0
    for seed in range(3):
        for i in range(24):
            scene = trimesh.load(trimesh.util.wrap_as_stream(make_asset(seed, i).glb), file_type="glb",
                                 force="scene")
            for geom in scene.geometry.values():
                mat = geom.visual.material
                if getattr(mat, "alphaMode", None) != "MASK":
                    continue
                masked += 1
                alpha = np.asarray(mat.baseColorFactor, np.float64)[3] / 255.0
                texture = mat.baseColorTexture
                if texture is not None and texture.mode == "RGBA":
                    alpha = alpha * np.asarray(texture)[..., 3].max() / 255.0
                assert alpha >= mat.alphaCutoff, (seed, i, alpha, mat.alphaCutoff)
    assert masked >= 10  # the check saw masked materials
