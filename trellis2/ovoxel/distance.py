"""Exact point → triangle-mesh distances (uniform-grid accelerated, Numba) and two-sided mesh distances.

Used to measure O-Voxel round-trip fidelity (Hausdorff / mean distance in voxel units) without depending
on a GPU or an external geometry library.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
from numba import njit, prange
from ._parallel import threads_for

__all__ = ["point_mesh_distance", "sample_surface", "HausdorffDistance", "hausdorff_distance"]


@njit(cache=True, inline="always")
def _closest_on_triangle(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):
    """Squared distance from p to triangle abc (Ericson, Real-Time Collision Detection §5.1.5)."""
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        qx, qy, qz = ax, ay, az
    else:
        bpx, bpy, bpz = px - bx, py - by, pz - bz
        d3 = abx * bpx + aby * bpy + abz * bpz
        d4 = acx * bpx + acy * bpy + acz * bpz
        if d3 >= 0.0 and d4 <= d3:
            qx, qy, qz = bx, by, bz
        else:
            vc = d1 * d4 - d3 * d2
            if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
                v = d1 / (d1 - d3) if d1 != d3 else 0.0
                qx, qy, qz = ax + v * abx, ay + v * aby, az + v * abz
            else:
                cpx, cpy, cpz = px - cx, py - cy, pz - cz
                d5 = abx * cpx + aby * cpy + abz * cpz
                d6 = acx * cpx + acy * cpy + acz * cpz
                if d6 >= 0.0 and d5 <= d6:
                    qx, qy, qz = cx, cy, cz
                else:
                    vb = d5 * d2 - d1 * d6
                    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
                        w = d2 / (d2 - d6) if d2 != d6 else 0.0
                        qx, qy, qz = ax + w * acx, ay + w * acy, az + w * acz
                    else:
                        va = d3 * d6 - d5 * d4
                        if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
                            den = (d4 - d3) + (d5 - d6)
                            w = (d4 - d3) / den if den != 0.0 else 0.0
                            qx, qy, qz = bx + w * (cx - bx), by + w * (cy - by), bz + w * (cz - bz)
                        else:
                            den = va + vb + vc
                            if den == 0.0:  # degenerate triangle: nearest vertex
                                da = apx * apx + apy * apy + apz * apz
                                db = bpx * bpx + bpy * bpy + bpz * bpz
                                dc = cpx * cpx + cpy * cpy + cpz * cpz
                                return min(da, min(db, dc))
                            inv = 1.0 / den
                            v = vb * inv
                            w = vc * inv
                            qx = ax + abx * v + acx * w
                            qy = ay + aby * v + acy * w
                            qz = az + abz * v + acz * w
    dx, dy, dz = px - qx, py - qy, pz - qz
    return dx * dx + dy * dy + dz * dz


@njit(cache=True)
def _build_grid(tri, lo, h, dims):
    """CSR lists of the triangles whose bounding box touches each grid cell."""
    nx, ny, nz = dims[0], dims[1], dims[2]
    counts = np.zeros(nx * ny * nz + 1, dtype=np.int64)
    nt = tri.shape[0]
    bb = np.empty((nt, 6), dtype=np.int64)
    for t in range(nt):
        for a in range(3):
            mn = min(tri[t, 0, a], min(tri[t, 1, a], tri[t, 2, a]))
            mx = max(tri[t, 0, a], max(tri[t, 1, a], tri[t, 2, a]))
            d = dims[a]
            bb[t, a] = min(max(int(np.floor((mn - lo[a]) / h)), 0), d - 1)
            bb[t, 3 + a] = min(max(int(np.floor((mx - lo[a]) / h)), 0), d - 1)
        for i in range(bb[t, 0], bb[t, 3] + 1):
            for j in range(bb[t, 1], bb[t, 4] + 1):
                for k in range(bb[t, 2], bb[t, 5] + 1):
                    counts[(i * ny + j) * nz + k + 1] += 1
    for c in range(1, counts.shape[0]):
        counts[c] += counts[c - 1]
    items = np.empty(counts[-1], dtype=np.int64)
    fill = counts[:-1].copy()
    for t in range(nt):
        for i in range(bb[t, 0], bb[t, 3] + 1):
            for j in range(bb[t, 1], bb[t, 4] + 1):
                for k in range(bb[t, 2], bb[t, 5] + 1):
                    c = (i * ny + j) * nz + k
                    items[fill[c]] = t
                    fill[c] += 1
    return counts, items


@njit(cache=True, parallel=True)
def _query(points, tri, lo, h, dims, starts, items):
    n = points.shape[0]
    out = np.empty(n)
    nx, ny, nz = dims[0], dims[1], dims[2]
    maxring = max(nx, max(ny, nz))
    for p in prange(n):
        px, py, pz = points[p, 0], points[p, 1], points[p, 2]
        ci = min(max(int(np.floor((px - lo[0]) / h)), 0), nx - 1)
        cj = min(max(int(np.floor((py - lo[1]) / h)), 0), ny - 1)
        ck = min(max(int(np.floor((pz - lo[2]) / h)), 0), nz - 1)
        # distance from p to the boundary of its (clamped) cell bounds the ring search
        best = np.inf
        for ring in range(maxring + 1):
            for i in range(ci - ring, ci + ring + 1):
                if i < 0 or i >= nx:
                    continue
                for j in range(cj - ring, cj + ring + 1):
                    if j < 0 or j >= ny:
                        continue
                    for k in range(ck - ring, ck + ring + 1):
                        if k < 0 or k >= nz:
                            continue
                        if max(abs(i - ci), max(abs(j - cj), abs(k - ck))) != ring:
                            continue
                        c = (i * ny + j) * nz + k
                        for s in range(starts[c], starts[c + 1]):
                            t = items[s]
                            d = _closest_on_triangle(px, py, pz,
                                                     tri[t, 0, 0], tri[t, 0, 1], tri[t, 0, 2],
                                                     tri[t, 1, 0], tri[t, 1, 1], tri[t, 1, 2],
                                                     tri[t, 2, 0], tri[t, 2, 1], tri[t, 2, 2])
                            if d < best:
                                best = d
            # every cell outside this ring is at least `gap` away from p
            gx = min(px - (lo[0] + (ci - ring) * h), (lo[0] + (ci + ring + 1) * h) - px)
            gy = min(py - (lo[1] + (cj - ring) * h), (lo[1] + (cj + ring + 1) * h) - py)
            gz = min(pz - (lo[2] + (ck - ring) * h), (lo[2] + (ck + ring + 1) * h) - pz)
            gap = min(gx, min(gy, gz))
            if best < np.inf and gap > 0.0 and best <= gap * gap:
                break
        out[p] = np.sqrt(best)
    return out


def point_mesh_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                        cell_size: Optional[float] = None) -> np.ndarray:
    """Exact Euclidean distance of each point (P, 3) to the triangle mesh (float64)."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    tri = np.ascontiguousarray(np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)])
    if tri.shape[0] == 0:
        raise ValueError("point_mesh_distance needs a mesh with at least one face")
    lo = np.minimum(tri.reshape(-1, 3).min(axis=0), points.min(axis=0) if len(points) else np.inf)
    hi = np.maximum(tri.reshape(-1, 3).max(axis=0), points.max(axis=0) if len(points) else -np.inf)
    ext = float((hi - lo).max()) or 1.0
    if cell_size is None:
        tri_ext = (tri.max(axis=1) - tri.min(axis=1)).max(axis=1)
        # cells about the size of a typical triangle, but no more than ~128³ cells
        cell_size = max(float(np.median(tri_ext)) * 1.5, ext / 128.0, 1e-9)
    dims = np.maximum(np.ceil((hi - lo) / cell_size).astype(np.int64) + 1, 1)
    starts, items = _build_grid(tri, lo, float(cell_size), dims)
    with threads_for(points.shape[0] // 8):
        return _query(points, tri, lo, float(cell_size), dims, starts, items)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """``count`` area-uniform random points on a triangle mesh (plus all its vertices)."""
    v = np.asarray(vertices, dtype=np.float64)
    tri = v[np.asarray(faces, dtype=np.int64)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    if area.sum() <= 0:
        return v
    pick = rng.choice(len(tri), size=count, p=area / area.sum())
    r1 = np.sqrt(rng.random(count))[:, None]
    r2 = rng.random(count)[:, None]
    t = tri[pick]
    pts = (1 - r1) * t[:, 0] + r1 * (1 - r2) * t[:, 1] + r1 * r2 * t[:, 2]
    used = np.unique(np.asarray(faces).reshape(-1))
    return np.concatenate([pts, v[used]], axis=0)


@dataclass
class HausdorffDistance:
    """Two-sided surface distances, Hausdorff (max) and mean (in the units of the inputs)."""

    hausdorff: float      # max of both directed Hausdorff distances
    mean: float           # mean of both directions' mean distances
    a_to_b_max: float
    b_to_a_max: float
    a_to_b_mean: float
    b_to_a_mean: float


def hausdorff_distance(va, fa, vb, fb, samples: int = 100_000, seed: int = 0) -> HausdorffDistance:
    """Sampled two-sided Hausdorff and mean (Euclidean) distance between meshes A and B (exact point → mesh);
    the paper's MD (mean squared distance) is :func:`trellis2.metrics.geometry.mesh_distance`."""
    pa = sample_surface(va, fa, samples, seed)
    pb = sample_surface(vb, fb, samples, seed + 1)
    dab = point_mesh_distance(pa, vb, fb)
    dba = point_mesh_distance(pb, va, fa)
    return HausdorffDistance(
        hausdorff=float(max(dab.max(), dba.max())),
        mean=float(0.5 * (dab.mean() + dba.mean())),
        a_to_b_max=float(dab.max()), b_to_a_max=float(dba.max()),
        a_to_b_mean=float(dab.mean()), b_to_a_mean=float(dba.mean()),
    )
