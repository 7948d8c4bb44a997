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

from . import errors
from .errors import (
    AssetLoadError,
    AssetNotFoundError,
    CorruptAssetError,
    CorruptOVoxelFileError,
    EmptyMeshError,
    EmptyOVoxelError,
    FaceIndexError,
    InvalidOVoxelError,
    MeshInputError,
    MissingResourceError,
    NonFiniteVerticesError,
    OVoxelError,
    OVoxelFormatError,
    TruncatedOVoxelFileError,
    UnsupportedFormatError,
    UnsupportedOVoxelVersionError,
)
from .structure import DEFAULT_AABB, OVoxel, linear_keys, morton_decode, morton_encode
from .convert import mesh_to_ovoxel
from .mesh import orient_faces, ovoxel_to_mesh, quad_indices
from .asset import Asset, Material, load_asset, normalize_vertices, y_up_to_z_up, z_up_to_y_up
from .material import ATTR_LAYOUT, sample_attrs, voxelize_material
from .storage import from_bytes, read_header, read_ovoxel, to_bytes, write_ovoxel
from .export import ovoxel_to_glb

__all__ = [
    "OVoxel",
    "DEFAULT_AABB",
    "mesh_to_ovoxel",
    "ovoxel_to_mesh",
    "quad_indices",
    "orient_faces",
    "morton_encode",
    "morton_decode",
    "linear_keys",
    "Asset",
    "Material",
    "load_asset",
    "normalize_vertices",
    "y_up_to_z_up",
    "z_up_to_y_up",
    "ATTR_LAYOUT",
    "voxelize_material",
    "sample_attrs",
    "ovoxel_to_glb",
    "to_bytes",
    "from_bytes",
    "write_ovoxel",
    "read_ovoxel",
    "read_header",
    *errors.__all__,
]
