"""Mesh smoothing that keeps the enclosed volume: Taubin's lambda/mu steps."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _umbrella_step(vertices, faces, valence, factor, acc):
    acc[:] = 0.0
    for f in range(faces.shape[0]):
        for e in range(3):
            i, j = faces[f, e], faces[f, (e + 1) % 3]
            for c in range(3):
                acc[i, c] += vertices[j, c]
    for i in range(vertices.shape[0]):
        if valence[i] > 0:
            for c in range(3):
                vertices[i, c] += factor * (acc[i, c] / valence[i] - vertices[i, c])


@njit(cache=True)
def _taubin_kernel(vertices, faces, lamb, mu, iterations):
    valence = np.zeros(vertices.shape[0])
    for f in range(faces.shape[0]):
        for e in range(3):
            valence[faces[f, e]] += 1.0
    acc = np.empty_like(vertices)
    for _ in range(iterations):
        _umbrella_step(vertices, faces, valence, lamb, acc)
        _umbrella_step(vertices, faces, valence, mu, acc)


def taubin_smooth(
    vertices: np.ndarray, faces: np.ndarray, iterations: int = 5, lamb: float = 0.5, mu: float = -0.53
) -> np.ndarray:
    """Taubin's lambda/mu smoothing with the uniform (umbrella) Laplacian.

    Each iteration is a shrinking step ``v += lamb L(v)`` and an inflating step
    ``v += mu L(v)`` with ``mu < -lamb``: noise is removed, the enclosed volume is kept.
    The Laplacian averages each vertex's half-edge neighbours, which on a closed mesh are
    its one-ring, each once.

    Parameters
    ----------
    vertices : numpy.ndarray
        (N, 3) float64, any unit.
    faces : numpy.ndarray
        (M, 3) vertex indices of a closed mesh.
    iterations : int
        Lambda/mu pairs.
    lamb, mu : float
        Step factors, ``0 < lamb < -mu``.

    Returns
    -------
    numpy.ndarray
        (N, 3) smoothed vertices (a new array).
    """
    out = np.array(vertices, dtype=np.float64, order="C")
    _taubin_kernel(out, np.ascontiguousarray(faces), float(lamb), float(mu), int(iterations))
    return out
