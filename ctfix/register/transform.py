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

# The "covariance" entry of a transform JSON (ctfix.register.uncertainty, docs/formats.md).
ORDER = ("rx", "ry", "rz", "tx", "ty", "tz")
UNITS = ("rad", "mm")
# Symmetry and semidefiniteness are checked to this fraction of the largest entry: JSON
# round trips and float sums leave ~1e-16 relative asymmetry, a hand edit far more.
SYMMETRY_RTOL = 1e-6
PSD_RTOL = 1e-9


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
        Unreadable, not a finite 4x4 matrix, a translation beyond
        :data:`ctfix.bounds.MAX_COORDINATE_MM` (not millimetres), or a ``"covariance"``
        entry that :func:`covariance_refusal` refuses (a file without one loads).
    """
    return _load(path)[0]


def load_covariance(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, str] | None:
    """The checked ``"covariance"`` of a transform JSON: ``(covariance (6, 6), about_mm
    (3,), method)``, or None when the file has none (older files, OpenIGTLink).

    Raises
    ------
    InputError
        As :func:`load_json`.
    """
    record = _load(path)[1]
    if record is None:
        return None
    S = np.asarray(record["matrix"], float)
    return 0.5 * (S + S.T), np.asarray(record["about_mm"], float), record["method"]


def _load(path) -> tuple[np.ndarray, dict | None]:
    try:
        content = json.loads(Path(path).read_text())
        T = np.asarray(content["matrix"], float)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(path, f"not a transform JSON ({exc})") from None
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InputError(path, "transform must be a finite 4x4 matrix")
    refusal = coordinate_refusal(T[:3, 3], "its translation's components")
    if refusal:
        raise InputError(path, refusal)
    record = content.get("covariance") if isinstance(content, dict) else None
    if record is not None:
        refusal = covariance_refusal(record)
        if refusal:
            raise InputError(path, refusal)
    return T, record


def covariance_record(covariance: np.ndarray, about_mm: np.ndarray, method: str) -> dict:
    """The ``"covariance"`` entry of a transform JSON (docs/formats.md)."""
    return {
        "matrix": np.asarray(covariance, float).tolist(),
        "order": list(ORDER),
        "about_mm": np.asarray(about_mm, float).tolist(),
        "units": list(UNITS),
        "method": method,
    }


def covariance_refusal(record) -> str | None:
    """Why a transform JSON's ``"covariance"`` entry is unusable, or None.

    Checks: a table with ``matrix`` (6x6, finite, symmetric to :data:`SYMMETRY_RTOL` of
    its largest entry, eigenvalues >= -:data:`PSD_RTOL` of the largest), ``order`` equal
    to :data:`ORDER`, ``units`` to :data:`UNITS`, ``about_mm`` three finite numbers and
    ``method`` a string.
    """
    if not isinstance(record, dict):
        return "covariance must be a table with matrix, order, about_mm, units and method"
    missing = [k for k in ("matrix", "order", "about_mm", "units", "method") if k not in record]
    if missing:
        return f"covariance lacks {', '.join(missing)}"
    if record["order"] != list(ORDER):
        return f"covariance order must be {list(ORDER)}, not {record['order']!r}"
    if record["units"] != list(UNITS):
        return f"covariance units must be {list(UNITS)}, not {record['units']!r}"
    if not isinstance(record["method"], str):
        return "covariance method must be a string"
    try:
        S = np.asarray(record["matrix"], float)
        c = np.asarray(record["about_mm"], float)
    except (TypeError, ValueError):
        return "covariance matrix and about_mm must be numbers"
    if S.shape != (6, 6):
        return f"covariance matrix must be 6x6, not {'x'.join(map(str, S.shape)) or 'a scalar'}"
    if not np.isfinite(S).all():
        return "covariance matrix has NaN or infinite entries"
    if c.shape != (3,) or not np.isfinite(c).all():
        return "covariance about_mm must be three finite numbers"
    top = float(np.abs(S).max())
    asym = float(np.abs(S - S.T).max())
    if asym > SYMMETRY_RTOL * top:
        return f"covariance matrix is not symmetric (entries differ by {asym:.3g} from their transposes)"
    low = float(np.linalg.eigvalsh(0.5 * (S + S.T)).min())
    if low < -PSD_RTOL * top:
        return f"covariance matrix is not positive semidefinite (eigenvalue {low:.3g})"
    return None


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
