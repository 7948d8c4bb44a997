"""The outer (visible) surface of a mesh as a point cloud: depth maps from views around the object,
unprojected to points.

Depth maps are computed exactly by ray casting (open3d's Embree BVH): a hit point is the
unprojection of the pixel's depth. Every pixel ray is jittered within its pixel (seeded), so the pooled
hits are a random sample of the same density as a dense depth map, and ``n_points`` are drawn from that
pool; more jittered rounds are cast only when one round has fewer hits than ``n_points``.
"""

from __future__ import annotations

import math

import numpy as np

from .mesh_input import as_triangle_mesh
from .point_mesh import MeshScene

__all__ = ["outer_surface_cameras", "camera_rays", "sample_outer_surface"]

# Bounding sphere of the normalised unit cube [-0.5, 0.5]^3.
UNIT_CUBE_BOUND_RADIUS = math.sqrt(3.0) / 2.0


def fibonacci_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread uniformly over the sphere (Fibonacci lattice)."""
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _y_up_views_of_origin(eye: np.ndarray) -> np.ndarray:
    """(V, 4, 4) world→camera matrices (OpenCV: x right, y down, z forward) of cameras at ``eye`` looking at
    the origin, +y up (+z within 2.6° of the y axis), in float64. The metric's own view frames: the
    renderers' :func:`trellis2.render.camera.look_at_extrinsics` is +z up and switches axis only at the pole."""
    eye = np.asarray(eye, dtype=np.float64).reshape(-1, 3)
    forward = -eye
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    up = np.tile(np.array([0.0, 1.0, 0.0]), (len(eye), 1))
    near_pole = np.abs(forward @ np.array([0.0, 1.0, 0.0])) > 0.999
    up[near_pole] = np.array([0.0, 0.0, 1.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(forward, right)
    rot = np.stack([right, down, forward], axis=1)  # rows: camera axes in world coordinates
    ext = np.tile(np.eye(4), (len(eye), 1, 1))
    ext[:, :3, :3] = rot
    ext[:, :3, 3] = -np.einsum("vij,vj->vi", rot, eye)
    return ext


def outer_surface_cameras(
    n_views: int = 100, *, fov_deg: float = 40.0, resolution: int = 256, bound_radius: float = UNIT_CUBE_BOUND_RADIUS
) -> tuple[np.ndarray, np.ndarray]:
    """``n_views`` perspective cameras on a Fibonacci sphere looking at the origin, far enough that the
    sphere of ``bound_radius`` fills the field of view. Returns (extrinsics (V,4,4), intrinsics (V,3,3))."""
    if n_views <= 0:
        raise ValueError(f"n_views must be positive, got {n_views}")
    half = math.radians(fov_deg) / 2.0
    distance = bound_radius / math.sin(half)
    ext = _y_up_views_of_origin(fibonacci_directions(n_views) * distance)
    focal = 0.5 * resolution / math.tan(half)
    intr = np.tile(np.array([[focal, 0, resolution / 2], [0, focal, resolution / 2], [0, 0, 1]], float), (n_views, 1, 1))
    return ext, intr


def camera_rays(
    extrinsics: np.ndarray, intrinsics: np.ndarray, height: int, width: int, *, rng: np.random.Generator | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """World-space rays through the pixels of each camera: (origins (V·H·W, 3), directions (V·H·W, 3)),
    float32, pixel-major within each view (row ``i``, column ``j`` at index ``v·H·W + i·W + j``).

    Directions have unit camera-z component, so a hit distance ``t`` is the pixel's depth (camera z).
    Pixel centres are at ``+0.5``; with ``rng`` each ray is jittered uniformly inside its pixel.
    """
    extrinsics = np.asarray(extrinsics, np.float64).reshape(-1, 4, 4)
    intrinsics = np.asarray(intrinsics, np.float64).reshape(-1, 3, 3)
    n_views, n_pix = extrinsics.shape[0], height * width
    u = np.tile(np.arange(width, dtype=np.float32) + 0.5, height)[None].repeat(n_views, 0)
    v = np.repeat(np.arange(height, dtype=np.float32) + 0.5, width)[None].repeat(n_views, 0)
    if rng is not None:
        u += rng.random(u.shape, dtype=np.float32) - 0.5
        v += rng.random(v.shape, dtype=np.float32) - 0.5
    fx, fy = intrinsics[:, 0, 0, None], intrinsics[:, 1, 1, None]
    cx, cy = intrinsics[:, 0, 2, None], intrinsics[:, 1, 2, None]
    d_cam = np.empty((n_views, n_pix, 3), dtype=np.float32)
    d_cam[..., 0] = (u - cx) / fx
    d_cam[..., 1] = (v - cy) / fy
    d_cam[..., 2] = 1.0
    rot = extrinsics[:, :3, :3].astype(np.float32)
    d_world = d_cam @ rot  # row-vector form of Rᵀ d
    origin = -np.einsum("vji,vj->vi", extrinsics[:, :3, :3], extrinsics[:, :3, 3]).astype(np.float32)
    origins = np.broadcast_to(origin[:, None, :], d_world.shape)
    return origins.reshape(-1, 3), d_world.reshape(-1, 3)


def sample_outer_surface(
    vertices,
    faces=None,
    n_points: int = 1_000_000,
    *,
    n_views: int = 100,
    resolution: int = 256,
    fov_deg: float = 40.0,
    seed: int = 0,
    max_rounds: int = 64,
    views_per_batch: int = 10,
    scene: MeshScene | None = None,
) -> np.ndarray:
    """``n_points`` points (float64) drawn uniformly from the unprojected depth maps of ``n_views`` views.

    The draw gives every ray a random priority and keeps the ``n_points`` hits of lowest priority: a
    uniform subsample of the hits. Jitter and priorities come from ``seed`` alone, so two meshes sampled
    with the same seed share their rays (common random numbers): identical meshes give identical clouds
    and nearly identical meshes nearly corresponding points, which keeps the sampling noise out of the
    Chamfer distance without changing each cloud's distribution.

    Raises ``ValueError`` if no ray hits the mesh (mesh outside the views: normalise it to the unit cube).
    """
    if scene is None:
        scene = MeshScene(as_triangle_mesh(vertices, faces))
    if int(n_points) <= 0:
        raise ValueError(f"n_points must be positive, got {n_points}")
    ext, intr = outer_surface_cameras(n_views, fov_deg=fov_deg, resolution=resolution)
    rng = np.random.default_rng(seed)
    points: list[np.ndarray] = []
    priorities: list[np.ndarray] = []
    total, cast = 0, 0
    n_pix = resolution * resolution
    for round_index in range(max_rounds):
        # After the first full round, cast only about as many jittered rays as the hit rate says are still
        # missing (+25 %): a uniform random subset of a jittered grid keeps the same ray density. Every
        # random number is drawn for every ray whatever the subset, so two meshes keep sharing rays.
        if round_index == 0:
            keep_fraction = 1.0
        else:
            keep_fraction = min(1.0, 1.25 * (n_points - total) / max(total, 1) * cast / (n_views * n_pix) + 0.01)
        for s in range(0, n_views, views_per_batch):
            o, d = camera_rays(ext[s : s + views_per_batch], intr[s : s + views_per_batch], resolution, resolution, rng=rng)
            priority = rng.random(len(o), dtype=np.float32) + np.float32(round_index)
            if round_index > 0:
                subset = rng.random(len(o), dtype=np.float32) < keep_fraction
                o, d, priority = o[subset], d[subset], priority[subset]
            hit = scene.cast_rays(o, d, depth_only=True)
            ok = np.isfinite(hit["t"])
            points.append(o[ok] + d[ok] * hit["t"][ok, None])
            priorities.append(priority[ok])
            total += int(ok.sum())
            cast += len(o)
        if total >= n_points:
            break
        if total == 0:
            raise ValueError(
                "no view ray hit the mesh: sample_outer_surface expects a mesh normalised to the unit cube "
                "[-0.5, 0.5]^3"
            )
    cloud = np.concatenate(points, axis=0)
    if total >= n_points:
        keep = np.argpartition(np.concatenate(priorities), n_points - 1)[:n_points]
    else:  # the object covers too few pixels for n_points hits even after max_rounds: draw with replacement
        keep = rng.choice(total, size=n_points, replace=True)
    return cloud[keep].astype(np.float64)
