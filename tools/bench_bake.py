#!/usr/bin/env python
"""Benchmark the GLB texture bake (:func:`trellis2.ovoxel.export.bake_textures`) against a git revision's.

A shared mesh is voxelised with its material, its O-Voxel's dual mesh simplified to ``--faces`` faces and
unwrapped with xatlas (once), then at every texture size the atlas is rasterised and baked by the working
tree and by the baseline revision (its ``trellis2/ovoxel`` package imported under another name), the two
alternating in one process, min of ``--repeats`` runs each. Prints a Markdown table with the ratio and the
largest texel difference between the two bakes (0: the same images).

    python tools/bench_bake.py [--shared ../shared] [--mesh Duck] [--resolution 128] [--faces 100000]
                               [--sizes 1024 2048 4096] [--threads 2] [--repeats 1] [--baseline 613c491]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _import_baseline(rev: str, into: Path):
    spec = importlib.util.spec_from_file_location("bench_ovoxel", ROOT / "tools" / "bench_ovoxel.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.import_baseline(rev, ROOT, into)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--shared", default=str(ROOT.parent / "shared"))
    p.add_argument("--mesh", default="Duck")
    p.add_argument("--resolution", type=int, default=128, help="O-Voxel resolution")
    p.add_argument("--faces", type=int, default=100_000, help="simplify the dual mesh to this many faces")
    p.add_argument("--sizes", type=int, nargs="+", default=[1024, 2048, 4096])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--baseline", default="613c491", help="git revision of the bake to compare with")
    args = p.parse_args(argv)

    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import numba
    import numpy as np
    import torch

    numba.set_num_threads(args.threads)
    torch.set_num_threads(args.threads)
    import cv2
    import fast_simplification
    import xatlas

    from trellis2.ovoxel import mesh_to_ovoxel, ovoxel_to_mesh
    from trellis2.ovoxel.asset import load_asset
    from trellis2.ovoxel.export import bake_textures, rasterize_uv
    from trellis2.ovoxel.material import voxelize_material
    from trellis2.sparse.cpu import cpu_model

    cv2.setNumThreads(args.threads)
    mesh_dir = Path(args.shared) / "assets" / "meshes"
    path = next(f for f in sorted(mesh_dir.iterdir()) if f.stem == args.mesh)
    asset = load_asset(path)
    ov = mesh_to_ovoxel(asset.vertices, asset.faces, args.resolution)
    ov.attrs.update(voxelize_material(asset, ov))
    v, f = ovoxel_to_mesh(ov, oriented=True)
    v, f = v.numpy().astype(np.float64), f.numpy().astype(np.int64)
    used, inv = np.unique(f.reshape(-1), return_inverse=True)
    v, f = v[used], inv.reshape(-1, 3)
    if f.shape[0] > args.faces:
        v, f = fast_simplification.simplify(v.astype(np.float32), f, target_reduction=1.0 - args.faces / f.shape[0])
        v, f = np.asarray(v, np.float64), np.asarray(f, np.int64)
    t0 = time.perf_counter()
    vmap, indices, uvs = xatlas.parametrize(v.astype(np.float32), f.astype(np.uint32))
    t_uv = time.perf_counter() - t0
    v, f, uvs = v[vmap], indices.astype(np.int64), uvs.astype(np.float64)

    print(f"Machine: {os.cpu_count()} cores ({cpu_model()}), {args.threads} threads (Numba, torch, OpenCV), "
          f"min of {args.repeats} run(s).")
    print(f"{args.mesh} at {args.resolution}³: {ov.num_voxels} voxels, {f.shape[0]} faces; "
          f"xatlas unwrap {t_uv:.2f} s (once, not in the table).")
    print()
    with tempfile.TemporaryDirectory(prefix="bench-bake-") as tmp:
        base, sha = _import_baseline(args.baseline, Path(tmp))
        old_bake = importlib.import_module(f"{base.__name__}.export").bake_textures
        rasterize_uv(uvs, f, v, 16)
        small = rasterize_uv(uvs, f, v, 64)
        bake_textures(ov, *small)                     # load the cached Numba kernels of both versions
        old_bake(ov, *small)
        print(f"| texture | covered | rasterise s | {sha} bake s | ours bake s | speed-up | max texel diff |")
        print("|---|---|---|---|---|---|---|")
        for size in args.sizes:
            t0 = time.perf_counter()
            pos, covered = rasterize_uv(uvs, f, v, size)
            t_r = time.perf_counter() - t0
            best = {"old": float("inf"), "new": float("inf")}
            outs = {}
            for _ in range(args.repeats):
                for key, fn in (("old", old_bake), ("new", bake_textures)):
                    t0 = time.perf_counter()
                    outs[key] = fn(ov, pos, covered)
                    best[key] = min(best[key], time.perf_counter() - t0)
            diff = max(int(np.abs(outs["old"][k].astype(int) - outs["new"][k].astype(int)).max())
                       for k in ("base_color", "metallic_roughness"))
            print(f"| {size}² | {covered.mean():.3f} | {t_r:.2f} | {best['old']:.2f} | {best['new']:.2f} | "
                  f"{best['old'] / best['new']:.2f}x | {diff} |", flush=True)
            del pos, covered, outs


if __name__ == "__main__":
    main()
