"""Exceptions raised by :mod:`trellis2.ovoxel`.

Each failure mode has its own class so callers (the data pipeline in particular) can record *why* an
asset was skipped. All derive from :class:`OVoxelError`; most also derive from the built-in exception a
caller would naturally catch (``ValueError`` for bad values, ``OSError`` for unreadable files).
"""

from __future__ import annotations

__all__ = [
    "OVoxelError",
    "InvalidOVoxelError",
    "MeshInputError",
    "EmptyMeshError",
    "NonFiniteVerticesError",
    "FaceIndexError",
    "EmptyOVoxelError",
    "AssetLoadError",
    "AssetNotFoundError",
    "UnsupportedFormatError",
    "CorruptAssetError",
    "MissingResourceError",
    "OVoxelFormatError",
    "TruncatedOVoxelFileError",
    "CorruptOVoxelFileError",
    "UnsupportedOVoxelVersionError",
]


class OVoxelError(Exception):
    """Base class of every error raised by the O-Voxel package."""


class InvalidOVoxelError(OVoxelError, ValueError):
    """An :class:`~trellis2.ovoxel.OVoxel` violates its invariants (see ``OVoxel.validate``)."""


class MeshInputError(OVoxelError, ValueError):
    """A mesh given to a conversion function has the wrong shape, dtype or content."""


class EmptyMeshError(MeshInputError):
    """The mesh (or the asset file) has no vertices or no faces."""


class NonFiniteVerticesError(MeshInputError):
    """Some vertex coordinates are NaN or infinite."""


class FaceIndexError(MeshInputError, IndexError):
    """A face refers to a vertex index outside ``[0, num_vertices)``."""


class EmptyOVoxelError(OVoxelError, ValueError):
    """A conversion produced no voxels (degenerate or zero-area geometry)."""


class AssetLoadError(OVoxelError, OSError):
    """An asset file that cannot be used: missing, unreadable or in a format the loader cannot parse; the
    reason is in the message."""


class AssetNotFoundError(AssetLoadError, FileNotFoundError):
    """The asset file does not exist."""


class UnsupportedFormatError(AssetLoadError):
    """The file's format (extension or container version) is not one the loader reads."""


class CorruptAssetError(AssetLoadError):
    """The container is empty, truncated or malformed."""


class MissingResourceError(AssetLoadError):
    """A file the asset references (texture, buffer, material library) does not exist."""


class OVoxelFormatError(OVoxelError, ValueError):
    """An O-Voxel file or byte string cannot be decoded."""


class TruncatedOVoxelFileError(OVoxelFormatError):
    """The data ends before the header or the payload is complete."""


class CorruptOVoxelFileError(OVoxelFormatError):
    """Magic bytes, checksums or internal sizes do not match."""


class UnsupportedOVoxelVersionError(OVoxelFormatError):
    """The file was written by a newer (or unknown) version of the format."""
