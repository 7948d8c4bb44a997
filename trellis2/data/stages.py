"""Per-asset stages of ``prepare``: check → load → convert (per resolution) → voxelise material →
store → render prompt views → meta. Each stage is timed, and any error is re-raised as a
:class:`StageFailure` naming the stage, so the failures file says where and why.

The stages use the O-Voxel package (``load_asset``, ``mesh_to_ovoxel``, ``voxelize_material``,
``to_bytes``) and the renderer (``sphere_cameras``, ``render_textured`` on a ``TexturedMesh`` built from
the same asset, ``sample_point_lights``).

Frame: the project's Z-up world (``docs/architecture.md``). ``load_asset`` turns glTF's Y-up into Z-up
as the official (Blender-based) toolkit does, and keeps the axes of OBJ/PLY/STL/OFF; ``z_up=true`` in the
config turns every file (Blender's OBJ importer turns OBJ files too), ``z_up=false`` keeps file axes.
Views are rendered from the very asset the O-Voxels come from (``textured_mesh_from_asset``), so
O-Voxels, meshes and views always share one frame.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import time
from pathlib import Path
from typing import Any, Iterator, Optional

import numpy as np
import torch

from trellis2.ovoxel.asset import load_asset
from trellis2.ovoxel.convert import check_mesh_arrays, mesh_to_ovoxel
from trellis2.ovoxel.material import voxelize_material
from trellis2.ovoxel.storage import to_bytes
from trellis2.render.camera import sphere_cameras
from trellis2.render.shading import sample_point_lights
from trellis2.render.textured import render_textured, textured_mesh_from_asset

from . import format as fmt
from .checks import MISSING_MATERIAL_LIBRARY, inspect_asset_file, check_voxel_count
from .filters import voxel_count_key

__all__ = [
    "OVoxelSampleBuilder",
    "StageFailure",
    "z_up_argument",
    "has_real_material",
]


class StageFailure(Exception):
    """An asset failed in one stage; carries the stage name and the original error."""

    def __init__(self, stage: str, error: BaseException):
        super().__init__(f"{stage}: {type(error).__name__}: {error}")
        self.stage = stage
        self.error = error


def z_up_argument(mode: Any) -> Optional[bool]:
    """``load_asset``'s ``z_up`` for a config value: ``auto`` → None (the loader's per-format default)."""
    if isinstance(mode, bool) or mode is None:
        return mode
    value = str(mode).lower()
    if value == "auto":
        return None
    if value in ("true", "false"):
        return value == "true"
    raise ValueError(f"z_up must be 'auto', true or false, got {mode!r}")


_DEFAULT_FACTORS = (np.array([0.8, 0.8, 0.8, 1.0]), 0.0, 0.5, "OPAQUE")


def has_real_material(asset) -> bool:
    """True when the asset carries appearance data beyond the default grey material that ``load_asset``
    assigns to faces without one: any texture, non-default factor, alpha mode or vertex colours."""
    if getattr(asset, "face_colors", None) is not None:
        return True
    for m in asset.materials:
        if m.base_color_texture is not None or m.metallic_roughness_texture is not None:
            return True
        if (not np.allclose(m.base_color_factor, _DEFAULT_FACTORS[0]) or m.metallic_factor != _DEFAULT_FACTORS[1]
                or m.roughness_factor != _DEFAULT_FACTORS[2] or m.alpha_mode != _DEFAULT_FACTORS[3]):
            return True
    return False


def material_maps(asset) -> list[str]:
    maps = set()
    for m in asset.materials:
        if m.base_color_texture is not None:
            maps.add("base_color_texture")
            if m.alpha_mode != "OPAQUE" and m.base_color_texture.shape[-1] == 4:
                maps.add("alpha_texture")
        if m.metallic_roughness_texture is not None:
            maps.add("metallic_roughness_texture")
        if m.alpha_mode != "OPAQUE":
            maps.add(f"alpha_{m.alpha_mode.lower()}")
    if getattr(asset, "face_colors", None) is not None:
        maps.add("vertex_colors")
    return sorted(maps)


def _asset_seed(key: str, seed: int) -> int:
    return int.from_bytes(hashlib.sha256(f"{seed}/{key}".encode()).digest()[:8], "little") & ((1 << 63) - 1)


def _material_entry(m) -> dict:
    return {
        "name": m.name,
        "base_color_factor": np.asarray(m.base_color_factor, dtype=np.float32),
        "base_color_texture": m.base_color_texture,
        "metallic_factor": np.float32(m.metallic_factor),
        "roughness_factor": np.float32(m.roughness_factor),
        "metallic_roughness_texture": m.metallic_roughness_texture,
        "alpha_mode": m.alpha_mode,
        "alpha_cutoff": np.float32(m.alpha_cutoff),
        "wrap": ",".join(m.wrap),
    }


class OVoxelSampleBuilder:
    """Callable ``task -> (members, record)`` building one shard sample (see :mod:`trellis2.data.format`)."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.material_resolutions = set(cfg.material_resolutions or cfg.resolutions)

    @contextlib.contextmanager
    def stage(self, name: str, timings: dict) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        except StageFailure:
            raise
        except Exception as exc:  # noqa: BLE001 - every error is recorded against the stage it hit
            raise StageFailure(name, exc) from exc
        finally:
            timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0

    def __call__(self, task) -> tuple[dict, dict]:
        cfg = self.cfg
        timings: dict[str, float] = {}
        members: dict[str, bytes] = {}

        with self.stage("check", timings):
            warnings = inspect_asset_file(task.path)
        with self.stage("load", timings):
            asset = load_asset(task.path, z_up=z_up_argument(cfg.z_up))
            z_up = bool(getattr(asset, "converted_from_y_up", False))
            vertices, faces = np.asarray(asset.vertices), np.asarray(asset.faces)
            check_mesh_arrays(vertices, faces, name=Path(task.path).name)
            if cfg.max_faces is not None and len(faces) > cfg.max_faces:
                raise ValueError(f"{len(faces)} faces exceed max_faces={cfg.max_faces}")
            # an OBJ whose .mtl is missing gets a loader-made grey material: not training data for materials
            dangling_mtl = any(w.startswith(MISSING_MATERIAL_LIBRARY) for w in warnings)
            has_material = bool(cfg.material and has_real_material(asset) and not dangling_mtl)

        voxel_counts: dict[int, int] = {}
        ovoxels = {}
        with self.stage("convert", timings):
            for res in cfg.resolutions:
                ov = mesh_to_ovoxel(vertices, faces, res, boundary_weight=cfg.boundary_weight,
                                    regularization_weight=cfg.regularization_weight)
                check_voxel_count(ov.num_voxels, res, name=Path(task.path).name)
                ovoxels[res] = ov
                voxel_counts[res] = int(ov.num_voxels)

        if has_material:
            with self.stage("material", timings):
                for res in sorted(self.material_resolutions):
                    ovoxels[res].attrs.update(voxelize_material(asset, ovoxels[res]))

        with self.stage("store", timings):
            for res, ov in ovoxels.items():
                members[fmt.ovoxel_field(res)] = to_bytes(ov)
            if cfg.store_mesh:
                members[fmt.MESH] = fmt.encode_mesh(
                    vertices, faces,
                    face_uvs=asset.face_uvs if has_material else None,
                    face_material=asset.face_material if has_material else None,
                    materials=[_material_entry(m) for m in asset.materials] if has_material else None)

        if cfg.num_views > 0:
            with self.stage("render", timings):
                images, views_meta = self.render_views(asset, _asset_seed(task.key, task.seed))
                for i, img in enumerate(images):
                    members[fmt.view_field(i, cfg.view_format)] = fmt.encode_image(img, cfg.view_format)
                members[fmt.VIEWS] = fmt.encode_json(views_meta)

        record = {
            "source": str(task.path),
            "num_vertices": int(len(vertices)),
            "num_faces": int(len(faces)),
            "has_material": has_material,
            "pbr_maps": [] if dangling_mtl else material_maps(asset),
            "num_materials": len(asset.materials),
            "z_up": z_up,
            "score": task.score,
            "num_views": int(cfg.num_views),
            "view_size": int(cfg.view_size) if cfg.num_views else None,
            "warnings": warnings or None,
            **{voxel_count_key(r): n for r, n in voxel_counts.items()},
            **{f"time_{k}": round(v, 6) for k, v in timings.items()},
        }
        meta = dict(record, key=task.key, split=task.split, resolutions=sorted(voxel_counts))
        members[fmt.META] = fmt.encode_json(meta)
        record["timings"] = timings
        return members, record

    # -- rendering ---------------------------------------------------------------------------------
    def render_views(self, asset, seed: int, chunk: int = 4) -> tuple[list, dict]:
        """Shaded RGBA prompt views of the asset (the very mesh and materials of its O-Voxels):
        ``sphere_cameras`` (FoV range of the config, radius from the FoV), 1-3 random point lights per
        view, glTF materials with depth-peeled transparency."""
        cfg = self.cfg
        mesh = textured_mesh_from_asset(asset)
        gen = torch.Generator().manual_seed(seed)
        cams = sphere_cameras(cfg.num_views, gen, fov_deg=tuple(cfg.fov_deg), resolution=cfg.view_size)
        lights = sample_point_lights(cams, gen)
        images = []
        for start in range(0, len(cams), chunk):  # bounded memory at large view sizes
            idx = list(range(start, min(start + chunk, len(cams))))
            sub_lights = type(lights)(lights.positions[idx], lights.colors[idx])
            rgba = render_textured(mesh, cams[idx], lights=sub_lights)["rgba"]
            arr = (rgba.detach().clamp(0, 1) * 255 + 0.5).to(torch.uint8).permute(0, 2, 3, 1).numpy()
            images.extend(np.ascontiguousarray(a) for a in arr)
        views = {
            "convention": "opencv camera (x right, y down, z forward); extrinsics world->camera; "
                          "intrinsics in pixels; world z up",
            "width": int(cams.width),
            "height": int(cams.height),
            "frames": [
                {
                    "extrinsics": cams.extrinsics[i].tolist(),
                    "intrinsics": cams.intrinsics[i].tolist(),
                    "fov_deg": math.degrees(float(cams.fov_x[i])),
                    "radius": float(torch.linalg.norm(cams.position[i])),
                    "near": float(cams.near[i]),
                    "far": float(cams.far[i]),
                    "lights": [{"position": p.tolist(), "color": c.tolist()}
                               for p, c in zip(lights.positions[i], lights.colors[i]) if float(c.abs().sum()) > 0],
                }
                for i in range(len(cams))
            ],
        }
        return images, views
