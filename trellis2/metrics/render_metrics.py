"""Image-space metrics of reconstructions: normal maps and PBR material maps from the 4 evaluation views
(radius 10, pitch 30°, FoV 6°, yaws 30/120/210/300; :func:`trellis2.render.eval_cameras`), compared by
PSNR (:mod:`trellis2.metrics.image` convention) and LPIPS (VGG).

Conventions
-----------
* Normal maps: camera-space geometric (face) normals flipped towards the viewer (O-Voxel meshes are
  unoriented), encoded ``(n + 1) / 2``, over a black background, one sample per pixel centre. The L2
  difference of unit normals does not depend on the space, so PSNR is the same in world space.
* Material maps: ``base_color`` (sRGB), ``mra`` (metallic, roughness, alpha as RGB) and ``shaded``
  (metallic-roughness GGX under fixed point lights — :func:`eval_lights`, seeded — plus ambient, sRGB,
  composited over black), all in [0, 1], one sample per pixel centre (no antialiasing) like the normal
  maps, so a prediction and a ground truth rendered by different paths stay comparable.
"""

from __future__ import annotations

import warnings
from typing import Callable, Mapping

import torch
from torch import Tensor

from trellis2.render import VoxelAttributes, eval_cameras, render_mesh
from trellis2.render import load_lpips as load_render_lpips
from trellis2.render.shading import sample_point_lights, shade
from trellis2.render.textured import render_textured

from ..registry import METRICS
from .image import PSNR_CAP_DB, normals_to_image, psnr
from .mesh_input import as_triangle_mesh
from .base import AssetMeanMetric, mesh_list
from .point_mesh import MeshScene

__all__ = [
    "EVAL_RESOLUTION",
    "MATERIAL_IMAGES",
    "load_lpips_distance",
    "resolve_lpips",
    "eval_views",
    "eval_lights",
    "normal_images",
    "voxel_material_images",
    "textured_material_images",
    "NormalMapMetric",
    "MaterialMapMetric",
]

EVAL_RESOLUTION = 512
EVAL_LIGHT_SEED = 0
MATERIAL_IMAGES = ("base_color", "mra", "shaded")  # the material image groups compared


def load_lpips_distance(pretrained: bool = True, *, backbone_path=None,
                        device=None) -> Callable[[Tensor, Tensor], Tensor]:
    """LPIPS (VGG) as ``fn(a, b) -> (B,)`` for images ``(B, 3, H, W)`` in [0, 1], through the project's
    loader :func:`trellis2.render.load_lpips` (weights read from disk only; ``pretrained=False`` gives a
    random trunk, for tests). Raises ``FileNotFoundError`` naming where the VGG16 weights were looked for."""
    model = load_render_lpips(pretrained, backbone_path=backbone_path, device=device)

    @torch.no_grad()
    def lpips_distance(a: Tensor, b: Tensor) -> Tensor:
        dev = next(model.parameters()).device
        return model(a.to(dev, torch.float32), b.to(dev, torch.float32), normalize=True).reshape(-1)

    return lpips_distance


def resolve_lpips(lpips: str, lpips_fn=None):
    """``lpips_fn`` if given, else by mode: ``"pretrained"`` (VGG weights from disk, error when absent),
    ``"auto"`` (pretrained when the weights are on disk, else None with a warning), ``"random"`` (random
    trunk, tests), ``"off"`` (None)."""
    if lpips not in ("pretrained", "auto", "random", "off"):
        raise ValueError(f"lpips must be 'pretrained', 'auto', 'random' or 'off', got {lpips!r}")
    if lpips_fn is not None or lpips == "off":
        return lpips_fn
    if lpips == "auto":
        try:
            return load_lpips_distance(pretrained=True)
        except FileNotFoundError as exc:
            warnings.warn(f"LPIPS disabled: {exc}", stacklevel=3)
            return None
    return load_lpips_distance(pretrained=(lpips == "pretrained"))


def eval_views(resolution: int = EVAL_RESOLUTION, device=None):
    """The paper's 4 evaluation cameras at ``resolution``² (a :class:`trellis2.render.Camera`)."""
    return eval_cameras(resolution, device=device)


def eval_lights(cameras):
    """Fixed (seeded) point lights for the shaded evaluation images, 1–3 per view."""
    return sample_point_lights(cameras, torch.Generator().manual_seed(EVAL_LIGHT_SEED))


def _raycast_normal_maps(scene, cameras) -> tuple[Tensor, Tensor]:
    """Camera-space, viewer-facing normals (B, 3, H, W) and coverage (B, 1, H, W) at the pixel centres."""
    origins, dirs = cameras.pixel_rays(normalize=False)
    b, h, w, _ = dirs.shape
    hit = scene.cast_rays(origins.reshape(-1, 3).cpu().numpy(), dirs.reshape(-1, 3).cpu().numpy())
    n = torch.from_numpy(hit["normals"]).reshape(b, h * w, 3)
    d = dirs.reshape(b, h * w, 3).cpu().to(n.dtype)
    n = torch.where((n * d).sum(-1, keepdim=True) > 0, -n, n)  # towards the viewer
    n = n @ cameras.rotation.cpu().to(n.dtype).transpose(1, 2)  # world → camera: R n
    mask = torch.from_numpy(hit["face_ids"] >= 0).reshape(b, h * w, 1).to(n.dtype)
    n = n * mask
    to_img = lambda x: x.reshape(b, h, w, -1).permute(0, 3, 1, 2).contiguous()  # noqa: E731
    return to_img(n).to(cameras.device), to_img(mask).to(cameras.device)


def normal_images(vertices, faces=None, cameras=None, *, resolution: int = EVAL_RESOLUTION,
                  background: float = 0.0, backend: str = "raycast", device=None, scene=None) -> Tensor:
    """``(V, 3, H, W)`` normal-map images in [0, 1] of a mesh from ``cameras`` (default: the eval views).

    One sample per pixel centre, no antialiasing, so every backend gives the same image: ``"raycast"``
    (open3d's Embree BVH on CPU; measured fastest on CPU, see ``tools/bench_metrics.py``) or a
    rasterizer of :mod:`trellis2.render` (``"torch"``, ``"nvdiffrast"``, ``"auto"``: the GPU path).
    ``scene``: an already built :class:`~trellis2.metrics.MeshScene` of the mesh (ray casting).
    """
    mesh = scene.mesh if scene is not None else as_triangle_mesh(vertices, faces)
    cameras = eval_views(resolution, device=device) if cameras is None else cameras
    if backend == "raycast":
        normal, mask = _raycast_normal_maps(scene if scene is not None else MeshScene(mesh), cameras)
    else:
        v = torch.as_tensor(mesh.vertices, dtype=torch.float32, device=cameras.device)
        f = torch.as_tensor(mesh.faces, dtype=torch.int64, device=cameras.device)
        with torch.no_grad():
            out = render_mesh(v, f, cameras, normal_space="camera", normal_facing="viewer",
                                     antialias=False, backend=backend)
        normal, mask = out["normal"], out["mask"]
    return normals_to_image(normal, mask, background=background)


def _mra(maps: Mapping[str, Tensor]) -> Tensor:
    return torch.cat([maps["metallic"], maps["roughness"], maps["alpha"]], dim=1).clamp(0, 1)


def _shaded_rgb(rgba: Tensor) -> Tensor:
    return (rgba[:, :3] * rgba[:, 3:4]).clamp(0, 1)  # straight colour over black


def voxel_material_images(vertices, faces, coords: Tensor, attrs: Tensor, resolution: int, cameras=None, *,
                          image_size: int = EVAL_RESOLUTION, backend: str = "torch") -> dict[str, Tensor]:
    """Material images of a mesh whose PBR attributes live on voxels (an O-Voxel / decoded material latent).

    ``coords`` (N, 3) voxel indices at grid ``resolution``, ``attrs`` (N, 6) in [0, 1]: base colour (sRGB,
    3), metallic, roughness, alpha; sampled trilinearly at the surface (:class:`trellis2.render.VoxelAttributes`).
    Returns ``base_color``, ``mra``, ``shaded`` images ``(V, 3, H, W)``.
    """
    mesh = as_triangle_mesh(vertices, faces)
    cameras = eval_views(image_size) if cameras is None else cameras
    attrs = torch.as_tensor(attrs, dtype=torch.float32)
    if attrs.ndim != 2 or attrs.shape[1] != 6:
        raise ValueError(f"attrs must be (N, 6) (base colour 3, metallic, roughness, alpha), got {tuple(attrs.shape)}")
    dev = cameras.device
    field = VoxelAttributes(torch.as_tensor(coords).to(dev), attrs.to(dev), resolution)
    v = torch.as_tensor(mesh.vertices, dtype=torch.float32, device=dev)
    f = torch.as_tensor(mesh.faces, dtype=torch.int64, device=dev)
    with torch.no_grad():
        out = render_mesh(v, f, cameras, attrs={"pbr": field, "position": v}, normal_space="world",
                                 normal_facing="viewer", antialias=False, backend=backend)
        mask = out["mask"].clamp_min(1e-6)
        pbr = out["pbr"] / mask  # un-premultiply the antialiased edges
        maps = {"base_color": pbr[:, :3].clamp(0, 1), "metallic": pbr[:, 3:4], "roughness": pbr[:, 4:5],
                "alpha": pbr[:, 5:6]}
        rgba = shade(maps["base_color"], maps["metallic"], maps["roughness"], out["normal"] / mask,
                            out["position"] / mask, cameras, eval_lights(cameras), mask=out["mask"], alpha=maps["alpha"])
    m = out["mask"]
    return {"base_color": maps["base_color"] * m, "mra": _mra(maps) * m, "shaded": _shaded_rgb(rgba)}


def textured_material_images(textured_mesh, cameras=None, *, image_size: int = EVAL_RESOLUTION,
                             backend: str = "torch") -> dict[str, Tensor]:
    """Material images of a textured mesh (a :class:`trellis2.render.TexturedMesh`, e.g. a glTF asset)."""
    cameras = eval_views(image_size) if cameras is None else cameras
    with torch.no_grad():
        out = render_textured(textured_mesh.to(cameras.device), cameras, lights=eval_lights(cameras),
                                     antialias=False, backend=backend)
    m = out["mask"]
    safe = m.clamp_min(1e-6)
    maps = {k: out[k] / safe for k in ("base_color", "metallic", "roughness", "alpha")}
    return {"base_color": maps["base_color"].clamp(0, 1) * m, "mra": _mra(maps) * m, "shaded": _shaded_rgb(out["rgba"])}


def _mesh_pairs(preds, targets) -> list:
    preds, targets = mesh_list(preds), mesh_list(targets)
    if len(preds) != len(targets):
        raise ValueError(f"{len(preds)} predictions but {len(targets)} targets")
    return list(zip(preds, targets))


@METRICS.register("normal_maps")
class NormalMapMetric(AssetMeanMetric):
    """Normal-map PSNR and LPIPS over the 4 evaluation views, per asset then over assets.

    ``update(pred_meshes, gt_meshes)`` renders both; ``lpips_fn`` (``(a, b) -> (B,)``) or ``lpips=``
    ``"pretrained"`` (default; VGG weights from disk), ``"auto"``, ``"random"`` (tests) or ``"off"``
    (see :func:`resolve_lpips`). ``compute`` → ``normal_psnr`` and, with LPIPS, ``normal_lpips``.
    ``last_images`` keeps the latest (pred, gt) image pair for logging.
    """

    keys = ("normal_psnr", "normal_lpips")
    higher_is_better = None

    def __init__(self, resolution: int = EVAL_RESOLUTION, lpips: str = "pretrained",
                 lpips_fn: Callable[[Tensor, Tensor], Tensor] | None = None, cap_db: float = PSNR_CAP_DB,
                 backend: str = "raycast", **kwargs):
        lpips_fn = resolve_lpips(lpips, lpips_fn)
        if lpips_fn is None:
            self.keys = ("normal_psnr",)
        super().__init__(**kwargs)
        self.lpips_fn, self.resolution, self.cap_db, self.backend = lpips_fn, resolution, cap_db, backend
        self.last_images: tuple[Tensor, Tensor] | None = None

    def update(self, preds, targets) -> None:  # type: ignore[override]
        cameras = eval_views(self.resolution)
        for pred, gt in _mesh_pairs(preds, targets):
            a = normal_images(pred, cameras=cameras, backend=self.backend)
            b = normal_images(gt, cameras=cameras, backend=self.backend)
            values = {"normal_psnr": psnr(a, b, cap_db=self.cap_db).mean()}
            if self.lpips_fn is not None:
                values["normal_lpips"] = self.lpips_fn(a, b).double().mean().cpu()
            self._add(values)
            self.last_images = (a, b)


@METRICS.register("material_maps")
class MaterialMapMetric(AssetMeanMetric):
    """PSNR / LPIPS of material images (``base_color``, ``mra``, ``shaded``; see the module docstring).

    ``update(preds, targets)``: dicts name → ``(N, V, 3, H, W)`` (or ``(V, 3, H, W)`` for one asset), as
    :func:`voxel_material_images` / :func:`textured_material_images` return them.
    ``compute`` → ``{name}_psnr`` and ``{name}_lpips`` (LPIPS as in :class:`NormalMapMetric`).
    """

    higher_is_better = None

    def __init__(self, lpips: str = "pretrained", lpips_fn: Callable[[Tensor, Tensor], Tensor] | None = None,
                 channels: tuple[str, ...] = MATERIAL_IMAGES, cap_db: float = PSNR_CAP_DB, **kwargs):
        lpips_fn = resolve_lpips(lpips, lpips_fn)
        self.keys = tuple(f"{c}_{m}" for c in channels for m in (("psnr", "lpips") if lpips_fn else ("psnr",)))
        super().__init__(**kwargs)
        self.lpips_fn, self.channels, self.cap_db = lpips_fn, channels, cap_db

    def update(self, preds: Mapping[str, Tensor], targets: Mapping[str, Tensor]) -> None:  # type: ignore[override]
        per_asset: dict[str, Tensor] = {}
        for c in self.channels:
            if c not in preds or c not in targets:
                raise KeyError(f"material_maps: channel {c!r} missing (have {sorted(preds)} and {sorted(targets)})")
            p, t = preds[c], targets[c]
            if p.ndim == 4:
                p, t = p[None], t[None]
            n = p.shape[0]
            per_asset[f"{c}_psnr"] = psnr(p, t, cap_db=self.cap_db).mean(-1)
            if self.lpips_fn is not None:
                per_asset[f"{c}_lpips"] = self.lpips_fn(p.flatten(0, 1), t.flatten(0, 1)).double().cpu().reshape(n, -1).mean(-1)
        self._add(per_asset)
