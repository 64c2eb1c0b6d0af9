"""A coarse stand-in for a structure, for the shaft: fewer triangles, a proven distance.

A shaft lying along a finely meshed sheet (a sigmoid sinus, a dura) is within reach of
thousands of its triangles at once, and an exact query visits every one of them each
tick. A decimated copy of the structure (the *proxy*) has a tenth of them. If every point
of the structure lies within ``h`` of the proxy (the one-sided Hausdorff distance from the
structure to the proxy), then for any point ``x``, ``d(x, structure) >= d(x, proxy) - h``:
take the structure's point ``y`` closest to ``x`` and a proxy point ``c`` within ``h`` of
``y``; ``d(x, proxy) <= |x - c| <= |x - y| + h``. So the shaft kept ``R + h`` off the
proxy is kept ``R`` off the structure: the proxy's rows are sufficient. They cost room:
``d(x, structure) <= d(x, proxy) + h'`` with ``h'`` the proxy's own distance to the
structure (sampled within the tolerance), so the shaft may be held up to ``h + h'``
(about ``2 h``) farther than ``R``. The burr keeps the exact mesh.

``h`` is bounded, not sampled (:func:`distance_bound_mm`): the distance to the proxy is
1-Lipschitz, and every point of a structure's triangle lies within ``e / (m sqrt(3))`` of
a node of that triangle's grid of ``m`` subdivisions per side (``e`` its longest edge: no
point of a triangle is farther from its nearest corner than its circumradius, at most the
longest edge over ``sqrt(3)`` in an acute triangle and half of it in any other), so ``h``
is at most the largest distance at a node plus that.
"""

from __future__ import annotations

import numpy as np

from ctfix.ct.deviation import DistanceField
from ctfix.ct.repair import RepairParams, SurfaceReference, decimate_within
from ctfix.mesh import Mesh

# Reductions tried, the coarsest first; the first that holds the tolerance on samples is
# taken, and then bounded exactly.
PROXY_LEVELS = (0.95, 0.9, 0.75, 0.5)
# The grid's spacing is chosen so that its covering radius is this fraction of the tolerance.
COVER_FRACTION = 0.25
# Nodes a bound may measure in all (a few seconds' work); a mesh of long slivers that would
# need more keeps its own mesh for the shaft.
MAX_NODES = 30_000_000
# Open3D measures in float32 about the mesh centre: 1e-5 mm at 100 mm, with room to spare.
FLOAT32_SLACK_MM = 1e-4
# A proxy whose proven bound passes this many tolerances costs the shaft more room than was
# asked for: the next level is tried (and a stored proxy recording more is not one of these).
MAX_BOUND_FACTOR = 2.0
# Nodes measured per call, to bound the memory of a CT-sized structure's grid.
CHUNK_POINTS = 1 << 20


def _grid(m: int) -> np.ndarray:
    """(K, 3) barycentric weights of a triangle's grid of ``m`` subdivisions per side."""
    i, j = np.meshgrid(np.arange(m + 1), np.arange(m + 1), indexing="ij")
    keep = i + j <= m
    i, j = i[keep], j[keep]
    return np.stack([m - i - j, i, j], axis=1) / m


def _subdivisions(surface: Mesh, cover_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each triangle's corners (T, 3, 3), longest edge (T,) and the subdivisions (T,) its
    grid needs for every point to lie within ``cover_mm`` of a node."""
    tri = surface.vertices[surface.faces]
    longest = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2).max(axis=1)
    m = np.maximum(np.ceil(longest / (np.sqrt(3.0) * cover_mm)), 1.0).astype(np.int64)
    return tri, longest, m


def _node_count(m: np.ndarray) -> float:
    return float(((m + 1) * (m + 2) / 2).sum())


def distance_bound_mm(surface: Mesh, proxy: Mesh, cover_mm: float) -> float:
    """An upper bound on the distance from any point of ``surface`` to ``proxy``.

    Parameters
    ----------
    surface, proxy : Mesh
    cover_mm : float
        Largest distance from a point of ``surface`` to the nearest node measured (> 0):
        each triangle gets as many subdivisions as this needs.

    Returns
    -------
    float
        ``max`` over the nodes of their distance to ``proxy``, plus each one's covering
        radius (module notes), plus :data:`FLOAT32_SLACK_MM`.

    Raises
    ------
    ValueError
        ``cover_mm`` not > 0, or more than :data:`MAX_NODES` nodes needed.
    """
    if not cover_mm > 0.0:
        raise ValueError(f"cover_mm must be > 0, not {cover_mm}")
    tri, longest, m = _subdivisions(surface, cover_mm)
    nodes = _node_count(m)
    if nodes > MAX_NODES:
        raise ValueError(f"a grid {cover_mm:g} mm fine needs {nodes:.3g} nodes (at most {MAX_NODES:.3g})")
    field = DistanceField(proxy)
    bound = 0.0
    for mi in np.unique(m):
        faces = np.flatnonzero(m == mi)
        weights = _grid(int(mi))
        per_chunk = max(1, CHUNK_POINTS // len(weights))
        for s in range(0, len(faces), per_chunk):
            f = faces[s : s + per_chunk]
            nodes = np.einsum("kc,fcd->fkd", weights, tri[f]).reshape(-1, 3)
            d = field.distance(nodes).reshape(len(f), len(weights)).max(axis=1)
            bound = max(bound, float((d + longest[f] / (mi * np.sqrt(3.0))).max()))
    return bound + FLOAT32_SLACK_MM


def shaft_proxy(surface: Mesh, tolerance_mm: float, n_samples: int = 100_000) -> tuple[Mesh, float]:
    """The coarsest decimation of ``surface`` within ``tolerance_mm`` of it, and its bound.

    Parameters
    ----------
    surface : Mesh
        A closed 2-manifold (a fixture's mesh).
    tolerance_mm : float
        Largest sampled deviation accepted, both ways (> 0); the returned bound is
        proven (:func:`distance_bound_mm`, with a grid covering a quarter of it).
    n_samples : int
        Samples per side for choosing the level.

    Returns
    -------
    proxy : Mesh
        A closed 2-manifold without crossing faces (:func:`~ctfix.ct.repair.decimate_within`),
        or ``surface`` itself when no level holds (on samples, then within
        :data:`MAX_BOUND_FACTOR` tolerances by its bound) or the bound would need more than
        :data:`MAX_NODES` nodes.
    bound_mm : float
        Every point of ``surface`` lies within this of ``proxy``, at most
        :data:`MAX_BOUND_FACTOR` tolerances (0 for ``surface`` itself).

    Raises
    ------
    ValueError
        A tolerance that is not a finite number > 0.
    """
    if not (np.isfinite(tolerance_mm) and tolerance_mm > 0.0):
        raise ValueError(f"a shaft proxy's tolerance must be finite and > 0 mm, not {tolerance_mm}")
    cover_mm = COVER_FRACTION * tolerance_mm
    if _node_count(_subdivisions(surface, cover_mm)[2]) > MAX_NODES:
        return surface, 0.0  # slivers too long to bound at this tolerance: no decimation is worth trying
    reference = SurfaceReference(surface, n_samples)
    block = RepairParams().block_faces
    for reduction in PROXY_LEVELS:
        proxy, _ = decimate_within(surface, reduction, reference, block, tolerance_mm)
        if proxy is not None:
            # As a PLY file stores it (ctfix structures writes proxies): the bound is the
            # stored mesh's.
            proxy = Mesh(proxy.vertices.astype(np.float32).astype(np.float64), proxy.faces)
            bound = distance_bound_mm(surface, proxy, cover_mm)
            if bound <= MAX_BOUND_FACTOR * tolerance_mm:
                return proxy, bound
    return surface, 0.0
