"""Textured meshes with glTF metallic-roughness materials, and their shaded RGBA renders.

:func:`load_textured_mesh` reads a mesh file through :func:`trellis2.ovoxel.load_asset`, the project's one
asset loader (GLB/glTF with their PBR materials, OBJ with MTL textures, PLY/STL/OFF plain): the scene graph
flattened, glTF's Y-up turned into the Z-up world frame (``(x, y, z) → (x, −z, y)``, as Blender's importer
does), optionally normalised the O-Voxel way (bounding box centre → origin, scale
``0.99999 / longest extent``). :func:`textured_mesh_from_asset` makes the renderer's mesh from an asset
already loaded, e.g. the one an O-Voxel was made from.

Materials follow glTF 2.0: base colour = texture · factor (sRGB), metallic = texture.B · factor,
roughness = texture.G · factor (defaults 1.0 when absent), alpha 1 for OPAQUE, texture.A · factor for BLEND,
binarised at ``alpha_cutoff`` (default 0.5) for MASK. Texture lookup: ``x = u·W``, ``y = (1 − v)·H``
(trimesh's v points up), bilinear with texel centres at +0.5, the sampler's glTF wrap modes (REPEAT,
CLAMP, MIRROR). Meshes without a material get the official default: 0.8 grey, metallic 0, roughness 0.5,
OPAQUE; OBJ/MTL materials give base colour ``Kd`` × ``map_Kd``, metallic 0, roughness 0.5.

:func:`render_textured` peels depth layers so that MASK cut-outs and BLEND surfaces show what is behind
them, shades each layer with :func:`trellis2.render.shading.shade` and composites front to back.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from trellis2.ovoxel.asset import WRAP_MODES, Material, load_asset

from .camera import Camera
from .rasterize import Rasterization, _resolve_size, antialias as antialias_image, interpolate_pixels, rasterize
from .shading import PointLights, composite_layers, linear_to_srgb, shade

__all__ = ["MaterialTextures", "material_textures", "TexturedMesh", "load_textured_mesh", "textured_mesh_from_asset", "render_textured",
           "sample_texture"]



class MaterialTextures(NamedTuple):
    """The renderer's textures of one :class:`~trellis2.ovoxel.Material`: (H, W, C) float tensors in [0, 1]
    (base colour sRGB-encoded with linear alpha; metallic-roughness with G roughness, B metallic), or None."""

    base_color: Tensor | None
    metallic_roughness: Tensor | None


def _texture_tensor(image) -> Tensor | None:
    if image is None:
        return None
    t = torch.as_tensor(np.ascontiguousarray(image))
    return t.float() / 255.0 if t.dtype == torch.uint8 else t.float()


def material_textures(material: Material) -> MaterialTextures:
    """:class:`MaterialTextures` of a material (uint8 textures → [0, 1])."""
    return MaterialTextures(_texture_tensor(material.base_color_texture),
                            _texture_tensor(material.metallic_roughness_texture))


@dataclass
class TexturedMesh:
    """Triangles with per-vertex UVs and a material per face.

    Attributes:
        vertices: (V, 3) float32 world positions.
        faces: (F, 3) int64.
        uvs: (V, 2) texture coordinates (trimesh convention, v up) or None.
        vertex_colors: (V, 4) sRGB-encoded colours in [0, 1] multiplied into the base colour, or None.
        vertex_normals: (V, 3) unit shading normals or None (then faces are shaded flat).
        face_material: (F,) int64 index into ``materials``.
        materials: list of :class:`~trellis2.ovoxel.Material` (the project's one material type).
        textures: the materials' textures as float tensors, one :class:`MaterialTextures` per material;
            derived from ``materials`` when not given (pass them to render textures that require grad).
    """

    vertices: Tensor
    faces: Tensor
    uvs: Tensor | None
    vertex_colors: Tensor | None
    face_material: Tensor
    materials: list[Material]
    vertex_normals: Tensor | None = None
    textures: list[MaterialTextures] | None = None

    def __post_init__(self):
        if self.textures is None:
            self.textures = [material_textures(m) for m in self.materials]
        if len(self.textures) != len(self.materials):
            raise ValueError(f"{len(self.textures)} texture sets for {len(self.materials)} materials")

    def to(self, device) -> "TexturedMesh":
        mv = lambda t: None if t is None else t.to(device)  # noqa: E731
        textures = [MaterialTextures(mv(t.base_color), mv(t.metallic_roughness)) for t in self.textures]
        return TexturedMesh(self.vertices.to(device), self.faces.to(device), mv(self.uvs), mv(self.vertex_colors),
                            self.face_material.to(device), self.materials, mv(self.vertex_normals), textures)

    def evaluate(self, rast: Rasterization) -> dict[str, Tensor]:
        """Material values at the covered pixels: base_color (P, 3) sRGB, metallic, roughness, alpha (P, 1)."""
        p = rast.face_index.numel()
        dev, dt = self.vertices.device, self.vertices.dtype
        base = torch.empty(p, 4, device=dev, dtype=dt)
        mr = torch.empty(p, 2, device=dev, dtype=dt)  # metallic, roughness
        mat_of_pixel = self.face_material[rast.face_index]
        uv = interpolate_pixels(self.uvs, rast) if self.uvs is not None else None
        for i, (m, tex) in enumerate(zip(self.materials, self.textures)):
            sel = (mat_of_pixel == i).nonzero()[:, 0]
            if sel.numel() == 0:
                continue
            bc = torch.as_tensor(m.base_color_factor, device=dev, dtype=dt).expand(sel.numel(), 4)
            if tex.base_color is not None and uv is not None:
                bc = bc * sample_texture(tex.base_color, uv[sel], m.wrap)
            met = torch.full((sel.numel(),), float(m.metallic_factor), device=dev, dtype=dt)
            rough = torch.full((sel.numel(),), float(m.roughness_factor), device=dev, dtype=dt)
            if tex.metallic_roughness is not None and uv is not None:
                t = sample_texture(tex.metallic_roughness, uv[sel], m.wrap)
                rough = rough * t[:, 1]
                met = met * t[:, 2]
            a = bc[:, 3]
            if m.alpha_mode == "OPAQUE":
                a = torch.ones_like(a)
            elif m.alpha_mode == "MASK":
                a = (a >= m.alpha_cutoff).to(dt)
            base[sel] = torch.cat([bc[:, :3], a[:, None]], dim=1)
            mr[sel] = torch.stack([met, rough], dim=1)
        if self.vertex_colors is not None:
            vc = interpolate_pixels(self.vertex_colors, rast)
            base = torch.cat([base[:, :3] * vc[:, :3], base[:, 3:] * vc[:, 3:]], dim=1)
        return {"base_color": base[:, :3], "metallic": mr[:, :1], "roughness": mr[:, 1:], "alpha": base[:, 3:]}


def _wrap_coordinate(t: Tensor, mode: str) -> Tensor:
    if mode == "REPEAT":
        return torch.remainder(t, 1.0)
    if mode == "CLAMP":
        return t.clamp(0.0, 1.0)
    if mode == "MIRROR":
        return 1.0 - (1.0 - torch.remainder(t, 2.0)).abs()
    raise ValueError(f"wrap mode must be one of {WRAP_MODES}, got {mode!r}")


def sample_texture(texture: Tensor, uv: Tensor, wrap: Sequence[str] = ("REPEAT", "REPEAT")) -> Tensor:
    """Bilinear lookup of an (H, W, C) texture at UVs (N, 2): ``x = u·W``, ``y = (1 − v)·H``, texel centres
    at +0.5, out-of-range UVs mapped by the glTF wrap modes ``(wrapS, wrapT)`` (REPEAT, CLAMP or MIRROR).
    Differentiable w.r.t. texture and UVs."""
    u = _wrap_coordinate(uv[:, 0], wrap[0])
    v = _wrap_coordinate(uv[:, 1], wrap[1])
    grid = torch.stack([u * 2 - 1, (1 - v) * 2 - 1], dim=-1).to(texture.dtype)[None, None]  # (1, 1, N, 2)
    img = texture.permute(2, 0, 1)[None]
    # align_corners=False puts texel centres at +0.5, matching the lookup convention
    out = F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[0, :, 0].t()


# --- loading ---------------------------------------------------------------------------------------


def textured_mesh_from_asset(asset) -> TexturedMesh:
    """The :class:`TexturedMesh` of a :class:`trellis2.ovoxel.Asset`: the same vertices (and so the same
    frame as O-Voxels made from it), faces, materials and per-face material ids.

    The asset keeps UVs, vertex colours and shading normals per face corner; here the corners of one asset
    vertex share a render vertex where all of these agree, so seams and creases survive. An asset without
    ``corner_normals`` is shaded flat (``vertex_normals`` None).
    """
    vertices = np.asarray(asset.vertices, dtype=np.float32)
    faces = np.asarray(asset.faces, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"asset faces must have shape (F, 3), got {faces.shape}")
    if vertices.shape[0] >= 2**31:
        raise ValueError(f"{vertices.shape[0]} vertices exceed the int32 corner keys")
    n_faces = faces.shape[0]
    corner_vertex = faces.reshape(-1)
    columns = [corner_vertex.astype(np.int32).view(np.float32)[:, None]]  # bit pattern: compared as bytes
    layout: dict[str, slice] = {}
    for name, values, width in (("normal", asset.corner_normals, 3), ("uv", asset.face_uvs, 2),
                                ("color", asset.face_colors, 4)):
        if values is None:
            continue
        values = np.asarray(values)
        if values.shape != (n_faces, 3, width):
            raise ValueError(f"asset per-corner {name}s must have shape ({n_faces}, 3, {width}), got {values.shape}")
        values = values.astype(np.float32) / 255.0 if name == "color" else values.astype(np.float32)
        start = sum(c.shape[1] for c in columns)
        layout[name] = slice(start, start + width)
        columns.append(values.reshape(-1, width) + np.float32(0.0))  # −0.0 → +0.0: equal values, equal bytes
    corners = np.ascontiguousarray(np.concatenate(columns, axis=1))
    row = np.dtype((np.void, corners.dtype.itemsize * corners.shape[1]))
    _, first, inverse = np.unique(corners.view(row).reshape(-1), return_index=True, return_inverse=True)
    table = corners[first]
    pick = lambda name: None if name not in layout else torch.from_numpy(np.ascontiguousarray(table[:, layout[name]]))  # noqa: E731
    face_material = np.asarray(asset.face_material, dtype=np.int64)
    if face_material.shape != (n_faces,) or (n_faces and (face_material.min() < 0 or face_material.max() >= len(asset.materials))):
        raise ValueError("asset face_material must index its materials, one entry per face")
    return TexturedMesh(
        vertices=torch.from_numpy(np.ascontiguousarray(vertices[corner_vertex[first]])),
        faces=torch.from_numpy(inverse.reshape(n_faces, 3).astype(np.int64)),
        uvs=pick("uv"),
        vertex_colors=pick("color"),
        face_material=torch.from_numpy(face_material.copy()),
        materials=list(asset.materials),
        vertex_normals=pick("normal"),
    )


def load_textured_mesh(path: str | Path, *, normalize: bool = True, z_up: bool | None = None) -> TexturedMesh:
    """Load a mesh file with its materials through :func:`trellis2.ovoxel.load_asset`, the project's one
    loader, so renders share the frame (Z-up world) and normalisation of the O-Voxels made from the file.

    ``z_up`` (default: True for .glb/.gltf, False otherwise) turns a Y-up file into the Z-up world,
    ``(x, y, z) → (x, −z, y)``; ``normalize`` fits it into ``[-0.5, 0.5]³`` the official way. Raises
    ``FileNotFoundError`` for a missing file, ``OSError`` for an unreadable one, ``ValueError`` for one
    without usable triangles (the :mod:`trellis2.ovoxel.errors` classes).
    """
    return textured_mesh_from_asset(load_asset(path, normalize=normalize, z_up=z_up))


# --- rendering ---------------------------------------------------------------------------------------


def render_textured(
    mesh: TexturedMesh,
    cameras: Camera,
    resolution: int | tuple[int, int] | None = None,
    lights: PointLights | None = None,
    *,
    max_layers: int = 4,
    ambient: float | Sequence[float] = 0.3,
    env_map: Tensor | None = None,
    antialias: bool = True,
    background: Sequence[float] | None = None,
    backend: str | Any = "torch",
) -> dict[str, Tensor]:
    """Shaded sRGB RGBA renders (B, 4, H, W) of a textured mesh, with depth-peeled transparency.

    Layers are peeled until every pixel is opaque, no fragment remains, or ``max_layers`` is reached; the
    composite is then antialiased along the nearest layer's silhouettes.
    Shading uses the interpolated vertex normals when the mesh has them (flat face normals otherwise), on
    the viewer-facing side. Also returns the nearest layer's maps: ``mask``, ``depth``, ``normal`` (world,
    the shading normal), ``base_color``,
    ``metallic``, ``roughness``, ``alpha`` (all (B, C, H, W)).
    """
    if max_layers < 1:
        raise ValueError("max_layers must be >= 1")
    cameras = _resolve_size(cameras, resolution).to(device=mesh.vertices.device)
    layers: list[tuple[Tensor, Tensor]] = []
    first: dict[str, Tensor] = {}
    rast = None
    peel = None
    trans = None
    no_key = torch.iinfo(torch.int64).max
    first_rast = None
    for layer in range(max_layers):
        if peel is not None and not bool((peel != no_key).any()):
            break  # every pixel is opaque or empty: nothing to peel
        rast = rasterize(mesh.vertices, mesh.faces, cameras, backend=backend if layer == 0 else "torch", peel=peel)
        if rast.pixel_index.numel() == 0:
            break
        mats = mesh.evaluate(rast)
        normal = rast.face_normals("viewer")
        rot = cameras.rotation.to(normal.dtype)[rast.batch_index]
        normal = (rot.transpose(1, 2) @ normal[:, :, None])[:, :, 0]
        if mesh.vertex_normals is not None:
            smooth = interpolate_pixels(mesh.vertex_normals, rast)
            smooth = smooth / smooth.norm(dim=-1, keepdim=True).clamp_min(1e-8)
            # keep the viewer-facing side of the (possibly unoriented) surface
            smooth = torch.where((smooth * normal).sum(-1, keepdim=True) < 0, -smooth, smooth)
            normal = torch.where(torch.isfinite(smooth).all(-1, keepdim=True), smooth, normal)
        position = interpolate_pixels(mesh.vertices, rast)
        chans = [torch.ones_like(rast.depth)[:, None], rast.depth[:, None], normal, position,
                 mats["base_color"], mats["metallic"], mats["roughness"], mats["alpha"]]
        dense = rast.to_dense(torch.cat(chans, 1))
        names, sizes = ["mask", "depth", "normal", "position", "base_color", "metallic", "roughness", "alpha"], [1, 1, 3, 3, 3, 1, 1, 1]
        maps = dict(zip(names, torch.split(dense.permute(0, 3, 1, 2), sizes, dim=1)))
        if layer == 0:
            first_rast = rast
            shown = antialias_image(dense, rast) if antialias else dense
            first = {k: v for k, v in zip(names, torch.split(shown.permute(0, 3, 1, 2), sizes, dim=1)) if k != "position"}
        rgba = shade(maps["base_color"], maps["metallic"], maps["roughness"], maps["normal"], maps["position"],
                     cameras, lights, mask=maps["mask"], alpha=maps["alpha"], ambient=ambient, env_map=env_map,
                     output="linear")
        layers.append((rgba[:, :3], rgba[:, 3:]))
        a = rgba[:, 3:]
        trans = (1 - a) if trans is None else trans * (1 - a)
        # peel on only where light still gets through
        peel = rast.dense_keys().masked_fill(trans.reshape(-1) <= 1e-3, no_key)
    if not layers:
        b = len(cameras)
        empty = torch.zeros(b, 4, cameras.height, cameras.width, device=mesh.vertices.device)
        out = {"rgba": empty}
        return out
    rgba = composite_layers(layers)
    if antialias:  # silhouettes of the nearest layer, on premultiplied colour
        pre = torch.cat([rgba[:, :3] * rgba[:, 3:], rgba[:, 3:]], 1).permute(0, 2, 3, 1)
        pre = antialias_image(pre.contiguous(), first_rast).permute(0, 3, 1, 2)
        alpha = pre[:, 3:].clamp(0, 1)
        rgba = torch.cat([pre[:, :3] / alpha.clamp_min(1e-8) * (alpha > 0), alpha], 1)
    rgba = torch.cat([linear_to_srgb(rgba[:, :3]) * (rgba[:, 3:] > 0), rgba[:, 3:]], dim=1)
    if background is not None:
        bg = torch.as_tensor(background, dtype=rgba.dtype, device=rgba.device).view(1, 3, 1, 1)
        a = rgba[:, 3:]
        rgba = torch.cat([rgba[:, :3] * a + bg * (1 - a), torch.ones_like(a)], dim=1)
    return {"rgba": rgba, **first}
