"""Mesh files: STL, PLY, OBJ, OFF in and out, refusing meshes no query can be exact on.

STL carries no coordinate frame, so the frame of every written mesh is recorded in the
run manifest (``"frame": "LPS"``, ``"units": "mm"``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh

from ctfix.atomic import atomic_file
from ctfix.bounds import coordinate_refusal, extent_refusal
from ctfix.errors import InputError
from ctfix.mesh.core import Mesh

MESH_SUFFIXES = (".stl", ".ply", ".obj", ".off")


def validate_mesh(mesh: Mesh, source: str | os.PathLike | None = None) -> None:
    """Refuse meshes no query can be exact on.

    Raises
    ------
    InputError
        Empty mesh, faces not (M, 3), indices out of range or negative, non-finite
        vertex coordinates.
    """
    v, f = mesh.vertices, mesh.faces
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError(source, f"mesh has no triangles (faces shape {f.shape})")
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise InputError(source, f"mesh has no vertices (shape {v.shape})")
    if f.min() < 0 or f.max() >= len(v):
        raise InputError(source, f"face indices {f.min()}..{f.max()} outside the {len(v)} vertices")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise InputError(
            source, f"{int(bad.sum())} vertices have non-finite coordinates (first: {np.flatnonzero(bad)[0]})"
        )


def load_mesh(path: str | os.PathLike) -> Mesh:
    """Read an STL, PLY, OBJ or OFF file; duplicate STL vertices are merged.

    Raises
    ------
    InputError
        Missing file, unknown suffix, unreadable content, no triangles, faces indexing
        past the vertices, non-finite coordinates, coordinates or a size no mesh in
        millimetres has (:mod:`ctfix.bounds`).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(path, f"not a mesh file (expected one of {', '.join(MESH_SUFFIXES)})")
    try:
        tm = trimesh.load_mesh(str(path), process=False)
    except Exception as exc:  # trimesh raises many unrelated types for bad files
        raise InputError(path, f"cannot read mesh ({type(exc).__name__}: {exc})") from None
    if isinstance(tm, trimesh.Scene):
        tm = tm.to_mesh() if len(tm.geometry) else None
    if tm is None or not hasattr(tm, "faces") or len(tm.faces) == 0:
        raise InputError(path, "mesh has no triangles")
    # Checked before any processing: trimesh's would drop faces with non-finite vertices
    # without a word, leaving a mesh with holes instead of a refusal.
    validate_mesh(Mesh(np.asarray(tm.vertices), np.asarray(tm.faces)), path)
    if path.suffix.lower() == ".stl":
        tm.process()  # merges the per-face vertex copies STL stores, which topology needs
    mesh = Mesh(np.asarray(tm.vertices), np.asarray(tm.faces))
    validate_mesh(mesh, path)
    refusal = coordinate_refusal(mesh.vertices, "mesh coordinates") or extent_refusal(mesh.vertices)
    if refusal:
        raise InputError(path, refusal)
    return mesh


def save_mesh(mesh: Mesh, path: str | os.PathLike) -> Path:
    """Write a mesh atomically; the suffix (.stl, .ply, .obj, .off) picks the format."""
    path = Path(path)
    with atomic_file(path) as tmp:
        mesh.to_trimesh().export(str(tmp), file_type=path.suffix.lower().lstrip("."))
    return path
