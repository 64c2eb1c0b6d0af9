"""Independent float64 brute-force oracles over all triangles (plain numpy)."""

from __future__ import annotations

from fractions import Fraction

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
    Computed in the inputs' precision (at least float64): ``np.longdouble`` inputs keep
    the barycentrics of a 1e-6 mm wide sliver good to far below 1e-9 mm, where float64
    loses ~4e-10 mm.
    """
    dtype = np.result_type(np.asarray(p).dtype, vertices.dtype, np.float64)
    p = np.asarray(p, dtype)
    vertices = np.asarray(vertices, dtype)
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
    best = np.full(len(faces), np.inf, dtype)
    point = np.zeros((len(faces), 3), dtype)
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


def _sub(p, q):
    return [x - y for x, y in zip(p, q)]


def _dot(p, q):
    return sum(x * y for x, y in zip(p, q))


def _cross(p, q):
    return [p[1] * q[2] - p[2] * q[1], p[2] * q[0] - p[0] * q[2], p[0] * q[1] - p[1] * q[0]]


def _sign(x) -> int:
    return (x > 0) - (x < 0)


def _exact_orient(a, b, c, d) -> int:
    return _sign(_dot(_sub(d, a), _cross(_sub(b, a), _sub(c, a))))


def _exact_pierces(p, q, a, b, c) -> bool:
    if _exact_orient(a, b, c, p) * _exact_orient(a, b, c, q) >= 0:
        return False
    s = [_exact_orient(p, q, a, b), _exact_orient(p, q, b, c), _exact_orient(p, q, c, a)]
    return all(x > 0 for x in s) or all(x < 0 for x in s)


def _open_interval(tri, normal, origin, den, direction):
    """The open interval of s where ``(origin + s direction) / den`` (integers, den > 0) is
    strictly inside the triangle (all three barycentric coordinates > 0): (lo, hi), None
    for +-infinity."""
    lo = hi = None
    for k in range(3):
        p, q = tri[(k + 1) % 3], tri[(k + 2) % 3]
        # Vertex k's barycentric coordinate (times |n|^2) at x is (p - x) x (q - x) . n,
        # which is p x q . n + (q - p) x x . n: affine in x, so in s (times den > 0).
        edge = _sub(q, p)
        alpha = den * _dot(_cross(p, q), normal) + _dot(_cross(edge, origin), normal)
        beta = _dot(_cross(edge, direction), normal)
        if beta == 0:
            if alpha <= 0:
                return 0, 0  # empty
        elif beta > 0:
            lo = Fraction(-alpha, beta) if lo is None else max(lo, Fraction(-alpha, beta))
        else:
            hi = Fraction(-alpha, beta) if hi is None else min(hi, Fraction(-alpha, beta))
    return lo, hi


def _overlap(i, j) -> bool:
    """Whether open intervals (lo, hi) (None: unbounded) share a point."""
    los = [x for x in (i[0], j[0]) if x is not None]
    his = [x for x in (i[1], j[1]) if x is not None]
    return not los or not his or max(los) < min(his)


def _interiors_meet(A, nA, B, nB) -> bool:
    """Relative interiors of two triangles in crossing planes share a point: both lie on
    the planes' common line, where each triangle's interior is an open interval."""
    d = _cross(nA, nB)
    # A point of the common line, nA.x = nA.a0, nB.x = nB.b0, d.x = 0, by Cramer's rule:
    # x = origin / det with integers.
    rows, rhs = [nA, nB, d], [_dot(nA, A[0]), _dot(nB, B[0]), 0]
    det = _dot(rows[0], _cross(rows[1], rows[2]))  # |d|^2 > 0
    origin = []
    for c in range(3):
        m = [[rhs[r] if k == c else rows[r][k] for k in range(3)] for r in range(3)]
        origin.append(_dot(m[0], _cross(m[1], m[2])))
    return _overlap(_open_interval(A, nA, origin, det, d), _open_interval(B, nB, origin, det, d))


def _edge_meets_interior(p, q, B, nB) -> bool:
    """The open segment pq (in B's plane) meets B's relative interior."""
    lo, hi = _open_interval(B, nB, p, 1, _sub(q, p))
    return _overlap((lo, hi), (0, 1))


def _across_line(x, origin, axis):
    """The component of x - origin across the line (times |axis|^2, to stay integer)."""
    y = _sub(x, origin)
    return _sub([c * _dot(axis, axis) for c in y], [c * _dot(y, axis) for c in axis])


def _in_open_sector(x, p, q, axis) -> bool:
    """x strictly inside the sector swept counter-clockwise (about ``axis``) from p to q;
    all three are vectors perpendicular to the axis."""
    turn = _dot(_cross(p, q), axis)
    if turn > 0:
        return _dot(_cross(p, x), axis) > 0 and _dot(_cross(x, q), axis) > 0
    if turn < 0:  # more than a half turn: outside the closed sector from q to p
        return not (_dot(_cross(q, x), axis) >= 0 and _dot(_cross(x, p), axis) >= 0)
    if _dot(p, q) < 0:  # a half turn
        return _dot(_cross(p, x), axis) > 0
    return False  # p and q in one direction: no sector


def crossing_pairs(vertices, faces, pairs=None) -> np.ndarray:
    """Every pair of crossing faces, in exact rational arithmetic over all pairs (small
    meshes only) or over the candidate ``pairs`` given ((K, 2) face ids).

    Definition, from the geometry: faces A and B in crossing planes cross when (1) their
    relative interiors share a point; or (2) an edge of one lies in the other's plane, its
    open segment meets the other's interior, and a face across that edge (same two vertex
    ids) lies strictly on the other side of that plane; or (3) an edge of each lies on one
    line, the open edges overlap, the edges are not the same vertex-id pair, and faces
    across them make the two pairs of half-planes about the line strictly alternate. A
    zero-area face crosses a face that an edge of it pierces strictly (ends strictly on
    both sides, line strictly inside). Coplanar faces never cross.
    """
    faces = np.asarray(faces)
    # Exact integers: every float times the largest power-of-two denominator among them
    # (the definition does not change under scaling; ints are much faster than Fractions).
    ratios = [[float(x).as_integer_ratio() for x in p] for p in np.asarray(vertices, float)]
    scale = max((d for p in ratios for _, d in p), default=1)
    pts = [[n * (scale // d) for n, d in p] for p in ratios]
    tri = [[pts[k] for k in face] for face in faces]
    normal = [_cross(_sub(t[1], t[0]), _sub(t[2], t[0])) for t in tri]
    across = {}  # vertex-id pair -> [(face, third vertex id)]
    for i, face in enumerate(faces):
        for k in range(3):
            u, w = int(face[k]), int(face[(k + 1) % 3])
            across.setdefault(frozenset((u, w)), []).append((i, int(face[(k + 2) % 3])))

    def edges(i):
        return [(int(faces[i][k]), int(faces[i][(k + 1) % 3]), int(faces[i][(k + 2) % 3])) for k in range(3)]

    def flat_crossing(i, j) -> bool:
        # (2): an edge of face i in face j's plane, inside it, with i's surface going on
        # across it to the other side.
        nB, b0 = normal[j], tri[j][0]
        for u, w, t in edges(i):
            if _dot(nB, _sub(pts[u], b0)) != 0 or _dot(nB, _sub(pts[w], b0)) != 0:
                continue
            if not _edge_meets_interior(pts[u], pts[w], tri[j], nB):
                continue
            side = _sign(_dot(nB, _sub(pts[t], b0)))
            for other, t2 in across[frozenset((u, w))]:
                if other != i and side * _sign(_dot(nB, _sub(pts[t2], b0))) < 0:
                    return True
        return False

    def collinear_crossing(i, j) -> bool:
        # (3): edges on one line, overlapping, fans about it alternating.
        for u, w, a in edges(i):
            axis = _sub(pts[w], pts[u])
            for r, s, b in edges(j):
                if {u, w} == {r, s}:
                    continue
                if any(_cross(axis, _sub(pts[x], pts[u])) != [0, 0, 0] for x in (r, s)):
                    continue
                n2 = _dot(axis, axis)
                t0, t1 = (Fraction(_dot(_sub(pts[x], pts[u]), axis), n2) for x in (r, s))
                if not _overlap((min(t0, t1), max(t0, t1)), (0, 1)):
                    continue
                for i2, a2 in across[frozenset((u, w))]:
                    for j2, b2 in across[frozenset((r, s))]:
                        if i2 == i or j2 == j:
                            continue
                        dirs = [_across_line(pts[x], pts[u], axis) for x in (a, a2, b, b2)]
                        if any(x == [0, 0, 0] for x in dirs):
                            continue
                        p, p2, q, q2 = dirs
                        if (_in_open_sector(q, p, p2, axis) and _in_open_sector(q2, p2, p, axis)) or (
                            _in_open_sector(q2, p, p2, axis) and _in_open_sector(q, p2, p, axis)
                        ):
                            return True
        return False

    def cross(i, j) -> bool:
        A, B = tri[i], tri[j]
        if normal[i] == [0, 0, 0] or normal[j] == [0, 0, 0]:
            return any(_exact_pierces(P[r], P[(r + 1) % 3], *Q) for P, Q in ((A, B), (B, A)) for r in range(3))
        if _cross(normal[i], normal[j]) == [0, 0, 0]:
            return False  # parallel or coplanar
        for P, n, q in ((A, normal[j], B[0]), (B, normal[i], A[0])):
            sides = {_sign(_dot(n, _sub(p, q))) for p in P}
            if sides in ({1}, {-1}):
                return False  # strictly on one side of the other's plane: apart
        return (
            _interiors_meet(A, normal[i], B, normal[j])
            or flat_crossing(i, j)
            or flat_crossing(j, i)
            or collinear_crossing(i, j)
        )

    if pairs is None:
        pairs = [(i, j) for i in range(len(tri)) for j in range(i + 1, len(tri))]
    out = sorted((min(i, j), max(i, j)) for i, j in pairs if cross(int(i), int(j)))
    return np.array(out, np.int64).reshape(-1, 2)


def box_overlapping_pairs(vertices, faces) -> np.ndarray:
    """Every pair of faces whose bounding boxes meet (touching counts), by brute force:
    the candidates to hand :func:`crossing_pairs` for a mesh too big for all pairs."""
    tri = np.asarray(vertices, float)[np.asarray(faces)]
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    out = []
    for i in range(len(tri) - 1):
        meet = np.all((lo[i + 1 :] <= hi[i]) & (lo[i] <= hi[i + 1 :]), axis=1)
        out.extend((i, i + 1 + j) for j in np.flatnonzero(meet))
    return np.array(out, np.int64).reshape(-1, 2)


def _golden_pair(p0, p1, q0, d2, iterations=90):
    """The pair at the golden-section minimum over t in [0, 1] of the distance from
    ``q0 + t d2`` to segment p0p1, row by row (rows of the same length)."""

    def dist(t):
        Q = q0 + t[:, None] * d2
        P, _ = _closest_on_segments(Q, p0, p1)
        return np.linalg.norm(P - Q, axis=1)

    ratio = (np.sqrt(5.0) - 1.0) / 2.0
    lo, hi = np.zeros(len(q0)), np.ones(len(q0))
    for _ in range(iterations):
        x1, x2 = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
        left = dist(x1) <= dist(x2)
        lo, hi = np.where(left, lo, x1), np.where(left, x2, hi)
    t = 0.5 * (lo + hi)
    Q = q0 + t[:, None] * d2
    P, s = _closest_on_segments(Q, p0, p1)
    return P, Q, s, t


def closest_segment_segment(p0, p1, q0, q1):
    """Closest points between segments p0p1 and q0q1, row by row ((K, 3) each).

    Method: the unconstrained least-squares pair ``p0 + s d1 ~ q0 + t d2`` by the
    pseudo-inverse (batched SVD), kept where both parameters lie in [0, 1], against the
    four ends projected onto the other segment. The minimum of the convex distance over
    the unit square is at the unconstrained pair or on the square's boundary, and each
    boundary side is one end against the other segment. For nearly parallel segments
    the least-squares pair loses digits as 1 / sin^2 of their angle (3e-9 mm measured
    at 1e-8 mm apart), so there a golden-section search over ``t`` of the distance from
    ``q0 + t d2`` to the other segment (convex in ``t``; each value a point-segment
    distance, well conditioned) is a candidate too.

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
    # Only nearly parallel rows need the search (sin^2 of the angle below 1e-6: there the
    # least-squares pair may be off by more than 1e-10 of the segments' size); the others
    # repeat the first end's pair.
    cross = np.cross(d1, d2)
    cross2 = np.einsum("ij,ij->i", cross, cross)
    scale2 = np.einsum("ij,ij->i", d1, d1) * np.einsum("ij,ij->i", d2, d2)
    parallel = cross2 <= 1e-6 * scale2
    P, Q, s, t = (np.array(x, float) for x in cands[0])
    if parallel.any():
        P[parallel], Q[parallel], s[parallel], t[parallel] = _golden_pair(
            p0[parallel], p1[parallel], q0[parallel], d2[parallel]
        )
    cands.append((P, Q, s, t))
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
