"""Triangle meshes shared by every wing: the data type, files, topology, sampling, transforms."""

from ctfix.mesh.core import Mesh, face_normals, triangle_normals
from ctfix.mesh.io import MESH_SUFFIXES, load_mesh, save_mesh, validate_mesh
from ctfix.mesh.transform import apply_transform

__all__ = [
    "MESH_SUFFIXES",
    "Mesh",
    "apply_transform",
    "face_normals",
    "load_mesh",
    "save_mesh",
    "triangle_normals",
    "validate_mesh",
]
