"""Margins inflated by the registration's uncertainty, one value per mesh feature.

A registration with error covariance ``S`` (6x6, rad and mm, about ``c``; see
:mod:`ctfix.register.uncertainty`) moves the true position of a structure's point ``x``
to ``x + J(x) theta``, ``theta ~ N(0, S)``. Every ``theta`` in the ellipsoid
``theta^T S^-1 theta <= k^2`` moves ``x`` along a unit direction ``u`` by at most
``k sigma_u(x)``, ``sigma_u(x) = sqrt(u^T J S J^T u)`` (Cauchy-Schwarz), for every point
and direction at once. With ``k^2`` the chi-square quantile of the confidence at the rank
of ``S`` (:func:`coverage_factor`, ``"simultaneous"``), the true structure lies inside the
margin inflated this way with that probability; the default ``k`` is the per-point normal
quantile, measured to keep the true structures clear at the confidence with about half
the inflation (docs/method.md, section 9).

Per feature, conservative over the whole feature (both bounds are convex in ``x``, so
their largest value over a face or edge is at one of its vertices):

- a face's row keeps the distance along its normal ``n``: ``k max_v sigma_n(x_v)`` over
  its three vertices;
- an edge's or a vertex's row points along ``(p - c) / |p - c|``, any direction:
  ``k max_v sqrt(lambda_max(J S J^T))`` over its vertices.
"""

from __future__ import annotations

import numpy as np

# scipy.special's quantiles, not scipy.stats' (half a second to import in every process).
from scipy.special import chdtri, ndtri

from ctfix.covtree import CovarianceTree
from ctfix.register.uncertainty import displacement_covariance, normal_sigma_mm

# Eigenvalues below this fraction of the largest do not count toward the rank of S.
RANK_RTOL = 1e-12
# The two statistics docs/method.md compares: every point and direction at once, or
# each point alone (one-sided along its normal).
SIMULTANEOUS, PER_POINT = "simultaneous", "per_point"
STATISTICS = (SIMULTANEOUS, PER_POINT)


def error_rank(covariance: np.ndarray) -> int:
    """The number of independent error directions of a 6x6 covariance (3 for a translation-only one)."""
    lam = np.linalg.eigvalsh(np.asarray(covariance, float))
    return int((lam > RANK_RTOL * max(float(lam.max()), 1e-300)).sum()) if lam.max() > 0 else 0


def coverage_factor(confidence: float, rank: int = 6, statistic: str = PER_POINT) -> float:
    """``k`` such that ``margin + k sigma`` holds with probability ``confidence``.

    Parameters
    ----------
    confidence : float
        In (0.5, 1).
    rank : int
        The rank of the registration's covariance (:func:`error_rank`).
    statistic : str
        ``"per_point"`` (the default): the normal quantile, each point on its own;
        ``"simultaneous"``: ``sqrt(chi2_rank quantile)``, every point and direction at once.

    Returns
    -------
    float
    """
    if statistic == PER_POINT:
        return float(ndtri(confidence))
    if statistic != SIMULTANEOUS:
        raise ValueError(f"statistic must be one of {', '.join(STATISTICS)}, not {statistic!r}")
    return float(np.sqrt(chdtri(max(rank, 1), 1.0 - confidence)))


def fallback_covariance(tre_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """An isotropic translation error of 3D RMS ``tre_mm`` (``tre / sqrt(3)`` per axis), no
    rotation: the covariance used when a registration carries none. Returns ``(S, about_mm)``."""
    S = np.zeros((6, 6))
    S[3:, 3:] = np.eye(3) * tre_mm**2 / 3.0
    return S, np.zeros(3)


def vertex_sigmas_mm(tree: CovarianceTree, covariance: np.ndarray, about_mm: np.ndarray) -> tuple:
    """Per vertex of the tree's mesh: ``sigma_n`` along the vertex pseudonormal and the
    largest standard deviation in any direction, ``sqrt(lambda_max(J S J^T))``.

    Returns
    -------
    sigma_n_mm, sigma_max_mm : numpy.ndarray
        (V,) each, mm.
    """
    x = tree.mesh.vertices
    sigma_n = normal_sigma_mm(covariance, about_mm, x, tree.topology.vertex_normals)
    lam = np.linalg.eigvalsh(displacement_covariance(covariance, about_mm, x))[:, -1]
    return sigma_n, np.sqrt(np.maximum(lam, 0.0))


def feature_inflations_mm(tree: CovarianceTree, covariance: np.ndarray, about_mm: np.ndarray, k: float) -> np.ndarray:
    """Each feature's margin inflation, in the tree's global feature order (faces, edges,
    vertices), mm: see the module notes.

    Parameters
    ----------
    tree : CovarianceTree
    covariance, about_mm : numpy.ndarray
        The registration's (6, 6) covariance and its (3,) centre, in the tree's frame.
    k : float
        :func:`coverage_factor`.

    Returns
    -------
    numpy.ndarray
        (n_faces + n_edges + n_vertices,) >= 0.
    """
    return inflations_mm(tree, covariance, about_mm, k)[0]


def inflations_mm(tree: CovarianceTree, covariance: np.ndarray, about_mm: np.ndarray, k: float) -> tuple:
    """:func:`feature_inflations_mm` and each vertex's local ``k sigma_n`` along its
    pseudonormal (what the summaries and the report show), from one pass over the vertices.

    Returns
    -------
    features_mm, vertices_mm : numpy.ndarray
        (n_faces + n_edges + n_vertices,) and (n_vertices,), mm.
    """
    topo, faces, x = tree.topology, tree.mesh.faces, tree.mesh.vertices
    sigma_n, sigma_max = vertex_sigmas_mm(tree, covariance, about_mm)
    n = topo.face_normals
    face = np.max([normal_sigma_mm(covariance, about_mm, x[faces[:, j]], n) for j in range(3)], axis=0)
    # A zero-area face has no normal: bound it in every direction, as an edge.
    degenerate = np.linalg.norm(n, axis=1) == 0.0
    face[degenerate] = sigma_max[faces[degenerate]].max(axis=1)
    edge = sigma_max[topo.edges].max(axis=1)
    return k * np.concatenate([face, edge, sigma_max]), k * sigma_n


def inflation_summary(tree: CovarianceTree, inflation_mm: np.ndarray, local_mm: np.ndarray) -> dict:
    """Least, largest and mean of the local ``k sigma_n`` over a structure's vertices, and the
    largest row inflation (edges and vertices bound every direction), mm."""
    return {
        "least_mm": float(local_mm.min()),
        "largest_mm": float(local_mm.max()),
        "mean_mm": float(local_mm.mean()),
        "largest_row_mm": float(inflation_mm.max()),
        "mean_face_mm": float(inflation_mm[: tree.topology.n_faces].mean()),
    }


__all__ = [
    "PER_POINT",
    "SIMULTANEOUS",
    "STATISTICS",
    "coverage_factor",
    "error_rank",
    "fallback_covariance",
    "feature_inflations_mm",
    "inflation_summary",
    "inflations_mm",
    "vertex_sigmas_mm",
]
