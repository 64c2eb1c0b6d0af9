"""Self-intersections of a triangle mesh: pairs of faces that cross each other.

A crossing breaks the sign of the distance near it (the pseudonormal test assumes the
surface bounds a solid), so the surface stage undoes them, repair refuses decimated
meshes with them and reports the count, and ``ctfix build`` counts them.

Two faces in different planes cross when, near a point they share, the two surfaces
pass through each other. Pairwise, that is (1) the faces' insides share a point; each
face meets the other's plane in a segment on the planes' common line, and the open
segments overlap. Where the crossing runs along an edge, no two faces' insides meet, and
the faces across the edge (by vertex ids) decide: (2) an edge of one face lies in the
other's plane and its open segment meets the other's inside: they cross when a face
across that edge lies strictly on the other side of that plane (the surface goes
through), not when it stays on the same side (a touch); (3) an edge of each lies on one
line and the open edges overlap: they cross when the faces across them make the two
surfaces' half-planes about that line strictly alternate. So two interpenetrating closed
surfaces always give crossing pairs along their intersection, whatever its path through
vertices and edges (an axis-aligned pair included), while faces that only touch (a
shared vertex or edge, a vertex or edge lying on the other face from one side, edges
along edges without alternating) do not cross. Neighbours are tested like any other
pair, so a fold between faces sharing a vertex is found. A zero-area face crosses a face
that an edge of it passes strictly through. Coplanar overlaps are not found (nor a
crossing made only of faces lying in one plane).

Signs are exact: Shewchuk's error bound decides nearly every orientation in floating
point, and the few it cannot tell (points on or within rounding of a plane, as grid
coordinates and symmetric meshes give) are evaluated exactly with float expansions.

Broad phase: a uniform grid of cells four times the mean triangle extent, each face
listed in every cell its bounding box touches; a pair is tested only in the cell
holding the low corner of the two boxes' overlap, so no pair is tested twice.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Shewchuk's static error bound for orient3d, relative to the sum of the absolute terms.
_ORIENT_BOUND = (7.0 + 56.0 * 2.0**-53) * 2.0**-53
# A component of a computed normal (b - a) x (c - a) above this times the sum of its two
# products' absolute values is nonzero in exact arithmetic too (rounding the differences,
# products and difference errs by under 4 u of that sum plus u of the component, u =
# 2^-53): the face certainly has an area.
_NORMAL_BOUND = 8.0 * 2.0**-53
_SPLITTER = 2.0**27 + 1.0  # Dekker's split of a float64 into two 26-bit halves


def self_intersecting_pairs(vertices: np.ndarray, faces: np.ndarray, among: np.ndarray | None = None) -> np.ndarray:
    """Pairs of faces that cross each other (see the module notes).

    Parameters
    ----------
    vertices : numpy.ndarray
        (N, 3) float, mm (any frame: crossings do not change under affine maps).
    faces : numpy.ndarray
        (M, 3) int vertex indices, valid for ``vertices``.
    among : numpy.ndarray, optional
        (M,) bool: only pairs with at least one of these faces (e.g. the faces a repair
        just moved); only the grid cells they touch are visited.

    Returns
    -------
    numpy.ndarray
        (K, 2) int64 face ids, each row ``(lower, higher)``, rows sorted.
    """
    v = np.ascontiguousarray(vertices, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    if len(f) < 2 or (among is not None and not among.any()):
        return np.zeros((0, 2), np.int64)
    restrict = among is not None
    pairs = _pairs_kernel(v, f, np.ascontiguousarray(among if restrict else np.ones(len(f), np.bool_)), restrict)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


@njit(cache=True, inline="always")
def _two_sum(a, b):
    """a + b as a rounded sum and its exact rounding error (Knuth)."""
    x = a + b
    bv = x - a
    av = x - bv
    return x, (a - av) + (b - bv)


@njit(cache=True, inline="always")
def _two_product(a, b):
    """a * b as a rounded product and its exact rounding error (Dekker's split)."""
    x = a * b
    c = _SPLITTER * a
    ahi = c - (c - a)
    alo = a - ahi
    c = _SPLITTER * b
    bhi = c - (c - b)
    blo = b - bhi
    return x, alo * blo - (((x - ahi * bhi) - alo * bhi) - ahi * blo)


@njit(cache=True, inline="always")
def _grow(e, n, b):
    """Add b to the expansion ``e[:n]`` (non-overlapping, increasing magnitude) in place,
    dropping zero components (Shewchuk's Grow-Expansion); returns the new length."""
    q = b
    m = 0
    for k in range(n):
        q, h = _two_sum(q, e[k])
        if h != 0.0:
            e[m] = h
            m += 1
    if q != 0.0 or m == 0:
        e[m] = q
        m += 1
    return m


# Work array: [0] the fast pass's "cannot tell" flag, [1:] :func:`_orient_exact`'s floats.
_WORK = 1 + 18 + 6 * 8 * 4 + 1


@njit(cache=True, inline="always")
def _dd_mul(ah, al, bh, bl):
    """(ah + al)(bh + bl) as a double-double, to within about 5 u^2 of |a||b|."""
    p, e = _two_product(ah, bh)
    return p, e + (ah * bl + al * bh)


@njit(cache=True)
def _orient_double_double(v, a, b, c, d):
    """The sign of orient(a, b, c, d) from a double-double evaluation when that decides
    it, else 2: the cheap middle stage before the exact expansion.

    Differences are split exactly into rounded value and error, products and minors
    carried as double-doubles. The result is within 256 u^2 (u = 2^-53) of the
    permanent (the error analysis sums to about 30 u^2), which settles nearly every sign
    the static filter could not (points within rounding of a plane after a rotation).
    When no rounding occurred at all (points on a coarse grid) the result is exact,
    zero included: the many exact zeros that planes through grid points give.
    """
    ux, eux = _two_sum(v[b, 0], -v[a, 0])
    uy, euy = _two_sum(v[b, 1], -v[a, 1])
    uz, euz = _two_sum(v[b, 2], -v[a, 2])
    wx, ewx = _two_sum(v[c, 0], -v[a, 0])
    wy, ewy = _two_sum(v[c, 1], -v[a, 1])
    wz, ewz = _two_sum(v[c, 2], -v[a, 2])
    tx, etx = _two_sum(v[d, 0], -v[a, 0])
    ty, ety = _two_sum(v[d, 1], -v[a, 1])
    tz, etz = _two_sum(v[d, 2], -v[a, 2])
    exact = (eux == 0.0 and euy == 0.0 and euz == 0.0 and ewx == 0.0 and ewy == 0.0 and ewz == 0.0) and (
        etx == 0.0 and ety == 0.0 and etz == 0.0
    )
    hi = lo = permanent = 0.0
    for uh, ul, ph, pl, qh, ql, rh, rl, sh, sl in (
        (ux, eux, wy, ewy, tz, etz, wz, ewz, ty, ety),
        (uy, euy, wz, ewz, tx, etx, wx, ewx, tz, etz),
        (uz, euz, wx, ewx, ty, ety, wy, ewy, tx, etx),
    ):
        m1, e1 = _dd_mul(ph, pl, qh, ql)
        m2, e2 = _dd_mul(rh, rl, sh, sl)
        minor, minor_lo = _two_sum(m1, -m2)
        minor_lo += e1 - e2
        term, term_lo = _dd_mul(uh, ul, minor, minor_lo)
        hi, sum_lo = _two_sum(hi, term)
        lo += sum_lo + term_lo
        exact &= e1 == 0.0 and e2 == 0.0 and minor_lo == 0.0 and term_lo == 0.0 and sum_lo == 0.0
        permanent += abs(uh) * (abs(m1) + abs(m2))
    if exact and lo == 0.0:
        return 1 if hi > 0.0 else (-1 if hi < 0.0 else 0)
    value = hi + lo
    if abs(value) > 256.0 * 2.0**-106 * permanent:
        return 1 if value > 0.0 else -1
    return 2


@njit(cache=True)
def _orient_exact(v, a, b, c, d, work):
    """Exact sign of the volume of tetrahedron abcd, for when rounding cannot tell.

    Each difference is split exactly into a rounded value and its error, and the
    determinant's products of three such parts are summed exactly as an expansion, whose
    largest component has the sign of the sum (exact unless products underflow, i.e. for
    coordinates above ~1e-90 in magnitude or zero). Its floats are ``work[1:]``.
    """
    settled = _orient_double_double(v, a, b, c, d)
    if settled != 2:
        return settled
    # scratch[0:18]: (rounded, error) of b - a, c - a, d - a per axis; then the expansion.
    scratch = work[1:]
    for r in range(3):
        for vec, x in enumerate((b, c, d)):
            scratch[6 * vec + 2 * r], scratch[6 * vec + 2 * r + 1] = _two_sum(v[x, r], -v[a, r])
    e = scratch[18:]
    n = 0
    for term in range(6):
        # u . (w x t) = sum over the permutations (i, j, k) of sign * u_i w_j t_k.
        i, j, k = term % 3, (term + 1 + term // 3) % 3, (term + 2 - term // 3) % 3
        sign = 1.0 if term < 3 else -1.0  # the permutation's
        for p in range(2):
            for q in range(2):
                x, y = scratch[2 * i + p], scratch[6 + 2 * j + q]
                if x == 0.0 or y == 0.0:
                    continue
                hi, lo = _two_product(x, y)
                for r in range(2):
                    z = scratch[12 + 2 * k + r]
                    if z == 0.0:
                        continue
                    for part in (hi, lo):
                        prod, err = _two_product(part, z)
                        if err != 0.0:
                            n = _grow(e, n, sign * err)
                        if prod != 0.0:
                            n = _grow(e, n, sign * prod)
    if n == 0 or e[n - 1] == 0.0:
        return 0
    return 1 if e[n - 1] > 0.0 else -1


@njit(cache=True, inline="always")
def _orient(v, a, b, c, d, work, exact):
    """Sign of the volume of tetrahedron abcd (vertex ids): 1 when d is above abc
    (counter-clockwise), -1 below, 0 when the four are coplanar; exact."""
    ux, uy, uz = v[b, 0] - v[a, 0], v[b, 1] - v[a, 1], v[b, 2] - v[a, 2]
    wx, wy, wz = v[c, 0] - v[a, 0], v[c, 1] - v[a, 1], v[c, 2] - v[a, 2]
    tx, ty, tz = v[d, 0] - v[a, 0], v[d, 1] - v[a, 1], v[d, 2] - v[a, 2]
    det = ux * (wy * tz - wz * ty) + uy * (wz * tx - wx * tz) + uz * (wx * ty - wy * tx)
    permanent = (
        abs(ux) * (abs(wy * tz) + abs(wz * ty))
        + abs(uy) * (abs(wz * tx) + abs(wx * tz))
        + abs(uz) * (abs(wx * ty) + abs(wy * tx))
    )
    if abs(det) > _ORIENT_BOUND * permanent:
        return 1 if det > 0.0 else -1
    # A repeated vertex (faces sharing one: the common case) or every product zero: 0.
    if d == a or d == b or d == c or a == b or b == c or c == a or permanent == 0.0:
        return 0
    if exact is None:
        # The fast pass: flag it, the caller redoes the pair with exact=True. (Compiled
        # apart, the fast pass carries none of the exact code, which would slow it.)
        work[0] = 1.0
        return 0
    return _orient_exact(v, a, b, c, d, work)


@njit(cache=True, inline="always")
def _plane(v, a, b, c):
    """Face abc's normal (b - a) x (c - a) and the absolute values of its terms, for
    :func:`_side`."""
    ux, uy, uz = v[b, 0] - v[a, 0], v[b, 1] - v[a, 1], v[b, 2] - v[a, 2]
    wx, wy, wz = v[c, 0] - v[a, 0], v[c, 1] - v[a, 1], v[c, 2] - v[a, 2]
    return (
        uy * wz - uz * wy,
        uz * wx - ux * wz,
        ux * wy - uy * wx,
        abs(uy * wz) + abs(uz * wy),
        abs(uz * wx) + abs(ux * wz),
        abs(ux * wy) + abs(uy * wx),
    )


@njit(cache=True, inline="always")
def _side(v, plane, a, b, c, d, work, exact):
    """:func:`_orient` (a, b, c, d) with abc's :func:`_plane` computed once, for the
    three vertices of a face against another's plane: the same determinant, summed as
    (d - a) . normal, within the same error bound."""
    tx, ty, tz = v[d, 0] - v[a, 0], v[d, 1] - v[a, 1], v[d, 2] - v[a, 2]
    det = tx * plane[0] + ty * plane[1] + tz * plane[2]
    permanent = abs(tx) * plane[3] + abs(ty) * plane[4] + abs(tz) * plane[5]
    if abs(det) > _ORIENT_BOUND * permanent:
        return 1 if det > 0.0 else -1
    return _orient(v, a, b, c, d, work, exact)


@njit(cache=True)
def _line_inside(v, p, q, a, b, c, work, exact):
    """Whether the line pq passes strictly inside triangle abc: it turns the same way
    around all three sides."""
    s1 = _orient(v, p, q, a, b, work, exact)
    s2 = _orient(v, p, q, b, c, work, exact)
    s3 = _orient(v, p, q, c, a, work, exact)
    return (s1 > 0 and s2 > 0 and s3 > 0) or (s1 < 0 and s2 < 0 and s3 < 0)


# How a face meets the other face's plane, from its vertices' signs.
_APART = 0  # strictly on one side, or touching it at one vertex: no segment in the plane
_EDGE = 1  # one edge in the plane, the third vertex off it
_CHORD = 2  # vertices strictly on both sides: a chord through the face's inside
_FLAT = 3  # all three in the plane: coplanar, or one of the two faces has zero area


@njit(cache=True, inline="always")
def _meeting(s0, s1, s2):
    if (s0 > 0 or s1 > 0 or s2 > 0) and (s0 < 0 or s1 < 0 or s2 < 0):
        return _CHORD
    zeros = (s0 == 0) + (s1 == 0) + (s2 == 0)
    if zeros == 3:
        return _FLAT
    return _EDGE if zeros == 2 else _APART


@njit(cache=True, inline="always")
def _end(t, s, k):
    """The end of the segment where a face (vertex ids ``t``) meets the other's plane (its
    vertices' signs ``s``) on the face's side k (from vertex k to k + 1) or at vertex k,
    as the face's two vertices whose line meets the plane there, ordered from the lower
    side to the upper (a vertex in the plane goes with one off it); (-1, -1) for none."""
    k1 = (k + 1) % 3
    if s[k] * s[k1] < 0:
        return (t[k], t[k1]) if s[k] < s[k1] else (t[k1], t[k])
    if s[k] == 0:
        off = k1 if s[k1] != 0 else (k + 2) % 3
        return (t[k], t[off]) if s[off] > 0 else (t[off], t[k])
    return -1, -1


@njit(cache=True)
def _segments_overlap(v, ta, sa, tb, sb, work, exact):
    """Whether the open segments where faces A and B meet each other's plane overlap.

    Both lie on the planes' common line. For an end X of A's (line pq meeting B's plane,
    p below it) and an end Y of B's (line rs meeting A's, r below), orient(p, q, r, s)
    is det(q - p, Y - X, s - r): the sign of Y - X along the line times a factor that
    is the same for all four pairs of ends. The open segments miss each other exactly
    when one lies wholly at or before the other: all four signs >= 0, or all <= 0.
    """
    pos = neg = False
    for x in range(3):
        p, q = _end(ta, sa, x)
        if p < 0:
            continue
        for y in range(3):
            r, s = _end(tb, sb, y)
            if r < 0:
                continue
            o = _orient(v, p, q, r, s, work, exact)
            pos |= o > 0
            neg |= o < 0
            if pos and neg:
                return True
    return False


@njit(cache=True)
def _pair_test(v, f, i, j, work, exact):
    """Whether faces i and j cross (see the module notes), as ``(verdict, ka, kb)``.

    ``verdict`` 1: they cross; 0: they do not; 2: they meet in the open, but along an
    edge of one of them (local edge ``ka`` of i, ``kb`` of j, else -1), so whether the
    surfaces cross there depends on the faces across that edge (:func:`_resolve`).
    A face must meet the other's plane in a segment (most pairs, neighbours included,
    are rejected after three or six orientation tests).
    """
    ta = (f[i, 0], f[i, 1], f[i, 2])
    tb = (f[j, 0], f[j, 1], f[j, 2])
    shared = 0
    for x in ta:
        shared += x == tb[0] or x == tb[1] or x == tb[2]
    if shared >= 2:
        # Neighbours across an edge never cross: one free vertex each, so neither face
        # meets the other's plane off that edge (in the plane: flat, coplanar).
        return 0, -1, -1
    pb = _plane(v, tb[0], tb[1], tb[2])
    sa = (
        _side(v, pb, tb[0], tb[1], tb[2], ta[0], work, exact),
        _side(v, pb, tb[0], tb[1], tb[2], ta[1], work, exact),
        _side(v, pb, tb[0], tb[1], tb[2], ta[2], work, exact),
    )
    ma = _meeting(sa[0], sa[1], sa[2])
    if ma == _APART:
        return 0, -1, -1
    if ma == _FLAT and (
        abs(pb[0]) > _NORMAL_BOUND * pb[3] or abs(pb[1]) > _NORMAL_BOUND * pb[4] or abs(pb[2]) > _NORMAL_BOUND * pb[5]
    ):
        return 0, -1, -1  # i lies in the plane of j, which has an area: coplanar (or i is a point or segment in it)
    ka = -1
    if ma == _EDGE:
        ka = 0 if sa[2] != 0 else (1 if sa[0] != 0 else 2)  # edge (ka, ka + 1) lies in the plane
    pa = _plane(v, ta[0], ta[1], ta[2])
    sb = (
        _side(v, pa, ta[0], ta[1], ta[2], tb[0], work, exact),
        _side(v, pa, ta[0], ta[1], ta[2], tb[1], work, exact),
        _side(v, pa, ta[0], ta[1], ta[2], tb[2], work, exact),
    )
    mb = _meeting(sb[0], sb[1], sb[2])
    if mb == _APART:
        return 0, -1, -1
    if ma == _FLAT or mb == _FLAT:
        # Coplanar faces do not cross. Otherwise one face has zero area (it is a
        # segment, every point is in its "plane") and crosses the other where an edge of
        # it passes strictly through the other's inside.
        if ma == _FLAT and mb == _CHORD:
            for k in range(3):
                p, q = tb[k], tb[(k + 1) % 3]
                if sb[k] * sb[(k + 1) % 3] < 0 and _line_inside(v, p, q, ta[0], ta[1], ta[2], work, exact):
                    return 1, -1, -1
        if mb == _FLAT and ma == _CHORD:
            for k in range(3):
                p, q = ta[k], ta[(k + 1) % 3]
                if sa[k] * sa[(k + 1) % 3] < 0 and _line_inside(v, p, q, tb[0], tb[1], tb[2], work, exact):
                    return 1, -1, -1
        return 0, -1, -1
    kb = -1
    if mb == _EDGE:
        kb = 0 if sb[2] != 0 else (1 if sb[0] != 0 else 2)
    if not _segments_overlap(v, ta, sa, tb, sb, work, exact):
        return 0, -1, -1
    if ka < 0 and kb < 0:
        return 1, -1, -1  # the two faces' insides share a stretch of the line
    return 2, ka, kb


@njit(cache=True)
def _wedge_side(v, u, w, a, a2, turn, x, work):
    """Where point x is about line uw against the wedge (less than a half turn) between
    the half-planes through a and a2: 1 strictly inside, -1 strictly outside, 0 on one
    of the two. ``turn`` is orient(u, w, a, a2), nonzero."""
    inside_a = _orient(v, u, w, a, x, work, True) * turn  # x on a2's side of a's plane
    inside_a2 = -_orient(v, u, w, a2, x, work, True) * turn  # x on a's side of a2's plane
    if inside_a > 0 and inside_a2 > 0:
        return 1
    if inside_a < 0 or inside_a2 < 0:
        return -1
    return 0


@njit(cache=True)
def _alternate(v, u, w, a, a2, b, b2, work):
    """Whether the half-planes about line uw through b and b2 lie strictly on either side
    of the surface made of the half-planes through a and a2 (b is off a's plane)."""
    turn = _orient(v, u, w, a, a2, work, True)
    if turn != 0:
        return _wedge_side(v, u, w, a, a2, turn, b, work) * _wedge_side(v, u, w, a, a2, turn, b2, work) < 0
    # a2 in a's plane: either across the line (a flat surface, its sides are the plane's)
    # or folded back onto a's half-plane, or on the line (zero area): no sides.
    side = _orient(v, u, w, a, b, work, True)
    if side * _orient(v, u, w, a2, b, work, True) >= 0:
        return False
    return side * _orient(v, u, w, a, b2, work, True) < 0


@njit(cache=True)
def _across(f, keys, order, u, w, n_vertices, face):
    """Faces other than ``face`` with an edge between vertices u and w, and their third
    vertices, from the edges' sorted keys."""
    key = min(u, w) * n_vertices + max(u, w)
    at = np.searchsorted(keys, key)
    n = 0
    while at + n < keys.shape[0] and keys[at + n] == key:
        n += 1
    others = np.empty((n, 2), np.int64)
    m = 0
    for e in range(at, at + n):
        g, k = order[e] // 3, order[e] % 3
        if g != face:
            others[m, 0], others[m, 1] = g, f[g, (k + 2) % 3]
            m += 1
    return others[:m]


@njit(cache=True)
def _resolve(v, f, keys, order, i, j, ka, kb, work):
    """Whether faces i and j, meeting along an edge of one (or each) of them, cross: the
    faces across that edge go on to the other side of the other face's plane, or (an
    edge of each on one line) the two surfaces' half-planes about it alternate."""
    nv = v.shape[0]
    if kb < 0 or ka < 0:
        if kb >= 0:
            i, j, ka = j, i, kb
        u, w, t = f[i, ka], f[i, (ka + 1) % 3], f[i, (ka + 2) % 3]
        b0, b1, b2 = f[j, 0], f[j, 1], f[j, 2]
        side = _orient(v, b0, b1, b2, t, work, True)
        others = _across(f, keys, order, u, w, nv, i)
        for o in range(others.shape[0]):
            if side * _orient(v, b0, b1, b2, others[o, 1], work, True) < 0:
                return True
        return False
    u, w, a = f[i, ka], f[i, (ka + 1) % 3], f[i, (ka + 2) % 3]
    r, s, b = f[j, kb], f[j, (kb + 1) % 3], f[j, (kb + 2) % 3]
    across_a = _across(f, keys, order, u, w, nv, i)
    across_b = _across(f, keys, order, r, s, nv, j)
    for x in range(across_a.shape[0]):
        for y in range(across_b.shape[0]):
            if _alternate(v, u, w, a, across_a[x, 1], b, across_b[y, 1], work):
                return True
    return False


@njit(cache=True, inline="always")
def _cell(x, origin, h):
    return int((x - origin) / h)


@njit(cache=True, inline="always")
def _face_cells(lo, hi, t, origin, h, dims, out):
    """Keys of the grid cells face t's box touches, into ``out`` (grown as needed)."""
    n = 0
    for i in range(_cell(lo[t, 0], origin[0], h), _cell(hi[t, 0], origin[0], h) + 1):
        for j in range(_cell(lo[t, 1], origin[1], h), _cell(hi[t, 1], origin[1], h) + 1):
            for k in range(_cell(lo[t, 2], origin[2], h), _cell(hi[t, 2], origin[2], h) + 1):
                if n == out.shape[0]:
                    grown = np.empty(2 * n, np.int64)
                    grown[:n] = out
                    out = grown
                out[n] = (i * dims[1] + j) * dims[2] + k
                n += 1
    return out, n


@njit(cache=True)
def _pairs_kernel(v, f, among, restrict):
    m = f.shape[0]
    lo = np.empty((m, 3))
    hi = np.empty((m, 3))
    extent = 0.0
    for t in range(m):
        for r in range(3):
            x0, x1, x2 = v[f[t, 0], r], v[f[t, 1], r], v[f[t, 2], r]
            lo[t, r] = min(x0, min(x1, x2))
            hi[t, r] = max(x0, max(x1, x2))
            extent += hi[t, r] - lo[t, r]
    origin = np.empty(3)
    dims = np.empty(3, np.int64)
    for r in range(3):
        origin[r] = lo[:, r].min()
    # Cells four times the mean box extent: a face touches about two cells (memory), a cell
    # holds a few dozen faces (the pair tests reject most at once).
    h = max(4.0 * extent / (3 * m), 1e-9)
    # At most 2^20 cells a side, so cell keys fit in int64 (a wrapped key would send a
    # pair to a cell it is never tested in) even for a few small faces far apart.
    for r in range(3):
        h = max(h, (hi[:, r].max() - origin[r]) / 2.0**20)
    for r in range(3):
        dims[r] = _cell(hi[:, r].max(), origin[r], h) + 1
    cells = np.empty(64, np.int64)
    # With ``restrict``, only the cells the chosen faces touch (sorted, for lookups).
    wanted = np.empty(0, np.int64)
    if restrict:
        n_wanted = 0
        for t in range(m):
            if among[t]:
                cells, n = _face_cells(lo, hi, t, origin, h, dims, cells)
                n_wanted += n
        wanted = np.empty(n_wanted, np.int64)
        n_wanted = 0
        for t in range(m):
            if among[t]:
                cells, n = _face_cells(lo, hi, t, origin, h, dims, cells)
                wanted[n_wanted : n_wanted + n] = cells[:n]
                n_wanted += n
        wanted = np.unique(wanted)
    # (cell key, face) entries, counted then filled, then sorted by key.
    keys = np.empty(0, np.int64)
    owner = np.empty(0, np.int32)
    for fill in range(2):
        e = 0
        for t in range(m):
            cells, n = _face_cells(lo, hi, t, origin, h, dims, cells)
            for c in range(n):
                key = cells[c]
                if restrict:
                    at = np.searchsorted(wanted, key)
                    if at == wanted.shape[0] or wanted[at] != key:
                        continue
                if fill:
                    keys[e] = key
                    owner[e] = t
                e += 1
        if not fill:
            keys = np.empty(e, np.int64)
            owner = np.empty(e, np.int32)
    n_entries = keys.shape[0]
    order = np.argsort(keys)
    # Rows (face, face, local edge of the first, of the second): -1s for a decided crossing.
    out = np.empty((16, 4), np.int64)
    work = np.zeros(_WORK)
    count = 0
    n_open = 0
    start = 0
    while start < n_entries:
        key = keys[order[start]]
        stop = start + 1
        while stop < n_entries and keys[order[stop]] == key:
            stop += 1
        ci = key // (dims[1] * dims[2])
        cj = (key // dims[2]) % dims[1]
        ck = key % dims[2]
        for u in range(start, stop):
            a = owner[order[u]]
            for w in range(start, u):
                b = owner[order[w]]
                if not (among[a] or among[b]):
                    continue
                overlap = True
                for r in range(3):
                    if lo[a, r] > hi[b, r] or lo[b, r] > hi[a, r]:
                        overlap = False
                if not overlap:
                    continue
                # Test the pair only in the cell of its boxes' overlap's low corner.
                if (
                    _cell(max(lo[a, 0], lo[b, 0]), origin[0], h) != ci
                    or _cell(max(lo[a, 1], lo[b, 1]), origin[1], h) != cj
                    or _cell(max(lo[a, 2], lo[b, 2]), origin[2], h) != ck
                ):
                    continue
                work[0] = 0.0
                verdict, ka, kb = _pair_test(v, f, a, b, work, None)
                if work[0] != 0.0:  # rounding could not tell a sign
                    verdict, ka, kb = _pair_test(v, f, a, b, work, True)
                if verdict == 0:
                    continue
                if count == out.shape[0]:
                    grown = np.empty((2 * count, 4), np.int64)
                    grown[:count] = out
                    out = grown
                out[count, 0], out[count, 1], out[count, 2], out[count, 3] = a, b, ka, kb
                if verdict == 2:
                    n_open += 1
                count += 1
        start = stop
    if n_open:
        # Pairs meeting along an edge: the faces across it decide. Edges keyed by their
        # vertex ids, sorted, built only now (they are rare).
        nv = v.shape[0]
        edge_keys = np.empty(3 * m, np.int64)
        for t in range(m):
            for k in range(3):
                u, w = f[t, k], f[t, (k + 1) % 3]
                edge_keys[3 * t + k] = min(u, w) * nv + max(u, w)
        order = np.argsort(edge_keys)
        edge_keys = edge_keys[order]
        kept = 0
        for c in range(count):
            if (
                out[c, 2] < 0
                and out[c, 3] < 0
                or _resolve(v, f, edge_keys, order, out[c, 0], out[c, 1], out[c, 2], out[c, 3], work)
            ):
                out[kept] = out[c]
                kept += 1
        count = kept
    pairs = np.empty((count, 2), np.int64)
    for c in range(count):
        pairs[c, 0], pairs[c, 1] = min(out[c, 0], out[c, 1]), max(out[c, 0], out[c, 1])
    return pairs
