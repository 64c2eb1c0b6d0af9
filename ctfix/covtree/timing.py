"""Query timings on a built tree (``ctfix build --time-queries``)."""

from __future__ import annotations

import time

import numpy as np

from ctfix.covtree.tree import CovarianceTree
from ctfix.mesh import Mesh, triangle_normals


def _stats_us(samples_s: list[float]) -> dict:
    us = np.asarray(samples_s) * 1e6
    return {"median": float(np.median(us)), "p99": float(np.percentile(us, 99)), "max": float(us.max())}


def surface_trajectory(mesh: Mesh, n: int, offset_mm: float = 1.0, seed: int = 0) -> np.ndarray:
    """A smooth path that wanders over the surface ``offset_mm`` outside it (a tool tip)."""
    rng = np.random.default_rng(seed)
    start = rng.integers(len(mesh.faces))
    tri = mesh.vertices[mesh.faces]
    normals = triangle_normals(tri)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    centroids = tri.mean(axis=1)
    # Walk from centroid to nearby centroid: the path stays on the surface and moves a
    # fraction of a millimetre per tick, like a tool tip at 1 kHz.
    order = np.argsort(np.linalg.norm(centroids - centroids[start], axis=1))[: max(n // 10, 2)]
    anchors = centroids[order] + offset_mm * normals[order]
    t = np.linspace(0, len(anchors) - 1, n)
    i = np.minimum(t.astype(int), len(anchors) - 2)
    w = (t - i)[:, None]
    return (1 - w) * anchors[i] + w * anchors[i + 1]


def time_queries(tree: CovarianceTree, n_queries: int = 2000) -> dict:
    """Time closest-point and 5 mm feature queries along a path over the surface.

    Returns
    -------
    dict
        ``closest_us`` and ``features_us`` (median, p99, max) and
        ``features_median_count``.
    """
    path = surface_trajectory(tree.mesh, n_queries)
    tree.closest_point(path[0])  # compile outside the timed loop
    tree.features_within(path[0], 5.0)
    closest, feats, counts = [], [], []
    for p in path:
        t = time.perf_counter()
        tree.closest_point(p)
        closest.append(time.perf_counter() - t)
    for p in path[::4]:
        t = time.perf_counter()
        f = tree.features_within(p, 5.0)
        feats.append(time.perf_counter() - t)
        counts.append(len(f))
    return {
        "closest_us": _stats_us(closest),
        "features_us": _stats_us(feats),
        "features_median_count": float(np.median(counts)),
    }
