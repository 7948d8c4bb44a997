"""Validation and conversion of the triangle meshes every metric takes as input."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from trellis2.ovoxel.convert import check_mesh_arrays
from trellis2.ovoxel.errors import MeshInputError

__all__ = ["TriangleMesh", "as_triangle_mesh", "InvalidMeshError"]


class InvalidMeshError(ValueError):
    """A mesh given to a metric is malformed (shape, dtype, non-finite values, bad indices, no area)."""


@dataclass(frozen=True)
class TriangleMesh:
    """A validated triangle mesh: ``vertices`` (V, 3) float64, ``faces`` (F, 3) int64, all indices valid;
    ``areas`` (F,) the face areas, computed once at validation."""

    vertices: np.ndarray
    faces: np.ndarray
    areas: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    def triangles(self) -> np.ndarray:
        """(F, 3, 3) corner positions."""
        return self.vertices[self.faces]

    def face_areas(self) -> np.ndarray:
        if self.areas is not None:
            return self.areas
        tri = self.triangles()
        return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def as_triangle_mesh(vertices, faces=None, *, name: str = "mesh") -> TriangleMesh:
    """Validate ``(vertices, faces)`` (NumPy, torch or nested lists) or an object with ``.vertices`` and
    ``.faces`` (a trimesh, a :class:`TriangleMesh`) and return a :class:`TriangleMesh`.

    Raises :class:`InvalidMeshError` naming the problem: wrong shapes, non-integer or out-of-range face
    indices, non-finite vertices, no faces, or zero total area (nothing to sample points from).
    """
    if faces is None:
        if isinstance(vertices, TriangleMesh):
            return vertices
        if isinstance(vertices, (tuple, list)) and len(vertices) == 2:
            vertices, faces = vertices
        elif hasattr(vertices, "vertices") and hasattr(vertices, "faces"):
            vertices, faces = vertices.vertices, vertices.faces
        else:
            raise InvalidMeshError(
                f"{name}: expected (vertices, faces) or an object with .vertices/.faces, got {type(vertices).__name__}"
            )
    try:
        v, f = check_mesh_arrays(vertices, faces)
    except MeshInputError as exc:
        raise InvalidMeshError(f"{name}: {exc}") from exc
    mesh = TriangleMesh(np.ascontiguousarray(v), np.ascontiguousarray(f))
    mesh = replace(mesh, areas=mesh.face_areas())
    if not mesh.areas.sum() > 0.0:
        raise InvalidMeshError(f"{name}: all {f.shape[0]} faces are degenerate (zero total area)")
    return mesh
