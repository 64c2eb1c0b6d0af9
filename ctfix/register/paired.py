"""Paired-point registration (Horn / Umeyama), FRE and predicted TRE.

Predicted TRE follows Fitzpatrick, West and Maurer (1998):
``TRE^2(r) = FLE^2 / N * (1 + 1/3 * sum_k d_k^2 / f_k^2)``, with ``d_k`` the target's
distance from the k-th principal axis of the fiducial configuration and ``f_k`` the RMS
distance of the fiducials from that axis. FLE is estimated from FRE by
``FLE^2 = FRE^2 * N / (N - 2)``.
"""

from __future__ import annotations

import numpy as np

from ctfix.errors import InputError
from ctfix.mesh import apply_transform
from ctfix.register.transform import from_rt


def check_fiducials(points: np.ndarray, source=None) -> None:
    """Refuse configurations that cannot fix a rigid transform.

    Raises
    ------
    InputError
        Fewer than 3 points, coincident points, or (near) collinear points.
    """
    points = np.asarray(points, float)
    if len(points) < 3:
        raise InputError(source, f"{len(points)} fiducials: at least 3 are needed")
    d = np.linalg.norm(points[:, None] - points[None], axis=2)
    if (d[np.triu_indices(len(points), 1)] < 1e-3).any():
        raise InputError(source, "two fiducials coincide")
    s = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    if s[1] < 1e-3 * s[0] + 1e-6:
        raise InputError(source, "fiducials are collinear: the rotation about their line is undetermined")


def paired_point(fixed: np.ndarray, moving: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid ``T_fixed_from_moving`` (rotation without reflection).

    Parameters
    ----------
    fixed, moving : numpy.ndarray
        (N, 3) corresponding points.
    weights : numpy.ndarray, optional
        (N,) non-negative weights.
    """
    fixed, moving = np.asarray(fixed, float), np.asarray(moving, float)
    w = np.ones(len(fixed)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    cf, cm = w @ fixed, w @ moving
    H = (moving - cm).T @ ((fixed - cf) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])  # the reflection fix
    R = Vt.T @ D @ U.T
    return from_rt(R, cf - R @ cm)


def fre(fixed: np.ndarray, moving: np.ndarray, T: np.ndarray) -> float:
    """Fiducial registration error: RMS distance after registration, mm."""
    return float(np.sqrt(np.mean(np.sum((apply_transform(T, moving) - fixed) ** 2, axis=1))))


def _axis_distance2(points: np.ndarray, center: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Squared distances of points from the line through ``center`` along unit ``axis``."""
    q = points - center
    return np.sum(q**2, axis=1) - (q @ axis) ** 2


def predicted_tre(fiducials: np.ndarray, targets: np.ndarray, fle_mm: float) -> np.ndarray:
    """Expected TRE (RMS, mm) at each target for a fiducial configuration (same frame)."""
    fiducials, targets = np.asarray(fiducials, float), np.atleast_2d(np.asarray(targets, float))
    n = len(fiducials)
    c = fiducials.mean(axis=0)
    _, _, Vt = np.linalg.svd(fiducials - c)
    ratio = np.zeros(len(targets))
    for axis in Vt:
        f2 = np.mean(_axis_distance2(fiducials, c, axis))
        ratio += _axis_distance2(targets, c, axis) / f2
    return np.sqrt(fle_mm**2 / n * (1.0 + ratio / 3.0))


def fle_from_fre(fre_mm: float, n: int) -> float:
    """Fiducial localisation error estimated from FRE (needs N > 2)."""
    return float(fre_mm * np.sqrt(n / max(n - 2, 1)))
