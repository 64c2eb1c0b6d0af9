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


def closest_segment_segment(p0, p1, q0, q1):
    """Closest points between segments p0p1 and q0q1, row by row ((K, 3) each).

    Method: the unconstrained least-squares pair ``p0 + s d1 ~ q0 + t d2`` by the
    pseudo-inverse (batched SVD), kept where both parameters lie in [0, 1], against the
    four ends projected onto the other segment. The minimum of the convex distance over
    the unit square is at the unconstrained pair or on the square's boundary, and each
    boundary side is one end against the other segment.

    Returns
    -------
    tuple
        ``(P, Q, s, t, distance)``: points on each segment, their parameters, |P - Q|.
    """
    p0, p1, q0, q1 = (np.asarray(x, float) for x in (p0, p1, q0, q1))
    d1, d2 = p1 - p0, q1 - q0
    cands = []
    for s_fixed, P in ((0.0, p0), (1.0, p1)):
        Q, t = _closest_on_segments(P, q0, q1)
        cands.append((P, Q, np.full(len(P), s_fixed), t))
    for t_fixed, Q in ((0.0, q0), (1.0, q1)):
        P, s = _closest_on_segments(Q, p0, p1)
        cands.append((P, Q, s, np.full(len(Q), t_fixed)))
    st = np.einsum("kij,kj->ki", np.linalg.pinv(np.stack([d1, -d2], axis=2)), q0 - p0)
    inside = np.all((st >= 0) & (st <= 1), axis=1)
    s, t = np.clip(st[:, 0], 0, 1), np.clip(st[:, 1], 0, 1)
    cands.append((p0 + s[:, None] * d1, q0 + t[:, None] * d2, s, t))
    dist = np.stack([np.linalg.norm(P - Q, axis=1) for P, Q, _, _ in cands])
    dist[-1, ~inside] = np.inf
    pick = np.argmin(dist, axis=0)
    rows = np.arange(len(p0))
    P = np.stack([c[0] for c in cands])[pick, rows]
    Q = np.stack([c[1] for c in cands])[pick, rows]
    s = np.stack([c[2] for c in cands])[pick, rows]
    t = np.stack([c[3] for c in cands])[pick, rows]
    return P, Q, s, t, dist[pick, rows]


def segment_triangle_distances(a, b, vertices, faces):
    """Distance from segment ab to each triangle, with a closest pair.

    Method: the smallest of (i) the segment piercing the triangle, from a 3x3 solve of
    ``a + t (b - a) = v0 + u e1 + w e2`` (distance 0), (ii) each end against the
    triangle (:func:`closest_per_triangle`), (iii) each edge against the segment
    (:func:`closest_segment_segment`). A closest pair that pierces nothing has an end
    of the segment or a point of the triangle's boundary, which (ii) and (iii) cover.

    Returns
    -------
    tuple
        ``(on_segment, on_triangle, distance)``, (M, 3), (M, 3), (M,).
    """
    a, b = np.asarray(a, float), np.asarray(b, float)
    tri = vertices[faces]
    m = len(faces)
    cands = []
    for p in (a, b):
        c, d, _, _ = closest_per_triangle(p, vertices, faces)
        cands.append((np.broadcast_to(p, (m, 3)), c, d))
    for k in range(3):
        e0, e1 = tri[:, k], tri[:, (k + 1) % 3]
        P, Q, _, _, d = closest_segment_segment(np.broadcast_to(a, (m, 3)), np.broadcast_to(b, (m, 3)), e0, e1)
        cands.append((P, Q, d))
    v0, ea, eb = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    M = np.stack([np.broadcast_to(b - a, (m, 3)), -ea, -eb], axis=2)
    with np.errstate(divide="ignore", invalid="ignore"):  # singular ones are not solved
        det = np.linalg.det(M)
    scale = np.linalg.norm(b - a) * np.linalg.norm(ea, axis=1) * np.linalg.norm(eb, axis=1)
    solvable = np.abs(det) > 1e-12 * scale
    tuw = np.zeros((m, 3))
    if solvable.any():
        tuw[solvable] = np.linalg.solve(M[solvable], (v0 - a)[solvable][:, :, None])[:, :, 0]
    t, u, w = tuw.T
    pierce = solvable & (t >= 0) & (t <= 1) & (u >= 0) & (w >= 0) & (u + w <= 1)
    P, Q = a + t[:, None] * (b - a), v0 + u[:, None] * ea + w[:, None] * eb
    cands.append((P, Q, np.where(pierce, np.linalg.norm(P - Q, axis=1), np.inf)))
    dist = np.stack([c[2] for c in cands])
    pick = np.argmin(dist, axis=0)
    rows = np.arange(m)
    on_seg = np.stack([c[0] for c in cands])[pick, rows]
    on_tri = np.stack([c[1] for c in cands])[pick, rows]
    return on_seg, on_tri, dist[pick, rows]
