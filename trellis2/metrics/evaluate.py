"""Shape-reconstruction evaluation with the paper's Table 1 columns (what ``tools/eval_recon.py`` runs).

:func:`evaluate_reconstructions` reconstructs every reference mesh — by default the O-Voxel round trip
(mesh → O-Voxel at ``resolution`` → mesh, :func:`ovoxel_round_trip`), or any ``reconstruct`` callable (e.g.
an SC-VAE's encode + decode) — and scores it against the reference: MD ×1e6 and F1 @ 1e-8 on full surfaces
(point-to-mesh), CD ×1e6 and F1 @ 1e-6 on outer surfaces (depth views), normal-map PSNR / LPIPS over the 4
evaluation views and, for textured assets, the voxel materials against the textured asset. A reference
that cannot be read or scored does not stop the run: it is returned among the failures with its error.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Optional

import numpy as np
import torch
from tqdm import tqdm

from trellis2.ovoxel.asset import Asset
from trellis2.ovoxel.convert import mesh_to_ovoxel
from trellis2.ovoxel.material import ATTR_LAYOUT, voxelize_material
from trellis2.ovoxel.mesh import ovoxel_to_mesh
from trellis2.ovoxel.structure import OVoxel
from trellis2.render import textured_mesh_from_asset

from .geometry import mesh_distance, outer_chamfer_distance
from .image import psnr
from .mesh_input import as_triangle_mesh
from .point_mesh import MeshScene
from .render_metrics import eval_views, normal_images, textured_material_images, voxel_material_images

__all__ = ["EvalSettings", "ReferenceMesh", "Reconstruction", "EvalResult", "ovoxel_round_trip", "material_scores",
           "score_reconstruction", "evaluate_reconstructions"]

log = logging.getLogger(__name__)

LpipsFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class EvalSettings:
    """Sample counts and image sizes of the metrics (the defaults are the paper's protocol)."""

    md_points: int = 1_000_000  # points per surface for MD / F1 @ 1e-8
    cd_points: int = 1_000_000  # points per outer surface for CD / F1 @ 1e-6
    cd_views: int = 100  # depth views that find the outer surface
    cd_view_resolution: int = 256  # pixels per side of each depth view
    image_size: int = 512  # normal / material map resolution
    normal_backend: str = "raycast"  # raycast (CPU) or a trellis2.render rasterizer
    materials: bool = False  # also compare voxel materials with the textured asset (O-Voxel round trip only)
    seed: int = 0


@dataclass
class ReferenceMesh:
    """One reference: ``vertices`` (V, 3) and ``faces`` (F, 3) normalised to the unit cube, the textured
    ``asset`` when it came from a mesh file (needed for the material scores), or the ``error`` that kept it
    from being read (then the arrays are None and it is reported as failed)."""

    name: str
    vertices: Optional[np.ndarray]
    faces: Optional[np.ndarray]
    asset: Optional[Asset] = None
    error: Optional[BaseException] = None


@dataclass
class Reconstruction:
    """A reconstructed mesh, its token count (voxels or latent tokens) and the seconds it took; ``ovoxel``
    is the O-Voxel it was extracted from, when the material scores can use it."""

    vertices: np.ndarray
    faces: np.ndarray
    tokens: int
    encode_s: float
    decode_s: float
    ovoxel: Optional[OVoxel] = None


@dataclass
class EvalResult:
    """``rows``: one dict of scores per scored reference (``asset``, ``faces``, ``tokens``, ``encode_s``,
    ``decode_s``, ``md``, ``md_f1``, ``cd``, ``cd_f1``, ``normal_psnr``, ... , ``eval_s``); ``failed``:
    ``{"asset", "error"}`` per reference that could not be read or scored; ``seconds``: the whole loop."""

    rows: list[dict] = field(default_factory=list)
    failed: list[dict] = field(default_factory=list)
    seconds: float = 0.0


Reconstructor = Callable[[ReferenceMesh], Reconstruction]


def ovoxel_round_trip(vertices: np.ndarray, faces: np.ndarray, resolution: int) -> Reconstruction:
    """Mesh → O-Voxel at ``resolution`` → mesh; ``tokens`` is the number of active voxels."""
    t0 = time.perf_counter()
    ov = mesh_to_ovoxel(vertices.astype(np.float32), faces, resolution)
    t1 = time.perf_counter()
    rv, rf = ovoxel_to_mesh(ov)
    t2 = time.perf_counter()
    return Reconstruction(rv.detach().cpu().numpy().astype(np.float64), rf.detach().cpu().numpy(),
                          int(ov.num_voxels), t1 - t0, t2 - t1, ovoxel=ov)


def material_scores(asset: Asset, rec: Reconstruction, image_size: int, lpips_fn: Optional[LpipsFn]) -> dict:
    """PSNR (and LPIPS) of base colour, metallic-roughness-alpha and shaded images: the O-Voxel's voxel
    materials on its reconstructed mesh vs the textured asset."""
    ov = rec.ovoxel
    attrs = voxelize_material(asset, ov)
    feats = torch.cat([attrs[name].reshape(ov.num_voxels, ch).float() / 255.0 for name, ch in ATTR_LAYOUT], dim=1)
    pred = voxel_material_images(rec.vertices, rec.faces, ov.coords, feats, ov.resolution, image_size=image_size)
    gt = textured_material_images(textured_mesh_from_asset(asset), image_size=image_size)
    row = {}
    for name in ("base_color", "mra", "shaded"):
        row[f"{name}_psnr"] = float(psnr(pred[name], gt[name]).mean())
        if lpips_fn is not None:
            row[f"{name}_lpips"] = float(lpips_fn(pred[name], gt[name]).mean())
    return row


def score_reconstruction(ref: ReferenceMesh, rec: Reconstruction, settings: EvalSettings, cameras,
                         lpips_fn: Optional[LpipsFn] = None) -> dict:
    """One reference's row: the reconstruction's sizes and times and every metric against the reference."""
    gv, gf = ref.vertices, ref.faces
    row = {"asset": ref.name, "faces": int(len(gf)), "tokens": rec.tokens, "encode_s": rec.encode_s,
           "decode_s": rec.decode_s}
    rv, rf = rec.vertices, rec.faces
    if len(rf) == 0:
        row.update(md=float("nan"), md_f1=0.0, cd=float("nan"), cd_f1=0.0, normal_psnr=float("nan"))
        return row
    # validate each mesh and build its BVH once, for all the metrics of this pair
    pm, gm = as_triangle_mesh(rv, rf, name="reconstruction"), as_triangle_mesh(gv, gf, name=ref.name)
    scenes = {"pred_scene": MeshScene(pm), "gt_scene": MeshScene(gm)}
    md = mesh_distance(pm, None, gm, None, n_points=settings.md_points, seed=settings.seed, **scenes)
    cd = outer_chamfer_distance(pm, None, gm, None, n_points=settings.cd_points, n_views=settings.cd_views,
                                resolution=settings.cd_view_resolution, seed=settings.seed, **scenes)
    a = normal_images(pm, cameras=cameras, backend=settings.normal_backend, scene=scenes["pred_scene"])
    b = normal_images(gm, cameras=cameras, backend=settings.normal_backend, scene=scenes["gt_scene"])
    row.update(md=md.reported, md_f1=md.f1, md_precision=md.precision, md_recall=md.recall,
               cd=cd.reported, cd_f1=cd.f1, cd_precision=cd.precision, cd_recall=cd.recall,
               normal_psnr=float(psnr(a, b).mean()))
    if lpips_fn is not None:
        row["normal_lpips"] = float(lpips_fn(a, b).mean())
    if settings.materials and ref.asset is not None and rec.ovoxel is not None:
        row.update(material_scores(ref.asset, rec, settings.image_size, lpips_fn))
    return row


def _compile_converter(resolution: int) -> None:
    """Compile the converter's Numba kernels on a tetrahedron, so that no reference's time includes it."""
    tet = np.array([[0, 0, 0], [0.3, 0, 0], [0, 0.3, 0], [0, 0, 0.3]], float) - 0.1
    ovoxel_round_trip(tet, np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]), resolution)


def evaluate_reconstructions(references: Iterable[ReferenceMesh], resolution: int,
                             settings: Optional[EvalSettings] = None, *, reconstruct: Optional[Reconstructor] = None,
                             lpips_fn: Optional[LpipsFn] = None, progress: bool = True) -> EvalResult:
    """Reconstruct and score every reference (see the module docstring).

    ``reconstruct`` maps a :class:`ReferenceMesh` to its :class:`Reconstruction`; by default the O-Voxel
    round trip at ``resolution``. A reference with an ``error``, or whose reconstruction or scoring raises,
    goes to ``failed`` (and is logged); the others are scored. ``settings``: default :class:`EvalSettings`
    (the paper's protocol); ``lpips_fn`` adds the LPIPS columns.
    """
    settings = EvalSettings() if settings is None else settings
    if reconstruct is None:
        def reconstruct(ref: ReferenceMesh) -> Reconstruction:
            return ovoxel_round_trip(ref.vertices, ref.faces, resolution)

    _compile_converter(resolution)
    cameras = eval_views(settings.image_size)
    references = list(references)
    result = EvalResult()
    bar = tqdm(references, desc=f"eval R={resolution}", unit="asset", disable=not progress)
    t_start = time.perf_counter()
    for ref in bar:
        bar.set_postfix_str(ref.name)
        t_asset = time.perf_counter()
        try:
            if ref.error is not None:
                raise ref.error
            row = score_reconstruction(ref, reconstruct(ref), settings, cameras, lpips_fn)
        except Exception as exc:  # noqa: BLE001 - the other references are still scored
            result.failed.append({"asset": ref.name, "error": f"{type(exc).__name__}: {exc}"})
            log.warning("failed %s: %s: %s", ref.name, type(exc).__name__, exc)
            continue
        row["eval_s"] = time.perf_counter() - t_asset
        result.rows.append(row)
    result.seconds = time.perf_counter() - t_start
    return result
