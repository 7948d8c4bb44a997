"""Texture bake by tiles: the same images as the whole-atlas algorithm, and the cell-coherent lookups the
same floats as the plain trilinear sampling."""

import dataclasses

import cv2
import numpy as np
import pytest
import torch
import xatlas

from trellis2.ovoxel import export, mesh_to_ovoxel, ovoxel_to_mesh
from trellis2.ovoxel.asset import load_asset
from trellis2.ovoxel.export import bake_textures, rasterize_uv
from trellis2.ovoxel.material import AttrSampler, sample_attrs, voxelize_material


def _reference_inpaint(img, covered, radius, band=8):
    if covered.all() or not covered.any():
        return img
    out = img.copy()
    near = cv2.dilate(covered.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=band).astype(bool)
    out[~near] = np.round(img[covered].mean(axis=0)).astype(np.uint8)
    holes = (near & ~covered).astype(np.uint8)
    if out.shape[2] == 4:
        rgb = cv2.inpaint(np.ascontiguousarray(out[:, :, :3]), holes, radius, cv2.INPAINT_TELEA)
        a = cv2.inpaint(np.ascontiguousarray(out[:, :, 3]), holes, radius, cv2.INPAINT_TELEA)
        return np.concatenate([rgb, a[:, :, None]], axis=2)
    return cv2.inpaint(out, holes, radius, cv2.INPAINT_TELEA)


def _reference_bake(ov, positions, covered):
    """The whole-atlas bake: every covered texel sampled in one call, then inpainted image by image."""
    h, w = covered.shape
    pts = torch.from_numpy(positions[covered].astype(np.float32))
    names = [k for k in ("base_color", "metallic", "roughness", "alpha") if k in ov.attrs]
    vals = sample_attrs(ov, pts, names) if names else {}
    defaults = {"base_color": (0.8, 0.8, 0.8), "metallic": (0.0,), "roughness": (0.5,), "alpha": (1.0,)}
    chans = {}
    for k, d in defaults.items():
        img = np.zeros((h, w, len(d)), dtype=np.uint8)
        v = vals[k].numpy() if k in vals else np.tile(np.asarray(d, dtype=np.float32), (pts.shape[0], 1))
        img[covered] = np.clip(np.round(v * 255.0), 0, 255).astype(np.uint8)
        chans[k] = img
    rgba = _reference_inpaint(np.concatenate([chans["base_color"], chans["alpha"]], axis=2), covered, 3)
    mr = np.concatenate([np.zeros((h, w, 1), np.uint8), chans["roughness"], chans["metallic"]], axis=2)
    return {"base_color": rgba, "metallic_roughness": _reference_inpaint(mr, covered, 1)}


@pytest.fixture(scope="module")
def duck_atlas(mesh_files):
    asset = load_asset(mesh_files["Duck"])
    ov = mesh_to_ovoxel(asset.vertices, asset.faces, 32)
    ov.attrs.update(voxelize_material(asset, ov))
    v, f = ovoxel_to_mesh(ov, oriented=True)
    v, f = v.numpy().astype(np.float64), f.numpy().astype(np.int64)
    vmap, indices, uvs = xatlas.parametrize(v.astype(np.float32), f.astype(np.uint32))
    pos, covered = rasterize_uv(uvs.astype(np.float64), indices.astype(np.int64), v[vmap], 256)
    assert 0.3 < covered.mean() < 0.95
    return ov, pos, covered


@pytest.mark.parametrize("attrs", ["all", "base_color only"])
def test_tiled_bake_gives_the_whole_atlas_images(duck_atlas, attrs, monkeypatch):
    ov, pos, covered = duck_atlas
    if attrs != "all":   # missing metallic/roughness/alpha take their defaults
        ov = dataclasses.replace(ov, attrs={"base_color": ov.attrs["base_color"]})
    ref = _reference_bake(ov, pos, covered)
    monkeypatch.setattr(export, "TILE_ROWS", 40)   # several tiles, the last one short (256 = 6·40 + 16)
    for threads in (1, 3):
        got = bake_textures(ov, pos, covered, threads=threads)
        for k in ("base_color", "metallic_roughness"):
            assert got[k].shape == ref[k].shape and got[k].dtype == np.uint8
            assert np.array_equal(got[k], ref[k]), (k, threads, np.abs(got[k].astype(int) - ref[k]).max())
    # the images carry the sampled colour (not a flat fill) and the inpainted band is not left black
    rgba = got["base_color"]
    assert rgba[covered][:, :3].std(axis=0).min() > 1.0
    assert (rgba[~covered][:, :3].max(axis=1) > 0).mean() > 0.99


def test_coherent_lookups_give_the_same_floats(duck_atlas):
    ov, pos, covered = duck_atlas
    sampler = AttrSampler(ov, ["base_color", "roughness"])
    texels = pos[covered]                              # raster order: neighbours share voxel cells
    rng = np.random.default_rng(0)
    shuffled = texels[rng.permutation(texels.shape[0])]
    lo, hi = ov.aabb.numpy().astype(np.float64)
    outside = rng.uniform(lo - 0.2, hi + 0.2, size=(2000, 3))   # some beyond the grid, some far from voxels
    for pts in (texels, shuffled, outside):
        plain = sampler(pts)
        assert np.array_equal(sampler(pts, coherent=True), plain)
    assert (sampler(outside) == 0).all(axis=1).any() and np.abs(sampler(texels)).sum() > 0
    ref = sample_attrs(ov, torch.from_numpy(texels))
    assert np.array_equal(sampler.split(sampler(texels).astype(np.float32))["base_color"],
                          ref["base_color"].numpy())
