"""Procedural PBR assets for tests and the quickstart, written as GLB files, deterministic by seed.

Every asset is a glTF scene of one or more parts; each part has its own metallic-roughness material.
The generators cover what the O-Voxel pipeline must cope with: closed primitives, open surfaces
(hemispheres, uncapped tubes, single sheets), nested shells (a sphere inside a sphere), thin parts (plates
and rods much thinner than a voxel at low resolution), and compositions of several parts. Materials mix
factors and textures: base colour, metallic-roughness (glTF packing: G = roughness, B = metallic) and
alpha (OPAQUE, MASK with a cutoff, BLEND), with power-of-two textures.

    python -m trellis2.data.synthetic --out data/synthetic --num 16 --seed 0

Asset ``i`` of seed ``s`` depends on ``(s, i)`` only, so ``--num`` can grow without changing earlier
assets, and the same arguments give byte-identical files.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import trimesh
from PIL import Image
from trimesh.visual.material import PBRMaterial
from trimesh.visual.texture import TextureVisuals

__all__ = [
    "ASSET_KINDS",
    "SyntheticAsset",
    "make_asset",
    "write_synthetic_assets",
    "main",
]


# --------------------------------------------------------------------------------------------------
# Parametric surfaces with natural UVs


def _grid_faces(nu: int, nv: int) -> np.ndarray:
    """Two triangles per cell of an (nu+1) x (nv+1) vertex grid (row-major in u then v)."""
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = (i * (nv + 1) + j).reshape(-1)
    b = a + nv + 1
    return np.stack([np.stack([a, b, b + 1], 1), np.stack([a, b + 1, a + 1], 1)], 1).reshape(-1, 3).astype(np.int64)


def _parametric(fn: Callable[[np.ndarray, np.ndarray], np.ndarray], nu: int, nv: int) -> tuple:
    """Sample ``fn(u, v) -> (..., 3)`` on a grid of u, v in [0, 1]; returns vertices, faces, uvs.

    Seam vertices are duplicated (u = 0 and u = 1) so UVs stay continuous, as in real textured assets.
    Degenerate triangles (at poles) are removed.
    """
    u, v = np.meshgrid(np.linspace(0.0, 1.0, nu + 1), np.linspace(0.0, 1.0, nv + 1), indexing="ij")
    verts = fn(u, v).reshape(-1, 3)
    uvs = np.stack([u.reshape(-1), v.reshape(-1)], axis=1)
    faces = _grid_faces(nu, nv)
    tri = verts[faces]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    faces = faces[area2 > 1e-12]
    return verts.astype(np.float64), faces, uvs


def _sphere(radius: float, theta_max: float = math.pi, res: int = 24) -> tuple:
    def fn(u, v):
        phi = 2.0 * math.pi * u
        theta = theta_max * v
        return np.stack(
            [radius * np.sin(theta) * np.cos(phi), radius * np.cos(theta), radius * np.sin(theta) * np.sin(phi)],
            axis=-1,
        )

    return _parametric(fn, 2 * res, max(2, int(res * theta_max / math.pi)))


def _tube(radius: float, height: float, res: int = 24) -> tuple:
    """Open cylinder (no caps) along y."""

    def fn(u, v):
        phi = 2.0 * math.pi * u
        return np.stack([radius * np.cos(phi), height * (v - 0.5), radius * np.sin(phi)], axis=-1)

    return _parametric(fn, 2 * res, 4)


def _torus(major: float, minor: float, res: int = 24) -> tuple:
    def fn(u, v):
        a, b = 2.0 * math.pi * u, 2.0 * math.pi * v
        r = major + minor * np.cos(b)
        return np.stack([r * np.cos(a), minor * np.sin(b), r * np.sin(a)], axis=-1)

    return _parametric(fn, 2 * res, res)


def _sheet(width: float, depth: float, waves: float = 0.0, res: int = 8) -> tuple:
    """A single-sided (open) sheet in the xz plane, optionally wavy."""

    def fn(u, v):
        x, z = width * (u - 0.5), depth * (v - 0.5)
        y = waves * np.sin(2.0 * math.pi * u) * np.cos(math.pi * v)
        return np.stack([x, y, z], axis=-1)

    return _parametric(fn, res, res)


def _box(extents: Sequence[float]) -> tuple:
    """Closed box built from 6 planar faces, each with its own [0,1]^2 UVs (unwelded at the edges)."""
    ex = np.asarray(extents, dtype=np.float64) / 2.0
    verts, faces, uvs = [], [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            a1, a2 = (axis + 1) % 3, (axis + 2) % 3
            quad_uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
            q = np.zeros((4, 3))
            q[:, axis] = sign * ex[axis]
            q[:, a1] = (quad_uv[:, 0] * 2 - 1) * ex[a1]
            q[:, a2] = (quad_uv[:, 1] * 2 - 1) * ex[a2]
            base = len(verts) * 4
            tri = [(0, 1, 2), (0, 2, 3)] if sign > 0 else [(0, 2, 1), (0, 3, 2)]
            faces.extend([(base + i, base + j, base + k) for i, j, k in tri])
            verts.append(q)
            uvs.append(quad_uv)
    return np.concatenate(verts), np.asarray(faces, dtype=np.int64), np.concatenate(uvs)


def _spherical_uv(vertices: np.ndarray) -> np.ndarray:
    c = vertices - vertices.mean(axis=0)
    r = np.linalg.norm(c, axis=1) + 1e-12
    return np.stack([(np.arctan2(c[:, 2], c[:, 0]) / (2 * math.pi)) % 1.0, np.arccos(np.clip(c[:, 1] / r, -1, 1)) / math.pi], 1)


def _from_trimesh(mesh: trimesh.Trimesh) -> tuple:
    v = np.asarray(mesh.vertices, dtype=np.float64)
    return v, np.asarray(mesh.faces, dtype=np.int64), _spherical_uv(v)


# --------------------------------------------------------------------------------------------------
# Procedural textures and materials


def _texture_pattern(rng: np.random.Generator, size: int) -> np.ndarray:
    """A (size, size) float pattern in [0, 1]: checkerboard, stripes or smooth value noise."""
    kind = rng.integers(3)
    y, x = np.mgrid[0:size, 0:size] / size
    if kind == 0:
        n = int(rng.choice([2, 4, 8]))
        return ((np.floor(x * n) + np.floor(y * n)) % 2).astype(np.float64)
    if kind == 1:
        n = int(rng.choice([3, 5, 9]))
        angle = rng.uniform(0, math.pi)
        return 0.5 + 0.5 * np.sin(2 * math.pi * n * (x * math.cos(angle) + y * math.sin(angle)))
    coarse = rng.uniform(0, 1, size=(5, 5))
    img = Image.fromarray((coarse * 255).astype(np.uint8)).resize((size, size), Image.BICUBIC)
    return np.asarray(img, dtype=np.float64) / 255.0


def _rgb_from_pattern(rng: np.random.Generator, pattern: np.ndarray) -> np.ndarray:
    c0, c1 = rng.uniform(0, 1, 3), rng.uniform(0, 1, 3)
    return c0[None, None] * (1 - pattern[..., None]) + c1[None, None] * pattern[..., None]


def _to_image(arr: np.ndarray, mode: str) -> Image.Image:
    return Image.fromarray(np.clip(np.round(arr * 255), 0, 255).astype(np.uint8), mode=mode)


@dataclass
class MaterialSpec:
    """What a generated material contains (recorded in the asset description)."""

    base_color_texture: bool = False
    metallic_roughness_texture: bool = False
    alpha_mode: str = "OPAQUE"
    alpha_texture: bool = False
    base_color_factor: tuple = (1.0, 1.0, 1.0, 1.0)
    metallic_factor: float = 0.0
    roughness_factor: float = 1.0
    alpha_cutoff: float | None = None
    texture_size: int = 0


def _make_material(rng: np.random.Generator, name: str) -> tuple[PBRMaterial, MaterialSpec]:
    spec = MaterialSpec()
    spec.texture_size = int(rng.choice([32, 64, 128]))
    spec.base_color_texture = bool(rng.random() < 0.6)
    spec.metallic_roughness_texture = bool(rng.random() < 0.4)
    spec.alpha_mode = str(rng.choice(["OPAQUE", "OPAQUE", "MASK", "BLEND"]))
    spec.alpha_texture = spec.alpha_mode != "OPAQUE" and spec.base_color_texture and bool(rng.random() < 0.7)
    rgb = rng.uniform(0.05, 1.0, 3)
    alpha = 1.0 if spec.alpha_mode == "OPAQUE" else float(rng.uniform(0.3, 1.0))
    spec.base_color_factor = tuple(float(round(c, 4)) for c in (*rgb, alpha))
    spec.metallic_factor = float(round(rng.choice([0.0, 1.0, rng.uniform()]), 4))
    spec.roughness_factor = float(round(rng.uniform(0.05, 1.0), 4))
    if spec.alpha_mode == "MASK":
        # relative to the factor: a cutoff above it would cut the whole part away (invisible in every view)
        spec.alpha_cutoff = float(round(rng.uniform(0.3, 0.7) * alpha, 4))

    size = spec.texture_size
    base_tex = mr_tex = None
    if spec.base_color_texture:
        rgb_img = _rgb_from_pattern(rng, _texture_pattern(rng, size))
        if spec.alpha_texture:
            a = 0.15 + 0.85 * _texture_pattern(rng, size)
            base_tex = _to_image(np.concatenate([rgb_img, a[..., None]], axis=-1), "RGBA")
        else:
            base_tex = _to_image(rgb_img, "RGB")
        # the texture carries the colour, the factor only tints it
        spec.base_color_factor = (1.0, 1.0, 1.0, spec.base_color_factor[3])
    if spec.metallic_roughness_texture:
        rough = 0.1 + 0.9 * _texture_pattern(rng, size)
        metal = (_texture_pattern(rng, size) > 0.5).astype(np.float64)
        mr_tex = _to_image(np.stack([np.zeros_like(rough), rough, metal], axis=-1), "RGB")
        spec.metallic_factor, spec.roughness_factor = 1.0, 1.0
    material = PBRMaterial(
        name=name,
        baseColorFactor=[int(round(c * 255)) for c in spec.base_color_factor],
        metallicFactor=spec.metallic_factor,
        roughnessFactor=spec.roughness_factor,
        baseColorTexture=base_tex,
        metallicRoughnessTexture=mr_tex,
        alphaMode=spec.alpha_mode,
        alphaCutoff=spec.alpha_cutoff,
        doubleSided=True,
    )
    return material, spec


# --------------------------------------------------------------------------------------------------
# Asset kinds: each returns a list of parts (vertices, faces, uvs) and a short description


def _rot(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return trimesh.transformations.quaternion_matrix(q)[:3, :3]


def _place(part: tuple, rotation: np.ndarray | None = None, offset: Sequence[float] = (0, 0, 0)) -> tuple:
    v, f, uv = part
    if rotation is not None:
        v = v @ rotation.T
    return v + np.asarray(offset, dtype=np.float64), f, uv


def _kind_primitive(rng: np.random.Generator) -> tuple[list, str]:
    choice = int(rng.integers(6))
    if choice == 0:
        part, desc = _sphere(rng.uniform(0.3, 0.5)), "sphere"
    elif choice == 1:
        part, desc = _box(rng.uniform(0.3, 1.0, 3)), "box"
    elif choice == 2:
        part, desc = _torus(0.35, rng.uniform(0.05, 0.15)), "torus"
    elif choice == 3:
        part, desc = _from_trimesh(trimesh.creation.cone(radius=0.3, height=0.8, sections=32)), "cone"
    elif choice == 4:
        part, desc = _from_trimesh(trimesh.creation.capsule(height=0.6, radius=0.2, count=[16, 16])), "capsule"
    else:
        part, desc = _from_trimesh(trimesh.creation.icosphere(subdivisions=2, radius=0.4)), "icosphere"
    return [_place(part, _rot(rng))], f"primitive:{desc}"


def _kind_open_surface(rng: np.random.Generator) -> tuple[list, str]:
    choice = int(rng.integers(3))
    if choice == 0:
        part, desc = _sphere(0.4, theta_max=math.pi / 2), "hemisphere"
    elif choice == 1:
        part, desc = _tube(rng.uniform(0.15, 0.35), rng.uniform(0.4, 0.9)), "tube"
    else:
        part, desc = _sheet(0.9, rng.uniform(0.4, 0.9), waves=rng.uniform(0.0, 0.15)), "sheet"
    return [_place(part, _rot(rng))], f"open:{desc}"


def _kind_nested_shells(rng: np.random.Generator) -> tuple[list, str]:
    outer = rng.uniform(0.4, 0.5)
    inner = outer * rng.uniform(0.4, 0.7)
    return [_sphere(outer), _sphere(inner)], "nested:spheres"


def _kind_thin_parts(rng: np.random.Generator) -> tuple[list, str]:
    thickness = rng.uniform(0.003, 0.02)
    plate = _box((0.9, thickness, 0.6))
    parts = [_place(plate, offset=(0, 0.2, 0))]
    for sx in (-1, 1):
        for sz in (-1, 1):
            rod = _from_trimesh(trimesh.creation.cylinder(radius=thickness, height=0.4, sections=8))
            rot = trimesh.transformations.rotation_matrix(math.pi / 2, [1, 0, 0])[:3, :3]
            parts.append(_place(rod, rot, offset=(0.4 * sx, 0.0, 0.25 * sz)))
    return parts, "thin:table"


def _kind_composition(rng: np.random.Generator) -> tuple[list, str]:
    makers = [_kind_primitive, _kind_open_surface, _kind_thin_parts]
    parts, descs = [], []
    for _ in range(int(rng.integers(2, 4))):
        sub, desc = makers[int(rng.integers(len(makers)))](rng)
        scale = rng.uniform(0.3, 0.6)
        offset = rng.uniform(-0.5, 0.5, 3)
        parts.extend((v * scale + offset, f, uv) for v, f, uv in sub)
        descs.append(desc)
    return parts, "composition:" + "+".join(descs)


ASSET_KINDS: dict[str, Callable[[np.random.Generator], tuple[list, str]]] = {
    "primitive": _kind_primitive,
    "open_surface": _kind_open_surface,
    "nested_shells": _kind_nested_shells,
    "thin_parts": _kind_thin_parts,
    "composition": _kind_composition,
}


# --------------------------------------------------------------------------------------------------


@dataclass
class SyntheticAsset:
    """A generated asset: the GLB bytes and a description of what it contains."""

    name: str
    kind: str
    description: str
    glb: bytes
    num_parts: int
    num_faces: int
    materials: list = field(default_factory=list)

    def info(self) -> dict:
        return {
            "name": self.name,
            "kind": self.kind,
            "description": self.description,
            "num_parts": self.num_parts,
            "num_faces": self.num_faces,
            "sha256": hashlib.sha256(self.glb).hexdigest(),
            "materials": self.materials,
        }


def make_asset(seed: int, index: int, kinds: Sequence[str] | None = None) -> SyntheticAsset:
    """Build asset ``index`` of ``seed`` (deterministic: the same arguments give identical bytes)."""
    kinds = list(kinds) if kinds else list(ASSET_KINDS)
    unknown = [k for k in kinds if k not in ASSET_KINDS]
    if unknown:
        raise ValueError(f"unknown synthetic asset kind(s) {unknown}; known: {sorted(ASSET_KINDS)}")
    rng = np.random.default_rng([int(seed), int(index)])
    kind = kinds[index % len(kinds)]
    parts, description = ASSET_KINDS[kind](rng)

    scene = trimesh.Scene()
    specs = []
    num_faces = 0
    for p, (v, f, uv) in enumerate(parts):
        material, spec = _make_material(rng, name=f"material_{p}")
        mesh = trimesh.Trimesh(
            vertices=v, faces=f, visual=TextureVisuals(uv=uv, material=material), process=False
        )
        scene.add_geometry(mesh, geom_name=f"part_{p}", node_name=f"part_{p}")
        specs.append(spec.__dict__.copy())
        num_faces += len(f)
    glb = scene.export(file_type="glb")
    name = f"synthetic_{int(seed):04d}_{int(index):05d}_{kind}"
    return SyntheticAsset(name, kind, description, glb, len(parts), num_faces, specs)


def write_synthetic_assets(out_dir: str | Path, num: int, seed: int = 0, kinds: Sequence[str] | None = None,
             progress: bool = True) -> list[Path]:
    """Write ``num`` assets as ``out_dir/<name>.glb`` plus ``out_dir/assets.json`` describing them."""
    from tqdm.auto import tqdm

    if num < 0:
        raise ValueError(f"num must be >= 0, got {num}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths, infos = [], []
    for i in tqdm(range(num), desc="synthetic assets", disable=not progress):
        asset = make_asset(seed, i, kinds)
        path = out / f"{asset.name}.glb"
        path.write_bytes(asset.glb)
        paths.append(path)
        infos.append(asset.info())
    (out / "assets.json").write_text(json.dumps({"seed": seed, "assets": infos}, indent=1))
    return paths


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m trellis2.data.synthetic", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="data/synthetic", help="output folder (default: data/synthetic)")
    parser.add_argument("--num", type=int, default=16, help="number of assets")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--kinds", nargs="*", default=None, help=f"subset of {sorted(ASSET_KINDS)}")
    args = parser.parse_args(argv)
    paths = write_synthetic_assets(args.out, args.num, args.seed, args.kinds)
    print(f"wrote {len(paths)} assets to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
