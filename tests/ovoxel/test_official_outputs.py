"""Voxel-by-voxel comparison with the official converters' outputs (``design/official-outputs/``).

Each case prints its figures (run with ``-s`` to see them): voxel-set and flag equality, dual-vertex
distance to the official one (p50 / p99 / max, voxels) in the default mode and with
``emulate_official_precision=True``, and the per-channel p95 of the material difference (1/255 units).
"""

from __future__ import annotations

import numpy as np
import pytest

from trellis2.ovoxel import mesh_to_ovoxel
from trellis2.ovoxel.asset import load_asset
from trellis2.ovoxel.material import ATTR_LAYOUT, voxelize_material

SLOW_256 = pytest.param(256, marks=pytest.mark.slow)


@pytest.fixture(scope="session")
def official_dir(design_dir):
    d = design_dir / "official-outputs"
    if not d.is_dir():
        pytest.skip(f"official outputs not found at {d}")
    return d


def _keys(coords: np.ndarray, res: int) -> np.ndarray:
    c = coords.astype(np.int64)
    return (c[:, 0] * res + c[:, 1]) * res + c[:, 2]


@pytest.mark.parametrize("res", [64, SLOW_256])
@pytest.mark.parametrize("name", ["Silver", "Duck"])
def test_dual_grid_matches_the_official_output(official_dir, name, res):
    ref = np.load(official_dir / f"{name}.npz")
    v, f = ref["vertices"], ref["faces"]
    ref_keys = _keys(ref[f"coords_{res}"], res)
    ref_order = np.argsort(ref_keys)
    figures = {}
    for mode, emulate in (("default", False), ("emulated", True)):
        ov = mesh_to_ovoxel(v, f, res, emulate_official_precision=emulate)
        keys = _keys(ov.coords.numpy(), res)
        order = np.argsort(keys)
        same_set = keys.shape == ref_keys.shape and np.array_equal(keys[order], ref_keys[ref_order])
        assert same_set, f"{name}@{res} {mode}: {keys.size} voxels vs official {ref_keys.size}, or other voxels"
        assert np.array_equal(keys, ref_keys), "voxel order differs from the official first-touch order"
        assert np.array_equal(ov.flags.numpy()[order], ref[f"flags_{res}"][ref_order]), f"{name}@{res}: flags"
        d = np.linalg.norm(ov.dual_vertices.numpy()[order] - ref[f"dual_local_{res}"][ref_order], axis=1)
        figures[mode] = (float(np.median(d)), float(np.quantile(d, 0.99)), float(d.max()))
    print(f"\n{name}@{res}: voxel set and flags identical ({ref_keys.size} voxels); dual vertex vs official "
          + "; ".join(f"{m} p50 {a:.5f} p99 {b:.5f} max {c:.4f} voxel" for m, (a, b, c) in figures.items()))
    assert figures["default"][1] <= 0.01, figures
    assert figures["emulated"][1] <= 0.002, figures


@pytest.mark.parametrize("res", [64, SLOW_256])
@pytest.mark.parametrize("name", ["Duck", "BoxTextured"])
def test_material_matches_the_official_output(official_dir, mesh_files, name, res):
    ref = np.load(official_dir / f"{name}_material.npz")
    asset = load_asset(mesh_files[name], z_up=False)          # the official outputs are in file axes
    ov = mesh_to_ovoxel(asset.vertices, asset.faces, res)
    attrs = voxelize_material(asset, ov)
    keys = _keys(ov.coords.numpy(), res)
    ref_keys = _keys(ref[f"coords_{res}"], res)
    common, ours, theirs = np.intersect1d(keys, ref_keys, return_indices=True)
    # the official material pass loads the file on its own (unwelded triangles): at most a few voxels of
    # its set differ from the shape conversion's (Duck at 256³: 3 of 242,557)
    assert common.size >= 0.9999 * ref_keys.size, (common.size, ref_keys.size)
    p95 = {}
    for attr, _ in ATTR_LAYOUT:
        diff = np.abs(attrs[attr].numpy()[ours].astype(int) - ref[f"{attr}_{res}"][theirs].astype(int))
        p95[attr] = np.quantile(diff, 0.95, axis=0).tolist()
    print(f"\n{name}@{res}: {common.size} common voxels of {ref_keys.size}; material |ours - official| p95 "
          + ", ".join(f"{k} {v}" for k, v in p95.items()))
    for attr, values in p95.items():
        assert max(values) <= 2, (attr, p95)
