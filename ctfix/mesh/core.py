"""The triangle mesh every stage passes on, in LPS millimetres, and its face normals."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import trimesh


@dataclass
class Mesh:
    """An indexed triangle mesh.

    Attributes
    ----------
    vertices : numpy.ndarray
        float64 (N, 3), LPS mm.
    faces : numpy.ndarray
        int64 (M, 3), counter-clockwise seen from outside (outward normals).
    """

    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self):
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64)

    @property
    def n_faces(self) -> int:
        return int(len(self.faces))

    def to_trimesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def sha256(self) -> str:
        """Hash of the vertex and face arrays (not of a file), stable across formats."""
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.vertices, dtype="<f8").tobytes())
        h.update(np.ascontiguousarray(self.faces, dtype="<i8").tobytes())
        return h.hexdigest()


def triangle_normals(triangles: np.ndarray) -> np.ndarray:
    """(M, 3) ``(b - a) x (c - a)`` of (M, 3, 3) triangles: outward on a consistently
    wound mesh, twice the triangle's area long (not unit)."""
    return np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M, 3) :func:`triangle_normals` of a mesh's faces."""
    return triangle_normals(vertices[faces])
