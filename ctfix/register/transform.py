"""Rigid transforms: 4x4 float64 ``T_<to>_from_<from>``, JSON and ITK ``.tfm`` files.

ITK transform files use the resampling convention (they map fixed-space points to the
moving space) in LPS; 3D Slicer inverts linear ones on load to get its "to parent"
modelling transform. So the ``.tfm`` for ``T_mesh_from_points`` holds its inverse, and
Slicer, applying the loaded transform to the points, places them on the mesh.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ctfix.atomic import atomic_file
from ctfix.bounds import coordinate_refusal
from ctfix.errors import InputError


def rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def rotation_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rodrigues' rotation about a unit axis."""
    a = np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * K + (1 - np.cos(angle_rad)) * K @ K


def from_rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def save_json(T: np.ndarray, path: str | os.PathLike, name: str = "T_mesh_from_points", extra: dict | None = None):
    """Write ``{"name": ..., "matrix": 4x4, "units": "mm", "frame": "LPS"}`` atomically."""
    record = {"name": name, "matrix": np.asarray(T).tolist(), "units": "mm", "frame": "LPS", **(extra or {})}
    with atomic_file(path) as tmp:
        Path(tmp).write_text(json.dumps(record, indent=2) + "\n")


def load_json(path: str | os.PathLike) -> np.ndarray:
    """Read a transform written by :func:`save_json` (or any JSON with a 4x4 ``matrix``).

    Raises
    ------
    InputError
        Unreadable, not a finite 4x4 matrix, or a translation beyond
        :data:`ctfix.bounds.MAX_COORDINATE_MM` (not millimetres).
    """
    try:
        T = np.asarray(json.loads(Path(path).read_text())["matrix"], float)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(path, f"not a transform JSON ({exc})") from None
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InputError(path, "transform must be a finite 4x4 matrix")
    refusal = coordinate_refusal(T[:3, 3], "its translation's components")
    if refusal:
        raise InputError(path, refusal)
    return T


def save_itk_tfm(T_mesh_from_points: np.ndarray, path: str | os.PathLike) -> None:
    """Write ``T_mesh_from_points`` as an ITK affine transform file that 3D Slicer loads."""
    import SimpleITK as sitk

    T_points_from_mesh = np.linalg.inv(np.asarray(T_mesh_from_points, float))
    itk = sitk.AffineTransform(3)
    itk.SetMatrix(T_points_from_mesh[:3, :3].ravel().tolist())
    itk.SetTranslation(T_points_from_mesh[:3, 3].tolist())
    with atomic_file(path) as tmp:
        sitk.WriteTransform(itk, str(tmp))


def load_itk_tfm(path: str | os.PathLike) -> np.ndarray:
    """Read a file written by :func:`save_itk_tfm` back as ``T_mesh_from_points``."""
    import SimpleITK as sitk

    itk = sitk.AffineTransform(sitk.ReadTransform(str(path)))
    T = from_rt(np.asarray(itk.GetMatrix()).reshape(3, 3), np.asarray(itk.GetTranslation()))
    return np.linalg.inv(T)
