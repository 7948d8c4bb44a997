"""trellis2.metrics: the paper's evaluation protocol.

* geometry — :func:`mesh_distance` (MD ×1e6, F1 @ 1e-8, full surfaces, point-to-mesh through a BVH) and
  :func:`outer_chamfer_distance` (CD ×1e6, F1 @ 1e-6, outer surfaces from 100 depth views);
* images — :func:`psnr` (capped at 100 dB), LPIPS, normal / material maps from the 4 evaluation views
  (:mod:`trellis2.metrics.render_metrics`);
* CLIP — :func:`load_clip` (transformers, offline) and :func:`clip_score`;
* evaluate — :func:`~trellis2.metrics.evaluate.evaluate_reconstructions`, the Table 1 evaluation of a set of
  reconstructions (``tools/eval_recon.py``);
* ``torchmetrics`` wrappers registered in ``METRICS`` (``mesh_distance``, ``outer_chamfer``,
  ``normal_maps``, ``material_maps``, ``psnr``, ``lpips``, ``clip_score``) that accumulate over samples and sync across ranks.

Pure library: no Lightning imports.
"""

from .clip import ClipImageEncoder, clip_score, load_clip
from .geometry import (
    CD_F1_THRESHOLD,
    MD_F1_THRESHOLD,
    REPORT_SCALE,
    DistanceF1,
    distance_f1_from_squared,
    mesh_distance,
    outer_chamfer_distance,
)
from .image import PSNR_CAP_DB, composite_rgba, normals_to_image, psnr
from .mesh_input import InvalidMeshError, TriangleMesh, as_triangle_mesh
from .modules import (
    AssetMeanMetric,
    ClipScoreMetric,
    ImageLPIPSMetric,
    ImagePSNRMetric,
    MeshDistanceMetric,
    OuterChamferMetric,
)
from .nearest import squared_nearest_distance
from .outer_surface import camera_rays, outer_surface_cameras, sample_outer_surface
from .render_metrics import (
    MaterialMapMetric,
    NormalMapMetric,
    eval_lights,
    eval_views,
    load_lpips_distance,
    normal_images,
    textured_material_images,
    voxel_material_images,
)
from .point_mesh import MeshScene, brute_force_squared_distance, squared_point_mesh_distance
from .sampling import sample_surface_points

__all__ = [
    "CD_F1_THRESHOLD",
    "MD_F1_THRESHOLD",
    "PSNR_CAP_DB",
    "REPORT_SCALE",
    "AssetMeanMetric",
    "ClipImageEncoder",
    "ClipScoreMetric",
    "DistanceF1",
    "ImageLPIPSMetric",
    "ImagePSNRMetric",
    "InvalidMeshError",
    "MeshDistanceMetric",
    "MaterialMapMetric",
    "MeshScene",
    "NormalMapMetric",
    "OuterChamferMetric",
    "TriangleMesh",
    "as_triangle_mesh",
    "brute_force_squared_distance",
    "camera_rays",
    "clip_score",
    "composite_rgba",
    "distance_f1_from_squared",
    "eval_lights",
    "eval_views",
    "load_clip",
    "load_lpips_distance",
    "normal_images",
    "textured_material_images",
    "voxel_material_images",
    "mesh_distance",
    "normals_to_image",
    "outer_chamfer_distance",
    "outer_surface_cameras",
    "psnr",
    "sample_outer_surface",
    "sample_surface_points",
    "squared_nearest_distance",
    "squared_point_mesh_distance",
]
