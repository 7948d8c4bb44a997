"""O-Voxel → textured PBR glTF (GLB): dual mesh, optional simplification, xatlas UVs, texture bake."""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from typing import Optional, Union

import numpy as np
import torch
from numba import njit
from tqdm.auto import tqdm

from .asset import z_up_to_y_up
from .material import AttrSampler
from .mesh import ovoxel_to_mesh
from .postprocess import postprocess_mesh
from .quality import mesh_quality
from .structure import OVoxel

__all__ = ["ovoxel_to_glb", "bake_textures", "rasterize_uv"]


@njit(cache=True)
def rasterize_uv(uv, faces, positions, size):
    """Rasterise UV triangles into a ``size``² atlas (row 0 = v = 1, texel centres at +0.5).

    Returns the interpolated 3-D position of every covered texel and the coverage mask.
    """
    pos = np.zeros((size, size, 3))
    mask = np.zeros((size, size), dtype=np.bool_)
    for f in range(faces.shape[0]):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        x0, y0 = uv[i0, 0] * size, (1.0 - uv[i0, 1]) * size
        x1, y1 = uv[i1, 0] * size, (1.0 - uv[i1, 1]) * size
        x2, y2 = uv[i2, 0] * size, (1.0 - uv[i2, 1]) * size
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if area == 0.0:
            continue
        xmin = max(int(np.floor(min(x0, min(x1, x2)))), 0)
        xmax = min(int(np.ceil(max(x0, max(x1, x2)))), size - 1)
        ymin = max(int(np.floor(min(y0, min(y1, y2)))), 0)
        ymax = min(int(np.ceil(max(y0, max(y1, y2)))), size - 1)
        eps = -1e-7 * abs(area)
        for row in range(ymin, ymax + 1):
            py = row + 0.5
            for col in range(xmin, xmax + 1):
                px = col + 0.5
                w0 = ((x1 - px) * (y2 - py) - (x2 - px) * (y1 - py)) / area
                w1 = ((x2 - px) * (y0 - py) - (x0 - px) * (y2 - py)) / area
                w2 = 1.0 - w0 - w1
                if w0 * abs(area) < eps or w1 * abs(area) < eps or w2 * abs(area) < eps:
                    continue
                for c in range(3):
                    pos[row, col, c] = (w0 * positions[i0, c] + w1 * positions[i1, c]
                                        + w2 * positions[i2, c])
                mask[row, col] = True
    return pos, mask


_DEFAULTS = {"base_color": (0.8, 0.8, 0.8), "metallic": (0.0,), "roughness": (0.5,), "alpha": (1.0,)}
TILE_ROWS = 256
"""Texel rows sampled per tile of :func:`bake_textures` (one progress step each)."""


def _inpaint_jobs(img: np.ndarray, covered: np.ndarray, near: np.ndarray, holes: np.ndarray, radius: int) -> list:
    """Fill ``img``'s texels beyond ``near`` with the mean colour of the covered ones (in place) and return
    the Telea inpainting of the band ``holes`` as ``(channel slice, thunk)`` jobs (cv2.inpaint takes 1 or 3
    channels)."""
    import cv2

    img[~near] = np.round(img[covered].mean(axis=0)).astype(np.uint8)
    groups = [slice(0, 3), slice(3, 4)] if img.shape[2] == 4 else [slice(0, img.shape[2])]
    jobs = []
    for sl in groups:
        part = img[:, :, sl]
        src = np.ascontiguousarray(part if part.shape[2] == 3 else part[:, :, 0])
        jobs.append((sl, lambda src=src: cv2.inpaint(src, holes.view(np.uint8), radius, cv2.INPAINT_TELEA)))
    return jobs


def bake_textures(ov: OVoxel, positions: np.ndarray, covered: np.ndarray, *, progress: bool = False,
                  threads: Optional[int] = None) -> dict[str, np.ndarray]:
    """Sample the O-Voxel's material at the texel positions and inpaint the rest.

    Returns ``base_color`` (H, W, 4) RGBA and ``metallic_roughness`` (H, W, 3) (R 0, G roughness,
    B metallic) uint8 images. Missing attributes fall back to 0.8 grey / metallic 0 / roughness 0.5 /
    alpha 1. Uncovered texels within 8 texels of a covered one are inpainted (Telea, radius 3 for the
    colour, 1 for metallic/roughness), the others get the mean of the covered texels.

    The texels are sampled in tiles of :data:`TILE_ROWS` rows (texels in raster order share voxel-cell
    lookups; one ``progress`` step per tile), then the inpainting runs its images on up to ``threads``
    threads (default: the CPU count).
    """
    h, w = covered.shape
    names = [k for k in _DEFAULTS if k in ov.attrs]
    sampler = AttrSampler(ov, names)
    chans = {k: np.zeros((h, w, len(d)), dtype=np.uint8) for k, d in _DEFAULTS.items()}
    for k, d in _DEFAULTS.items():
        if k not in names:
            chans[k][covered] = np.clip(np.round(np.asarray(d, dtype=np.float32) * 255.0), 0, 255).astype(np.uint8)
    covered_any = bool(covered.any())
    tiles = range(0, h, TILE_ROWS)
    with tqdm(total=len(tiles) + 3, desc="bake", unit="tile", leave=False, disable=not progress) as bar:
        for r0 in tiles:
            r1 = min(h, r0 + TILE_ROWS)
            cov = covered[r0:r1]
            if names and cov.any():
                # float32 texel positions, as the atlas is sampled at them
                pts = positions[r0:r1][cov].astype(np.float32).astype(np.float64)
                for k, v in sampler.split(sampler(pts, coherent=True).astype(np.float32)).items():
                    chans[k][r0:r1][cov] = np.clip(np.round(v * 255.0), 0, 255).astype(np.uint8)
            bar.update(1)
        rgba = np.concatenate([chans["base_color"], chans["alpha"]], axis=2)
        mr = np.concatenate([np.zeros((h, w, 1), np.uint8), chans["roughness"], chans["metallic"]], axis=2)
        if covered_any and not covered.all():
            import cv2

            near = cv2.dilate(covered.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=8).astype(bool)
            holes = near & ~covered
            jobs = [(rgba, *j) for j in _inpaint_jobs(rgba, covered, near, holes, 3)]
            jobs += [(mr, *j) for j in _inpaint_jobs(mr, covered, near, holes, 1)]
            workers = max(1, min(len(jobs), threads or os.cpu_count() or 1))
            with ThreadPoolExecutor(max_workers=workers) as pool:
                futures = {pool.submit(fn): (img, sl) for img, sl, fn in jobs}
                for fut in as_completed(futures):
                    img, sl = futures[fut]
                    out = fut.result()
                    img[:, :, sl] = out if out.ndim == 3 else out[:, :, None]
                    bar.update(1)
        else:
            bar.update(3)
    return {"base_color": rgba, "metallic_roughness": mr}


def ovoxel_to_glb(
    ov: OVoxel,
    path: Union[str, os.PathLike],
    *,
    texture_size: int = 1024,
    simplify_to: Optional[int] = 50_000,
    z_up: bool = True,
    alpha_mode: str = "OPAQUE",
    mesh: Optional[tuple] = None,
    progress: bool = False,
) -> dict:
    """Export an O-Voxel with material attributes as a textured PBR GLB.

    The consistently oriented dual mesh (unreferenced vertices dropped) goes through the official clean-up
    sequence down to ``simplify_to`` faces (:func:`~trellis2.ovoxel.postprocess.postprocess_mesh`; ``None``:
    holes filled and cleaned, not simplified), is unwrapped with xatlas, and baked: each covered texel's 3-D position samples
    the voxel attributes trilinearly; uncovered texels are inpainted. Returns a summary dict: vertex and face
    counts, texture size and texel coverage, ``postprocess`` (what the clean-up filled and removed, its steps'
    seconds), ``mesh_quality`` (:func:`~trellis2.ovoxel.quality.mesh_quality` of the written mesh) and
    ``timings_s`` (seconds of each step: postprocess, unwrap, bake, write, quality).

    Frame: the O-Voxel is taken to be in the Z-up world frame (the project's convention, and the official
    toolkit's) and is written as glTF Y-up, ``(x, y, z) → (x, z, −y)``, as the official export does, so
    ``load_asset`` of the file (which turns glTF Y-up into Z-up) lands back on the O-Voxel's voxels.
    ``z_up=False`` writes the O-Voxel's axes unchanged (for O-Voxels made with ``load_asset(...,
    z_up=False)``). ``mesh``: ``(vertices (V, 3), faces (F, 3))`` in world units to export instead of the
    O-Voxel's own dual mesh (e.g. after hole filling); its texels still sample the O-Voxel's attributes.
    ``progress``: a bar over the bake's tiles (:func:`bake_textures`).
    """
    import trimesh
    import xatlas
    from PIL import Image

    if texture_size < 8 or texture_size & (texture_size - 1):
        raise ValueError(f"texture_size must be a power of two >= 8, got {texture_size}")
    if alpha_mode not in ("OPAQUE", "MASK", "BLEND"):
        raise ValueError(f"alpha_mode must be OPAQUE, MASK or BLEND, got {alpha_mode!r}")
    ov = ov.cpu()
    verts, faces = ovoxel_to_mesh(ov, oriented=True) if mesh is None else mesh
    v = np.asarray(verts.detach().cpu().numpy() if isinstance(verts, torch.Tensor) else verts, dtype=np.float64)
    f = np.asarray(faces.cpu().numpy() if isinstance(faces, torch.Tensor) else faces, dtype=np.int64).reshape(-1, 3)
    if f.shape[0] == 0:
        raise ValueError("O-Voxel produces no faces; nothing to export")
    used, inv = np.unique(f.reshape(-1), return_inverse=True)
    v, f = v[used], inv.reshape(-1, 3)
    timings: dict[str, float] = {}
    clock = [time.perf_counter()]

    def lap(step: str) -> None:
        now = time.perf_counter()
        timings[step] = round(now - clock[0], 4)
        clock[0] = now

    v, f, post = postprocess_mesh(v, f, decimation_target=simplify_to)
    if f.shape[0] == 0:
        raise ValueError("O-Voxel mesh has no faces left after the clean-up; nothing to export")
    lap("postprocess")
    vmapping, indices, uvs = xatlas.parametrize(v.astype(np.float32), f.astype(np.uint32))
    v_out = v[vmapping]
    f_out = indices.astype(np.int64)
    uvs = uvs.astype(np.float64)
    lap("unwrap")
    pos, covered = rasterize_uv(uvs, f_out, v_out, int(texture_size))
    tex = bake_textures(ov, pos, covered, progress=progress)
    lap("bake")
    if z_up:
        v_out = z_up_to_y_up(v_out)
    material = trimesh.visual.material.PBRMaterial(
        name="ovoxel",
        baseColorTexture=Image.fromarray(tex["base_color"], mode="RGBA"),
        metallicRoughnessTexture=Image.fromarray(tex["metallic_roughness"], mode="RGB"),
        baseColorFactor=[255, 255, 255, 255],
        metallicFactor=1.0,
        roughnessFactor=1.0,
        alphaMode=alpha_mode,
        doubleSided=False,
    )
    mesh = trimesh.Trimesh(vertices=v_out, faces=f_out, process=False,
                           visual=trimesh.visual.TextureVisuals(uv=uvs, material=material))
    mesh.export(str(path), file_type="glb")
    lap("write")
    quality = mesh_quality(v, f)  # the written geometry (before the unwrap split vertices along UV seams)
    lap("quality")
    return {"vertices": int(v_out.shape[0]), "faces": int(f_out.shape[0]),
            "texture_size": int(texture_size), "texel_coverage": float(covered.mean()),
            "postprocess": post, "mesh_quality": quality, "timings_s": timings}
