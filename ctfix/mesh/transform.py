"""Rigid transforms of points: 4x4 float64 matrices named ``T_<to>_from_<from>``."""

from __future__ import annotations

import numpy as np


def apply_transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map points through a 4x4 transform.

    Parameters
    ----------
    T : numpy.ndarray
        (4, 4) ``T_b_from_a``.
    points : numpy.ndarray
        (N, 3) or (3,) points in frame a.

    Returns
    -------
    numpy.ndarray
        The points in frame b, same shape.
    """
    return np.asarray(points) @ T[:3, :3].T + T[:3, 3]
