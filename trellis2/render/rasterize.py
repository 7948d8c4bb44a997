"""Triangle rasterization behind the ``RASTERIZERS`` registry, plus ``interpolate`` and ``antialias``.

Backends
--------
* ``torch`` (default): pure PyTorch, runs wherever PyTorch runs (CPU and CUDA).
* ``nvdiffrast``: registered only when ``nvdiffrast`` imports; CUDA only.
* ``auto``: ``nvdiffrast`` for CUDA inputs when it is available, else ``torch``.

Both return a :class:`Rasterization`: the covered pixels as a compact list (flat pixel index, triangle id,
perspective-correct barycentrics, camera depth). Barycentrics and depth are differentiable functions of
the vertex positions (and of the camera pose), so everything :func:`interpolate` computes from them is too.

How the ``torch`` backend works
-------------------------------
Visibility (no autograd), for groups of cameras and chunks of faces at once: each triangle's pixel
bounding box (clipped to the image and, for triangles crossing the near plane, to the visible part) is cut
into tiles of at most 8×8 pixels; tiles wholly outside an edge are dropped. Tiles are grouped by size
class (1, 2, 4 or 8 pixels wide and high) and every pixel of a class is tested in one vectorised pass
with the triangle's three homogeneous edge functions ``E_i = d · (P_j × P_k)`` (``d`` the pixel's
camera ray, ``P`` camera-space vertices). These are exact ray–triangle tests and need no clipping: depth
is ``det(P0, P1, P2) / ΣE``, kept when in ``[near, far]`` (this is near/far clipping). The edge vector of
a shared edge is computed so that the two triangles get exactly negated values, so meshes rasterize
watertight (no pixel falls between two triangles sharing an edge). The depth test packs
``(float32 depth bits << 32) | triangle id`` into one int64 key and keeps the per-pixel minimum with
``scatter_reduce(amin)``: nearest surface wins, ties go to the lower triangle id, deterministically.
Memory is bounded by ``max_faces`` (camera, triangle) pairs and ``max_candidates`` pixel tests at once.

Differentiable part: for the winning triangle of each covered pixel the barycentrics and depth are
recomputed from the (autograd-tracked) camera-space vertices by a Möller–Trumbore ray–triangle
intersection.

Pixel centres are at ``(j + 0.5, i + 0.5)`` (see :mod:`trellis2.render.camera`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch
from torch import Tensor

from trellis2.registry import RASTERIZERS

from .camera import Camera

__all__ = [
    "Rasterization",
    "Rasterizer",
    "TorchRasterizer",
    "rasterize",
    "interpolate",
    "interpolate_pixels",
    "antialias",
    "get_rasterizer",
]

_INT64_MAX = torch.iinfo(torch.int64).max
_FACE_BITS = 32
_FACE_MASK = (1 << _FACE_BITS) - 1


@dataclass
class Rasterization:
    """Rasterizer output for ``batch`` cameras at ``height × width``, as a compact list of covered pixels.

    Attributes:
        pixel_index: (P,) int64 flat index into ``(batch, height, width)``, ascending.
        face_index: (P,) int64 id of the visible triangle.
        barycentrics: (P, 3) perspective-correct barycentrics (weights of the triangle's three vertices),
            differentiable w.r.t. the vertex positions.
        depth: (P,) camera z of the visible surface, differentiable.
        camera_vertices: (B, V, 3) camera-space vertices the output was computed from (autograd-tracked).
        faces: (F, 3) int64 triangles.
        cameras: the cameras, already at ``height × width``.
        keys: (P,) int64 packed depth/triangle keys of the visible fragments (used for depth peeling), or None.
        pixel_triangles: (P, 3, 3) camera-space vertices of each covered pixel's triangle (autograd-tracked).
    """

    batch: int
    height: int
    width: int
    pixel_index: Tensor
    face_index: Tensor
    barycentrics: Tensor
    depth: Tensor
    camera_vertices: Tensor
    faces: Tensor
    cameras: Camera
    keys: Tensor | None = None
    pixel_triangles: Tensor | None = None
    _directions: Tensor | None = field(default=None, repr=False)

    @property
    def num_pixels(self) -> int:
        return self.batch * self.height * self.width

    @property
    def batch_index(self) -> Tensor:
        return self.pixel_index // (self.height * self.width)

    @property
    def row_col(self) -> tuple[Tensor, Tensor]:
        rem = self.pixel_index % (self.height * self.width)
        return rem // self.width, rem % self.width

    def to_dense(self, values: Tensor, background: float | Tensor = 0.0) -> Tensor:
        """Scatter per-pixel values (P, ...) into a dense (B, H, W, ...) map (differentiable)."""
        tail = values.shape[1:]
        out = torch.empty((self.num_pixels, *tail), device=values.device, dtype=values.dtype)
        out[...] = background
        out = out.index_copy(0, self.pixel_index, values)
        return out.view(self.batch, self.height, self.width, *tail)

    @property
    def mask(self) -> Tensor:
        """(B, H, W) bool coverage."""
        m = torch.zeros(self.num_pixels, dtype=torch.bool, device=self.pixel_index.device)
        m[self.pixel_index] = True
        return m.view(self.batch, self.height, self.width)

    @property
    def triangle_id(self) -> Tensor:
        """(B, H, W) int64 visible triangle per pixel, −1 for background."""
        t = torch.full((self.num_pixels,), -1, dtype=torch.int64, device=self.pixel_index.device)
        t[self.pixel_index] = self.face_index
        return t.view(self.batch, self.height, self.width)

    def depth_map(self, background: float = 0.0) -> Tensor:
        return self.to_dense(self.depth, background)

    def dense_keys(self) -> Tensor:
        """(B·H·W,) int64 keys of the visible fragments, ``INT64_MAX`` on background."""
        if self.keys is None:
            raise ValueError("this rasterization carries no depth keys (depth peeling needs the torch backend)")
        k = torch.full((self.num_pixels,), _INT64_MAX, dtype=torch.int64, device=self.pixel_index.device)
        k[self.pixel_index] = self.keys
        return k

    def pixel_directions(self) -> Tensor:
        """(P, 3) camera-space rays ``((u-cx)/fx, (v-cy)/fy, 1)`` of the covered pixels."""
        if self._directions is None:
            dense = self.cameras.to(dtype=self.camera_vertices.dtype).pixel_directions().reshape(-1, 3)
            self._directions = dense.index_select(0, self.pixel_index)
        return self._directions

    def triangles(self) -> Tensor:
        """(P, 3, 3) camera-space vertices of each covered pixel's triangle (autograd-tracked)."""
        if self.pixel_triangles is None:
            nv = self.camera_vertices.shape[1]
            flat_index = (self.faces[self.face_index] + (self.batch_index * nv)[:, None]).reshape(-1)
            cv = self.camera_vertices
            if cv.shape[0] != self.batch:
                cv = cv.expand(self.batch, -1, -1)
            self.pixel_triangles = cv.reshape(-1, 3).index_select(0, flat_index).view(-1, 3, 3)
        return self.pixel_triangles

    def face_normals(self, facing: str = "viewer") -> Tensor:
        """(P, 3) unit camera-space geometric normals of the visible triangles.

        ``facing="viewer"`` flips each normal towards the camera (meshes may be unoriented),
        ``"away"`` away from it (the official renderer's choice), ``"none"`` keeps the winding's normal.
        """
        tri = self.triangles()
        n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1)
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-20)
        if facing == "none":
            return n
        toward_ray = (n * self.pixel_directions()).sum(-1, keepdim=True) > 0  # normal points away from camera
        if facing == "viewer":
            return torch.where(toward_ray, -n, n)
        if facing == "away":
            return torch.where(toward_ray, n, -n)
        raise ValueError(f"facing must be 'viewer', 'away' or 'none', got {facing!r}")


class Rasterizer(Protocol):
    """A rasterizer backend: camera-space vertices → :class:`Rasterization`."""

    def rasterize(
        self, camera_vertices: Tensor, faces: Tensor, cameras: Camera, *, peel: Rasterization | Tensor | None = None
    ) -> Rasterization: ...


# --- geometry shared by the backends -----------------------------------------------------------------


def _barycentrics_from_rays(tri: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
    """Perspective-correct barycentrics (P, 3) and depth (P,) of camera rays ``d`` (z = 1) hitting triangles
    (P, 3, 3), by Möller–Trumbore (edge vectors relative to vertex 0: well conditioned for small, distant
    triangles). The ray parameter is the depth because ``d`` has unit z."""
    p0 = tri[:, 0]
    e1 = tri[:, 1] - p0
    e2 = tri[:, 2] - p0
    pvec = torch.linalg.cross(d, e2, dim=-1)
    det = (e1 * pvec).sum(-1)
    det = torch.where(det == 0, torch.full_like(det, 1e-30), det)
    inv = 1.0 / det
    tvec = -p0  # ray origin (camera centre) minus vertex 0
    qvec = torch.linalg.cross(tvec, e1, dim=-1)
    u = (tvec * pvec).sum(-1) * inv
    v = (d * qvec).sum(-1) * inv
    depth = (e2 * qvec).sum(-1) * inv
    return torch.stack([1 - u - v, u, v], dim=-1), depth


def _resolve_size(cameras: Camera, resolution) -> Camera:
    if resolution is None:
        return cameras
    if isinstance(resolution, int):
        h = w = resolution
    else:
        h, w = (int(x) for x in resolution)
    if h <= 0 or w <= 0:
        raise ValueError(f"resolution must be positive, got {resolution}")
    if (h, w) == (cameras.height, cameras.width):
        return cameras
    return cameras.resized(w, h)


def _check_mesh(vertices: Tensor, faces: Tensor, n_cameras: int) -> tuple[Tensor, Tensor]:
    if not torch.is_tensor(vertices) or not vertices.is_floating_point():
        raise TypeError("vertices must be a floating-point tensor")
    if vertices.ndim not in (2, 3) or vertices.shape[-1] != 3:
        raise ValueError(f"vertices must be (V, 3) or (B, V, 3), got {tuple(vertices.shape)}")
    if vertices.ndim == 3 and vertices.shape[0] not in (1, n_cameras):
        raise ValueError(f"vertices batch {vertices.shape[0]} does not match {n_cameras} cameras")
    if not torch.is_tensor(faces) or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be an (F, 3) integer tensor, got {getattr(faces, 'shape', type(faces))}")
    if faces.is_floating_point() or faces.dtype == torch.bool:
        raise TypeError(f"faces must be integer, got {faces.dtype}")
    faces = faces.to(device=vertices.device, dtype=torch.int64)
    if faces.numel():
        lo, hi = int(faces.min()), int(faces.max())
        if lo < 0 or hi >= vertices.shape[-2]:
            raise ValueError(f"faces index vertices out of range [0, {vertices.shape[-2]}): min {lo}, max {hi}")
    if faces.shape[0] >= 2**31:
        raise ValueError("at most 2^31 - 1 triangles are supported")
    return vertices, faces


# --- the torch backend -------------------------------------------------------------------------------


def _pixel_ranges(lo: Tensor, hi: Tensor, size: Tensor, eps: float) -> tuple[Tensor, Tensor]:
    """First pixel and count of pixel centres (k + 0.5) within [lo, hi] (conservative by ``eps``), per column
    of (N, 2) bounds with image ``size`` (2,) = (W, H)."""
    top = size.to(lo.dtype) + 2.0
    lo = torch.minimum(lo.clamp_min(-2.0), top)
    hi = torch.minimum(hi.clamp_min(-2.0), top)
    first = torch.ceil(lo - (0.5 + eps)).clamp_min(0).to(torch.int64)
    last = torch.minimum(torch.floor(hi - (0.5 - eps)).to(torch.int64), size - 1)
    return first, (last - first + 1).clamp_min(0)


@RASTERIZERS.register("torch")
class TorchRasterizer:
    """Pure-PyTorch rasterizer (CPU and CUDA). See the module docstring for the algorithm.

    Args:
        max_candidates: (triangle, pixel) candidates evaluated at once (about 60 bytes each).
        max_faces: (camera, triangle) pairs set up at once (about 250 bytes each); larger meshes are
            processed in chunks of faces, more cameras in groups. Together they bound peak memory.
        bbox_eps: pixel margin of the conservative bounding boxes.
    """

    TILE = 8

    def __init__(self, max_candidates: int = 1 << 20, max_faces: int = 1 << 18, bbox_eps: float = 1e-3):
        if max_candidates < 1024:
            raise ValueError("max_candidates must be at least 1024")
        if max_faces < 1:
            raise ValueError("max_faces must be positive")
        self.max_candidates = int(max_candidates)
        self.max_faces = int(max_faces)
        self.bbox_eps = float(bbox_eps)

    @staticmethod
    @torch.no_grad()
    def _project(pc: Tensor, intr: Tensor, near_b: Tensor) -> Tensor:
        """(b, V, 3) pixel u, v (with z clamped to the near plane) and camera z of every vertex, float32."""
        pc = pc.to(torch.float32)
        intr = intr.to(device=pc.device, dtype=torch.float32)
        zv = pc[..., 2]
        zs = torch.maximum(zv, near_b.to(device=pc.device, dtype=torch.float32)[:, None])
        return torch.stack([pc[..., 0] / zs * intr[:, 0, 0, None] + intr[:, 0, 2, None],
                            pc[..., 1] / zs * intr[:, 1, 1, None] + intr[:, 1, 2, None], zv], dim=-1)

    # visibility of a group of cameras and a chunk of faces: scatter-min of packed keys into zbuf (b·H·W,)
    @torch.no_grad()
    def _visible(self, zbuf: Tensor, pc: Tensor, proj: Tensor, faces: Tensor, face_offset: int, intr: Tensor,
                 near_b: Tensor, far_b: Tensor, h: int, w: int, peel_keys: Tensor | None) -> None:
        device = pc.device
        b, n_verts = pc.shape[0], pc.shape[1]
        intr = intr.to(device=device, dtype=torch.float32)
        fx_b, fy_b, cx_b, cy_b = intr[:, 0, 0], intr[:, 1, 1], intr[:, 0, 2], intr[:, 1, 2]
        near_b = near_b.to(device=device, dtype=torch.float32)
        far_b = far_b.to(device=device, dtype=torch.float32)
        n_faces = faces.shape[0]
        if n_faces == 0:
            return
        # one gather per face corner of the projected vertices, then per-face min/max → (b·F, 3)
        fcols = faces.t().contiguous()
        c0, c1, c2 = (proj.index_select(1, fcols[i]) for i in range(3))  # (b, F, 3) each: u, v, z
        lo = torch.minimum(torch.minimum(c0, c1), c2)
        hi = torch.maximum(torch.maximum(c0, c1), c2)
        keep = ((hi[..., 2] >= near_b[:, None]) & (lo[..., 2] <= far_b[:, None])).view(-1)
        lo, hi = lo.view(b * n_faces, 3), hi.view(b * n_faces, 3)
        in_front = (lo[:, 2].view(b, n_faces) >= near_b[:, None]).view(-1)
        # triangles crossing the near plane are bounded by their visible part
        crossing = (keep & ~in_front).nonzero()[:, 0]
        if crossing.numel():
            inf = torch.tensor(float("inf"), device=device)
            cam = torch.div(crossing, n_faces, rounding_mode="floor")
            vid = faces[crossing - cam * n_faces] + (cam * n_verts)[:, None]
            t3 = pc.reshape(-1, 3)[vid]  # (C, 3, 3)
            nr, fxc, fyc, cxc, cyc = near_b[cam], fx_b[cam], fy_b[cam], cx_b[cam], cy_b[cam]
            front = t3[..., 2] >= nr[:, None]
            corner_uv = torch.stack([c.view(b * n_faces, 3)[crossing, :2] for c in (c0, c1, c2)], 1)  # (C, 3, 2)
            cu, cv = corner_uv[..., 0], corner_uv[..., 1]
            lo_u, hi_u = torch.where(front, cu, inf).amin(1), torch.where(front, cu, -inf).amax(1)
            lo_v, hi_v = torch.where(front, cv, inf).amin(1), torch.where(front, cv, -inf).amax(1)
            for a, c in ((0, 1), (1, 2), (2, 0)):
                za, zc = t3[:, a, 2], t3[:, c, 2]
                cut = (za - nr) * (zc - nr) < 0
                frac = ((nr - za) / torch.where(cut, zc - za, torch.ones_like(za))).clamp(0, 1)
                pt = t3[:, a] + frac[:, None] * (t3[:, c] - t3[:, a])
                pu, pv = pt[:, 0] / nr * fxc + cxc, pt[:, 1] / nr * fyc + cyc
                lo_u = torch.minimum(lo_u, torch.where(cut, pu, inf))
                hi_u = torch.maximum(hi_u, torch.where(cut, pu, -inf))
                lo_v = torch.minimum(lo_v, torch.where(cut, pv, inf))
                hi_v = torch.maximum(hi_v, torch.where(cut, pv, -inf))
            lo[crossing, 0], hi[crossing, 0], lo[crossing, 1], hi[crossing, 1] = lo_u, hi_u, lo_v, hi_v
        first, count = _pixel_ranges(lo[:, :2], hi[:, :2], torch.tensor([w, h], device=device), self.bbox_eps)
        tri_ids = (keep & (count > 0).all(1)).nonzero()[:, 0]  # into (b·F)
        if tri_ids.numel() == 0:
            return
        x0, y0 = first.index_select(0, tri_ids).unbind(1)
        nx, ny = count.index_select(0, tri_ids).unbind(1)
        cam_t = torch.div(tri_ids, n_faces, rounding_mode="floor")
        local_ids = tri_ids - cam_t * n_faces
        face_ids = local_ids + face_offset  # ids in the whole mesh
        n_tri = tri_ids.numel()

        # edge vectors c_i = P_j × P_k (edge opposite vertex i) in structure-of-arrays form (contiguous (T,)
        # vectors), written as mid × (P_k − P_j) with mid = (P_j + P_k)/2: swapping an edge's vertices negates
        # it bit for bit (two triangles sharing an edge get exactly opposite edge functions: watertight), and
        # it is far better conditioned than P_j × P_k for small, distant triangles. Oriented by sign(det) so
        # that "inside" is e_i >= 0 for all i, and depth = |det| / Σe.
        vid = (faces.index_select(0, local_ids) + (cam_t * n_verts)[:, None]).reshape(-1)
        tri = pc.reshape(-1, 3).index_select(0, vid).view(n_tri, 3, 3)
        q = tri.permute(1, 2, 0).contiguous()  # (vertex, xyz, T)
        cs = []
        for j, kk in ((1, 2), (2, 0), (0, 1)):
            mx, my, mz = ((q[j, c] + q[kk, c]) * 0.5 for c in range(3))
            dx, dy, dz = (q[kk, c] - q[j, c] for c in range(3))
            cs.append((my * dz - mz * dy, mz * dx - mx * dz, mx * dy - my * dx))
        det = q[0, 0] * cs[0][0] + q[0, 1] * cs[0][1] + q[0, 2] * cs[0][2]
        sign = torch.where(det < 0, -1.0, 1.0)
        coef = torch.stack([c * sign for edge in cs for c in edge] + [det.abs()], dim=1)  # (T, 10)

        # cut boxes into tiles of at most TILE×TILE pixels: instance = (triangle, x0, nx, y0, ny)
        tile = self.TILE
        tiles_x, tiles_y = (nx + tile - 1) // tile, (ny + tile - 1) // tile
        n_tiles = tiles_x * tiles_y
        inst = torch.arange(n_tri, device=device)
        if bool((n_tiles > 1).any()):
            inst = torch.repeat_interleave(inst, n_tiles)
            k_tile = torch.arange(inst.numel(), device=device) - (torch.cumsum(n_tiles, 0) - n_tiles)[inst]
            tx = k_tile % tiles_x[inst]
            ty = torch.div(k_tile, tiles_x[inst], rounding_mode="floor")
            x0, y0 = x0[inst] + tx * tile, y0[inst] + ty * tile
            nx = torch.minimum(nx[inst] - tx * tile, torch.full_like(tx, tile))
            ny = torch.minimum(ny[inst] - ty * tile, torch.full_like(ty, tile))
            # drop tiles that lie wholly outside one edge (edge functions are linear: test the corners)
            from_big = (n_tiles > 1)[inst]
            cand = from_big.nonzero()[:, 0]
            if cand.numel():
                ci = inst[cand]
                cc = cam_t[ci]
                xa = (x0[cand].to(torch.float32) + 0.5 - cx_b[cc]) / fx_b[cc]
                xb = ((x0[cand] + nx[cand] - 1).to(torch.float32) + 0.5 - cx_b[cc]) / fx_b[cc]
                ya = (y0[cand].to(torch.float32) + 0.5 - cy_b[cc]) / fy_b[cc]
                yb = ((y0[cand] + ny[cand] - 1).to(torch.float32) + 0.5 - cy_b[cc]) / fy_b[cc]
                cf = coef.index_select(0, ci)
                outside = torch.zeros(cand.numel(), dtype=torch.bool, device=device)
                for i in range(3):
                    ax_, ay_, az_ = cf[:, 3 * i], cf[:, 3 * i + 1], cf[:, 3 * i + 2]
                    best = torch.maximum(ax_ * xa, ax_ * xb) + torch.maximum(ay_ * ya, ay_ * yb) + az_
                    scale = (ax_.abs() * torch.maximum(xa.abs(), xb.abs()) + ay_.abs() * torch.maximum(ya.abs(), yb.abs()) + az_.abs())
                    outside |= best < -1e-5 * scale  # margin for rounding: never drops a covered pixel
                keep_t = torch.ones(inst.numel(), dtype=torch.bool, device=device)
                keep_t[cand[outside]] = False
                sel = keep_t.nonzero()[:, 0]
                inst, x0, nx, y0, ny = inst[sel], x0[sel], nx[sel], y0[sel], ny[sel]
        # size class per instance: the next power of two of its width and height (1, 2, 4, ... TILE)
        levels = int(math.log2(tile)) + 1
        lut = torch.tensor([0] + [math.ceil(math.log2(i)) for i in range(1, tile + 1)], device=device)
        cls = lut[nx] * levels + lut[ny]
        order = torch.argsort(cls)
        counts = torch.bincount(cls, minlength=levels * levels).tolist()
        meta = torch.stack([inst, x0, nx, y0, ny], 1).index_select(0, order)
        cam_params = torch.stack([fx_b, fy_b, cx_b, cy_b, near_b, far_b], 1)  # (b, 6)
        start = 0
        for c, n_c in enumerate(counts):
            if n_c == 0:
                continue
            sx, sy = 1 << (c // levels), 1 << (c % levels)
            per_chunk = max(1, self.max_candidates // (sx * sy))
            for a in range(start, start + n_c, per_chunk):
                e = min(a + per_chunk, start + n_c)
                self._stencil(zbuf, coef, face_ids, cam_t, cam_params, meta[a:e], sx, sy, h, w, peel_keys)
            start += n_c

    @staticmethod
    def _stencil(zbuf, coef, face_ids, cam_t, cam_params, meta, sx, sy, h, w, peel_keys):
        """Test instances whose pixel block fits sx × sy against their triangle; scatter-min into ``zbuf``.

        Edge functions are separable, ``e = (c_x·X) + (c_y·Y + c_z)``, so a block costs one add per pixel
        and edge; the same association everywhere keeps shared edges exactly negated (watertight).
        Columns/rows past an instance's extent get NaN coordinates, which fail every comparison.
        """
        device = zbuf.device
        inst, x0, nx, y0, ny = meta.unbind(1)
        cf = coef.index_select(0, inst)  # (T, 10): one gather per instance, not per pixel
        cam = cam_t.index_select(0, inst)
        fx, fy, cx, cy, near, far = cam_params.index_select(0, cam).unbind(1)
        ax = torch.arange(sx, device=device)
        ay = torch.arange(sy, device=device)
        xs = ((x0[:, None] + ax).to(torch.float32) + 0.5 - cx[:, None]) / fx[:, None]  # (T, sx)
        ys = ((y0[:, None] + ay).to(torch.float32) + 0.5 - cy[:, None]) / fy[:, None]  # (T, sy)
        nan = float("nan")
        if sx > 1:
            xs.masked_fill_(ax >= nx[:, None], nan)
        if sy > 1:
            ys.masked_fill_(ay >= ny[:, None], nan)
        e = []
        for i in range(3):
            ex = cf[:, 3 * i, None] * xs  # (T, sx)
            ey = cf[:, 3 * i + 1, None] * ys + cf[:, 3 * i + 2, None]  # (T, sy)
            e.append((ex[:, None, :] + ey[:, :, None]).view(-1))  # (T·sy·sx,)
        sel = (torch.minimum(torch.minimum(e[0], e[1]), e[2]) >= 0).nonzero()[:, 0]
        if sel.numel() == 0:
            return
        t = torch.div(sel, sx * sy, rounding_mode="floor")
        depth = cf[:, 9].index_select(0, t) / (e[0][sel] + e[1][sel] + e[2][sel])
        ok = ((depth >= near[t]) & (depth <= far[t])).nonzero()[:, 0]  # false for NaN (degenerate triangles)
        sel, t, depth = sel[ok], t[ok], depth[ok]
        rem = sel - t * (sx * sy)
        r = torch.div(rem, sx, rounding_mode="floor")
        pix = cam[t] * (h * w) + (y0[t] + r) * w + x0[t] + (rem - r * sx)
        key = (depth.view(torch.int32).to(torch.int64) << _FACE_BITS) | face_ids[inst[t]]
        if peel_keys is not None:
            later = key > peel_keys[pix]
            pix, key = pix[later], key[later]
        zbuf.scatter_reduce_(0, pix, key, reduce="amin", include_self=True)

    def rasterize(self, camera_vertices: Tensor, faces: Tensor, cameras: Camera, *,
                  peel: Rasterization | Tensor | None = None) -> Rasterization:
        b, h, w = len(cameras), cameras.height, cameras.width
        if peel is None:
            peel_keys = None
        else:
            peel_keys = peel.dense_keys() if isinstance(peel, Rasterization) else peel
            if peel_keys.shape != (b * h * w,) or peel_keys.dtype != torch.int64:
                raise ValueError(f"peel keys must be int64 of shape ({b * h * w},), got {peel_keys.dtype} {tuple(peel_keys.shape)}")
        pcs = camera_vertices.detach()
        if pcs.shape[0] != b:
            pcs = pcs.expand(b, -1, -1)
        # cameras in groups and faces in chunks, so per-face work stays within max_faces (camera, face) pairs
        n_faces = faces.shape[0]
        chunk = max(1, min(n_faces, self.max_faces))
        group = max(1, min(b, self.max_faces // chunk))
        pix_all, key_all = [], []
        for a in range(0, b, group):
            e = min(a + group, b)
            pk = None if peel_keys is None else peel_keys[a * h * w:e * h * w]
            zbuf = torch.full(((e - a) * h * w,), _INT64_MAX, dtype=torch.int64, device=pcs.device)
            pc32 = pcs[a:e].to(torch.float32)  # depth keys hold float32 depths; visibility needs no more
            proj = self._project(pc32, cameras.intrinsics[a:e], cameras.near[a:e])
            for f0 in range(0, n_faces, chunk):
                self._visible(zbuf, pc32, proj, faces[f0:f0 + chunk], f0, cameras.intrinsics[a:e],
                              cameras.near[a:e], cameras.far[a:e], h, w, pk)
            hit = (zbuf != _INT64_MAX).nonzero()[:, 0]
            pix_all.append(hit + a * h * w)
            key_all.append(zbuf[hit])
        pixel_index = torch.cat(pix_all)
        keys = torch.cat(key_all)
        face_index = keys & _FACE_MASK
        return _finish(b, h, w, pixel_index, face_index, camera_vertices, faces, cameras, keys)


def _finish(b, h, w, pixel_index, face_index, camera_vertices, faces, cameras, keys) -> Rasterization:
    """Recompute barycentrics and depth of the visible triangles with autograd."""
    rast = Rasterization(b, h, w, pixel_index, face_index, camera_vertices.new_empty(0, 3),
                         camera_vertices.new_empty(0), camera_vertices, faces, cameras, keys)
    if camera_vertices.shape[0] != b:
        camera_vertices = camera_vertices.expand(b, -1, -1)
        rast.camera_vertices = camera_vertices
    tri = rast.triangles()
    rast.barycentrics, rast.depth = _barycentrics_from_rays(tri, rast.pixel_directions())
    return rast


# --- nvdiffrast backend (CUDA only, optional) --------------------------------------------------------


class NvdiffrastRasterizer:
    """nvdiffrast's CUDA rasterizer behind the same interface (barycentrics get nvdiffrast's gradients).

    A CUDA rasterization context is made once per device and kept by this instance (making one costs
    milliseconds and GPU memory): hold one instance (``get_rasterizer``) and reuse it across calls.
    """

    def __init__(self, device: torch.device | str | None = None):
        import nvdiffrast.torch as dr  # noqa: F401 - fail early when missing

        self._dr = dr
        self._contexts: dict[torch.device, Any] = {}
        if device is not None:
            self._context(torch.device(device))

    def _context(self, device: torch.device):
        ctx = self._contexts.get(device)
        if ctx is None:
            ctx = self._contexts[device] = self._dr.RasterizeCudaContext(device=device)
        return ctx

    def rasterize(self, camera_vertices: Tensor, faces: Tensor, cameras: Camera, *,
                  peel: Rasterization | Tensor | None = None) -> Rasterization:
        if peel is not None:
            raise NotImplementedError("depth peeling is implemented by the 'torch' rasterizer only")
        if camera_vertices.device.type != "cuda":
            raise RuntimeError("the nvdiffrast rasterizer needs CUDA tensors; use the 'torch' backend on CPU")
        b, h, w = len(cameras), cameras.height, cameras.width
        pc = camera_vertices.expand(b, -1, -1) if camera_vertices.shape[0] != b else camera_vertices
        k = cameras.intrinsics.to(pc)
        n, f = cameras.near.to(pc), cameras.far.to(pc)
        x, y, z = pc.unbind(-1)
        # clip space for nvdiffrast: row i of its output is NDC y = 2(i + 0.5)/H − 1, so no flip is needed
        cx = (2 * k[:, 0, 0, None] / w) * x + (2 * k[:, 0, 2, None] / w - 1) * z
        cy = (2 * k[:, 1, 1, None] / h) * y + (2 * k[:, 1, 2, None] / h - 1) * z
        cz = ((f + n) / (f - n))[:, None] * z - (2 * f * n / (f - n))[:, None]
        clip = torch.stack([cx, cy, cz, z], dim=-1).float().contiguous()
        rast, _ = self._dr.rasterize(self._context(pc.device), clip, faces.to(torch.int32).contiguous(), (h, w))
        flat = rast.reshape(-1, 4)
        tri = flat[:, 3].round().to(torch.int64) - 1
        pixel_index = (tri >= 0).nonzero()[:, 0]
        uv = flat[pixel_index, :2]
        face_index = tri[pixel_index]
        bary = torch.stack([uv[:, 0], uv[:, 1], 1 - uv[:, 0] - uv[:, 1]], dim=-1).to(pc.dtype)
        rst = Rasterization(b, h, w, pixel_index, face_index, bary, bary.new_empty(0), pc, faces, cameras, None)
        rst.depth = (bary * rst.triangles()[:, :, 2]).sum(-1)
        return rst


def _nvdiffrast_importable() -> bool:
    try:
        import nvdiffrast.torch  # noqa: F401
    except Exception:  # noqa: BLE001 - a broken install (no CUDA build, ABI mismatch) counts as absent
        return False
    return True


if _nvdiffrast_importable():  # register only where it can work
    RASTERIZERS.add("nvdiffrast", NvdiffrastRasterizer)


def get_rasterizer(backend: str | Any = "torch", device: torch.device | None = None):
    """A rasterizer instance from a registry name (``torch``, ``nvdiffrast``, ``auto``) or an instance."""
    if not isinstance(backend, str):
        if not hasattr(backend, "rasterize"):
            raise TypeError(f"a rasterizer backend needs a .rasterize method, got {type(backend).__name__}")
        return backend
    if backend == "auto":
        use_nv = device is not None and torch.device(device).type == "cuda" and "nvdiffrast" in RASTERIZERS
        backend = "nvdiffrast" if use_nv else "torch"
    return RASTERIZERS.get(backend)()


# --- public functions --------------------------------------------------------------------------------


def rasterize(
    vertices: Tensor,
    faces: Tensor,
    cameras: Camera,
    resolution: int | tuple[int, int] | None = None,
    *,
    backend: str | Any = "torch",
    peel: Rasterization | Tensor | None = None,
) -> Rasterization:
    """Rasterize world-space ``vertices`` (V, 3) or (B, V, 3) with ``faces`` (F, 3) for a batch of cameras.

    ``resolution`` (int or (H, W)) overrides the cameras' image size. ``peel`` (torch backend) returns the
    next depth layer behind a previous result, for transparency: a :class:`Rasterization` or its
    ``dense_keys()`` (set a pixel's key to ``INT64_MAX`` to stop peeling there).
    """
    cameras = _resolve_size(cameras, resolution)
    vertices, faces = _check_mesh(vertices, faces, len(cameras))
    cameras = cameras.to(device=vertices.device)
    camera_vertices = cameras.to(dtype=vertices.dtype).world_to_camera(vertices)
    if camera_vertices.shape[0] != len(cameras):
        camera_vertices = camera_vertices.expand(len(cameras), -1, -1)
    return get_rasterizer(backend, vertices.device).rasterize(camera_vertices, faces, cameras, peel=peel)


def interpolate_pixels(attributes: Tensor, rast: Rasterization, faces: Tensor | None = None) -> Tensor:
    """Per-vertex attributes (V, C) or (B, V, C) → (P, C) values at the covered pixels (differentiable)."""
    faces = rast.faces if faces is None else faces.to(device=rast.face_index.device, dtype=torch.int64)
    if attributes.ndim == 1:
        attributes = attributes[:, None]
    tri = faces[rast.face_index]  # (P, 3)
    bary = rast.barycentrics.to(attributes.dtype)
    if attributes.ndim == 2:
        vals = attributes[tri]  # (P, 3, C)
    elif attributes.ndim == 3:
        if attributes.shape[0] not in (1, rast.batch):
            raise ValueError(f"attributes batch {attributes.shape[0]} does not match {rast.batch} cameras")
        bi = rast.batch_index if attributes.shape[0] > 1 else torch.zeros_like(rast.batch_index)
        vals = attributes[bi[:, None], tri]
    else:
        raise ValueError(f"attributes must be (V, C) or (B, V, C), got {tuple(attributes.shape)}")
    return (bary[:, :, None] * vals).sum(1)


def interpolate(attributes: Tensor, rast: Rasterization, faces: Tensor | None = None, background: float = 0.0) -> Tensor:
    """Per-vertex attributes (V, C) or (B, V, C) → dense (B, H, W, C) maps, ``background`` where uncovered.

    Differentiable w.r.t. the attributes and, through the barycentrics, the vertex positions.
    """
    return rast.to_dense(interpolate_pixels(attributes, rast, faces), background)


def antialias(image: Tensor, rast: Rasterization, background_depth: float = float("inf")) -> Tensor:
    """Analytic silhouette antialiasing of a (B, H, W, C) image rendered from ``rast``.

    Where two neighbouring pixels (horizontal or vertical) see different triangles across an occlusion
    boundary, the pixel the nearer triangle's edge reaches into is blended with its neighbour by the
    fraction of it the edge covers. Pairs on one continuous surface are left alone: triangles sharing an
    edge, or whose planes each predict the other pixel's depth within one pixel footprint (``z / f``), which
    also covers seams with split vertices and sub-pixel triangles. Mostly vertical edges are handled by
    horizontal pixel pairs and mostly horizontal ones by vertical pairs, so each silhouette is blended once.
    The fraction is a differentiable function of the edge's projected vertices, so silhouettes get
    gradients w.r.t. vertex positions (what per-pixel sampling alone cannot give).
    """
    b, h, w = rast.batch, rast.height, rast.width
    if image.shape[:3] != (b, h, w):
        raise ValueError(f"image must be (B, H, W, C) = ({b}, {h}, {w}, C), got {tuple(image.shape)}")
    device = image.device
    npx = b * h * w
    tid = rast.triangle_id.view(-1)
    faces = rast.faces
    with torch.no_grad():
        depth = torch.full((npx,), background_depth, device=device, dtype=rast.depth.dtype)
        depth[rast.pixel_index] = rast.depth.detach()
        tri = rast.triangles().detach()
        n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1)
        plane = torch.zeros(npx, 4, device=device, dtype=tri.dtype)  # normal and n·P0 of each pixel's triangle
        plane[rast.pixel_index] = torch.cat([n, (n * tri[:, 0]).sum(-1, keepdim=True)], 1)
        dirs = rast.cameras.to(dtype=tri.dtype).pixel_directions().reshape(-1, 3)
        footprint = 1.0 / rast.cameras.intrinsics[:, 0, 0].to(tri.dtype)  # lateral pixel size at depth 1

        def plane_depth(pl, d):
            den = (pl[:, :3] * d).sum(-1)
            return pl[:, 3] / torch.where(den == 0, torch.full_like(den, 1e-30), den)

        p_all, q_all, horiz_all = [], [], []
        for step, (hh, ww) in ((1, (h, w - 1)), (w, (h - 1, w))):  # horizontal, then vertical neighbours
            base = torch.arange(npx, device=device).view(b, h, w)[:, :hh, :ww].reshape(-1)
            tp, tq = tid[base], tid[base + step]
            differ = (tp != tq).nonzero()[:, 0]
            p, q = base[differ], base[differ] + step
            tp, tq = tp[differ], tq[differ]
            # drop pairs of edge-adjacent triangles (two shared vertex ids): no silhouette between them
            fp, fq = faces[tp.clamp_min(0)], faces[tq.clamp_min(0)]
            shared = (fp[:, :, None] == fq[:, None, :]).any(2).sum(1)
            cand = ((tp < 0) | (tq < 0) | (shared < 2)).nonzero()[:, 0]
            p, q, tp, tq = p[cand], q[cand], tp[cand], tq[cand]
            # drop pairs on one continuous surface: each triangle's plane predicts the other pixel's depth
            both = (tp >= 0) & (tq >= 0)
            zp, zq = depth[p], depth[q]
            tol = footprint[p // (h * w)] * torch.minimum(zp, zq)
            smooth = both & ((plane_depth(plane[p], dirs[q]) - zq).abs() <= tol) & ((plane_depth(plane[q], dirs[p]) - zp).abs() <= tol)
            cand = (~smooth & ((tp >= 0) | (tq >= 0))).nonzero()[:, 0]
            p, q = p[cand], q[cand]
            near_is_p = depth[p] <= depth[q]
            p_all.append(torch.where(near_is_p, p, q))
            q_all.append(torch.where(near_is_p, q, p))
            horiz_all.append(torch.full_like(p, step == 1, dtype=torch.bool))
        p = torch.cat(p_all)  # pixel showing the occluding triangle
        q = torch.cat(q_all)  # its neighbour across the silhouette
        horiz = torch.cat(horiz_all)
    if p.numel() == 0:
        return image

    # projected vertices of the occluding triangle (differentiable)
    bi = p // (h * w)
    tri_v = faces[tid[p]]  # (M, 3)
    cv = rast.camera_vertices
    pc = cv.reshape(-1, 3).index_select(0, (tri_v + (bi * cv.shape[1])[:, None]).reshape(-1)).view(-1, 3, 3)
    k = rast.cameras.intrinsics.to(pc.dtype)[bi]
    near = rast.cameras.near.to(pc.dtype)[bi]
    in_front = (pc[..., 2] > near[:, None]).all(1)
    zc = pc[..., 2].clamp_min(1e-12)
    su = k[:, None, 0, 0] * pc[..., 0] / zc + k[:, None, 0, 2]
    sv = k[:, None, 1, 1] * pc[..., 1] / zc + k[:, None, 1, 2]

    def centre(pix):
        rem = pix % (h * w)
        return (rem % w).to(pc.dtype) + 0.5, torch.div(rem, w, rounding_mode="floor").to(pc.dtype) + 0.5

    pu, pv = centre(p)
    qu, qv = centre(q)
    # 2-D edge functions of the three edges at p and at q, oriented so that p is inside (>= 0)
    e_p, e_q = [], []
    for a, c in ((1, 2), (2, 0), (0, 1)):
        ex, ey = su[:, c] - su[:, a], sv[:, c] - sv[:, a]
        e_p.append(ex * (pv - sv[:, a]) - ey * (pu - su[:, a]))
        e_q.append(ex * (qv - sv[:, a]) - ey * (qu - su[:, a]))
    e_p, e_q = torch.stack(e_p, 1), torch.stack(e_q, 1)
    area = (su[:, 1] - su[:, 0]) * (sv[:, 2] - sv[:, 0]) - (sv[:, 1] - sv[:, 0]) * (su[:, 2] - su[:, 0])
    sgn = torch.where(area >= 0, 1.0, -1.0).to(pc.dtype)[:, None]
    e_p, e_q = e_p * sgn, e_q * sgn
    with torch.no_grad():
        # the first edge the segment p→q leaves the triangle through
        leaving = (e_q < 0) & (e_p >= 0)
        frac = torch.where(leaving, e_p / (e_p - e_q).clamp_min(1e-20), torch.full_like(e_p, 2.0))
        edge = frac.argmin(1)
        valid = leaving.gather(1, edge[:, None])[:, 0] & in_front
        # each edge is handled by one pair direction only (horizontal pairs for mostly vertical edges and
        # vice versa), so a diagonal silhouette is not blended twice
        ea = torch.tensor([1, 2, 0], device=device)[edge]
        ec = torch.tensor([2, 0, 1], device=device)[edge]
        eu = su.gather(1, ec[:, None])[:, 0] - su.gather(1, ea[:, None])[:, 0]
        ev = sv.gather(1, ec[:, None])[:, 0] - sv.gather(1, ea[:, None])[:, 0]
        valid &= (ev.abs() >= eu.abs()) == horiz
        sel = valid.nonzero()[:, 0]
    if sel.numel() == 0:
        return image
    flat = image.reshape(npx, -1)
    p, q, edge = p[sel], q[sel], edge[sel]
    ep = e_p[sel].gather(1, edge[:, None])[:, 0]
    eq = e_q[sel].gather(1, edge[:, None])[:, 0]
    s = ep / (ep - eq)  # where the edge crosses the segment p→q, in (0, 1]; differentiable
    cp, cq = flat[p], flat[q]
    into_q = (s - 0.5).clamp_min(0)[:, None]  # the occluder reaches into q's pixel
    out_of_p = (0.5 - s).clamp_min(0)[:, None]  # the occluder leaves part of p's pixel
    delta = torch.zeros_like(flat)
    delta = delta.index_add(0, q, into_q * (cp - cq))
    delta = delta.index_add(0, p, out_of_p * (cq - cp))
    return (flat + delta).view_as(image)
