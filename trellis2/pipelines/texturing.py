"""Mesh + image → PBR textures on the mesh's own geometry: the TRELLIS.2 texturing pipeline.

Stages (the official ``Trellis2TexturingPipeline``):

1. **load** — the mesh file as trimesh reads it (:func:`load_texturing_mesh`): every mesh part of the scene
   with its node transform, its vertex array, faces and UVs exactly as stored.
2. **voxelize** — the documented normalisation: the parts placed by their node transforms, glTF's Y-up turned
   into the Z-up world frame (``(x, y, z) → (x, −z, y)``), bounding-box centre to the origin and scale
   ``0.99999 / longest extent`` (:func:`trellis2.ovoxel.normalize_vertices`); positions welded; then the
   O-Voxel (flexible dual grid) at ``resolution`` (1024 for the release; a pipeline file's ``resolution``
   key lowers it, e.g. for the tiny pipeline) with the official weights (face 1, boundary 0.2,
   regularisation 1e-2: :func:`trellis2.ovoxel.mesh_to_ovoxel`'s defaults).
3. **preprocess**, **condition** — the image as in image-to-3D; image tokens at the conditioner's size for
   ``resolution ≤ 512`` (the 512 texture flow), at twice that otherwise (the 1024 texture flow). Several
   views of the object (``run(mesh, [a, b, ...])``) condition the texture flow together as its multi-image
   mode says (``multi_image=``: ``stochastic`` or ``multidiffusion``, as in image-to-3D).
4. **shape_encode** — the shape SC-VAE encoder (``shape_slat_encoder``, the release's
   ``shape_enc_next_dc_f16c32_fp16``) on the dual vertices and flags: the shape latent (posterior mean).
5. **material**, **material_decode** — the texture flow with the normalised shape latent as ``concat_cond``
   and the material decoder guided by the encoder's own levels, so the decoded PBR voxels are exactly the
   mesh's O-Voxel voxels (shared with :class:`~trellis2.pipelines.ImageTo3DPipeline`).
6. **bake** — per part, every texel of its UV atlas (the mesh's UVs; xatlas ones for a part without UVs) is
   rasterised to its surface point, which samples the PBR voxels trilinearly (over occupied voxels only);
   texels outside the UV islands are inpainted (Telea near the islands, the mean colour beyond), so seams
   do not show (:func:`trellis2.ovoxel.export.bake_textures`). UVs outside [0, 1] (tiling) are taken per
   triangle modulo 1.

:meth:`TexturingPipeline.export_glb` writes a GLB with the input's scene graph: each part keeps its node
transform, its vertex array (the same values, never re-derived from the normalised ones), its faces and its
UVs; a part without UVs has its vertices duplicated along the xatlas seams (same positions, same triangles).
Its material is glTF metallic-roughness, double-sided as the official export (baseColor RGBA; metallicRoughness
G = roughness, B = metallic). Each part has its own textures: ``texture_size`` for the largest part, smaller
ones in proportion to the square root of their surface.

Every noise tensor is drawn from one CPU generator seeded with ``seed``, so a run is reproducible.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np
import torch
from PIL import Image
from torch import nn
from tqdm.auto import tqdm

from trellis2.models.conditioners import ImageConditioner
from trellis2.models.scvae import SubdivisionGuide, encode_shape_features
from trellis2.ovoxel import (AssetLoadError, EmptyMeshError, MeshInputError, OVoxel,
                             mesh_to_ovoxel, normalize_vertices, y_up_to_z_up)
from trellis2.ovoxel.asset import Y_UP_SUFFIXES, check_asset_file
from trellis2.ovoxel.convert import check_mesh_arrays
from trellis2.ovoxel.export import bake_textures, rasterize_uv
from trellis2.ovoxel.quality import mesh_quality
from trellis2.pipelines.background import BackgroundRemover
from trellis2.pipelines.release import TEXTURING_MODEL_KEYS, TEXTURING_RESOLUTION, TEXTURING_STAGES
from trellis2.pipelines.spec import (PipelineConfigError, PipelineSpec, SamplerSpec, load_pipeline_models,
                                     read_texturing_spec)
from trellis2.pipelines.stages import FlowStages, GenerationError, ImageInput, StageClock, multi_image_modes
from trellis2.sparse import SparseTensor

__all__ = ["MeshPart", "TexturingMesh", "TexturedPart", "TexturingResult", "TexturingPipeline",
           "load_texturing_mesh", "bake_mesh", "part_texture_sizes", "DEFAULT_TEXTURE_SIZE"]

DEFAULT_TEXTURE_SIZE = 2048
"""Side of the baked textures of the largest part (the official texturing pipeline's texture size)."""


@dataclass
class MeshPart:
    """One mesh of the input scene as stored: ``vertices`` (V, 3) float64 and ``faces`` (F, 3) int64 in the
    part's own frame, ``uvs`` (V, 2) (trimesh's convention, v = 0 at the bottom) or None, ``normals`` (V, 3)
    (the file's, or trimesh's smooth ones), ``transform`` (4, 4) node → scene, ``node`` / ``name`` its
    scene node and geometry names."""

    name: str
    node: str
    vertices: np.ndarray
    faces: np.ndarray
    uvs: Optional[np.ndarray]
    normals: Optional[np.ndarray]
    transform: np.ndarray


@dataclass
class TexturingMesh:
    """A mesh file's parts and the normalisation that maps them into the O-Voxel's world.

    ``normalized[i]`` (V_i, 3) float32: part ``i``'s vertices placed by its transform, turned Z-up when
    ``converted_from_y_up`` (glTF), then ``(p − center) · scale`` (in ``[-0.5, 0.5]³``)."""

    parts: list[MeshPart]
    normalized: list[np.ndarray]
    center: np.ndarray
    scale: float
    converted_from_y_up: bool
    source: str = ""

    @property
    def num_faces(self) -> int:
        return int(sum(p.faces.shape[0] for p in self.parts))

    def welded(self) -> tuple[np.ndarray, np.ndarray]:
        """All parts as one normalised triangle mesh, identical positions merged (UV seams closed)."""
        verts = np.concatenate(self.normalized, axis=0)
        offsets = np.cumsum([0] + [p.vertices.shape[0] for p in self.parts[:-1]])
        faces = np.concatenate([p.faces + o for p, o in zip(self.parts, offsets)], axis=0)
        unique, inverse = np.unique(verts, axis=0, return_inverse=True)
        return unique, inverse.reshape(-1)[faces]


def load_texturing_mesh(path: Union[str, Path], *, z_up: Optional[bool] = None) -> TexturingMesh:
    """Read a glb/gltf/obj/ply/stl/off file for texturing (see :class:`TexturingMesh`).

    ``z_up`` as in :func:`trellis2.ovoxel.load_asset`: None turns glTF (Y-up by specification) into the
    Z-up world frame and keeps the axes of the other formats. Raises :class:`~trellis2.ovoxel.AssetNotFoundError`,
    :class:`~trellis2.ovoxel.AssetLoadError` (unreadable or unsupported file),
    :class:`~trellis2.ovoxel.EmptyMeshError` (no faces) or another :class:`~trellis2.ovoxel.MeshInputError`
    (non-finite vertices, face indices out of range), each naming the file.
    """
    import trimesh

    path = check_asset_file(path, "mesh")
    suffix = path.suffix.lower()
    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as exc:  # noqa: BLE001 - trimesh raises many types for bad files
        raise AssetLoadError(f"cannot read mesh {path}: {type(exc).__name__}: {exc}") from exc
    if isinstance(loaded, trimesh.Trimesh):
        items = [(path.stem, path.stem, loaded, np.eye(4))]
    elif isinstance(loaded, trimesh.Scene):
        items = []
        for node in loaded.graph.nodes_geometry:
            transform, geom_name = loaded.graph[node]
            geom = loaded.geometry.get(geom_name)
            if isinstance(geom, trimesh.Trimesh):
                items.append((str(node), str(geom_name), geom, np.asarray(transform, dtype=np.float64)))
    else:
        items = []
    parts = []
    for node, name, geom, transform in items:
        verts = np.asarray(geom.vertices, dtype=np.float64)
        faces = np.asarray(geom.faces, dtype=np.int64).reshape(-1, 3)
        if verts.shape[0] == 0 or faces.shape[0] == 0:
            continue
        try:
            check_mesh_arrays(verts, faces)
        except MeshInputError as exc:
            raise type(exc)(f"{path} (part {name!r}): {exc}") from exc
        uv = getattr(geom.visual, "uv", None) if getattr(geom.visual, "kind", None) == "texture" else None
        uv = None if uv is None or len(uv) != verts.shape[0] else np.asarray(uv, dtype=np.float64)
        normals = np.asarray(geom.vertex_normals, dtype=np.float64)
        parts.append(MeshPart(name, node, verts, faces, uv, normals, transform))
    if not parts:
        raise EmptyMeshError(f"{path}: no triangle mesh with faces (got {type(loaded).__name__})")
    if z_up is None:
        z_up = suffix in Y_UP_SUFFIXES
    placed = [trimesh.transformations.transform_points(p.vertices, p.transform) for p in parts]
    world = np.concatenate(placed, axis=0)
    if z_up:
        world = y_up_to_z_up(world) + 0.0
    try:
        normalized, center, scale = normalize_vertices(world)
    except MeshInputError as exc:
        raise type(exc)(f"{path}: {exc}") from exc
    splits = np.cumsum([p.vertices.shape[0] for p in parts])[:-1]
    return TexturingMesh(parts, list(np.split(normalized, splits)), center, float(scale), bool(z_up), str(path))


@dataclass
class TexturedPart:
    """A part ready for export: ``vertices`` / ``faces`` / ``normals`` / ``uvs`` (the input's own, or
    xatlas's with the vertices duplicated along its seams: ``vertex_map[i]`` is the input vertex of output
    vertex ``i``), its node transform and its baked ``base_color`` (H, W, 4) and ``metallic_roughness``
    (H, W, 3) uint8 textures; ``uv_source``: ``mesh`` or ``xatlas``; ``covered`` (H, W) bool: the texels
    inside the UV islands (sampled; the others are inpainted)."""

    name: str
    node: str
    vertices: np.ndarray
    faces: np.ndarray
    normals: Optional[np.ndarray]
    uvs: np.ndarray
    transform: np.ndarray
    base_color: np.ndarray
    metallic_roughness: np.ndarray
    uv_source: str
    covered: np.ndarray
    vertex_map: Optional[np.ndarray] = None

    @property
    def coverage(self) -> float:
        """The UV islands' share of the texels."""
        return float(self.covered.mean())


@dataclass
class TexturingResult:
    """``parts``: the textured parts (see :class:`TexturedPart`); ``ovoxel``: the mesh's O-Voxel with the
    generated PBR attributes (normalised Z-up world); ``mesh``: the loaded input; ``image``: the conditioning
    image (the first, of several views); ``info``: seed, sampler, multi-image mode, resolution, token counts,
    timings; ``views``: every conditioning image."""

    parts: list[TexturedPart]
    ovoxel: OVoxel
    mesh: TexturingMesh
    image: Image.Image
    info: dict = field(default_factory=dict)
    views: list[Image.Image] = field(default_factory=list)


def _tile_local(uv_corners: np.ndarray) -> np.ndarray:
    """Per-triangle UVs (F, 3, 2) shifted by whole tiles so each triangle starts in [0, 1) (REPEAT tiling)."""
    return uv_corners - np.floor(uv_corners.min(axis=1, keepdims=True))


def part_texture_sizes(mesh: TexturingMesh, texture_size: int, min_size: int = 64) -> list[int]:
    """Texture side per part: ``texture_size`` for the part with the largest surface, smaller powers of two
    for the others in proportion to the square root of their surface (at least ``min_size``), so a scene of
    many parts keeps about one texture's texel density and memory."""
    areas = []
    for part, v in zip(mesh.parts, mesh.normalized):
        tri = v.astype(np.float64)[part.faces]
        areas.append(0.5 * float(np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()))
    top = max(areas)
    floor = min(int(min_size), int(texture_size))
    sizes = []
    for a in areas:
        want = texture_size * np.sqrt(a / top) if top > 0 else texture_size
        sizes.append(int(np.clip(1 << int(np.ceil(np.log2(max(want, 1.0)))), floor, texture_size)))
    return sizes


def _bake_part(ov: OVoxel, part: MeshPart, positions: np.ndarray, texture_size: int) -> TexturedPart:
    uvs = part.uvs
    if uvs is not None:
        corner_uv = _tile_local(uvs[part.faces]).reshape(-1, 2)
        corner_pos = positions[part.faces].reshape(-1, 3)
        corner_faces = np.arange(corner_uv.shape[0], dtype=np.int64).reshape(-1, 3)
        pos, covered = rasterize_uv(corner_uv, corner_faces, corner_pos, int(texture_size))
        if covered.any():
            tex = bake_textures(ov, pos, covered)
            return TexturedPart(part.name, part.node, part.vertices, part.faces, part.normals, uvs, part.transform,
                                tex["base_color"], tex["metallic_roughness"], "mesh", covered)
        # UVs that cover no texel (e.g. all zero) carry no layout: unwrapped like a mesh without UVs
    import xatlas

    vmap, indices, uvs = xatlas.parametrize(positions.astype(np.float32), part.faces.astype(np.uint32))
    vmap, faces, uvs = vmap.astype(np.int64), indices.astype(np.int64), uvs.astype(np.float64)
    corner_faces = np.arange(faces.size, dtype=np.int64).reshape(-1, 3)
    pos, covered = rasterize_uv(uvs[faces].reshape(-1, 2), corner_faces, positions[vmap][faces].reshape(-1, 3),
                                int(texture_size))
    tex = bake_textures(ov, pos, covered)
    normals = None if part.normals is None else part.normals[vmap]
    return TexturedPart(part.name, part.node, part.vertices[vmap], faces, normals, uvs, part.transform,
                        tex["base_color"], tex["metallic_roughness"], "xatlas", covered, vmap)


def bake_mesh(mesh: TexturingMesh, ov: OVoxel, texture_size: int = DEFAULT_TEXTURE_SIZE,
              progress: bool = False) -> list[TexturedPart]:
    """Bake the PBR attributes of ``ov`` (in the normalised world of ``mesh``) onto every part of ``mesh``:
    each texel of the part's UV atlas (its own UVs; xatlas ones when it has none, or when they cover no
    texel) samples the voxels at its surface point; the texels beyond the UV islands are inpainted. Texture
    sides follow :func:`part_texture_sizes`."""
    sizes = part_texture_sizes(mesh, int(texture_size))
    items = zip(mesh.parts, mesh.normalized, sizes)
    return [_bake_part(ov, part, positions.astype(np.float64), size)
            for part, positions, size in tqdm(items, total=len(sizes), desc="bake", leave=False, disable=not progress)]


def _scene_quality(parts: Sequence[TexturedPart]) -> dict:
    """:func:`mesh_quality` of the parts together, each placed by its node transform (the scene as shipped)."""
    vertices, faces, offset = [], [], 0
    for part in parts:
        v = np.asarray(part.vertices, np.float64)
        vertices.append(v @ part.transform[:3, :3].T + part.transform[:3, 3])
        faces.append(np.asarray(part.faces, np.int64) + offset)
        offset += len(v)
    return mesh_quality(np.concatenate(vertices), np.concatenate(faces))


def _check_resolution(resolution: Any, encoder: nn.Module) -> int:
    """``resolution`` as an int, if it is a positive multiple of the encoder's downsampling factor."""
    factor = encoder.downsample_factor
    try:
        res = int(resolution)
    except (TypeError, ValueError):
        res = -1
    if res < factor or res % factor or res != resolution:
        raise ValueError(f"resolution must be a positive multiple of the shape encoder's ×{factor}, got {resolution!r}")
    return res


class TexturingPipeline(FlowStages):
    """The texturing pipeline over the four models of :data:`~trellis2.pipelines.release.TEXTURING_MODEL_KEYS`.

    Args:
        models: ``{key: module}`` for ``shape_slat_encoder``, ``tex_slat_flow_model_512``,
            ``tex_slat_flow_model_1024`` and ``tex_slat_decoder``.
        sampler: the ``tex_slat`` sampler.
        normalization: ``{"shape": (mean, std), "tex": (mean, std)}`` of the latents.
        conditioner, background_remover: as in :class:`~trellis2.pipelines.ImageTo3DPipeline`.
        resolution: the O-Voxel resolution of the given mesh (a multiple of the encoder's ×16).
        low_vram, device, precision: as in :class:`~trellis2.pipelines.ImageTo3DPipeline`.
    """

    def __init__(self, models: Mapping[str, nn.Module], sampler: SamplerSpec, normalization: Mapping[str, tuple],
                 conditioner: ImageConditioner, background_remover: BackgroundRemover, *,
                 resolution: int = TEXTURING_RESOLUTION, low_vram: bool = True,
                 device: Union[str, torch.device] = "cpu", precision: str = "fp32"):
        missing = [k for k in TEXTURING_MODEL_KEYS if k not in models]
        if missing:
            raise ValueError(f"TexturingPipeline: models lacks {missing}")
        self.models = {k: models[k].eval() for k in TEXTURING_MODEL_KEYS}
        self.samplers = {"tex_slat": sampler}
        self.resolution = _check_resolution(resolution, self.models["shape_slat_encoder"])
        self._setup(normalization, conditioner, background_remover, self.models.values(), low_vram=low_vram,
                    device=device, precision=precision)

    # -- loading -------------------------------------------------------------------------------------
    @classmethod
    def from_spec(cls, spec: PipelineSpec, *, device: Union[str, torch.device] = "cpu",
                  background_remover: Any = None, low_vram: Optional[bool] = None,
                  resolution: Optional[int] = None, lora_scale: Optional[Mapping[str, Optional[float]]] = None,
                  **kwargs: Any) -> "TexturingPipeline":
        """Load the models, the conditioner and the background remover of a parsed texturing pipeline
        (:func:`~trellis2.pipelines.spec.read_texturing_spec`); ``resolution`` overrides the file's,
        ``lora_scale`` (``{"tex_slat": scale}``) the scale of its adapters."""
        if "tex_slat" not in spec.samplers:
            raise PipelineConfigError(f"{spec.source}: not a texturing pipeline (no tex_slat sampler)")
        if resolution is None:
            resolution = spec.extra.get("resolution", TEXTURING_RESOLUTION)
        models = load_pipeline_models(spec, TEXTURING_MODEL_KEYS, lora_scale=lora_scale)
        _check_resolution(resolution, models["shape_slat_encoder"])  # before the conditioner loads
        return cls(models, spec.samplers["tex_slat"], spec.normalization, spec.build_conditioner(),
                   spec.build_remover(background_remover), resolution=resolution,
                   low_vram=spec.low_vram if low_vram is None else low_vram, device=device, **kwargs)

    @classmethod
    def from_pretrained(cls, path: Union[str, Path], **kwargs: Any) -> "TexturingPipeline":
        """A pipeline folder with ``texturing_pipeline.json`` (the release's layout) or
        ``texturing_pipeline.yaml`` (trellis2's own), or one of those files."""
        return cls.from_spec(read_texturing_spec(path), **kwargs)

    # -- the run -------------------------------------------------------------------------------------
    @torch.no_grad()
    def run(self, mesh: Union[TexturingMesh, str, Path], image: Union[ImageInput, Sequence[ImageInput]], *,
            seed: int = 0, sampler_params: Optional[Mapping[str, Mapping[str, Any]]] = None,
            texture_size: int = DEFAULT_TEXTURE_SIZE, resolution: Optional[int] = None, preprocess: bool = True,
            z_up: Optional[bool] = None, progress: bool = True,
            multi_image: Union[None, str, Mapping[str, Optional[str]]] = None) -> TexturingResult:
        """Texture ``mesh`` (a file path or a loaded :class:`TexturingMesh`) after ``image`` (one image or a
        list of views of the object; ``multi_image``: their mode, or ``{"mode"|"tex_slat": ...}``).

        ``sampler_params``: overrides of the sampler, ``{"tex_slat": {steps, guidance_strength, ...}}``;
        ``texture_size``: side of the baked textures (a power of two ≥ 8) of the part with the largest surface,
        the others' in proportion (:func:`part_texture_sizes`); ``resolution``: the O-Voxel
        resolution (default: the pipeline's); ``z_up``: see :func:`load_texturing_mesh`.
        """
        sampler_params = dict(sampler_params or {})
        unknown = sorted(set(sampler_params) - set(TEXTURING_STAGES))
        if unknown:
            raise ValueError(f"sampler_params: unknown stage(s) {unknown}; known: {list(TEXTURING_STAGES)}")
        spec = self.sampler_for("tex_slat", sampler_params.get("tex_slat"))
        modes = multi_image_modes(multi_image, TEXTURING_STAGES)
        texture_size = int(texture_size)
        if texture_size < 8 or texture_size & (texture_size - 1):
            raise ValueError(f"texture_size must be a power of two >= 8, got {texture_size}")
        res = self.resolution if resolution is None else _check_resolution(resolution, self.models["shape_slat_encoder"])
        clock = StageClock(self.device, progress)
        gen = torch.Generator("cpu").manual_seed(int(seed))

        with clock.stage("load"):
            if not isinstance(mesh, TexturingMesh):
                mesh = load_texturing_mesh(mesh, z_up=z_up)
        with clock.stage("voxelize"):
            verts, faces = mesh.welded()
            ov = mesh_to_ovoxel(verts, faces, res)  # its defaults are the official weights
            if ov.num_voxels == 0:
                raise GenerationError(f"{mesh.source}: the mesh gives no voxels at {res}³")
        with clock.stage("preprocess"):
            views = self._prepare_images(image, preprocess)
        with clock.stage("condition"):
            size = self.conditioner.image_size * (1 if res <= 512 else 2)
            cond = self._condition(views, size)

        with clock.stage("shape_encode"), self._on_device(self.models["shape_slat_encoder"]) as enc, \
                self._autocast():
            coords = torch.cat([torch.zeros(ov.num_voxels, 1, dtype=torch.int32), ov.coords], 1).to(self.device)
            x = SparseTensor(encode_shape_features(ov.dual_vertices, ov.flags).to(self.device), coords)
            encoded = enc(x, sample_posterior=False)
            slat = encoded.latent.replace(encoded.latent.feats.float())
            guide = SubdivisionGuide.from_encoder(encoded)
        key = "tex_slat_flow_model_512" if res <= 512 else "tex_slat_flow_model_1024"
        ov.attrs, _ = self._material(self.models[key], self.models["tex_slat_decoder"], slat, cond, spec,
                                     modes["tex_slat"], gen, clock, guide, x.coords)

        with clock.stage("bake"):
            parts = bake_mesh(mesh, ov, texture_size, progress=progress)
        info = {
            "seed": int(seed), "resolution": int(res), "texture_size": texture_size,
            "samplers": {"tex_slat": {"name": spec.name, "sigma_min": spec.sigma_min, "params": dict(spec.params)}},
            "views": len(views), "multi_image": modes,
            "tokens": {"cond": int(cond[0].shape[1]), "voxels": ov.num_voxels, "shape_tokens": slat.num_voxels},
            "mesh": {"source": mesh.source, "parts": len(parts), "faces": mesh.num_faces,
                     "uv_sources": [p.uv_source for p in parts], "texel_coverage": [round(p.coverage, 4) for p in parts],
                     "converted_from_y_up": mesh.converted_from_y_up},
            "timings_s": clock.timings, "device": str(self.device), "precision": self.precision,
        }
        return TexturingResult(parts, ov, mesh, views[0], info, views)

    # -- export --------------------------------------------------------------------------------------
    def export_glb(self, result: TexturingResult, path: Union[str, Path], *, progress: bool = True) -> dict:
        """Write ``result`` as a GLB: the input's scene graph, each part's own vertices, faces and UVs, and a
        PBR material with its baked textures. Returns a summary (also in ``result.info["glb"]``, with the
        time in ``result.info["timings_s"]["glb"]`` and the :func:`~trellis2.ovoxel.quality.mesh_quality` of
        the parts together, placed by their transforms, in ``result.info["mesh_quality"]``)."""
        import trimesh

        t0 = time.perf_counter()
        scene = trimesh.Scene()
        with tqdm(total=len(result.parts), desc="glb", leave=False, disable=not progress) as bar:
            for i, part in enumerate(result.parts):
                material = trimesh.visual.material.PBRMaterial(
                    name=f"texture_{i}", baseColorTexture=Image.fromarray(part.base_color, mode="RGBA"),
                    metallicRoughnessTexture=Image.fromarray(part.metallic_roughness, mode="RGB"),
                    baseColorFactor=[255, 255, 255, 255], metallicFactor=1.0, roughnessFactor=1.0,
                    alphaMode="OPAQUE", doubleSided=True)  # as the official texturing export
                geom = trimesh.Trimesh(vertices=part.vertices, faces=part.faces, vertex_normals=part.normals,
                                       process=False, visual=trimesh.visual.TextureVisuals(uv=part.uvs,
                                                                                           material=material))
                scene.add_geometry(geom, node_name=part.node, geom_name=part.name, transform=part.transform)
                bar.update(1)
            Path(path).write_bytes(scene.export(file_type="glb"))
        summary = {"parts": len(result.parts), "vertices": int(sum(p.vertices.shape[0] for p in result.parts)),
                   "faces": int(sum(p.faces.shape[0] for p in result.parts)),
                   "texture_sizes": [int(p.base_color.shape[0]) for p in result.parts]}
        result.info["glb"] = summary
        result.info["mesh_quality"] = _scene_quality(result.parts)
        result.info["timings_s"]["glb"] = round(time.perf_counter() - t0, 4)
        return summary
