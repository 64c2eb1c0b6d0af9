"""Mesh features near a segment (numba, float64): the tool's shaft against a surface.

A drill's shaft is a capsule around a segment; its constraint rows need, for every
triangle near the segment, the feature (face interior, edge or vertex) that holds the
triangle's closest point to the segment, with both closest points. The query is the
segment counterpart of :func:`ctfix.covtree.query.features_kernel`, with the same
semantics: a feature found through several triangles is reported once, and a degenerate
segment (``a == b``) gives the features within the radius of that point.

Rows of ``out_f`` (see :func:`segment_outputs`), columns:

====== ==========================================================================
0-2    closest point ``c`` on the feature, mm
3      distance ``|s - c|``, mm
4-6    constraint normal: the face normal for a face interior, else
       ``(s - c) / |s - c|``, or the feature's pseudonormal when ``s`` touches it
7-9    closest point ``s`` on the segment, mm
10     its parameter ``t`` in [0, 1]: ``s = a + t (b - a)``
====== ==========================================================================

Rows of ``out_i``: global feature id, kind (``FEATURE_FACE``, ``FEATURE_EDGE``,
``FEATURE_VERTEX``), id within its kind, the face whose triangle found it (the layout
of :func:`features_kernel`'s ``out_i``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from ctfix.covtree.geometry import (
    REGION_E01,
    REGION_FACE,
    REGION_V0,
    RUN,
    RUN_ROWS,
    _segment,
    closest_on_triangle,
    closest_on_triangles,
)
from ctfix.covtree.query import ON_SURFACE_MM, SCAN_SLOTS
from ctfix.covtree.topology import DEGENERATE_AREA2

# Columns of the kernel's float output rows (see the module notes).
SEGMENT_COLUMNS = 11
COL_POINT, COL_DISTANCE, COL_NORMAL, COL_SEGMENT_POINT, COL_T = 0, 3, 4, 7, 10


@dataclass
class SegmentFeatures:
    """Features near a segment ab, one row per feature (each reported once).

    Attributes
    ----------
    kind : numpy.ndarray
        (K,) ``FEATURE_FACE``, ``FEATURE_EDGE`` or ``FEATURE_VERTEX``.
    feature_id : numpy.ndarray
        (K,) face, edge or vertex id within its kind.
    face : numpy.ndarray
        (K,) a face that holds the feature (the one whose closest point found it).
    point : numpy.ndarray
        (K, 3) closest point ``c`` of the feature to the segment, mm.
    distance : numpy.ndarray
        (K,) ``|s - c|``, mm.
    normal : numpy.ndarray
        (K, 3) constraint normal: the (outward) face normal for a face interior,
        ``(s - c) / |s - c|`` for an edge or vertex, or its pseudonormal when the segment
        touches it; zero only for a feature all of whose faces have zero area.
    segment_point : numpy.ndarray
        (K, 3) closest point ``s`` on the segment, mm. Where the closest points are not
        unique (the segment parallel to a face or an edge) this is one of them.
    t : numpy.ndarray
        (K,) parameter of ``s``: ``s = a + t (b - a)``, in [0, 1].
    """

    kind: np.ndarray
    feature_id: np.ndarray
    face: np.ndarray
    point: np.ndarray
    distance: np.ndarray
    normal: np.ndarray
    segment_point: np.ndarray
    t: np.ndarray

    def __len__(self) -> int:
        return len(self.kind)

    @classmethod
    def from_rows(cls, out_f: np.ndarray, out_i: np.ndarray, n: int) -> "SegmentFeatures":
        """Views of the first ``n`` rows of :func:`segment_features_kernel`'s outputs."""
        return cls(
            kind=out_i[:n, 1],
            feature_id=out_i[:n, 2],
            face=out_i[:n, 3],
            point=out_f[:n, COL_POINT : COL_POINT + 3],
            distance=out_f[:n, COL_DISTANCE],
            normal=out_f[:n, COL_NORMAL : COL_NORMAL + 3],
            segment_point=out_f[:n, COL_SEGMENT_POINT : COL_SEGMENT_POINT + 3],
            t=out_f[:n, COL_T],
        )


def segment_outputs(capacity: int) -> tuple:
    """Output buffers for :func:`segment_features_kernel`: ``(out_f, out_i)``.

    ``out_f`` is (capacity, :data:`SEGMENT_COLUMNS`) float64, ``out_i`` (capacity, 4) int64.
    """
    return np.empty((capacity, SEGMENT_COLUMNS)), np.empty((capacity, 4), np.int64)


def segment_workspace() -> np.ndarray:
    """Scratch for :func:`segment_features_kernel`: both ends' point tests of a run."""
    return np.empty((2, RUN_ROWS * RUN))


@njit(cache=True, inline="always")
def _onto_face(px, py, pz, cx, cy, cz, region, t, s):
    """``c`` again as the projection of p onto the plane when it is a face interior.

    Ericson's barycentrics lose digits on slivers (9e-7 mm measured for a point on a
    1 mm long, 1.4e-6 mm wide one); the projection along the face normal does not.
    """
    if region == REGION_FACE:
        v0x, v0y, v0z = t[0, s], t[1, s], t[2, s]
        e1x, e1y, e1z = t[3, s] - v0x, t[4, s] - v0y, t[5, s] - v0z
        e2x, e2y, e2z = t[6, s] - v0x, t[7, s] - v0y, t[8, s] - v0z
        nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
        h = ((px - v0x) * nx + (py - v0y) * ny + (pz - v0z) * nz) / (nx * nx + ny * ny + nz * nz)
        cx, cy, cz = px - h * nx, py - h * ny, pz - h * nz
    return cx, cy, cz, (px - cx) ** 2 + (py - cy) ** 2 + (pz - cz) ** 2


@njit(cache=True)
def closest_segment_triangle(ax, ay, az, bx, by, bz, t, s):
    """Closest points between segment ab and triangle ``t[:, s]``, exact in float64.

    The scalar form of what :func:`segment_features_kernel` computes per triangle (there
    the ends' tests are the branch-free run tests of the point query); see
    :func:`_segment_pair`.

    Returns
    -------
    tuple
        ``(cx, cy, cz, sx, sy, sz, u, d2, region)``: closest point on the triangle, on the
        segment, the segment parameter of ``s``, the squared distance and the region code
        (``REGION_*`` of :mod:`ctfix.covtree.geometry`) of the feature holding ``c``.
    """
    cax, cay, caz, ra = closest_on_triangle(ax, ay, az, t, s)
    cax, cay, caz, ga = _onto_face(ax, ay, az, cax, cay, caz, ra, t, s)
    slope_a = (ax - cax) * (bx - ax) + (ay - cay) * (by - ay) + (az - caz) * (bz - az)
    if slope_a >= 0.0:  # also a segment that is a point
        return cax, cay, caz, ax, ay, az, 0.0, ga, ra
    cbx, cby, cbz, rb = closest_on_triangle(bx, by, bz, t, s)
    cbx, cby, cbz, gb = _onto_face(bx, by, bz, cbx, cby, cbz, rb, t, s)
    return _segment_pair(ax, ay, az, bx, by, bz, t, s, slope_a, cax, cay, caz, ga, ra, cbx, cby, cbz, gb, rb, np.inf)


@njit(cache=True, inline="always")
def _segment_pair(ax, ay, az, bx, by, bz, t, s, slope_a, cax, cay, caz, ga, ra, cbx, cby, cbz, gb, rb, limit):
    """Closest pair of segment ab and triangle s, given each end's closest point (face
    interiors projected by :func:`_onto_face`), when the distance falls leaving ``a``
    (``slope_a < 0``).

    ``g(u)``, the squared distance from ``a + u (b - a)`` to the triangle, is convex with
    derivative ``2 (p - c(p)) . (b - a)``, twice ``slope_a`` at ``a``. Where it does not
    fall leaving ``a``, the pair at ``a`` is the closest (a pair closest to each other on
    each of two convex sets is closest overall): the callers settle that case, most
    triangles near a shaft that points away from them, with the point test of ``a``
    alone. Where it does not fall leaving ``b`` backwards, the pair at ``b``. Otherwise the tangents
    at both ends bound ``g`` from below; a triangle whose bound exceeds ``limit`` is
    dropped (``d2 = inf``). What remains has its closest point inside the segment, and
    the pair is the best of these candidates, each a pair on the segment and on the
    triangle:

    1. each end against the triangle (given);
    2. where the segment crosses the triangle's plane, that point against the triangle
       (distance 0 when it crosses the face; skipped for a zero-area triangle);
    3. each vertex of the triangle against the segment;
    4. each edge against the segment where both closest points are interior.

    An interior point of the segment closest to the triangle is where the segment crosses
    the face (2), or faces a point of its boundary (3, 4), or lies over the face parallel
    to it, where a boundary point (4) or an end (1) is as close. Ties go to the earlier
    candidate.

    Step 4 puts the edge point where the line of the segment crosses the plane through
    the edge that holds the common perpendicular (normal ``(d x e) x e``), rather than
    solving the 2x2 normal equations: for nearly parallel lines that plane only turns
    about the edge by rounding, so the error stays far below the distances involved,
    where the normal equations lose digits as 1 / sin^2 of the angle. Exactly parallel
    lines skip step 4 (an end of one is then a closest point).
    """
    dx, dy, dz = bx - ax, by - ay, bz - az
    slope_b = (bx - cbx) * dx + (by - cby) * dy + (bz - cbz) * dz
    if slope_b <= 0.0:
        return cbx, cby, cbz, bx, by, bz, 1.0, gb, rb
    # The tangents g(0) + 2 slope_a u and g(1) + 2 slope_b (u - 1) meet at g's lower bound;
    # the slack keeps rounding from dropping a triangle on the limit.
    u = (gb - ga - 2.0 * slope_b) / (2.0 * (slope_a - slope_b))
    if ga + 2.0 * slope_a * u > limit * (1.0 + 1e-9) + 1e-9 * (ga + gb):
        return cax, cay, caz, ax, ay, az, 0.0, np.inf, ra
    if ga <= gb:
        best, cx, cy, cz, sx, sy, sz, u, region = ga, cax, cay, caz, ax, ay, az, 0.0, ra
    else:
        best, cx, cy, cz, sx, sy, sz, u, region = gb, cbx, cby, cbz, bx, by, bz, 1.0, rb
    v0x, v0y, v0z = t[0, s], t[1, s], t[2, s]
    e1x, e1y, e1z = t[3, s] - v0x, t[4, s] - v0y, t[5, s] - v0z
    e2x, e2y, e2z = t[6, s] - v0x, t[7, s] - v0y, t[8, s] - v0z
    nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
    if nx * nx + ny * ny + nz * nz > DEGENERATE_AREA2:
        ha = (ax - v0x) * nx + (ay - v0y) * ny + (az - v0z) * nz
        hb = (bx - v0x) * nx + (by - v0y) * ny + (bz - v0z) * nz
        # Strictly opposite sides: an end in the plane is candidate 1 already, and
        # ha - hb cannot cancel.
        if (ha < 0.0 < hb) or (hb < 0.0 < ha):
            w = ha / (ha - hb)
            px, py, pz = ax + w * dx, ay + w * dy, az + w * dz
            x, y, z, reg = closest_on_triangle(px, py, pz, t, s)
            x, y, z, d2 = _onto_face(px, py, pz, x, y, z, reg, t, s)
            if d2 < best:
                best, cx, cy, cz, sx, sy, sz, u, region = d2, x, y, z, px, py, pz, w, reg
    for k in range(3):
        vx, vy, vz = t[3 * k, s], t[3 * k + 1, s], t[3 * k + 2, s]
        w, x, y, z = _segment(vx, vy, vz, ax, ay, az, bx, by, bz)
        d2 = (vx - x) ** 2 + (vy - y) ** 2 + (vz - z) ** 2
        if d2 < best:
            best, cx, cy, cz, sx, sy, sz, u, region = d2, vx, vy, vz, x, y, z, w, REGION_V0 + k
    for k in range(3):
        j = (k + 1) % 3
        fx, fy, fz = t[3 * k, s], t[3 * k + 1, s], t[3 * k + 2, s]
        ex, ey, ez = t[3 * j, s] - fx, t[3 * j + 1, s] - fy, t[3 * j + 2, s] - fz
        qx, qy, qz = dy * ez - dz * ey, dz * ex - dx * ez, dx * ey - dy * ex  # d x e
        mx, my, mz = qy * ez - qz * ey, qz * ex - qx * ez, qx * ey - qy * ex  # (d x e) x e
        den = dx * mx + dy * my + dz * mz
        if den == 0.0:
            continue  # parallel (or a zero-length edge): the ends decide
        w = ((fx - ax) * mx + (fy - ay) * my + (fz - az) * mz) / den
        if not (0.0 < w < 1.0):
            continue
        px, py, pz = ax + w * dx, ay + w * dy, az + w * dz
        v = ((px - fx) * ex + (py - fy) * ey + (pz - fz) * ez) / (ex * ex + ey * ey + ez * ez)
        if not (0.0 < v < 1.0):
            continue
        x, y, z = fx + v * ex, fy + v * ey, fz + v * ez
        d2 = (px - x) ** 2 + (py - y) ** 2 + (pz - z) ** 2
        if d2 < best:
            best, cx, cy, cz, sx, sy, sz, u, region = d2, x, y, z, px, py, pz, w, REGION_E01 + k
    return cx, cy, cz, sx, sy, sz, u, best, region


@njit(cache=True, inline="always")
def _segment_near_box(nodes_f, node, ax, ay, az, bx, by, bz, radius):
    """Whether segment ab meets the node's box grown by ``radius`` on every side.

    A slab test in the node's frame: it keeps every node within ``radius`` of the
    segment (and a few near the grown box's corners, which the rounded box excludes:
    their triangles are then tested and rejected exactly).
    """
    t0, t1 = 0.0, 1.0
    for r in range(3):
        qa = nodes_f[node, 3 * r] * ax + nodes_f[node, 3 * r + 1] * ay + nodes_f[node, 3 * r + 2] * az
        qb = nodes_f[node, 3 * r] * bx + nodes_f[node, 3 * r + 1] * by + nodes_f[node, 3 * r + 2] * bz
        lo = nodes_f[node, 9 + r] - radius
        hi = nodes_f[node, 12 + r] + radius
        d = qb - qa
        if d == 0.0:
            if qa < lo or qa > hi:
                return False
            continue
        u, w = (lo - qa) / d, (hi - qa) / d
        if u > w:
            u, w = w, u
        t0, t1 = max(t0, u), min(t1, w)
        if t0 > t1:
            return False
    return True


@njit(cache=True, inline="always")
def _box_within(nodes_f, node, ax, ay, az, bx, by, bz, radius):
    """Whether every point of the node's box lies within ``radius`` of segment ab.

    The box's centre's distance to the segment plus its half diagonal bounds the
    farthest point's (a conservative test: a box it refuses is searched further).
    """
    cx = cy = cz = 0.0
    half2 = 0.0
    for r in range(3):
        mid = 0.5 * (nodes_f[node, 9 + r] + nodes_f[node, 12 + r])
        half = 0.5 * (nodes_f[node, 12 + r] - nodes_f[node, 9 + r])
        half2 += half * half
        # Back to the mesh frame: the frame's rows are orthonormal axes.
        cx += nodes_f[node, 3 * r] * mid
        cy += nodes_f[node, 3 * r + 1] * mid
        cz += nodes_f[node, 3 * r + 2] * mid
    _, x, y, z = _segment(cx, cy, cz, ax, ay, az, bx, by, bz)
    return np.sqrt((cx - x) ** 2 + (cy - y) ** 2 + (cz - z) ** 2) + np.sqrt(half2) <= radius


@njit(cache=True, inline="always")
def _end_pair(px, py, pz, out, k, t, s):
    """Row k of a run's point test (:func:`closest_on_triangles`) for triangle s:
    ``(cx, cy, cz, squared distance, region)``; slivers and zero-area triangles, which
    it leaves, get the scalar test."""
    region = int(out[4 * RUN + k])
    if region < 0:
        cx, cy, cz, region = closest_on_triangle(px, py, pz, t, s)
    else:
        cx, cy, cz = out[k], out[RUN + k], out[2 * RUN + k]
    return cx, cy, cz, (px - cx) ** 2 + (py - cy) ** 2 + (pz - cz) ** 2, region


@njit(cache=True)
def _scan_segment_run(
    ax,
    ay,
    az,
    bx,
    by,
    bz,
    limit,
    start,
    end,
    tri,
    tri_feat,
    feat_normals,
    offsets,
    perm,
    seen,
    scratch,
    out_f,
    out_i,
    count,
):
    """Record the features of the triangles in slots ``[start, end)``; returns the count.

    The ends are tested against a run of triangles at once with the point query's
    branch-free test (``b`` only when some triangle of the run needs it: see
    :func:`_segment_pair`); :func:`_segment_pair` then settles each triangle.
    """
    dx, dy, dz = bx - ax, by - ay, bz - az
    point = dx == 0.0 and dy == 0.0 and dz == 0.0
    # Ericson's face interiors are off by up to ~1e-6 mm on slivers (see _onto_face):
    # a triangle is dropped unprojected only beyond that.
    far = limit * (1.0 + 1e-6) + 1e-12
    for s0 in range(start, end, RUN):
        s1 = min(s0 + RUN, end)
        closest_on_triangles(ax, ay, az, tri, s0, s1, scratch[0])
        need_b = False
        if not point:
            for k in range(s1 - s0):
                # A row the run test left (-1) has no point yet: assume it needs b.
                slope = (
                    (ax - scratch[0, k]) * dx + (ay - scratch[0, RUN + k]) * dy + (az - scratch[0, 2 * RUN + k]) * dz
                )
                need_b |= (slope < 0.0) | (scratch[0, 4 * RUN + k] < 0.0)
            if need_b:
                closest_on_triangles(bx, by, bz, tri, s0, s1, scratch[1])
        for k in range(s1 - s0):
            s = s0 + k
            cax, cay, caz, ga, ra = _end_pair(ax, ay, az, scratch[0], k, tri, s)
            slope_a = (ax - cax) * dx + (ay - cay) * dy + (az - caz) * dz
            if slope_a >= 0.0 and ga > far:
                continue  # settled at a, and beyond the limit even for a sliver's error
            cax, cay, caz, ga = _onto_face(ax, ay, az, cax, cay, caz, ra, tri, s)
            slope_a = (ax - cax) * dx + (ay - cay) * dy + (az - caz) * dz
            if slope_a >= 0.0:  # also a segment that is a point
                cx, cy, cz, sx, sy, sz, u, d2, region = cax, cay, caz, ax, ay, az, 0.0, ga, ra
            else:
                if need_b:
                    cbx, cby, cbz, gb, rb = _end_pair(bx, by, bz, scratch[1], k, tri, s)
                else:  # only where projecting a's point turned its slope
                    cbx, cby, cbz, rb = closest_on_triangle(bx, by, bz, tri, s)
                cbx, cby, cbz, gb = _onto_face(bx, by, bz, cbx, cby, cbz, rb, tri, s)
                cx, cy, cz, sx, sy, sz, u, d2, region = _segment_pair(
                    ax, ay, az, bx, by, bz, tri, s, slope_a, cax, cay, caz, ga, ra, cbx, cby, cbz, gb, rb, limit
                )
            if d2 > limit:
                continue
            feature = tri_feat[s, region]
            if seen[feature]:
                continue
            seen[feature] = True
            if count < out_f.shape[0]:
                _write_row(
                    count, feature, s, region, cx, cy, cz, sx, sy, sz, u, d2, feat_normals, offsets, perm, out_f, out_i
                )
            count += 1
    return count


@njit(cache=True)
def segment_features_kernel(
    ax,
    ay,
    az,
    bx,
    by,
    bz,
    radius,
    nodes_f,
    nodes_i,
    tri,
    tri_feat,
    feat_normals,
    offsets,
    perm,
    stack,
    seen,
    scratch,
    out_f,
    out_i,
):
    """Every feature whose closest point to segment ab lies within ``radius``, once each.

    Each triangle within ``radius`` of the segment contributes the feature holding its
    closest point (:func:`_segment_pair`); a feature found through several triangles is
    reported once, from the first. Nodes are pruned by a slab test of the segment
    against their oriented box grown by ``radius``; a node wholly within ``radius``, or
    holding at most :data:`SCAN_SLOTS` triangles, has all its triangles tested without
    visiting its children, and adjacent slot ranges are tested as one run. Callable from
    numba code as is (no allocation).

    Parameters
    ----------
    ax, ay, az, bx, by, bz : float
        The segment's ends in the mesh frame, mm (``a == b`` is a point).
    radius : float
        Largest distance reported, mm (>= 0).
    nodes_f, nodes_i, tri, tri_feat, feat_normals, offsets, perm, stack, seen : numpy.ndarray
        The tree's arrays, as :func:`features_kernel` takes them (``CovarianceTree``'s
        ``nodes_f``, ``nodes_i``, ``_tri``, ``_tri_feat``, ``_feat_normals``,
        ``_offsets``, ``perm``, ``_stack``, ``_seen``). ``seen`` is all False between
        calls and is left so.
    scratch : numpy.ndarray
        From :func:`segment_workspace`.
    out_f, out_i : numpy.ndarray
        From :func:`segment_outputs`; rows as in the module notes.

    Returns
    -------
    int
        Number of features; when it exceeds ``len(out_f)`` only the first ``len(out_f)``
        are written (call again with larger buffers).
    """
    limit = radius * radius
    count = 0
    run_start = run_end = 0
    stack[0, 0] = 0.0
    top = 1
    while top > 0:
        top -= 1
        node = int(stack[top, 0])
        if not _segment_near_box(nodes_f, node, ax, ay, az, bx, by, bz, radius):
            continue
        start, end = nodes_i[node, 0], nodes_i[node, 1]
        if (
            nodes_i[node, 2] >= 0
            and end - start > SCAN_SLOTS
            and not _box_within(nodes_f, node, ax, ay, az, bx, by, bz, radius)
        ):
            stack[top, 0] = nodes_i[node, 2]
            stack[top + 1, 0] = nodes_i[node, 3]
            top += 2
            continue
        # Children are pushed left then right, so a right sibling's run comes first.
        if end == run_start:
            run_start = start
        elif start == run_end:
            run_end = end
        else:
            count = _scan_segment_run(
                ax, ay, az, bx, by, bz, limit, run_start, run_end, tri, tri_feat, feat_normals, offsets, perm, seen,
                scratch, out_f, out_i, count,
            )  # fmt: skip
            run_start, run_end = start, end
    count = _scan_segment_run(
        ax, ay, az, bx, by, bz, limit, run_start, run_end, tri, tri_feat, feat_normals, offsets, perm, seen, scratch,
        out_f, out_i, count,
    )  # fmt: skip
    for row in range(min(count, out_f.shape[0])):
        seen[out_i[row, 0]] = False
    if count > out_f.shape[0]:
        seen[:] = False  # features past the capacity were not kept: clear them all
    return count


@njit(cache=True, inline="always")
def _write_row(row, feature, s, region, cx, cy, cz, sx, sy, sz, u, d2, feat_normals, offsets, perm, out_f, out_i):
    d = np.sqrt(d2)
    out_f[row, 0], out_f[row, 1], out_f[row, 2], out_f[row, 3] = cx, cy, cz, d
    if region == REGION_FACE or d <= ON_SURFACE_MM:
        nx, ny, nz = feat_normals[feature, 0], feat_normals[feature, 1], feat_normals[feature, 2]
    else:
        nx, ny, nz = (sx - cx) / d, (sy - cy) / d, (sz - cz) / d
    out_f[row, 4], out_f[row, 5], out_f[row, 6] = nx, ny, nz
    out_f[row, 7], out_f[row, 8], out_f[row, 9], out_f[row, 10] = sx, sy, sz, u
    kind = 2 * (region >= 1) - (region >= 4)  # face 0, vertex 1-3 -> 2, edge 4-6 -> 1
    out_i[row, 0], out_i[row, 1], out_i[row, 2], out_i[row, 3] = feature, kind, feature - offsets[kind], perm[s]
