"""O-Voxel: the native sparse 3D representation of TRELLIS.2 (flexible dual grid + voxel PBR material).

Public API::

    OVoxel                                       container (coords, dual vertices, flags, weights, attrs, aabb)
    mesh_to_ovoxel(vertices, faces, R, ...)      mesh → O-Voxel (official-compatible flexible dual grid)
    ovoxel_to_mesh(ov, ...)                      O-Voxel → triangle mesh (torch, CPU/CUDA, differentiable)
    load_asset(path, z_up=None) -> Asset         any mesh file → normalised Z-up triangles + PBR materials
    y_up_to_z_up / z_up_to_y_up                  glTF Y-up ⇄ Z-up world frame, (x, y, z) → (x, −z, y) / inverse
    voxelize_material(asset, ov) -> attrs        texture → O-Voxel (uint8 base_color/metallic/roughness/alpha)
    sample_attrs(ov, points)                     O-Voxel → attribute values at points (trilinear)
    ovoxel_to_glb(ov, path, ...)                 textured PBR GLB export
    to_bytes / from_bytes / write_ovoxel / read_ovoxel / read_header     ``.ovx`` storage
"""

import importlib

from . import errors

# Each public name loads its submodule on first use (PEP 562) instead of all of them here: a light
# submodule (the errors, the asset suffix list) must not load torch and numba (data preparation's start-up).
_SUBMODULE_OF = {
    **dict.fromkeys(errors.__all__, "errors"),
    **dict.fromkeys(("OVoxel", "DEFAULT_AABB", "morton_encode", "morton_decode", "linear_keys"), "structure"),
    "mesh_to_ovoxel": "convert",
    **dict.fromkeys(("ovoxel_to_mesh", "quad_indices", "orient_faces"), "mesh"),
    **dict.fromkeys(("Asset", "Material", "load_asset", "normalize_vertices", "y_up_to_z_up", "z_up_to_y_up"), "asset"),
    **dict.fromkeys(("ATTR_LAYOUT", "voxelize_material", "sample_attrs"), "material"),
    **dict.fromkeys(("to_bytes", "from_bytes", "write_ovoxel", "read_ovoxel", "read_header"), "storage"),
    "ovoxel_to_glb": "export",
}

__all__ = list(_SUBMODULE_OF)


def __getattr__(name: str):
    try:
        submodule = _SUBMODULE_OF[name]
    except KeyError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    value = getattr(importlib.import_module(f"{__name__}.{submodule}"), name)
    globals()[name] = value  # what ``from .submodule import name`` would have bound
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
