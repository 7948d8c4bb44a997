"""Squared point-to-mesh distances.

Backends (``backend=`` argument of the metrics):

* ``"open3d"`` (default): open3d's ``RaycastingScene`` — an Embree BVH with exact closest-point
  queries, multithreaded on CPU. Measured fastest for the protocol's 1 M-point queries (see
  ``tools/bench_metrics.py`` and ``docs/benchmarks.md``).
* ``"ovoxel_grid"``: the O-Voxel package's exact uniform-grid search (Numba, float64). Measured up to
  4× faster on meshes of a few large triangles, but 8× slower than the BVH for points far from the
  surface (an early, poor reconstruction), so not the default.
* ``"brute_force"``: exact point-triangle distances in chunked torch ops, on CPU or CUDA tensors;
  O(points × faces), the reference the BVH path is tested against, usable on small meshes or a GPU.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from trellis2.ovoxel.distance import point_mesh_distance

from .mesh_input import TriangleMesh, as_triangle_mesh

__all__ = [
    "MeshScene",
    "squared_point_mesh_distance",
    "brute_force_squared_distance",
    "POINT_MESH_BACKENDS",
]


def _import_open3d():
    try:
        import open3d as o3d
    except ImportError as exc:  # pragma: no cover - open3d is a declared dependency
        raise ImportError(
            "the 'open3d' point-to-mesh backend needs the open3d package (pip install open3d); "
            "or pass backend='brute_force'"
        ) from exc
    return o3d


class MeshScene:
    """One mesh in an open3d ``RaycastingScene`` (Embree BVH): closest-point distances and ray casts.

    Built once per mesh and reused for every query on it (mesh distance, depth maps, normal maps).
    Geometry is held in float32, as Embree requires; for meshes in the unit cube this bounds the
    distance error at ~1e-7, far below the protocol's smallest threshold (√1e-8 = 1e-4).
    """

    def __init__(self, mesh: TriangleMesh):
        o3d = _import_open3d()
        self.mesh = mesh
        self._o3c = o3d.core
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(mesh.vertices.astype(np.float32)),
            o3d.core.Tensor(mesh.faces.astype(np.uint32)),
        )

    def squared_distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) float64 squared distance of each point to the closest point of the mesh."""
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))
        if pts.shape[0] == 0:
            return np.zeros(0, dtype=np.float64)
        d = self._scene.compute_distance(self._o3c.Tensor(pts)).numpy().astype(np.float64)
        return d * d

    def cast_rays(self, origins: np.ndarray, directions: np.ndarray, *, depth_only: bool = False) -> dict[str, np.ndarray]:
        """Cast rays ``origin + t·direction`` (directions need not be unit length).

        Returns ``t`` (N,) float32 (``inf`` on a miss, in units of ``|direction|``) and, unless
        ``depth_only``, ``face_ids`` (N,) int64 (``-1`` on a miss), ``bary`` (N, 3) float32 barycentrics of
        the hit on its face and ``normals`` (N, 3) float32 geometric face normals (unit; as the winding).
        """
        rays = np.empty((np.asarray(origins).reshape(-1, 3).shape[0], 6), dtype=np.float32)
        rays[:, :3] = np.asarray(origins).reshape(-1, 3)
        rays[:, 3:] = np.asarray(directions).reshape(-1, 3)
        out = self._scene.cast_rays(self._o3c.Tensor(rays))
        t = out["t_hit"].numpy()
        if depth_only:
            return {"t": t}
        hit = np.isfinite(t)
        face_ids = out["primitive_ids"].numpy().astype(np.int64)
        face_ids[~hit] = -1
        uv = out["primitive_uvs"].numpy()
        bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1).astype(np.float32)
        return {"t": t, "face_ids": face_ids, "bary": bary, "normals": out["primitive_normals"].numpy()}


def brute_force_squared_distance(
    points, vertices, faces=None, *, pairs_per_chunk: int = 4_000_000
) -> torch.Tensor:
    """Exact squared point-to-mesh distances by checking every (point, triangle) pair.

    Runs where ``points`` lives when it is a torch tensor (CPU or CUDA); memory is bounded by
    ``pairs_per_chunk`` pairs at a time. Returns a float64 tensor (float32 on devices without fp64
    speed is not attempted: float64 everywhere, the reference must be exact).
    """
    mesh = as_triangle_mesh(vertices, faces)
    device = points.device if isinstance(points, torch.Tensor) else torch.device("cpu")
    p_all = torch.as_tensor(np.asarray(points) if not isinstance(points, torch.Tensor) else points)
    p_all = p_all.to(device=device, dtype=torch.float64).reshape(-1, 3)
    tri = torch.as_tensor(mesh.triangles(), dtype=torch.float64, device=device)  # (F, 3, 3)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, bc, ca = b - a, c - b, a - c
    n = torch.cross(ab, c - a, dim=1)
    nn = (n * n).sum(1)
    nondegenerate = nn > 0
    inv_nn = torch.where(nondegenerate, 1.0 / nn.clamp_min(1e-300), torch.zeros_like(nn))
    edge_inv_len2 = [1.0 / (e * e).sum(1).clamp_min(1e-300) for e in (ab, bc, ca)]

    def segment_sq(p, start, edge, inv_len2):
        w = p[:, None, :] - start[None]
        t = ((w * edge[None]).sum(-1) * inv_len2[None]).clamp(0.0, 1.0)
        d = w - t[..., None] * edge[None]
        return (d * d).sum(-1)

    chunk = max(1, pairs_per_chunk // max(1, mesh.num_faces))
    out = torch.empty(p_all.shape[0], dtype=torch.float64, device=device)
    for s in range(0, p_all.shape[0], chunk):
        p = p_all[s : s + chunk]
        pa = p[:, None, :] - a[None]
        plane = (pa * n[None]).sum(-1)  # (P, F) signed distance × |n|
        q = p[:, None, :] - (plane * inv_nn[None])[..., None] * n[None]  # projection onto the plane
        inside = nondegenerate[None].expand_as(plane).clone()
        for start, edge in ((a, ab), (b, bc), (c, ca)):
            inside &= (torch.cross(edge[None].expand_as(q), q - start[None], dim=-1) * n[None]).sum(-1) >= 0
        plane_sq = plane * plane * inv_nn[None]
        edge_sq = torch.minimum(
            torch.minimum(segment_sq(p, a, ab, edge_inv_len2[0]), segment_sq(p, b, bc, edge_inv_len2[1])),
            segment_sq(p, c, ca, edge_inv_len2[2]),
        )
        out[s : s + chunk] = torch.where(inside, plane_sq, edge_sq).min(dim=1).values
    return out


def _open3d_backend(points: np.ndarray, mesh: TriangleMesh) -> np.ndarray:
    return MeshScene(mesh).squared_distance(points)


def _brute_force_backend(points: np.ndarray, mesh: TriangleMesh) -> np.ndarray:
    return brute_force_squared_distance(torch.from_numpy(np.asarray(points, np.float64)), mesh).numpy()


def _ovoxel_grid_backend(points: np.ndarray, mesh: TriangleMesh) -> np.ndarray:
    d = point_mesh_distance(points, mesh.vertices, mesh.faces)
    return d * d


POINT_MESH_BACKENDS: dict[str, Callable[[np.ndarray, TriangleMesh], np.ndarray]] = {
    "open3d": _open3d_backend,
    "ovoxel_grid": _ovoxel_grid_backend,
    "brute_force": _brute_force_backend,
}


def squared_point_mesh_distance(points, vertices, faces=None, *, backend: str = "open3d") -> np.ndarray:
    """(N,) float64 squared distance from each point to the mesh, through ``backend``."""
    try:
        fn = POINT_MESH_BACKENDS[backend]
    except KeyError:
        raise ValueError(
            f"unknown point-to-mesh backend {backend!r}; known: {', '.join(sorted(POINT_MESH_BACKENDS))}"
        ) from None
    return fn(np.asarray(points, dtype=np.float64).reshape(-1, 3), as_triangle_mesh(vertices, faces))
