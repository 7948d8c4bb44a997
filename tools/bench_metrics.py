#!/usr/bin/env python
"""Benchmark the evaluation metrics' building blocks, each side by side with the alternatives considered.

1. MD (1 M + 1 M points on a 50 K-face mesh): exact point-to-mesh distance through open3d's Embree BVH,
   vs the naive exact alternatives (trimesh's rtree closest point, brute-force point-triangle pairs in
   torch) timed on a subset and extrapolated, and vs the approximate shortcut (dense surface samples +
   KD-tree nearest neighbour), whose error is reported too.
2. Outer-surface depth maps (100 views): open3d ray casting vs the project's rasterizer
   (``trellis2.render.render_mesh``) when it is importable.
3. Nearest neighbours for CD (1 M vs 1 M points): scipy cKDTree vs open3d's KNN vs torch brute force.

Prints one table per part with time ratios against the chosen method.

    python tools/bench_metrics.py [--points 1000000] [--threads 2] [--quick]
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np

from trellis2.cli import run_main

# torch and the metrics are imported inside the functions that use them, which run after the arguments are
# read: --help answers without loading them


def timed(fn, *args, repeat: int = 1, **kwargs):
    best, out = math.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn(*args, **kwargs)
        best = min(best, time.perf_counter() - t)
    return best, out


def bench_mesh(n_faces_target: int = 50_000, seed: int = 0):
    """A torus with 50 K faces (GT) and a copy whose vertices moved ~1e-4 along random directions (pred)."""
    import trimesh

    minor = 100
    major = max(3, n_faces_target // (2 * minor))
    gt = trimesh.creation.torus(major_radius=0.3, minor_radius=0.12, major_sections=major, minor_sections=minor)
    rng = np.random.default_rng(seed)
    pred_v = gt.vertices + rng.normal(0.0, 1e-4, gt.vertices.shape)
    return (pred_v, gt.faces), (gt.vertices, gt.faces)


def print_table(title: str, rows: list[tuple[str, float, str]], reference: str) -> None:
    ref = dict((name, t) for name, t, _ in rows)[reference]
    print(f"\n### {title}\n")
    print("| method | seconds | × chosen | note |")
    print("|---|---|---|---|")
    for name, t, note in rows:
        print(f"| {name} | {t:.3f} | {t / ref:.2f} | {note} |")


def part_md(n_points: int, quick: bool) -> None:
    import torch
    import trimesh
    from scipy.spatial import cKDTree

    from trellis2.metrics import (
        MeshScene,
        as_triangle_mesh,
        brute_force_squared_distance,
        mesh_distance,
        sample_surface_points,
    )

    (pv, pf), (gv, gf) = bench_mesh()
    pred, gt = as_triangle_mesh(pv, pf), as_triangle_mesh(gv, gf)
    print(f"\nmesh: torus, {gt.num_faces} faces; {n_points} + {n_points} points")
    t_total, result = timed(mesh_distance, pv, pf, gv, gf, n_points=n_points)
    t_sample, (pts, _, _) = timed(sample_surface_points, gt, n_points=n_points, seed=1)
    scene = MeshScene(pred)
    t_query, exact = timed(scene.squared_distance, pts)
    rows = [
        ("open3d BVH (Embree), full MD: sample + 2 queries", t_total, f"MD×1e6 = {result.reported:.4f}, F1 = {result.f1:.4f}"),
        ("  of which: sampling 1 mesh", t_sample, ""),
        ("  of which: BVH build + 1 query", t_query, ""),
    ]
    # Naive exact alternatives, on a subset, extrapolated linearly to 2 × n_points queries.
    sub = 20_000 if not quick else 5_000
    tm = trimesh.Trimesh(pred.vertices, pred.faces, process=False)
    t_tm, (_, d_tm, _) = timed(trimesh.proximity.closest_point, tm, pts[:sub])
    err_tm = np.abs(d_tm**2 - exact[:sub]).max()
    rows.append(("trimesh closest_point (rtree), exact", t_tm * 2 * n_points / sub,
                 f"extrapolated from {sub} queries; max abs Δd² vs BVH {err_tm:.1e}"))
    sub_bf = 500 if not quick else 200
    t_bf, d_bf = timed(brute_force_squared_distance, torch.from_numpy(pts[:sub_bf]), pred)
    err_bf = np.abs(d_bf.numpy() - exact[:sub_bf]).max()
    rows.append(("brute force point×triangle (torch, exact)", t_bf * 2 * n_points / sub_bf,
                 f"extrapolated from {sub_bf} queries; max abs Δd² vs BVH {err_bf:.1e}"))
    try:  # the O-Voxel package's Numba uniform-grid point-to-mesh distance (exact)
        from trellis2.ovoxel.distance import point_mesh_distance

        point_mesh_distance(pts[:10], pred.vertices, pred.faces)  # compile outside the timing
        sub_grid = min(n_points, 200_000 if not quick else 50_000)
        t_grid, d_grid = timed(point_mesh_distance, pts[:sub_grid], pred.vertices, pred.faces)
        rows.append(("Numba uniform grid (trellis2.ovoxel.distance), exact", t_grid * 2 * n_points / sub_grid,
                     f"extrapolated from {sub_grid} queries; max abs Δd² vs BVH {np.abs(d_grid**2 - exact[:sub_grid]).max():.1e}"))
    except ImportError as exc:
        rows.append(("Numba uniform grid (trellis2.ovoxel.distance)", float("nan"), f"not available: {exc}"))
    # Approximate: nearest neighbour among dense samples of the other mesh (biased upwards).
    n_dense = 10 * n_points if not quick else 2 * n_points

    def dense_kdtree():
        dense, _, _ = sample_surface_points(pred, n_points=n_dense, seed=2)
        d, _ = cKDTree(dense).query(pts, k=1, workers=-1)
        return d * d

    t_kd, approx = timed(dense_kdtree)
    rows.append((f"approx.: {n_dense // 1_000_000} M dense samples + cKDTree, 1 direction ×2", 2 * t_kd,
                 f"mean d² {approx.mean():.2e} vs exact {exact.mean():.2e} ({approx.mean() / exact.mean():.1f}×)"))
    print_table("MD: point-to-mesh distance", rows, "open3d BVH (Embree), full MD: sample + 2 queries")


def part_depth(quick: bool) -> None:
    import torch

    from trellis2.metrics import MeshScene, as_triangle_mesh, camera_rays, outer_surface_cameras

    _, (gv, gf) = bench_mesh()
    mesh = as_triangle_mesh(gv, gf)
    res = 256
    ext, intr = outer_surface_cameras(100, resolution=res)
    scene = MeshScene(mesh)

    def raycast_all():
        n = 0
        for s in range(0, 100, 10):
            o, d = camera_rays(ext[s : s + 10], intr[s : s + 10], res, res)
            n += int(np.isfinite(scene.cast_rays(o, d, depth_only=True)["t"]).sum())
        return n

    t_rc, hits = timed(raycast_all)
    rows = [("open3d ray casting (Embree)", t_rc, f"100 views × {res}², {hits} hits")]
    try:
        from trellis2.render import Camera, render_mesh
    except ImportError as exc:
        rows.append(("trellis2.render rasterizer", float("nan"), f"not available: {exc}"))
    else:
        v = torch.as_tensor(mesh.vertices, dtype=torch.float32)
        f = torch.as_tensor(mesh.faces, dtype=torch.int64)
        cams = Camera(torch.as_tensor(ext, dtype=torch.float32), torch.as_tensor(intr, dtype=torch.float32),
                      0.1, 100.0, res, res)
        n_views = 10 if quick else 100

        def raster_all():
            n = 0
            for s in range(0, n_views, 10):
                out = render_mesh(v, f, cams[s : s + 10], antialias=False)
                n += int((out["mask"] > 0).sum())
            return n

        t_ra, hits_ra = timed(raster_all)
        rows.append(("trellis2.render rasterizer (torch, CPU)", t_ra * 100 / n_views,
                     f"{hits_ra * 100 // n_views} covered pixels" + ("; extrapolated from 10 views" if quick else "")))
    print_table("CD: depth maps of 100 views", rows, "open3d ray casting (Embree)")

    try:
        from trellis2.metrics import normal_images
        from trellis2.metrics.render_metrics import eval_views
    except ImportError as exc:
        print(f"\nnormal maps: not available ({exc})")
        return
    cams = eval_views(512)
    normal_images(mesh, cameras=cams[:1], backend="raycast")  # warm-up
    t_nrc, a = timed(normal_images, mesh, cameras=cams, backend="raycast", repeat=2)
    t_nra, b = timed(normal_images, mesh, cameras=cams, backend="torch")
    from trellis2.metrics import psnr

    rows = [("open3d ray casting", t_nrc, ""),
            ("trellis2.render rasterizer (torch, CPU)", t_nra, f"PSNR vs ray casting {float(psnr(a, b).mean()):.1f} dB")]
    print_table(f"normal maps: 4 eval views at 512², {mesh.num_faces} faces", rows, "open3d ray casting")


def part_nn(n_points: int, quick: bool) -> None:
    from trellis2.metrics import squared_nearest_distance
    from trellis2.metrics.nearest import _torch as torch_nn

    rng = np.random.default_rng(0)
    a = rng.normal(size=(n_points, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True) * 2.5
    b = a + rng.normal(0, 1e-3, a.shape)
    t_o3, d_o3 = timed(squared_nearest_distance, a, b, backend="open3d")
    t_kd, d_kd = timed(squared_nearest_distance, a, b, backend="kdtree")
    rows = [
        ("open3d KNN (build + query, float32)", t_o3, f"max abs Δd² vs cKDTree {np.abs(d_o3 - d_kd).max():.1e}"),
        ("scipy cKDTree (build + query, float64)", t_kd, ""),
    ]
    sub = 500 if not quick else 200
    t_bf, d_bf = timed(torch_nn, a[:sub], b)
    rows.append(("torch brute force (CPU; the GPU path)", t_bf * n_points / sub,
                 f"extrapolated from {sub} queries; max abs Δd² {np.abs(d_bf - d_kd[:sub]).max():.1e}"))
    print_table(f"CD: nearest neighbours, {n_points} vs {n_points} points, one direction", rows,
                "open3d KNN (build + query, float32)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--quick", action="store_true", help="smaller subsets (a smoke run)")
    parser.add_argument("--parts", default="md,depth,nn")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    print(f"torch threads: {torch.get_num_threads()}; open3d and scipy use all {os.cpu_count()} cores")
    parts = set(args.parts.split(","))
    if "md" in parts:
        part_md(args.points, args.quick)
    if "depth" in parts:
        part_depth(args.quick)
    if "nn" in parts:
        part_nn(args.points, args.quick)


if __name__ == "__main__":
    run_main(main)
