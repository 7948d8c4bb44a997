"""trellis2.render: cameras, a differentiable mesh rasterizer (CPU and GPU), PBR shading, SSIM/LPIPS.

Conventions: see :mod:`trellis2.render.camera` (OpenCV camera frame, world→camera extrinsics, pixel
intrinsics, pixel centres at +0.5). Maps from :func:`render_mesh` are channel-first (B, C, H, W).

Pieces
------
* cameras and samplers: :class:`Camera`, :func:`sample_training_cameras` (official SC-VAE cameras),
  :func:`eval_cameras` (4 fixed views; :func:`framed_eval_cameras` aims them at an object's bounds),
  :func:`sphere_cameras` (Hammersley / Fibonacci views);
* rasterization behind the ``RASTERIZERS`` registry (``torch`` default, ``nvdiffrast`` when importable):
  :func:`rasterize`, :func:`interpolate`, :func:`antialias`; :func:`render_mesh` for mask / depth /
  normal / attribute maps, :class:`VoxelAttributes` for per-voxel attributes;
* shading: :func:`shade` (GGX metallic-roughness, point lights, ambient or environment map),
  :func:`load_textured_mesh` (through :func:`trellis2.ovoxel.load_asset`, the project's one loader, so
  renders and O-Voxels of a file share the Z-up world frame) / :func:`textured_mesh_from_asset` /
  :func:`render_textured` (glTF materials, depth-peeled transparency);
* losses: :func:`ssim`, :func:`load_lpips`, :func:`lpips_loss`.

Differences from the official code
----------------------------------
* The rasterizer is pure PyTorch (CPU and CUDA) instead of nvdiffrast (CUDA only); nvdiffrast is an
  optional backend. Visibility is exact ray–triangle testing at pixel centres, so it agrees with a ray
  caster (Embree) pixel for pixel; near/far clipping is per pixel on camera z.
* Antialiasing is this package's own analytic silhouette blend (see :func:`antialias`). It tells
  occlusion boundaries from continuous surfaces by shared edges and a plane-depth test rather than by
  nvdiffrast's edge topology, so it needs no consistent winding (O-Voxel meshes are unoriented).
* Normals: ``normal_facing="viewer"`` (default) flips face normals towards the camera; the official
  renderer flips them away (``normal_facing="away"`` reproduces it). Normals are unit vectors in [−1, 1];
  the official loss maps them to [0, 1] (``(n + 1) / 2``) before L1/SSIM/LPIPS: the caller does that.
  Background depth and normal are 0.
* Evaluation cameras use near 1, far 100 (not stated in the official configs; nothing is clipped).
* Sphere cameras: own Hammersley/Fibonacci point sets with a random azimuth rotation (the official
  offsets its own Hammersley sequence), so the exact directions differ; the FoV distribution is the
  official one (``1/r²`` uniform between the radii of 10° and 70°), ``fov_distribution="uniform"`` gives
  FoV ~ U(10°, 70°) instead.
* Prompt images: the official renders them with Blender Cycles (path tracing, 1–3 point lights); here
  they are rasterized and shaded with GGX point lights plus ambient or an environment map: no shadows,
  no interreflection. Transparency (glTF MASK/BLEND) is by depth peeling. Textures are sampled
  bilinearly without mipmaps.
* LPIPS never downloads: the VGG16 trunk is read from a local file or torch hub's cache (the official
  lets torchvision download it).
"""

from .camera import (
    EVAL_YAWS_DEG,
    Camera,
    eval_cameras,
    framed_eval_cameras,
    intrinsics_from_fov,
    look_at_extrinsics,
    sample_training_cameras,
    sphere_cameras,
    sphere_directions,
)
from .losses import LPIPSWeightsMissing, load_lpips, lpips_loss, ssim
from .mesh_render import PointAttributeField, VoxelAttributes, pixel_world_positions, render_mesh
from .rasterize import (
    Rasterization,
    Rasterizer,
    TorchRasterizer,
    antialias,
    get_rasterizer,
    interpolate,
    interpolate_pixels,
    rasterize,
)
from .shading import (
    PointLights,
    composite_layers,
    composite_over,
    ggx_distribution,
    linear_to_srgb,
    sample_point_lights,
    shade,
    srgb_to_linear,
)
from .textured import (MaterialTextures, TexturedMesh, material_textures, load_textured_mesh, render_textured, sample_texture,
                       textured_mesh_from_asset)

__all__ = [
    "EVAL_YAWS_DEG",
    "Camera",
    "eval_cameras",
    "framed_eval_cameras",
    "intrinsics_from_fov",
    "look_at_extrinsics",
    "sample_training_cameras",
    "sphere_cameras",
    "sphere_directions",
    "PointAttributeField",
    "VoxelAttributes",
    "pixel_world_positions",
    "render_mesh",
    "Rasterization",
    "Rasterizer",
    "TorchRasterizer",
    "antialias",
    "get_rasterizer",
    "interpolate",
    "interpolate_pixels",
    "rasterize",
    "LPIPSWeightsMissing",
    "load_lpips",
    "lpips_loss",
    "ssim",
    "PointLights",
    "composite_layers",
    "composite_over",
    "ggx_distribution",
    "linear_to_srgb",
    "sample_point_lights",
    "shade",
    "srgb_to_linear",
    "MaterialTextures",
    "material_textures",
    "TexturedMesh",
    "load_textured_mesh",
    "textured_mesh_from_asset",
    "render_textured",
    "sample_texture",
]
