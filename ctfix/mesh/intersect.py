"""Self-intersections of a triangle mesh: pairs of faces that cross each other.

A crossing breaks the sign of the distance near it (the pseudonormal test assumes the
surface bounds a solid), so the surface stage undoes them, repair refuses decimated
meshes with them and reports the count, and ``ctfix build`` counts them.

Two faces cross when an edge of one passes through the inside of the other: both of the
edge's ends strictly on either side of the face's plane, and the edge's line strictly
inside the face's three sides. Faces that only touch (at a shared vertex or edge, a
vertex on the other face, an edge along an edge) do not cross, so neighbours are tested
like any other pair and a fold between faces sharing a vertex is found. Orientation signs
within Shewchuk's error bound of zero count as zero: a crossing shallower than rounding
is taken for a touch. Coplanar overlaps are not found.

Broad phase: a uniform grid of cells four times the mean triangle extent, each face
listed in every cell its bounding box touches; a pair is tested only in the cell
holding the low corner of the two boxes' overlap, so no pair is tested twice.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Shewchuk's static error bound for orient3d, relative to the sum of the absolute terms.
_ORIENT_BOUND = (7.0 + 56.0 * 2.0**-53) * 2.0**-53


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
def _orient(v, a, b, c, d):
    """Sign of the volume of tetrahedron abcd (vertex ids): 1 when d is above abc
    (counter-clockwise), -1 below, 0 when rounding cannot tell."""
    ux, uy, uz = v[b, 0] - v[a, 0], v[b, 1] - v[a, 1], v[b, 2] - v[a, 2]
    wx, wy, wz = v[c, 0] - v[a, 0], v[c, 1] - v[a, 1], v[c, 2] - v[a, 2]
    tx, ty, tz = v[d, 0] - v[a, 0], v[d, 1] - v[a, 1], v[d, 2] - v[a, 2]
    det = ux * (wy * tz - wz * ty) + uy * (wz * tx - wx * tz) + uz * (wx * ty - wy * tx)
    permanent = (
        abs(ux) * (abs(wy * tz) + abs(wz * ty))
        + abs(uy) * (abs(wz * tx) + abs(wx * tz))
        + abs(uz) * (abs(wx * ty) + abs(wy * tx))
    )
    if abs(det) <= _ORIENT_BOUND * permanent:
        return 0
    return 1 if det > 0.0 else -1


@njit(cache=True)
def _line_inside(v, p, q, a, b, c):
    """Whether the line pq passes strictly inside triangle abc: it turns the same way
    around all three sides."""
    s1 = _orient(v, p, q, a, b)
    s2 = _orient(v, p, q, b, c)
    s3 = _orient(v, p, q, c, a)
    return (s1 > 0 and s2 > 0 and s3 > 0) or (s1 < 0 and s2 < 0 and s3 < 0)


@njit(cache=True)
def _off_one_side(s0, s1, s2):
    """Whether three points' signs put them all on one side of a plane, touching it
    allowed. All zeros do not count: the plane may be a zero-area face's, which has none."""
    return not ((s0 > 0 or s1 > 0 or s2 > 0) and (s0 < 0 or s1 < 0 or s2 < 0)) and (s0 or s1 or s2)


@njit(cache=True)
def _triangles_cross(v, f, i, j):
    """Whether an edge of face i or j passes through the inside of the other.

    An edge can only do so with its ends strictly on both sides of the other's plane, so
    each face must straddle the other's plane: that rejects most pairs, neighbours
    included, after three or six orientation tests (not where a face has zero area).
    """
    a0, a1, a2 = f[i, 0], f[i, 1], f[i, 2]
    b0, b1, b2 = f[j, 0], f[j, 1], f[j, 2]
    sa0, sa1, sa2 = _orient(v, b0, b1, b2, a0), _orient(v, b0, b1, b2, a1), _orient(v, b0, b1, b2, a2)
    if _off_one_side(sa0, sa1, sa2):
        return False
    sb0, sb1, sb2 = _orient(v, a0, a1, a2, b0), _orient(v, a0, a1, a2, b1), _orient(v, a0, a1, a2, b2)
    if _off_one_side(sb0, sb1, sb2):
        return False
    return (
        (sa0 * sa1 < 0 and _line_inside(v, a0, a1, b0, b1, b2))
        or (sa1 * sa2 < 0 and _line_inside(v, a1, a2, b0, b1, b2))
        or (sa2 * sa0 < 0 and _line_inside(v, a2, a0, b0, b1, b2))
        or (sb0 * sb1 < 0 and _line_inside(v, b0, b1, a0, a1, a2))
        or (sb1 * sb2 < 0 and _line_inside(v, b1, b2, a0, a1, a2))
        or (sb2 * sb0 < 0 and _line_inside(v, b2, b0, a0, a1, a2))
    )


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
    out = np.empty((16, 2), np.int64)
    count = 0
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
                if not _triangles_cross(v, f, a, b):
                    continue
                if count == out.shape[0]:
                    grown = np.empty((2 * count, 2), np.int64)
                    grown[:count] = out
                    out = grown
                out[count, 0], out[count, 1] = min(a, b), max(a, b)
                count += 1
        start = stop
    return out[:count].copy()
