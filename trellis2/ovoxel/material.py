"""Texture ⇄ O-Voxel: voxelise PBR materials onto the active voxels, and sample them back.

Attributes (all (N, C) uint8, ``floor(clamp(x·255, 0, 255))``): ``base_color`` (3), ``metallic`` (1),
``roughness`` (1), ``alpha`` (1) — the channels the official toolkit keeps.
"""

from __future__ import annotations

from typing import Iterable, Optional

import numpy as np
import torch

from . import _material_kernels as MK
from ._parallel import threads_for
from .asset import Asset, Material
from .structure import OVoxel, linear_keys
from .convert import check_mesh_arrays
from .errors import MeshInputError

__all__ = ["ATTR_LAYOUT", "voxelize_material", "sample_attrs", "AttrSampler", "build_mipmaps", "triangle_mip_lengths"]

ATTR_LAYOUT = (("base_color", 3), ("metallic", 1), ("roughness", 1), ("alpha", 1))
_WRAP = {"REPEAT": MK.WRAP_REPEAT, "CLAMP": MK.WRAP_CLAMP, "MIRROR": MK.WRAP_MIRROR}
_ALPHA = {"OPAQUE": MK.ALPHA_OPAQUE, "MASK": MK.ALPHA_MASK, "BLEND": MK.ALPHA_BLEND}
_DEFAULT = Material()


def build_mipmaps(tex: np.ndarray) -> list[np.ndarray]:
    """Mip chain of a (H, W, C) uint8 texture: 2×2 box filter with integer ``floor(sum / 4)``.

    Non-square or non-power-of-two textures are first resized (Lanczos) to the next power-of-two square,
    as the official Blender path does (its C++ path rejects them).
    """
    import cv2

    h, w = tex.shape[:2]
    size = 1 << int(np.ceil(np.log2(max(h, w, 1))))
    if (h, w) != (size, size):
        tex = cv2.resize(tex, (size, size), interpolation=cv2.INTER_LANCZOS4)
        if tex.ndim == 2:
            tex = tex[:, :, None]
    levels = [np.ascontiguousarray(tex, dtype=np.uint8)]
    cur = levels[0].astype(np.uint32)
    while cur.shape[0] > 1:
        cur = (cur[0::2, 0::2] + cur[1::2, 0::2] + cur[0::2, 1::2] + cur[1::2, 1::2]) // 4
        levels.append(cur.astype(np.uint8))
    return levels


def triangle_mip_lengths(tri: np.ndarray, uv: np.ndarray, voxel_size: float) -> np.ndarray:
    """UV units per voxel, ``vs / sqrt(|dP/du|·|dP/dv|)``, per triangle (float32, as the official code).

    Triangles whose UV determinant is below 1e-6 take the official default ``|dP/du| = |dP/dv| = 1e6``,
    i.e. ``vs · 1e-6`` UV units per voxel: they sample the base level, not the coarsest one.
    """
    f32 = np.float32
    t = tri.astype(f32)
    u = uv.astype(f32)
    e1 = t[:, 1] - t[:, 0]
    e2 = t[:, 2] - t[:, 0]
    du1 = u[:, 1, 0] - u[:, 0, 0]
    dv1 = u[:, 1, 1] - u[:, 0, 1]
    du2 = u[:, 2, 0] - u[:, 0, 0]
    dv2 = u[:, 2, 1] - u[:, 0, 1]
    det = du1 * dv2 - dv1 * du2
    ok = np.abs(det.astype(np.float64)) >= 1e-6
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv = f32(1.0) / np.where(ok, det, f32(1.0))
        tv = dv2[:, None] * e1 - dv1[:, None] * e2           # det · dP/du
        bv = du1[:, None] * e2 - du2[:, None] * e1           # det · dP/dv
        tn = np.sqrt(tv[:, 0] * tv[:, 0] + (tv[:, 1] * tv[:, 1] + tv[:, 2] * tv[:, 2]))
        bn = np.sqrt(bv[:, 0] * bv[:, 0] + (bv[:, 1] * bv[:, 1] + bv[:, 2] * bv[:, 2]))
        mu = np.where(ok, inv * tn, f32(1e6))
        mv = np.where(ok, inv * bn, f32(1e6))
        out = f32(voxel_size) / np.sqrt(mu * mv)
    return out.astype(f32)


def _pack_materials(materials: list[Material]):
    tex_chunks: list[np.ndarray] = []
    level_info: list[tuple[int, int, int]] = []
    tex_info: list[tuple[int, int, int, int]] = []
    offset = 0

    def add_texture(img: np.ndarray, channels: int) -> int:
        nonlocal offset
        if img.ndim == 2:
            img = img[:, :, None]
        if img.shape[2] == 1:
            img = np.repeat(img, 3, axis=2)
        if img.shape[2] == 3 and channels == 4:
            img = np.concatenate([img, np.full(img.shape[:2] + (1,), 255, dtype=np.uint8)], axis=2)
        img = img[:, :, :channels]
        levels = build_mipmaps(img)
        first = len(level_info)
        for lv in levels:
            level_info.append((offset, lv.shape[1], lv.shape[0]))
            tex_chunks.append(lv.reshape(-1))
            offset += lv.size
        tex_info.append((first, len(levels), channels, levels[0].shape[0]))
        return len(tex_info) - 1

    mat_f = np.zeros((len(materials), 7))
    mat_i = np.full((len(materials), 5), -1, dtype=np.int64)
    for m, mat in enumerate(materials):
        mat_f[m, :4] = mat.base_color_factor
        mat_f[m, 4] = mat.metallic_factor
        mat_f[m, 5] = mat.roughness_factor
        mat_f[m, 6] = mat.alpha_cutoff
        mat_i[m, 0] = _WRAP[mat.wrap[0]]
        mat_i[m, 1] = _WRAP[mat.wrap[1]]
        mat_i[m, 2] = _ALPHA[mat.alpha_mode]
        if mat.base_color_texture is not None:
            mat_i[m, 3] = add_texture(np.asarray(mat.base_color_texture, dtype=np.uint8), 4)
        if mat.metallic_roughness_texture is not None:
            mat_i[m, 4] = add_texture(np.asarray(mat.metallic_roughness_texture, dtype=np.uint8), 3)
    tex = np.concatenate(tex_chunks) if tex_chunks else np.zeros(1, dtype=np.uint8)
    li = np.array(level_info, dtype=np.int64).reshape(-1, 3)
    ti = np.array(tex_info, dtype=np.int64).reshape(-1, 4)
    return mat_f, mat_i, tex, ti, li


def _to_uint8(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.floor(np.clip(x * 255.0, 0.0, 255.0)).astype(np.uint8))


def voxelize_material(asset: Asset, ov: OVoxel) -> dict[str, torch.Tensor]:
    """Material attributes of every voxel of ``ov`` from the asset's triangles (see module docstring).

    Each (triangle, voxel) pair of the scan-line 4-neighbourhood (the conversion's own voxel set) projects
    the voxel centre onto the triangle plane, interpolates UV and vertex colour with unclamped
    barycentrics, samples the material (factor × texture, glTF wrap modes, mip level from texels per
    voxel, MASK alpha binarised at the cutoff, OPAQUE alpha 1) and averages with weight
    ``1 − |plane distance|``. Voxels no triangle reaches get the default material (0.8 grey, metallic 0,
    roughness 0.5, alpha 1). ``ov`` must use the asset's frame (same aabb as the conversion).
    """
    check_mesh_arrays(asset.vertices, asset.faces)
    nf = asset.faces.shape[0]
    fm = np.asarray(asset.face_material)
    if fm.shape != (nf,) or (nf and (fm.min() < 0 or fm.max() >= len(asset.materials))):
        raise MeshInputError(f"face_material must be ({nf},) indices into the {len(asset.materials)} materials")
    for name, arr, shape in (("face_uvs", asset.face_uvs, (nf, 3, 2)), ("face_colors", asset.face_colors,
                                                                        (nf, 3, 4))):
        if arr is not None and tuple(arr.shape) != shape:
            raise MeshInputError(f"{name} must have shape {shape}, got {tuple(arr.shape)}")
    ov.validate(dual_vertex_range=None)
    res = ov.resolution
    box = ov.aabb.detach().cpu().numpy().astype(np.float32)
    vs = np.float32(np.float32(box[1, 0] - box[0, 0]) / np.float32(res))
    local = asset.vertices.astype(np.float32) - box[0]
    tri = np.ascontiguousarray(local[asset.faces])
    nf = tri.shape[0]
    uv = asset.face_uvs if asset.face_uvs is not None else np.zeros((nf, 3, 2), dtype=np.float32)
    col = asset.face_colors if asset.face_colors is not None else np.full((nf, 3, 4), 255, dtype=np.uint8)
    n = ov.num_voxels
    out = np.empty((n, 6))
    out[:] = [*_DEFAULT.base_color_factor[:3], _DEFAULT.metallic_factor, _DEFAULT.roughness_factor, 1.0]
    if n and nf:
        r3 = np.int64(res) ** 3
        pairs = np.unique(MK.triangle_voxel_pairs(tri, res, vs))          # de-duplicated per triangle
        pair_tri = pairs // r3
        pair_key = pairs % r3
        keys = ov.keys().cpu().numpy()
        order = np.argsort(keys, kind="stable")
        sk = keys[order]
        pos = np.clip(np.searchsorted(sk, pair_key), 0, n - 1)
        hit = sk[pos] == pair_key
        pair_vox = order[pos[hit]]
        pair_tri = pair_tri[hit]
        pair_key = pair_key[hit]
        by_vox = np.argsort(pair_vox, kind="stable")
        pair_vox, pair_tri, pair_key = pair_vox[by_vox], pair_tri[by_vox], pair_key[by_vox]
        voxels, seg = np.unique(pair_vox, return_index=True)
        seg_start = np.append(seg, pair_vox.shape[0]).astype(np.int64)
        coords = np.stack([pair_key // (res * res), (pair_key // res) % res, pair_key % res], axis=1)
        mat_f, mat_i, tex, tex_info, level_info = _pack_materials(asset.materials)
        miplen = triangle_mip_lengths(tri, uv, float(vs))
        with threads_for(pair_vox.shape[0] // 4):
            shaded = MK.shade_pairs(seg_start, pair_tri, coords.astype(np.int64), tri, uv.astype(np.float64),
                                    col.astype(np.float64), asset.face_material.astype(np.int64), miplen, res,
                                    vs, mat_f, mat_i, tex, tex_info, level_info)
        out[voxels] = shaded
    return {
        "base_color": _to_uint8(out[:, 0:3]),
        "metallic": _to_uint8(out[:, 3:4]),
        "roughness": _to_uint8(out[:, 4:5]),
        "alpha": _to_uint8(out[:, 5:6]),
    }


def _sample_torch(ov: OVoxel, points: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
    """Device-agnostic trilinear sampling (sorted keys + searchsorted)."""
    res = ov.resolution
    aabb = ov.aabb.to(points.device)
    vs = (aabb[1] - aabb[0]) / res
    keys = linear_keys(ov.coords, res)
    sk, order = torch.sort(keys)
    q = (points.to(torch.float64) - aabb[0].double()) / vs.double() - 0.5
    base = torch.floor(q).to(torch.int64)
    out = torch.zeros(points.shape[0], feats.shape[1], dtype=torch.float64, device=points.device)
    wsum = torch.zeros(points.shape[0], dtype=torch.float64, device=points.device)
    for corner in range(8):
        off = torch.tensor([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1], device=points.device)
        nb = base + off
        w = (1.0 - (q - nb).abs()).clamp_min(0).prod(dim=1)
        inside = ((nb >= 0) & (nb < res)).all(dim=1) & (w > 0)
        key = (nb[:, 0] * res + nb[:, 1]) * res + nb[:, 2]
        pos = torch.searchsorted(sk, key).clamp_(max=max(sk.numel() - 1, 0))
        found = inside & (sk[pos] == key)
        w = torch.where(found, w, torch.zeros_like(w))
        out += w.unsqueeze(1) * feats.to(torch.float64)[order[pos]]
        wsum += w
    return out / wsum.clamp_min(1e-12).unsqueeze(1)


class AttrSampler:
    """:func:`sample_attrs` on the CPU, with the sorted voxel keys and the features prepared once, for many
    calls on one O-Voxel (e.g. a texture baked tile by tile). ``sampler(points)`` takes float64 world points
    (P, 3) and returns float64 (P, C) values, the attributes ``names`` side by side (uint8 ones / 255), the
    same floats as :func:`sample_attrs` before its float32 cast. ``coherent``: points whose neighbours tend
    to share a voxel cell (texels in raster order) reuse that cell's lookups; the values are unchanged."""

    def __init__(self, ov: OVoxel, names: Iterable[str]):
        self.names = list(names)
        missing = [k for k in self.names if k not in ov.attrs]
        if missing:
            raise KeyError(f"O-Voxel has no attribute(s) {missing}; available: {sorted(ov.attrs)}")
        ov = ov.cpu()
        self.channels = [int(ov.attrs[k].shape[1]) for k in self.names]
        scale = [1.0 / 255.0 if ov.attrs[k].dtype == torch.uint8 else 1.0 for k in self.names]
        self.feats = (torch.cat([ov.attrs[k].to(torch.float64) * s for k, s in zip(self.names, scale)], dim=1).numpy()
                      if self.names else np.zeros((ov.num_voxels, 0)))
        keys = ov.keys().numpy()
        self.order = np.argsort(keys, kind="stable")
        self.sorted_keys = keys[self.order]
        box = ov.aabb.numpy().astype(np.float64)
        self.lo, self.vs, self.res = box[0], (box[1, 0] - box[0, 0]) / ov.resolution, ov.resolution

    def __call__(self, points: np.ndarray, coherent: bool = False) -> np.ndarray:
        points = np.ascontiguousarray(points, dtype=np.float64)
        if self.sorted_keys.shape[0] == 0 or points.shape[0] == 0:
            return np.zeros((points.shape[0], self.feats.shape[1]))
        with threads_for(points.shape[0] // 4):
            if coherent:
                return MK.trilinear_sample_coherent(points, self.sorted_keys, self.order, self.feats, self.res,
                                                    self.lo, self.vs, 4096)
            return MK.trilinear_sample(points, self.sorted_keys, self.order, self.feats, self.res, self.lo, self.vs)

    def split(self, vals: np.ndarray) -> dict[str, np.ndarray]:
        """(P, C) values → ``{name: (P, channels) view}``."""
        out, c = {}, 0
        for k, ch in zip(self.names, self.channels):
            out[k] = vals[:, c:c + ch]
            c += ch
        return out


def sample_attrs(ov: OVoxel, points: torch.Tensor, names: Optional[Iterable[str]] = None
                 ) -> dict[str, torch.Tensor]:
    """Trilinear interpolation of voxel attributes at world points (P, 3), float32.

    Voxel centres sit at ``(i + 0.5)·vs``; of the 8 surrounding voxels only the existing ones count and
    their weights are renormalised, so a constant field is reproduced exactly wherever any neighbour
    exists (0 where none does). uint8 attributes are returned in [0, 1] (value / 255).
    """
    names = list(ov.attrs) if names is None else list(names)
    missing = [k for k in names if k not in ov.attrs]
    if missing:
        raise KeyError(f"O-Voxel has no attribute(s) {missing}; available: {sorted(ov.attrs)}")
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {tuple(points.shape)}")
    if not names:
        return {}
    scale = [1.0 / 255.0 if ov.attrs[k].dtype == torch.uint8 else 1.0 for k in names]
    feats = torch.cat([ov.attrs[k].to(torch.float64) * s for k, s in zip(names, scale)], dim=1)
    if ov.num_voxels == 0 or points.shape[0] == 0:
        vals = torch.zeros(points.shape[0], feats.shape[1], dtype=torch.float64, device=points.device)
    elif points.device.type == "cpu":
        vals = torch.from_numpy(AttrSampler(ov, names)(points.detach().numpy()))
    else:
        vals = _sample_torch(ov, points.detach(), feats.to(points.device))
    out, c = {}, 0
    for k in names:
        ch = ov.attrs[k].shape[1]
        out[k] = vals[:, c:c + ch].to(torch.float32)
        c += ch
    return out
