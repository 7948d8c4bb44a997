"""Asset loading: any trimesh-readable file → one normalised triangle mesh with PBR materials.

This is the project's one asset loader: O-Voxels are made from it and the renderer
(:func:`trellis2.render.load_textured_mesh`) builds on it, so voxels and rendered views of a file share a
frame.

Frame. World space is Z-up. glTF files are Y-up by specification; by default they are turned Z-up with
``(x, y, z) → (x, −z, y)``, the rotation Blender's glTF importer applies (the official training data is
imported through Blender). :func:`z_up_to_y_up` is its inverse, used by the GLB export. Other formats
have no defined up axis and keep their axes unless asked otherwise.

Normalisation is the official one, in float32: bounding-box centre to the origin, then scale by
``0.99999 / longest extent`` so the asset fits in ``[-0.5, 0.5]³``. Far from the origin (coordinates
beyond 256 extents, e.g. a part exported in world units at 1e5–1e7) float32 cannot hold the mesh's
detail, so there the bounding-box centre is taken out in float64 before the float32 rounding (welding
included); near the origin nothing changes, bit for bit.

Skinned glTF meshes follow the specification: the node transform of a skinned mesh is ignored and each
vertex is placed by its joints (linear blend skinning with ``JOINTS_n``/``WEIGHTS_n``, joint world
matrices times inverse bind matrices, in the file's rest pose; animations are not played). Vertex positions are welded per part
(identical positions merged, as the official Blender import does), while UVs, vertex colours and shading
normals are kept per face corner so texture seams and creases survive the welding.
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

import numpy as np

from .errors import (AssetLoadError, AssetNotFoundError, CorruptAssetError, EmptyMeshError, FaceIndexError,
                     MissingResourceError, NonFiniteVerticesError, UnsupportedFormatError)

__all__ = ["Material", "Asset", "check_asset_file", "read_gltf_json", "load_asset", "normalize_vertices", "y_up_to_z_up",
           "z_up_to_y_up", "SUPPORTED_SUFFIXES", "Y_UP_SUFFIXES"]

SUPPORTED_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".stl", ".off")
Y_UP_SUFFIXES = (".glb", ".gltf")          # formats whose specification fixes +Y as up
WRAP_MODES = ("REPEAT", "CLAMP", "MIRROR")
_GL_WRAP = {10497: "REPEAT", 33071: "CLAMP", 33648: "MIRROR"}


@dataclass
class Material:
    """A glTF metallic-roughness material (factors in [0, 1], textures as uint8 arrays, row 0 = top)."""

    name: str = "default"
    base_color_factor: np.ndarray = field(default_factory=lambda: np.array([0.8, 0.8, 0.8, 1.0]))
    base_color_texture: Optional[np.ndarray] = None           # (H, W, 4) uint8 RGBA
    metallic_factor: float = 0.0
    roughness_factor: float = 0.5
    metallic_roughness_texture: Optional[np.ndarray] = None   # (H, W, 3) uint8: G roughness, B metallic
    alpha_mode: str = "OPAQUE"                                 # OPAQUE | MASK | BLEND
    alpha_cutoff: float = 0.5
    wrap: tuple[str, str] = ("REPEAT", "REPEAT")               # (u/S, v/T)
    double_sided: bool = False                                 # glTF ``doubleSided`` (its default: False)

    def __post_init__(self) -> None:
        self.base_color_factor = np.asarray(self.base_color_factor, dtype=np.float64).reshape(4)
        if self.alpha_mode not in ("OPAQUE", "MASK", "BLEND"):
            raise ValueError(f"alpha_mode must be OPAQUE, MASK or BLEND, got {self.alpha_mode!r}")
        for w in self.wrap:
            if w not in WRAP_MODES:
                raise ValueError(f"wrap modes must be in {WRAP_MODES}, got {self.wrap!r}")


@dataclass
class Asset:
    """One merged, triangulated, normalised mesh with its materials.

    ``vertices`` (V, 3) float32 in ``[-0.5, 0.5]³``; ``faces`` (F, 3) int64; ``face_material`` (F,) index
    into ``materials``; ``face_uvs`` (F, 3, 2) float32 or None (corners without UVs are 0);
    ``face_colors`` (F, 3, 4) uint8 vertex colours per corner or None; ``corner_normals`` (F, 3, 3)
    float32 unit shading normals per corner (the file's, or angle-weighted smooth ones when the file has
    none) or None. ``converted_from_y_up`` tells whether the file's Y-up was turned into Z-up;
    ``center`` (float64) / ``scale`` undo the normalisation in that (converted) frame:
    ``unnormalised = vertices / scale + center``.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_material: np.ndarray
    materials: list[Material]
    face_uvs: Optional[np.ndarray] = None
    face_colors: Optional[np.ndarray] = None
    corner_normals: Optional[np.ndarray] = None
    converted_from_y_up: bool = False
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0
    source: str = ""

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])


# |coordinate| / longest extent above which float32 rounding of raw coordinates loses more than 2^-16
# of the extent (1/64 voxel at 1024³): such meshes are centred in float64 first
FLOAT32_SAFE_REACH = 256.0


def far_offset(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The float64 shift taken out of a mesh with bounding box ``[lo, hi]`` before any float32 rounding:
    zero near the origin (so the official float32 rounding is kept bit for bit), the bounding-box centre
    when the coordinates reach beyond :data:`FLOAT32_SAFE_REACH` extents."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    extent = float((hi - lo).max())
    reach = float(np.maximum(np.abs(lo), np.abs(hi)).max())
    if np.isfinite(reach) and extent > 0 and reach > FLOAT32_SAFE_REACH * extent:
        return (lo + hi) / 2.0
    return np.zeros(3)


def normalize_vertices(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.float32]:
    """The official normalisation in float32: ``(v − (min+max)/2) · 0.99999/max(max−min)``, rounded
    exactly as the official (torch float32) code rounds it, so voxel sets match bit for bit.

    Returns ``(normalised float32 (V, 3), centre float64 (3,), scale float32)`` with
    ``vertices ≈ normalised / scale + centre``. Far from the origin (:func:`far_offset`) the centre is
    subtracted in float64 first, so a mesh keeps its detail wherever it lies."""
    v64 = np.asarray(vertices, dtype=np.float64)
    if v64.ndim != 2 or v64.shape[0] == 0:
        raise EmptyMeshError(f"mesh has no vertices (shape {v64.shape})")
    shift = far_offset(v64.min(axis=0), v64.max(axis=0))
    v = (v64 - shift).astype(np.float32) if shift.any() else np.asarray(vertices).astype(np.float32)
    lo, hi = v.min(axis=0), v.max(axis=0)
    center = (lo + hi) / np.float32(2)
    extent = (hi - lo).max()
    if not extent > 0:
        raise EmptyMeshError("mesh has zero extent (all vertices coincide)")
    # torch evaluates ``0.99999 / tensor`` as ``reciprocal(tensor) * 0.99999``; round the same way
    scale = (np.float32(1.0) / extent) * np.float32(0.99999)
    return (v - center) * scale, shift + center.astype(np.float64), scale


def y_up_to_z_up(points):
    """``(x, y, z) → (x, −z, y)`` on the last axis (NumPy or torch): a Y-up frame (glTF) turned Z-up.

    A proper rotation (+90° about x), so it maps normals the same way and keeps face windings."""
    return _stack3(points, (points[..., 0], -points[..., 2], points[..., 1]))


def z_up_to_y_up(points):
    """``(x, y, z) → (x, z, −y)``: the inverse of :func:`y_up_to_z_up` (Z-up world → glTF Y-up)."""
    return _stack3(points, (points[..., 0], points[..., 2], -points[..., 1]))


def _stack3(like, cols):
    if isinstance(like, np.ndarray):
        return np.stack(cols, axis=-1)
    import torch

    return torch.stack(cols, dim=-1)


def read_gltf_json(path: Union[str, os.PathLike]) -> Optional[dict]:
    """The JSON document of a ``.gltf`` file or of a ``.glb`` container (its first chunk, read from the header
    alone), without the mesh loader; None when the container or its JSON is malformed. Raises ``OSError``
    when the file cannot be read."""
    path = Path(path)
    try:
        if path.suffix.lower() == ".gltf":
            doc = json.loads(path.read_text(encoding="utf-8"))
        else:
            with open(path, "rb") as fh:
                head = fh.read(20)
                if len(head) < 20 or head[:4] != b"glTF":
                    return None
                length, ctype = struct.unpack_from("<I4s", head, 12)
                if ctype != b"JSON":
                    return None
                # the JSON chunk is padded to 4 bytes with spaces (writers that pad with NULs exist)
                doc = json.loads(fh.read(length).decode("utf-8").rstrip(" \x00"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None
    return doc if isinstance(doc, dict) else None


_GL_COMPONENTS = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_GL_COMPONENT_COUNT = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _gltf_buffers(path: Path, doc: dict) -> list[bytes]:
    """The bytes of every glTF buffer: the GLB's BIN chunk, data URIs and files next to the asset."""
    import base64
    from urllib.parse import unquote

    bin_chunk = b""
    if path.suffix.lower() == ".glb":
        data = path.read_bytes()
        offset = 12
        while offset + 8 <= len(data):
            length, ctype = struct.unpack_from("<I4s", data, offset)
            if ctype == b"BIN\x00":
                bin_chunk = data[offset + 8: offset + 8 + length]
                break
            offset += 8 + length
    out = []
    for i, buf in enumerate(doc.get("buffers", [])):
        uri = buf.get("uri")
        if uri is None:
            out.append(bin_chunk)
        elif uri.startswith("data:"):
            out.append(base64.b64decode(uri.split(",", 1)[1]))
        else:
            target = path.parent / unquote(uri)
            if not target.is_file():
                raise MissingResourceError(f"{path}: buffer {i} references missing file {uri!r}")
            out.append(target.read_bytes())
    return out


def _gltf_accessor(doc: dict, buffers: list[bytes], index: int, path: Path) -> np.ndarray:
    """Accessor ``index`` as a (count, components) array (normalised integers mapped to [0, 1] / [-1, 1])."""
    acc = doc["accessors"][index]
    if "sparse" in acc:
        raise AssetLoadError(f"{path}: sparse accessor {index} in a skinned mesh is not supported")
    dtype = np.dtype(_GL_COMPONENTS[acc["componentType"]])
    width = _GL_COMPONENT_COUNT[acc["type"]]
    count = int(acc["count"])
    if "bufferView" not in acc:
        return np.zeros((count, width), dtype)
    view = doc["bufferViews"][acc["bufferView"]]
    data = buffers[view["buffer"]]
    start = int(view.get("byteOffset", 0)) + int(acc.get("byteOffset", 0))
    stride = int(view.get("byteStride") or width * dtype.itemsize)
    end = start + (count - 1) * stride + width * dtype.itemsize if count else start
    if end > len(data) or end > int(view.get("byteOffset", 0)) + int(view["byteLength"]):
        raise AssetLoadError(f"{path}: accessor {index} runs past the end of its buffer view")
    arr = np.ndarray((count, width), dtype, buffer=data, offset=start, strides=(stride, dtype.itemsize)).copy()
    if acc.get("normalized") and dtype.kind in "iu":
        arr = np.maximum(arr / float(np.iinfo(dtype).max), -1.0)
    return arr


def _quaternion_matrix(q) -> np.ndarray:
    x, y, z, w = (float(c) for c in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _node_matrix(node: dict) -> np.ndarray:
    """A glTF node's local matrix: ``matrix`` (column-major) or ``T · R · S``."""
    if "matrix" in node:
        return np.asarray(node["matrix"], np.float64).reshape(4, 4).T
    m = np.eye(4)
    m[:3, :3] = _quaternion_matrix(node.get("rotation", [0, 0, 0, 1])) * np.asarray(node.get("scale", [1, 1, 1]), np.float64)
    m[:3, 3] = node.get("translation", [0, 0, 0])
    return m


def _world_matrices(doc: dict, roots: list[int]) -> dict[int, np.ndarray]:
    """World matrix of every node reachable from ``roots`` (the rest pose: node transforms as stored)."""
    nodes = doc.get("nodes", [])
    world: dict[int, np.ndarray] = {}
    stack = [(r, np.eye(4)) for r in roots]
    while stack:
        i, parent = stack.pop()
        if i in world:
            continue
        world[i] = parent @ _node_matrix(nodes[i])
        stack.extend((c, world[i]) for c in nodes[i].get("children", []))
    return world


def _skin_vertices(doc, buffers, prim: dict, joint_mats: np.ndarray, path: Path) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """Linear blend skinning of one primitive: (positions, normals or None), float32."""
    attrs = prim["attributes"]
    pos = _gltf_accessor(doc, buffers, attrs["POSITION"], path).astype(np.float64)
    sets = sorted(k[len("JOINTS_"):] for k in attrs if k.startswith("JOINTS_") and f"WEIGHTS_{k[7:]}" in attrs)
    blend = np.zeros((pos.shape[0], 4, 4))
    total = np.zeros(pos.shape[0])
    for s in sets:
        joints = _gltf_accessor(doc, buffers, attrs[f"JOINTS_{s}"], path).astype(np.int64)
        weights = _gltf_accessor(doc, buffers, attrs[f"WEIGHTS_{s}"], path).astype(np.float64)
        if joints.shape != weights.shape or joints.shape[0] != pos.shape[0]:
            raise AssetLoadError(f"{path}: JOINTS_{s}/WEIGHTS_{s} do not match the primitive's vertices")
        used = weights != 0
        if (used & ((joints < 0) | (joints >= len(joint_mats)))).any():
            raise AssetLoadError(f"{path}: JOINTS_{s} names joints outside the skin's {len(joint_mats)} joints")
        blend += np.einsum("vk,vkij->vij", weights, joint_mats[np.clip(joints, 0, len(joint_mats) - 1)])
        total += weights.sum(axis=1)
    if not sets:
        if not np.allclose(joint_mats, joint_mats[:1], rtol=1e-6, atol=1e-9):
            raise AssetLoadError(f"{path}: a skinned primitive has no JOINTS_0/WEIGHTS_0 and its joints disagree")
        blend[:] = joint_mats[0]
        total[:] = 1.0
    ok = total > 0
    blend[ok] /= total[ok, None, None]
    blend[~ok] = np.eye(4)  # unweighted vertices stay where the file put them
    out = np.einsum("vij,vj->vi", blend[:, :3, :3], pos) + blend[:, :3, 3]
    normals = None
    if "NORMAL" in attrs:
        n = _gltf_accessor(doc, buffers, attrs["NORMAL"], path).astype(np.float64)
        n = np.einsum("vji,vj->vi", np.linalg.pinv(blend[:, :3, :3]), n)   # inverse transpose
        length = np.linalg.norm(n, axis=1, keepdims=True)
        normals = (n / np.where(length > 0, length, 1.0)).astype(np.float32)
    return out.astype(np.float32), normals


def _apply_skins(path: Path, doc: dict) -> Optional[dict]:
    """A copy of the glTF document whose skinned meshes are posed by their joints and placed at the scene
    root without their node's transform (glTF 2.0 §5.25: the transform of a skinned mesh's node is
    ignored); None when the loaded scene has no skinned mesh."""
    import base64
    import copy

    nodes = doc.get("nodes", [])
    scenes = doc.get("scenes", [])
    if not doc.get("skins") or not scenes:
        return None
    scene = int(doc.get("scene", 0))
    world = _world_matrices(doc, list(scenes[scene].get("nodes", [])))
    skinned = [i for i in sorted(world) if "skin" in nodes[i] and "mesh" in nodes[i]]
    if not skinned:
        return None
    doc = copy.deepcopy(doc)
    buffers = _gltf_buffers(path, doc)
    blob = bytearray()
    new_buffer = len(doc.get("buffers", []))

    def add_accessor(arr: np.ndarray, kind: str) -> int:
        blob.extend(b"\0" * ((-len(blob)) % 4))
        doc.setdefault("bufferViews", []).append({"buffer": new_buffer, "byteOffset": len(blob),
                                                  "byteLength": arr.nbytes})
        blob.extend(np.ascontiguousarray(arr, "<f4").tobytes())
        acc = {"bufferView": len(doc["bufferViews"]) - 1, "componentType": 5126, "count": len(arr), "type": kind}
        if kind == "VEC3" and len(arr):
            acc.update(min=arr.min(axis=0).tolist(), max=arr.max(axis=0).tolist())
        doc["accessors"].append(acc)
        return len(doc["accessors"]) - 1

    for i in skinned:
        node = doc["nodes"][i]
        skin = doc["skins"][node["skin"]]
        joints = skin.get("joints", [])
        if not joints:
            raise AssetLoadError(f"{path}: skin {node['skin']} has no joints")
        if "inverseBindMatrices" in skin:
            ibm = _gltf_accessor(doc, buffers, skin["inverseBindMatrices"], path).astype(np.float64)
            ibm = ibm.reshape(-1, 4, 4).transpose(0, 2, 1)   # column-major
        else:
            ibm = np.broadcast_to(np.eye(4), (len(joints), 4, 4))
        if len(ibm) < len(joints):
            raise AssetLoadError(f"{path}: skin {node['skin']} has {len(ibm)} inverse bind matrices for "
                                 f"{len(joints)} joints")
        joint_world = [world.get(j) if j in world else _world_matrices(doc, [j])[j] for j in joints]
        joint_mats = np.stack([w @ ibm[k] for k, w in enumerate(joint_world)])
        mesh = copy.deepcopy(doc["meshes"][node["mesh"]])
        mesh.pop("weights", None)
        for prim in mesh.get("primitives", []):
            if "POSITION" not in prim.get("attributes", {}):
                continue
            positions, normals = _skin_vertices(doc, buffers, prim, joint_mats, path)
            attrs = prim["attributes"]
            attrs["POSITION"] = add_accessor(positions, "VEC3")
            if normals is not None:
                attrs["NORMAL"] = add_accessor(normals, "VEC3")
            attrs.pop("TANGENT", None)
            prim.pop("targets", None)
        doc["meshes"].append(mesh)
        doc["nodes"].append({"name": node.get("name", f"skinned_{i}"), "mesh": len(doc["meshes"]) - 1})
        doc["scenes"][scene].setdefault("nodes", []).append(len(doc["nodes"]) - 1)
        node.pop("mesh")
        node.pop("skin")
    for i, buf in enumerate(doc.get("buffers", [])):
        if buf.get("uri") is None:   # the GLB's BIN chunk travels as a data URI in the rewritten JSON
            buf["uri"] = "data:application/octet-stream;base64," + base64.b64encode(buffers[i]).decode()
    doc.setdefault("buffers", []).append({"byteLength": len(blob),
                                          "uri": "data:application/octet-stream;base64," + base64.b64encode(bytes(blob)).decode()})
    return doc


def _load_trimesh(path: Path, suffix: str):
    """trimesh's scene of the file; glTF skinned meshes are posed first (:func:`_apply_skins`)."""
    import io

    import trimesh

    if suffix in (".glb", ".gltf"):
        doc = read_gltf_json(path)
        posed = _apply_skins(path, doc) if doc is not None else None
        if posed is not None:
            return trimesh.load(io.BytesIO(json.dumps(posed).encode()), file_type="gltf",
                                resolver=trimesh.resolvers.FilePathResolver(str(path.parent) + os.sep),
                                process=False, force=None)
    return trimesh.load(str(path), process=False, force=None)


def _gltf_wraps(doc: Optional[dict]) -> dict[str, tuple[str, str]]:
    """Material name → (wrapS, wrapT) of its base-colour texture sampler (trimesh drops samplers)."""
    out: dict[str, tuple[str, str]] = {}
    if not doc:
        return out
    textures, samplers = doc.get("textures", []), doc.get("samplers", [])
    for mat in doc.get("materials", []):
        tex = mat.get("pbrMetallicRoughness", {}).get("baseColorTexture")
        wrap = ("REPEAT", "REPEAT")
        if tex is not None and 0 <= tex.get("index", -1) < len(textures):
            s = textures[tex["index"]].get("sampler")
            if s is not None and 0 <= s < len(samplers):
                smp = samplers[s]
                wrap = (_GL_WRAP.get(smp.get("wrapS", 10497), "REPEAT"),
                        _GL_WRAP.get(smp.get("wrapT", 10497), "REPEAT"))
        if "name" in mat:
            out[mat["name"]] = wrap
    return out


def _image_array(img, channels: int) -> Optional[np.ndarray]:
    if img is None:
        return None
    mode = "RGBA" if channels == 4 else "RGB"
    return np.asarray(img.convert(mode), dtype=np.uint8).copy()


def _convert_material(mat, wraps: dict[str, tuple[str, str]]) -> Material:
    import trimesh

    pbr = trimesh.visual.material.PBRMaterial
    name = getattr(mat, "name", None) or "material"
    if isinstance(mat, pbr):
        bcf = mat.baseColorFactor
        factor = np.ones(4) if bcf is None else np.asarray(bcf, dtype=np.float64) / 255.0
        alpha_mode = (mat.alphaMode or "OPAQUE").upper()
        return Material(
            name=name,
            base_color_factor=factor,
            base_color_texture=_image_array(mat.baseColorTexture, 4),
            metallic_factor=1.0 if mat.metallicFactor is None else float(mat.metallicFactor),
            roughness_factor=1.0 if mat.roughnessFactor is None else float(mat.roughnessFactor),
            metallic_roughness_texture=_image_array(mat.metallicRoughnessTexture, 3),
            alpha_mode=alpha_mode if alpha_mode in ("OPAQUE", "MASK", "BLEND") else "OPAQUE",
            alpha_cutoff=0.5 if mat.alphaCutoff is None else float(mat.alphaCutoff),
            wrap=wraps.get(name, ("REPEAT", "REPEAT")),
            double_sided=bool(mat.doubleSided),
        )
    # OBJ/MTL (SimpleMaterial): diffuse colour (× map_Kd), no metalness, mid roughness
    diffuse = getattr(mat, "diffuse", None)
    factor = np.ones(4) if diffuse is None else np.asarray(diffuse, dtype=np.float64).reshape(-1)[:4] / 255.0
    image = getattr(mat, "image", None)
    tex = _image_array(image, 4)
    if tex is not None and tex.shape[0] * tex.shape[1] <= 4 and diffuse is not None:
        tex = None   # trimesh's placeholder image for untextured OBJ materials
    return Material(name=name, base_color_factor=factor, base_color_texture=tex, metallic_factor=0.0,
                    roughness_factor=0.5)


def _is_placeholder_material(mat) -> bool:
    """trimesh's stand-in for an OBJ whose MTL file is missing (grey 102, 2×2 image, no MTL fields)."""
    import trimesh

    if not isinstance(mat, trimesh.visual.material.SimpleMaterial):
        return False
    img = getattr(mat, "image", None)
    diffuse = getattr(mat, "diffuse", None)
    diffuse = np.zeros(0) if diffuse is None else np.asarray(diffuse).reshape(-1)[:3]
    return (not getattr(mat, "kwargs", None) and (img is None or img.size[0] * img.size[1] <= 4)
            and diffuse.shape == (3,) and (diffuse == 102).all())


def _weld(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices with identical float32 positions."""
    v32 = np.ascontiguousarray(vertices.astype(np.float32))
    uniq, inverse = np.unique(v32.view(np.dtype((np.void, 12))).reshape(-1), return_inverse=True)
    welded = uniq.view(np.float32).reshape(-1, 3)
    return welded, inverse.reshape(-1)[faces]


def _file_vertex_normals(geom, num_vertices: int) -> Optional[np.ndarray]:
    """The vertex normals the file stored (glTF NORMAL, OBJ vn, ...), or None. trimesh keeps them in its
    cache and would otherwise compute angle-weighted ones, which is slow on large meshes."""
    cache = getattr(geom, "_cache", None)
    try:
        stored = cache is not None and "vertex_normals" in cache
    except Exception:  # noqa: BLE001 - a trimesh version without this cache layout: compute our own
        stored = False
    if not stored:
        return None
    normals = np.asarray(geom.vertex_normals, dtype=np.float64)
    return normals if normals.shape == (num_vertices, 3) else None


def _corner_normals(geom, transform: np.ndarray, faces: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """(F, 3, 3) unit shading normals per corner in the scene frame (``verts`` already transformed).

    The file's vertex normals go through the inverse transpose of the node transform; without them, the
    angle-weighted average of the adjacent face normals (trimesh's rule; smooth over the file's vertex
    sharing, so flat for triangle soups such as STL). Corners without a usable normal get their face's
    geometric normal."""
    tri = verts[faces]
    e01, e02, e12 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], tri[:, 2] - tri[:, 1]
    face_n = np.cross(e01, e02)
    twice_area = np.sqrt(np.einsum("ij,ij->i", face_n, face_n))
    unit_face = face_n / np.where(twice_area > 0, twice_area, 1.0)[:, None]
    normals = _file_vertex_normals(geom, verts.shape[0])
    if normals is not None:
        # row vectors: n' = n · M⁻¹ is the inverse-transpose map; pinv tolerates degenerate node scales
        normals = normals @ np.linalg.pinv(transform[:3, :3])
    else:
        # corner angles atan2(|e × e'|, e · e'): the cross norm is twice the area at all three corners
        dots = np.stack([np.einsum("ij,ij->i", e01, e02), -np.einsum("ij,ij->i", e01, e12),
                         np.einsum("ij,ij->i", e02, e12)], axis=1)
        angles = np.arctan2(twice_area[:, None], dots)
        flat = faces.reshape(-1)
        normals = np.stack([np.bincount(flat, weights=(angles * unit_face[:, c:c + 1]).reshape(-1),
                                        minlength=verts.shape[0]) for c in range(3)], axis=1)
    length = np.sqrt(np.einsum("ij,ij->i", normals, normals))
    usable = np.isfinite(length) & (length > 1e-12)
    normals = normals / np.where(usable, length, 1.0)[:, None]
    corner = normals[faces]
    bad = ~usable[faces]
    if bad.any():
        rows, cols = np.nonzero(bad)
        corner[rows, cols] = unit_face[rows]
    return corner.astype(np.float32)


def check_asset_file(path: Union[str, os.PathLike], what: str = "asset") -> Path:
    """``path`` as a :class:`~pathlib.Path` when it is a non-empty file of a supported format; otherwise
    :class:`AssetNotFoundError`, :class:`UnsupportedFormatError` or :class:`CorruptAssetError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise AssetNotFoundError(f"{what} file not found: {path}" + (" (a folder)" if path.is_dir() else ""))
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise UnsupportedFormatError(f"{path}: unsupported {what} format {suffix!r}; "
                                     f"supported: {', '.join(SUPPORTED_SUFFIXES)}")
    if path.stat().st_size == 0:
        raise CorruptAssetError(f"cannot read {what} {path}: empty file (0 bytes)")
    return path


def load_asset(path: Union[str, os.PathLike], *, normalize: bool = True, z_up: Optional[bool] = None) -> Asset:
    """Load a glb/gltf/obj/ply/stl/off file into one normalised :class:`Asset` in the Z-up world frame.

    Scene-graph transforms are applied, every mesh part is merged, faces are triangulated (by trimesh),
    vertices are welded per part and normalised the official way (``normalize=False`` keeps the file's
    scale and origin, e.g. to re-voxelise an exported GLB in its O-Voxel's frame).

    ``z_up`` says whether the file is Y-up and is turned into the Z-up world frame with
    ``(x, y, z) → (x, −z, y)`` (:func:`y_up_to_z_up`, Blender's glTF import rotation) before
    normalisation; vertices and shading normals rotate, UVs, colours and materials are unchanged, and face
    windings are kept (a proper rotation). ``None`` (the default) means True for .glb/.gltf, whose
    specification defines +Y as up, and False for OBJ/PLY/STL/OFF, which define no up axis (their axes
    are kept; pass ``z_up=True`` for a file known to be Y-up). ``z_up=False`` keeps any file's own axes.

    Raises :class:`AssetNotFoundError` (a ``FileNotFoundError``) for missing files,
    :class:`AssetLoadError` for unreadable ones, :class:`EmptyMeshError`, :class:`NonFiniteVerticesError`
    or :class:`FaceIndexError` for bad content.
    """
    import trimesh

    from .convert import check_mesh_arrays  # here: the suffix list and frame helpers load without torch and numba

    path = check_asset_file(path)
    suffix = path.suffix.lower()
    if z_up is None:
        z_up = suffix in Y_UP_SUFFIXES
    elif not isinstance(z_up, (bool, np.bool_)):
        raise TypeError(f"z_up must be None, True or False, got {z_up!r}")
    try:
        loaded = _load_trimesh(path, suffix)
    except AssetLoadError:
        raise
    except IndexError as exc:
        raise FaceIndexError(f"{path}: face indices out of range ({exc})") from exc
    except Exception as exc:  # noqa: BLE001 - trimesh raises many types for bad files
        raise AssetLoadError(f"cannot read asset {path}: {type(exc).__name__}: {exc}") from exc

    parts: list[tuple[np.ndarray, np.ndarray, object, np.ndarray, object]] = []
    if isinstance(loaded, trimesh.Scene):
        for node in loaded.graph.nodes_geometry:
            transform, geom_name = loaded.graph[node]
            geom = loaded.geometry.get(geom_name)
            if isinstance(geom, trimesh.Trimesh):
                parts.append((np.asarray(geom.vertices, dtype=np.float64), np.asarray(geom.faces), geom.visual,
                              np.asarray(transform, dtype=np.float64), geom))
    elif isinstance(loaded, trimesh.Trimesh):
        parts.append((np.asarray(loaded.vertices, dtype=np.float64), np.asarray(loaded.faces), loaded.visual,
                      np.eye(4), loaded))
    elif isinstance(loaded, trimesh.PointCloud):
        raise EmptyMeshError(f"{path} has {len(loaded.vertices)} vertices but no faces")
    else:
        raise AssetLoadError(f"{path} contains no triangle mesh (got {type(loaded).__name__})")

    wraps = _gltf_wraps(read_gltf_json(path)) if suffix in (".glb", ".gltf") else {}
    materials: list[Material] = []
    mat_index: dict[int, int] = {}
    all_v, all_f, all_m, all_uv, all_col, all_n = [], [], [], [], [], []
    any_uv = any_col = False
    offset = 0
    for verts, faces, visual, transform, geom in parts:
        if verts.shape[0] == 0 or faces.size == 0:
            continue  # empty parts are skipped, as in the official toolkit
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise AssetLoadError(f"{path}: a part has faces of shape {faces.shape}, expected (F, 3)")
        if faces.min() < 0 or faces.max() >= verts.shape[0]:
            raise FaceIndexError(f"{path}: face indices range over [{faces.min()}, {faces.max()}] but the part "
                                 f"has {verts.shape[0]} vertices")
        if not np.isfinite(verts).all():
            bad = int((~np.isfinite(verts).all(axis=1)).sum())
            raise NonFiniteVerticesError(f"{path}: {bad} vertices have NaN/inf coordinates")
        # trimesh's own homogeneous transform, so positions round exactly as in trimesh scene dumps
        verts = trimesh.transformations.transform_points(verts, transform)
        all_n.append(_corner_normals(geom, transform, faces, verts))
        kind = getattr(visual, "kind", None)
        uv = getattr(visual, "uv", None) if kind == "texture" else None
        mat = getattr(visual, "material", None) if kind == "texture" else None
        if mat is not None and _is_placeholder_material(mat):
            mat = None   # missing MTL: the default material, as the official (Blender) import gives
        if mat is not None:
            key = id(mat)
            if key not in mat_index:
                mat_index[key] = len(materials)
                materials.append(_convert_material(mat, wraps))
            mid = mat_index[key]
        else:
            mid = -1
        corner_uv = np.zeros((faces.shape[0], 3, 2), dtype=np.float32)
        if uv is not None and len(uv) == verts.shape[0]:
            corner_uv = np.asarray(uv, dtype=np.float32)[faces]
            any_uv = True
        corner_col = np.full((faces.shape[0], 3, 4), 255, dtype=np.uint8)
        if kind == "vertex":
            corner_col = np.asarray(visual.vertex_colors, dtype=np.uint8)[faces]
            any_col = True
        elif kind == "face":
            corner_col = np.repeat(np.asarray(visual.face_colors, dtype=np.uint8)[:, None], 3, axis=1)
            any_col = True
        all_v.append(verts)
        all_f.append(faces)
        all_m.append(np.full(faces.shape[0], mid, dtype=np.int64))
        all_uv.append(corner_uv)
        all_col.append(corner_col)
    if not all_f:
        raise EmptyMeshError(f"{path}: no non-empty mesh parts (no vertices or no faces)")
    # far from the origin, the float64 centre comes out before welding rounds positions to float32
    shift = far_offset(np.min([v.min(axis=0) for v in all_v], axis=0), np.max([v.max(axis=0) for v in all_v], axis=0))
    welded, offset = [], 0
    for k, (verts, faces) in enumerate(zip(all_v, all_f)):
        wv, wf = _weld(verts - shift if shift.any() else verts, faces)
        welded.append(wv)
        all_f[k] = wf + offset
        offset += wv.shape[0]
    vertices = np.concatenate(welded)
    faces = np.concatenate(all_f).astype(np.int64)
    check_mesh_arrays(vertices, faces)
    face_material = np.concatenate(all_m)
    if (face_material < 0).any() or not materials:
        # the official default material for faces without one: 0.8 grey, metallic 0, roughness 0.5
        face_material[face_material < 0] = len(materials)
        materials.append(Material(name="default"))
    corner_normals = np.concatenate(all_n)
    if z_up:
        # exact (a permutation and a negation), so normalising afterwards equals rotating the normalised
        # mesh bit for bit; + 0.0 turns the −0.0 of negated zeros into +0.0 so welding keys stay unique
        vertices = y_up_to_z_up(vertices) + np.float32(0.0)
        corner_normals = y_up_to_z_up(corner_normals) + np.float32(0.0)
        shift = y_up_to_z_up(shift) + 0.0
    if normalize:
        normalized, center, scale = normalize_vertices(vertices)
        center = center + shift
    else:
        normalized, center, scale = (vertices + shift).astype(np.float32), np.zeros(3), np.float32(1.0)
    return Asset(
        vertices=normalized,
        faces=faces,
        face_material=face_material,
        materials=materials,
        face_uvs=np.concatenate(all_uv) if any_uv else None,
        face_colors=np.concatenate(all_col) if any_col else None,
        corner_normals=corner_normals,
        converted_from_y_up=bool(z_up),
        center=center,
        scale=float(scale),
        source=str(path),
    )
