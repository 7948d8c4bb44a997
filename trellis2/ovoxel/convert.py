"""Mesh → O-Voxel (flexible dual grid) conversion."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Optional, Union

import numba
import numpy as np
import torch

from . import _kernels as K
from ._parallel import MIN_WORK_PER_THREAD, threads_for
from .errors import EmptyMeshError, FaceIndexError, MeshInputError, NonFiniteVerticesError
from .structure import DEFAULT_AABB, MAX_RESOLUTION, AabbLike, OVoxel, as_aabb_tensor

__all__ = ["mesh_to_ovoxel", "check_mesh_arrays", "boundary_edges"]

ArrayLike = Union[np.ndarray, torch.Tensor]


def _to_numpy(x: ArrayLike, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    if isinstance(x, np.ndarray):
        return x
    try:
        return np.asarray(x)
    except Exception as exc:  # noqa: BLE001 - re-raised with context
        raise MeshInputError(f"{name} must be a NumPy array or torch tensor, got {type(x).__name__}") from exc


def check_mesh_arrays(vertices: ArrayLike, faces: ArrayLike, *, name: Optional[str] = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Validate a triangle mesh and return ``(float64 (V, 3), int64 (F, 3))`` NumPy arrays.

    Raises :class:`MeshInputError` (shape/dtype), :class:`EmptyMeshError`, :class:`NonFiniteVerticesError`
    or :class:`FaceIndexError` with a message that names the problem (after ``name``, e.g. the asset's file
    name, when given).
    """
    try:
        return _check_mesh_arrays(vertices, faces)
    except MeshInputError as exc:
        if name is None:
            raise
        raise type(exc)(f"{name}: {exc}") from exc


def _check_mesh_arrays(vertices: ArrayLike, faces: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    v = _to_numpy(vertices, "vertices")
    f = _to_numpy(faces, "faces")
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshInputError(f"vertices must have shape (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise MeshInputError(f"faces must have shape (F, 3) (triangles), got {f.shape}")
    if not (np.issubdtype(v.dtype, np.floating) or np.issubdtype(v.dtype, np.integer)):
        raise MeshInputError(f"vertices must be numeric, got dtype {v.dtype}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise MeshInputError(f"faces must be integer indices, got dtype {f.dtype}")
    if v.shape[0] == 0:
        raise EmptyMeshError("empty mesh: no vertices")
    if f.shape[0] == 0:
        raise EmptyMeshError(f"empty mesh: no faces ({v.shape[0]} vertices)")
    v = v.astype(np.float64, copy=False)
    finite = np.isfinite(v).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise NonFiniteVerticesError(
            f"{bad.size} vertices have non-finite (NaN/inf) coordinates (first: index {bad[0]}, value {v[bad[0]].tolist()})")
    f = f.astype(np.int64, copy=False)
    fmin, fmax = int(f.min()), int(f.max())
    if fmin < 0 or fmax >= v.shape[0]:
        bad = np.flatnonzero(((f < 0) | (f >= v.shape[0])).any(axis=1))
        raise FaceIndexError(
            f"face indices must lie in [0, {v.shape[0]}) but range over [{fmin}, {fmax}]: out of range in "
            f"{bad.size} faces (first: face {bad[0]} = {f[bad[0]].tolist()})")
    return v, f


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """Index edges used by exactly one face, as (E, 2) ``(min, max)`` pairs in ascending order."""
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    e = np.sort(e, axis=1)
    nv = int(faces.max()) + 1
    key = e[:, 0] * nv + e[:, 1]
    uniq, counts = np.unique(key, return_counts=True)
    once = uniq[counts == 1]
    return np.stack([once // nv, once % nv], axis=1)


def _check_resolution(resolution: int) -> int:
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)):
        raise ValueError(f"resolution must be an int, got {type(resolution).__name__}")
    r = int(resolution)
    if not (2 <= r <= MAX_RESOLUTION):
        raise ValueError(f"resolution must lie in [2, {MAX_RESOLUTION}], got {r}")
    return r


def _triangle_planes(tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals and planes rounded as the official converter does: float32 ``n = normalize((v1−v0)×(v2−v1))``
    and ``d = −n·v0`` (Eigen's summation order), returned as ``n`` (F, 3) float32 and the planes ``(n, d)``
    (F, 4) float64 with ``n·x + d = 0`` (world units relative to the aabb minimum)."""
    v0, v1, v2 = tri[:, 0], tri[:, 1], tri[:, 2]
    with np.errstate(over="ignore", invalid="ignore"):   # absurdly large inputs: treated as degenerate
        n = np.cross(v1 - v0, v2 - v1).astype(np.float32)
        sq = n[:, 0] * n[:, 0] + (n[:, 1] * n[:, 1] + n[:, 2] * n[:, 2])
        ok = (sq > 0) & np.isfinite(sq)
        n[ok] = n[ok] / np.sqrt(sq[ok])[:, None]
        n[~ok] = 0.0
        d = -(n[:, 0] * v0[:, 0] + (n[:, 1] * v0[:, 1] + n[:, 2] * v0[:, 2]))
    planes = np.concatenate([n.astype(np.float64), d[:, None].astype(np.float64)], axis=1)
    return n, np.ascontiguousarray(planes)


def area_l1_axis_x(tri: np.ndarray, vs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per triangle: L1 area in voxel units and the voxel x-range it spans (for slab balancing)."""
    cross = np.cross(tri[:, 1].astype(np.float64) - tri[:, 0], tri[:, 2].astype(np.float64) - tri[:, 0])
    area = 0.5 * np.abs(cross).sum(axis=1) / float(vs) ** 2
    x = tri[:, :, 0].astype(np.float64) / float(vs)
    return area, np.floor(x.min(axis=1)), np.floor(x.max(axis=1))


def _slab_bounds(res: int, weights, count: int) -> np.ndarray:
    """x-slab boundaries holding about equal estimated voxel counts."""
    area, xlo, xhi = weights
    lo = np.clip(xlo, 0, res - 1).astype(np.int64)
    hi = np.clip(xhi, 0, res - 1).astype(np.int64)
    dens = np.zeros(res + 1)
    w = area / (hi - lo + 1)
    np.add.at(dens, lo, w)
    np.add.at(dens, hi + 1, -w)
    cum = np.cumsum(np.cumsum(dens[:res]))
    if cum[-1] <= 0:
        return np.array([0, res], dtype=np.int64)
    cuts = np.searchsorted(cum, cum[-1] * np.arange(1, count) / count)
    return np.unique(np.concatenate([[0], cuts, [res]])).astype(np.int64)


@dataclass(frozen=True)
class _Triangles:
    """The mesh as the kernels take it: box-relative float32 corners, planes, and the faces for boundary edges."""

    tri: np.ndarray       # (F, 3, 3) corners relative to the box minimum
    normals: np.ndarray
    planes: np.ndarray
    local: np.ndarray     # (V, 3) box-relative vertices
    faces: np.ndarray     # (F, 3) vertex indices (canonical order unless the official precision is emulated)


@dataclass(frozen=True)
class _Settings:
    """Grid and quadric weights of one conversion."""

    res: int
    voxel_size: np.float32
    face_weight: float
    boundary_weight: float
    regularization_weight: float
    official_precision: bool  # ``emulate_official_precision``: every voxel solved with the official float32 path


def _convert_serial(mesh: _Triangles, cfg: _Settings, vox_est: float):
    tri, normals, planes, local, faces = mesh.tri, mesh.normals, mesh.planes, mesh.local, mesh.faces
    res, vs, face_weight, boundary_weight = cfg.res, cfg.voxel_size, cfg.face_weight, cfg.boundary_weight
    vox_cap = int(vox_est)
    brick_cap = int(min(vox_cap // 6 + 1024, ((res + 3) // 4) ** 3))
    while True:
        bsize = 1 << int(np.ceil(np.log2(2 * brick_cap)))
        # only the brick hash table must start zeroed: the kernel initialises each row it creates
        keys = np.empty(vox_cap, dtype=np.int64)
        acc = np.empty((vox_cap, K.ACC_SIZE), dtype=np.float32)
        flags = np.empty(vox_cap, dtype=np.uint8)
        bkeys = np.zeros(bsize, dtype=np.int64)
        bvals = np.empty(bsize, dtype=np.int32)
        bvox = np.empty((brick_cap, K.BRICK_VOX), dtype=np.int32)
        n, _ = K.scan_crossings(tri, planes, res, vs, keys, acc, flags, bkeys, bvals, bvox)
        if n >= 0:
            break
        vox_cap *= 2  # estimate was short (rare): start over with larger buffers
        brick_cap *= 2
    vmap = (bkeys, bvals, np.uint64(64 - int(np.log2(bsize))), bsize - 1, bvox, (res + 3) >> K.BRICK_SHIFT)
    keys, acc, flags = keys[:n], acc[:n], flags[:n]
    t1 = time.perf_counter()
    if face_weight > 0 and n:
        with threads_for(n) as nt:
            slab_bounds = np.array([0, res], dtype=np.int64)
            if nt > 1:   # 8 x-slabs of about n / 8 voxels (the k-th cut: the x of the (k·n/8)-th voxel by x)
                per_x = np.cumsum(np.bincount(keys // (res * res), minlength=res))
                cuts = np.searchsorted(per_x, (np.arange(1, 8) * n) // 8, side="right")
                slab_bounds = np.unique(np.concatenate([slab_bounds, cuts])).astype(np.int64)
            K.face_term(tri, normals, planes, res, vs, *vmap, acc, slab_bounds)
    t2 = time.perf_counter()
    if boundary_weight > 0 and n:
        be = boundary_edges(faces)
        if be.shape[0]:
            seg = np.ascontiguousarray(local[be])
            K.boundary_term(seg, float(boundary_weight), res, vs, *vmap, acc)
    t3 = time.perf_counter()
    with threads_for(n):
        dv = K.solve_dual_vertices(acc, keys, res, vs, cfg.regularization_weight, cfg.official_precision)
    return keys, flags, dv, (t1, t2, t3)


def _convert_by_slabs(mesh: _Triangles, cfg: _Settings, weights, nslabs: int):
    """The same conversion with every phase run per x-slab in parallel; voxels are merged back into the
    serial first-touch order and every voxel's sums are those of the serial run (bitwise)."""
    tri, normals, planes, local, faces = mesh.tri, mesh.normals, mesh.planes, mesh.local, mesh.faces
    res, vs, face_weight, boundary_weight = cfg.res, cfg.voxel_size, cfg.face_weight, cfg.boundary_weight
    t0 = time.perf_counter()
    bounds = _slab_bounds(res, weights, nslabs)
    area, xlo, xhi = weights
    per_slab = [area[(xhi >= bounds[s] - 2) & (xlo <= bounds[s + 1] + 1)].sum() for s in range(len(bounds) - 1)]
    vox_cap = int(min(1.25 * max(per_slab) + 4096.0, float(res) ** 3))
    brick_cap = int(min(vox_cap // 6 + 1024, ((res + 3) // 4) ** 3))
    ns = len(bounds) - 1
    while True:
        bsize = 1 << int(np.ceil(np.log2(2 * brick_cap)))
        keys = np.empty((ns, vox_cap), dtype=np.int64)
        acc = np.empty((ns, vox_cap, K.ACC_SIZE), dtype=np.float32)
        flags = np.empty((ns, vox_cap), dtype=np.uint8)
        stamps = np.empty((ns, vox_cap), dtype=np.int64)
        bkeys = np.zeros((ns, bsize), dtype=np.int64)
        bvals = np.empty((ns, bsize), dtype=np.int32)
        bvox = np.empty((ns, brick_cap, K.BRICK_VOX), dtype=np.int32)
        counts = K.scan_slabs(tri, planes, res, vs, bounds, keys, acc, flags, stamps, bkeys, bvals, bvox)
        if (counts >= 0).all():
            break
        vox_cap *= 2
        brick_cap *= 2
    bshift, bmask, nb = np.uint64(64 - int(np.log2(bsize))), bsize - 1, (res + 3) >> K.BRICK_SHIFT
    t1 = time.perf_counter()
    if face_weight > 0:
        K.face_slabs(tri, normals, planes, res, vs, bounds, bkeys, bvals, bshift, bmask, bvox, nb, acc)
    t2 = time.perf_counter()
    if boundary_weight > 0:
        be = boundary_edges(faces)
        if be.shape[0]:
            seg = np.ascontiguousarray(local[be])
            K.boundary_slabs(seg, float(boundary_weight), res, vs, bounds, bkeys, bvals, bshift, bmask, bvox, nb,
                             acc)
    t3 = time.perf_counter()
    dv = K.solve_slabs(acc, keys, counts, res, vs, cfg.regularization_weight, cfg.official_precision)
    keys, flags, dv = K.merge_slabs(counts, stamps, keys, flags, dv)
    return keys, flags, dv, (t1 - t0, t2 - t0, t3 - t0)


def mesh_to_ovoxel(
    vertices: ArrayLike,
    faces: ArrayLike,
    resolution: int,
    *,
    aabb: AabbLike = DEFAULT_AABB,
    boundary_weight: float = 0.2,
    regularization_weight: float = 1e-2,
    face_weight: float = 1.0,
    emulate_official_precision: bool = False,
    timings: Optional[dict] = None,
) -> OVoxel:
    """Convert a triangle mesh into an O-Voxel (flexible dual grid) at ``resolution``³ over ``aabb``.

    For each axis, the lattice lines parallel to it (interior lines only: the outer planes are never
    tested) are intersected with every triangle by scan-line; each crossing activates the 4 voxels around
    the crossed edge and flags the edge on the voxel whose max corner it passes through. Each voxel's
    dual vertex minimises, inside the voxel (box-constrained minimum, not clamping), the quadric

        Σ plane quadrics of the triangles crossing its 12 edges
        + Σ plane quadrics of the triangles overlapping it (if ``face_weight > 0``; the value itself is
          ignored, as in the official converter)
        + boundary_weight · Σ squared distances to the lines of boundary edges (edges of one face) through it
        + regularization_weight · (number of crossings) · squared distance to the mean crossing point.

    Geometry outside ``aabb`` is clipped. ``vertices``/``faces`` may be NumPy arrays or torch tensors;
    vertex coordinates are rounded to float32 as in the official converter. The result is in the
    official first-touch voxel order (``OVoxel.sort()`` gives Morton order). If ``timings`` is a dict it
    receives the seconds spent per phase.

    The quadrics are float32 4×4 matrices accumulated in world units in the official order with the
    official rounding. Where a voxel's unconstrained minimum lies outside it, the official converter picks
    among 6 + 12 + 8 face/edge/corner candidates by their float32 energies, and many of those choices
    are decided by rounding (candidates whose energies differ by less than the float32 error of ``pᵀQp``),
    up to a whole voxel apart; such voxels are solved with the official float32 arithmetic.

    ``emulate_official_precision=True`` reproduces the official output bit for bit: each face keeps its
    given vertex order and every voxel is solved with the official float32 arithmetic (Eigen's
    column-pivoting Householder QR and the candidate enumeration). By default each face's vertices are put
    in a canonical (sorted index) order first, so that any winding or vertex rotation gives the
    bit-identical O-Voxel, and voxels whose minimum lies inside (at least 0.001 voxel from its faces) are
    solved in float64 in the voxel's frame.
    """
    t0 = time.perf_counter()
    v, f = check_mesh_arrays(vertices, faces)
    res = _check_resolution(resolution)
    box = as_aabb_tensor(aabb)
    box_np = box.numpy()
    extent = box_np[1] - box_np[0]
    if not np.allclose(extent, extent[0], rtol=1e-6, atol=0):
        raise ValueError(f"aabb must be a cube (equal extents), got extents {extent.tolist()}")
    for name, w in (("boundary_weight", boundary_weight), ("regularization_weight", regularization_weight),
                    ("face_weight", face_weight)):
        if not np.isfinite(w) or w < 0:
            raise ValueError(f"{name} must be a finite number >= 0, got {w!r}")
    vs = np.float32(np.float32(extent[0]) / np.float32(res))

    if not emulate_official_precision:
        # an O-Voxel has no orientation: a canonical vertex order per face makes every rounding of the
        # Hermite data independent of the winding, so flipped faces give the bit-identical O-Voxel
        f = np.sort(f, axis=1)
    local = v.astype(np.float32) - box_np[0].astype(np.float32)
    tri = np.ascontiguousarray(local[f])
    normals, planes = _triangle_planes(tri)
    mesh = _Triangles(tri, normals, planes, local, f)
    cfg = _Settings(res, vs, float(face_weight), float(boundary_weight), float(regularization_weight),
                    bool(emulate_official_precision))

    # Buffer capacity: the voxel count is close to the L1 (sum of axis-projected) area in voxel units,
    # since each voxel carries about one crossing (geometry clipped to the box: outside it makes no voxels);
    # a short estimate makes the kernels report overflow and run again with larger buffers.
    tri_box = np.clip(tri.astype(np.float64), -1.0 * float(extent[0]), 2.0 * float(extent[0]))
    cross = np.cross(tri_box[:, 1] - tri_box[:, 0], tri_box[:, 2] - tri_box[:, 0])
    area_l1 = 0.5 * float(np.abs(cross).sum()) / float(vs) ** 2
    # Buffers are uninitialised NumPy memory (the kernels set the rows they use), so generous capacities
    # cost address space only.
    vox_est = min(1.25 * area_l1 + 4096.0, float(res) ** 3)
    t1 = time.perf_counter()
    threads = numba.get_num_threads()
    stamp_fits = tri.shape[0] * 6.0 * float(res) ** 2 * 4.0 < 2.0 ** 62
    if threads > 1 and stamp_fits and vox_est >= 2 * MIN_WORK_PER_THREAD:
        keys, flags, dv, tm = _convert_by_slabs(mesh, cfg, area_l1_axis_x(tri, vs), 2 * threads)
        t2, t3, t4 = t1 + tm[0], t1 + tm[1], t1 + tm[2]
    else:
        keys, flags, dv, (t2, t3, t4) = _convert_serial(mesh, cfg, vox_est)
    coords, flag_bool = K.decode_voxels(keys, flags, res)
    t5 = time.perf_counter()
    if timings is not None:
        timings.update(prepare=t1 - t0, intersect=t2 - t1, face=t3 - t2, boundary=t4 - t3, solve=t5 - t4,
                       total=t5 - t0)
    return OVoxel(
        resolution=res,
        coords=torch.from_numpy(coords),
        dual_vertices=torch.from_numpy(dv),
        flags=torch.from_numpy(flag_bool),
        aabb=box,
    )
