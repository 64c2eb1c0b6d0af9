"""Independent float64 brute-force oracles over all triangles (plain numpy)."""

from __future__ import annotations

import numpy as np

FACE, EDGE, VERTEX = 0, 1, 2


def _closest_on_segments(p, a, b):
    ab = b - a
    den = np.einsum("ij,ij->i", ab, ab)
    t = np.where(den > 0, np.einsum("ij,ij->i", p - a, ab) / np.where(den > 0, den, 1), 0.0)
    t = np.clip(t, 0.0, 1.0)
    return a + t[:, None] * ab, t


def closest_per_triangle(p, vertices, faces):
    """For each triangle: closest point to p, distance, and the feature (kind, local id).

    Method: project onto the plane and test barycentric coordinates; otherwise the best
    of the three edge segments (a different algorithm from the tree's Voronoi regions).
    """
    p = np.asarray(p, float)
    tri = vertices[faces]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    n2 = np.einsum("ij,ij->i", n, n)
    ok = n2 > 1e-24
    proj = p - (np.einsum("ij,ij->i", p - a, n) / np.where(ok, n2, 1))[:, None] * n
    # Barycentric coordinates of the projection.
    v0, v1, v2 = b - a, c - a, proj - a
    d00, d01, d11 = (np.einsum("ij,ij->i", x, y) for x, y in ((v0, v0), (v0, v1), (v1, v1)))
    d20, d21 = np.einsum("ij,ij->i", v2, v0), np.einsum("ij,ij->i", v2, v1)
    den = np.where(ok, d00 * d11 - d01 * d01, 1)
    # A sliver can pass the area test yet round its Gram determinant to 0: its NaN
    # barycentrics then fail the inside test, and its edges decide, as they should.
    with np.errstate(divide="ignore", invalid="ignore"):
        bv = (d11 * d20 - d01 * d21) / den
        bw = (d00 * d21 - d01 * d20) / den
        bu = 1 - bv - bw
    inside = ok & (bu > 0) & (bv > 0) & (bw > 0)
    best = np.full(len(faces), np.inf)
    point = np.zeros((len(faces), 3))
    kind = np.zeros(len(faces), int)
    local = np.zeros(len(faces), int)  # face: 0; edge k: side k; vertex k
    for k in range(3):
        s, e = tri[:, k], tri[:, (k + 1) % 3]
        q, t = _closest_on_segments(np.broadcast_to(p, s.shape), s, e)
        d = np.linalg.norm(q - p, axis=1)
        better = d < best
        best[better], point[better] = d[better], q[better]
        kind[better] = np.where(t[better] <= 0, VERTEX, np.where(t[better] >= 1, VERTEX, EDGE))
        local[better] = np.where(t[better] <= 0, k, np.where(t[better] >= 1, (k + 1) % 3, k))
    dface = np.linalg.norm(proj - p, axis=1)
    use_face = inside & (dface <= best)
    best[use_face], point[use_face], kind[use_face], local[use_face] = dface[use_face], proj[use_face], FACE, 0
    return point, best, kind, local


def feature_key(faces, edge_index, face, kind, local):
    """(kind, global id) of a triangle's feature: face id, edge id, or vertex id."""
    if kind == FACE:
        return (FACE, int(face))
    if kind == VERTEX:
        return (VERTEX, int(faces[face, local]))
    a, b = sorted((int(faces[face, local]), int(faces[face, (local + 1) % 3])))
    return (EDGE, edge_index[(a, b)])


def edge_index_of(edges):
    return {(int(a), int(b)): i for i, (a, b) in enumerate(edges)}


def winding_number(points, vertices, faces):
    """Generalised winding number (Jacobson et al. 2013): ~1 inside, ~0 outside a closed mesh."""
    out = []
    tri = vertices[faces]
    for p in np.atleast_2d(points):
        a, b, c = tri[:, 0] - p, tri[:, 1] - p, tri[:, 2] - p
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        det = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("ij,ij->i", a, b) * lc
            + np.einsum("ij,ij->i", b, c) * la
            + np.einsum("ij,ij->i", c, a) * lb
        )
        out.append(np.sum(2 * np.arctan2(det, den)) / (4 * np.pi))
    return np.array(out)


def _exact_orient(a, b, c, d) -> int:
    u, w, t = [[y - x for x, y in zip(a, p)] for p in (b, c, d)]
    det = u[0] * (w[1] * t[2] - w[2] * t[1]) + u[1] * (w[2] * t[0] - w[0] * t[2]) + u[2] * (w[0] * t[1] - w[1] * t[0])
    return (det > 0) - (det < 0)


def _exact_pierces(p, q, a, b, c) -> bool:
    if _exact_orient(a, b, c, p) * _exact_orient(a, b, c, q) >= 0:
        return False
    s = [_exact_orient(p, q, a, b), _exact_orient(p, q, b, c), _exact_orient(p, q, c, a)]
    return all(x > 0 for x in s) or all(x < 0 for x in s)


def crossing_pairs(vertices, faces) -> np.ndarray:
    """Every pair of faces where an edge of one passes through the inside of the other,
    in exact rational arithmetic over all pairs (small meshes only)."""
    from fractions import Fraction

    tri = [[[Fraction(float(x)) for x in vertices[k]] for k in face] for face in faces]
    out = []
    for i in range(len(tri)):
        for j in range(i + 1, len(tri)):
            A, B = tri[i], tri[j]
            if any(_exact_pierces(P[r], P[(r + 1) % 3], *Q) for P, Q in ((A, B), (B, A)) for r in range(3)):
                out.append((i, j))
    return np.array(out, np.int64).reshape(-1, 2)
