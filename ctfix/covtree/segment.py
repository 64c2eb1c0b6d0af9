"""Mesh features near a segment (numba, float64): the tool's shaft against a surface.

A drill's shaft is a capsule around a segment; its constraint rows need, for every
triangle near the segment, the feature (face interior, edge or vertex) that holds the
triangle's closest point to the segment, with both closest points. The query is the
segment counterpart of :func:`ctfix.covtree.query.features_kernel`, with the same
semantics: a feature found through several triangles is reported once, and a degenerate
segment (``a == b``) gives the features within the radius of that point.

Exact in float64: every candidate pair lies on the segment and on the triangle, and the
closest pair is always among them (:func:`_run_pairs`). Triangles are tested a run at a
time in SIMD loops, like the point query's. A ball around each triangle first drops those
surely beyond the radius (:func:`_near_slots`: a shaft lying along a surface meets the
boxes of thousands of triangles and the balls of far fewer). A run of triangles that
all lie within the segment's span (every vertex projecting inside it, as along a shaft
lying on a surface) needs only the search for a pair inside the segment
(:func:`_within_span`); in other runs each end's closest point settles most (the
squared distance along the segment is convex), and only the others are searched so.
Where the closest points are not unique (the segment parallel to a face or an edge)
one pair is reported.

Rows of ``out_f`` (see :func:`segment_outputs`), columns:

====== ==========================================================================
0-2    closest point ``c`` on the feature, mm
3      distance ``|s - c|``, mm
4-6    constraint normal: the face normal for a face interior, else
       ``(s - c) / |s - c|``, or the feature's pseudonormal when ``s`` touches it
7-9    closest point ``s`` on the segment, mm
10     its parameter ``t`` in [0, 1]: ``s = a + t (b - a)``
11-13  the feature's pseudonormal (gathered here, where its row is completed, so that
       a caller's loop over the rows reads no scattered memory)
14     free for the caller (the mesh fixture keeps the feature's margin inflation there)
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
    _segment,
    closest_on_triangle,
    closest_on_triangles,
)
from ctfix.covtree.query import ON_SURFACE_MM, SCAN_SLOTS
from ctfix.covtree.topology import DEGENERATE_AREA2

# Columns of the kernel's float output rows (see the module notes).
SEGMENT_COLUMNS = 15
COL_POINT, COL_DISTANCE, COL_NORMAL, COL_SEGMENT_POINT, COL_T, COL_FREE = 0, 3, 4, 7, 10, 14
# Rows of a run's pair scratch: both closest points, segment parameter, squared
# distance, region and (for the triangles' pairs) their state.
PAIR_ROWS = 10
# The SIMD pass of _interior_pairs over a span of a run costs about a fifth per triangle
# of a pass over one triangle at a time (16 and 76 ns measured): it is taken when the
# triangles that need it fill at least this fraction of their span.
SPAN_FILL = 0.2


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

    ``capacity`` features fit; ``out_f`` is (capacity + 1, :data:`SEGMENT_COLUMNS`)
    float64 and ``out_i`` (capacity + 1, 4) int64: the extra row absorbs writes past the
    capacity (as :func:`~ctfix.covtree.query.feature_outputs`).
    """
    return np.empty((capacity + 1, SEGMENT_COLUMNS)), np.empty((capacity + 1, 4), np.int64)


@njit(cache=True)
def segment_workspace():
    """Scratch for :func:`segment_features_kernel` (one run of triangles at a time): rows
    for each end's point tests, the triangles' pairs, interior pairs of a span, of one,
    the run's triangles that pass the ball test (:func:`_near_slots`) and their slots.
    Callable from numba code too."""
    return np.empty((7, PAIR_ROWS * RUN))


@njit(cache=True, inline="always")
def _onto_face(px, py, pz, cx, cy, cz, face, t, s):
    """``(c, |p - c|^2)`` with c the projection of p onto the plane of triangle s when
    ``face`` (c is then a face interior), else c as given: a select, not a branch.

    Ericson's barycentrics lose digits on slivers (9e-7 mm measured for a point on a
    1 mm long, 1.4e-6 mm wide one); the projection along the face normal does not.
    """
    v0x, v0y, v0z = t[0, s], t[1, s], t[2, s]
    e1x, e1y, e1z = t[3, s] - v0x, t[4, s] - v0y, t[5, s] - v0z
    e2x, e2y, e2z = t[6, s] - v0x, t[7, s] - v0y, t[8, s] - v0z
    nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
    h = ((px - v0x) * nx + (py - v0y) * ny + (pz - v0z) * nz) / (nx * nx + ny * ny + nz * nz)
    cx = px - h * nx if face else cx
    cy = py - h * ny if face else cy
    cz = pz - h * nz if face else cz
    return cx, cy, cz, (px - cx) ** 2 + (py - cy) ** 2 + (pz - cz) ** 2


# A triangle's state in a run: dropped (beyond the limit), settled (its pair known),
# waiting for b's test, or with a pair to look for inside the segment.
DROPPED, SETTLED, PENDING, INTERIOR = 0.0, 1.0, 2.0, 3.0
# Relative rounding of a slope (p - c) . d, with c computed from p and the triangle's
# vertices: ~64 ulps of the coordinates' size, with a margin.
SLOPE_EPS = 1e-13


@njit(cache=True, inline="always")
def _slope(px, py, pz, cx, cy, cz, dx, dy, dz, d_len):
    """``((p - c) . d, its rounding bound)``: half the derivative of the squared distance
    to the triangle along d at p, when c is p's closest point on it."""
    size = abs(px) + abs(py) + abs(pz) + abs(cx) + abs(cy) + abs(cz)
    return (px - cx) * dx + (py - cy) * dy + (pz - cz) * dz, SLOPE_EPS * size * d_len


@njit(cache=True)
def _fix_flagged(px, py, pz, t, s0, n, pt):
    """Rows of a run's point test (:func:`closest_on_triangles`) that it left to the
    scalar test (zero-area triangles and slivers, region -1) get it."""
    for k in range(n):
        if pt[4 * RUN + k] < 0.0:
            pt[k], pt[RUN + k], pt[2 * RUN + k], region = closest_on_triangle(px, py, pz, t, s0 + k)
            pt[4 * RUN + k] = region


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _settle_a(ax, ay, az, dx, dy, dz, d_len, limit, t, s0, n, pa, pair):
    """Each triangle's pair at ``a`` and whether it settles the triangle; returns how
    many wait for ``b`` (SIMD loop, selects for branches).

    ``g(u)``, the squared distance from ``a + u d`` to the triangle, is convex with
    derivative ``2 (p - c(p)) . d``. Where it rises leaving ``a`` (beyond the slope's
    rounding, :func:`_slope`), the pair at ``a`` is the closest, since a pair closest to
    each other on each of two convex sets is closest overall: most triangles near a shaft
    that points away from them are settled so, with the point test of ``a`` alone. Where
    it does not fall leaving ``a``, it stays above ``g(0)``, and a triangle beyond the
    limit there is dropped.

    ``pa`` holds ``a``'s point test (rows 0-4) and receives the slope and its rounding
    bound (rows 5, 6); ``pair`` receives the pair at ``a`` and the state (rows as in
    :func:`_interior_pairs`, state in row 9).
    """
    pending = 0
    point = d_len == 0.0
    for k in range(min(n, RUN)):  # never past the rows: numba does not check
        s = np.uint64(s0 + k)
        region = pa[4 * RUN + k]
        cx, cy, cz, g = _onto_face(ax, ay, az, pa[k], pa[RUN + k], pa[2 * RUN + k], region == REGION_FACE, t, s)
        slope, tol = _slope(ax, ay, az, cx, cy, cz, dx, dy, dz, d_len)
        drop = (point | (slope > -tol)) & (g - 4.0 * tol > limit)
        state = DROPPED if drop else (SETTLED if point | (slope > tol) else PENDING)
        pending += state == PENDING
        pa[5 * RUN + k], pa[6 * RUN + k] = slope, tol
        pair[k], pair[RUN + k], pair[2 * RUN + k] = cx, cy, cz
        pair[3 * RUN + k], pair[4 * RUN + k], pair[5 * RUN + k] = ax, ay, az
        pair[6 * RUN + k], pair[7 * RUN + k], pair[8 * RUN + k], pair[9 * RUN + k] = 0.0, g, region, state
    return pending


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _settle_b(bx, by, bz, dx, dy, dz, d_len, limit, t, s0, n, pa, pb, pair):
    """For the triangles waiting for ``b`` (:func:`_settle_a`): the pair at ``b``, and
    whether it settles them or drops them; returns ``(count, first, end)`` of those left
    with a pair to look for inside the segment (SIMD loop, selects for branches).

    Where ``g`` falls arriving at ``b``, the pair at ``b`` is the closest. Where it surely
    falls leaving ``a`` and rises arriving at ``b``, the tangents at both ends bound it
    from below, and a triangle whose bound exceeds the limit is dropped. The rest keep
    the closer end's pair (``a``'s on a tie) to compare with :func:`_interior_pairs`; a
    slope within its rounding (a segment nearly parallel to a face or an edge and nearly
    touching it) settles nothing.
    """
    count, first, end = 0, RUN, 0
    for k in range(min(n, RUN)):
        s = np.uint64(s0 + k)
        region = pb[4 * RUN + k]
        cx, cy, cz, gb = _onto_face(bx, by, bz, pb[k], pb[RUN + k], pb[2 * RUN + k], region == REGION_FACE, t, s)
        slope_b, tol_b = _slope(bx, by, bz, cx, cy, cz, dx, dy, dz, d_len)
        slope_a, tol_a, ga = pa[5 * RUN + k], pa[6 * RUN + k], pair[7 * RUN + k]
        # The tangents g(0) + 2 slope_a u and g(1) + 2 slope_b (u - 1) meet at g's lower
        # bound; the slack keeps rounding from dropping a triangle on the limit.
        u = (gb - ga - 2.0 * slope_b) / (2.0 * (slope_a - slope_b))
        bound = ga + 2.0 * slope_a * u - 1e-9 * (limit + ga + gb) - 4.0 * (tol_a + tol_b)
        drop = (slope_a < -tol_a) & (slope_b > tol_b) & (bound > limit)
        settled = slope_b < -tol_b
        waiting = pair[9 * RUN + k] == PENDING
        use_b = waiting & (settled | (gb < ga))
        inside = waiting & (not settled) & (not drop)
        state = (SETTLED if settled else (DROPPED if drop else INTERIOR)) if waiting else pair[9 * RUN + k]
        count += inside
        first = min(first, k if inside else RUN)
        end = max(end, k + 1 if inside else 0)
        pair[k] = cx if use_b else pair[k]
        pair[RUN + k] = cy if use_b else pair[RUN + k]
        pair[2 * RUN + k] = cz if use_b else pair[2 * RUN + k]
        pair[3 * RUN + k] = bx if use_b else pair[3 * RUN + k]
        pair[4 * RUN + k] = by if use_b else pair[4 * RUN + k]
        pair[5 * RUN + k] = bz if use_b else pair[5 * RUN + k]
        pair[6 * RUN + k] = 1.0 if use_b else pair[6 * RUN + k]
        pair[7 * RUN + k] = gb if use_b else pair[7 * RUN + k]
        pair[8 * RUN + k] = region if use_b else pair[8 * RUN + k]
        pair[9 * RUN + k] = state
    return count, first, end


@njit(cache=True, inline="always")
def _better(better, d2, x, y, z, px, py, pz, w, region, pair):
    """``(d2, x, y, z, px, py, pz, w, region)`` if ``better``, else ``pair``: selects."""
    return (
        (d2 if better else pair[0]),
        (x if better else pair[1]),
        (y if better else pair[2]),
        (z if better else pair[3]),
        (px if better else pair[4]),
        (py if better else pair[5]),
        (pz if better else pair[6]),
        (w if better else pair[7]),
        (region if better else pair[8]),
    )


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _interior_pairs(ax, ay, az, bx, by, bz, t, s0, s1, out):
    """Closest pairs of segment ab and the triangles in slots ``[s0, s1)`` among those
    with a point inside the segment, into column ``k`` of ``out``'s rows for slot ``s0 + k``.

    The candidates, each a pair on the segment and on the triangle:

    1. where the segment crosses the face (distance 0: the crossing of the plane, inside
       the three edges' planes; none for a zero-area triangle);
    2. each vertex of the triangle against the segment;
    3. each edge against the segment where both closest points are interior.

    A point inside the segment closest to the triangle is where the segment crosses
    the face (1), or faces a point of its boundary (2, 3), or lies over the face parallel
    to it, where a boundary point (3) or an end (:func:`_settle_b`) is as close. Ties
    go to the earlier candidate. Written as selects, not branches, so the loop compiles to
    SIMD code (as :func:`~ctfix.covtree.geometry.closest_on_triangles`; divisions by zero
    in unselected lanes are harmless).

    Step 3 puts the edge point where the line of the segment crosses the plane through
    the edge that holds the common perpendicular (normal ``(d x e) x e``), rather than
    solving the 2x2 normal equations: for nearly parallel lines that plane only turns
    about the edge by rounding, so the error stays far below the distances involved,
    where the normal equations lose digits as 1 / sin^2 of the angle. Exactly parallel
    lines have no such pair (an end of one is then a closest point).

    Parameters
    ----------
    out : numpy.ndarray
        (PAIR_ROWS * RUN,) flat; row r of column j at ``r * RUN + j``: closest point on
        the triangle (rows 0-2), on the segment (3-5), segment parameter (6), squared
        distance (7, ``inf`` without a candidate), region code as a float (8).
    """
    dx, dy, dz = bx - ax, by - ay, bz - az
    inv_dd = 1.0 / (dx * dx + dy * dy + dz * dz)
    for k in range(min(s1 - s0, RUN)):  # never past ``out``: numba does not check
        s = np.uint64(s0 + k)
        v0x, v0y, v0z = t[0, s], t[1, s], t[2, s]
        v1x, v1y, v1z = t[3, s], t[4, s], t[5, s]
        v2x, v2y, v2z = t[6, s], t[7, s], t[8, s]
        # 1: the crossing of the plane, kept when inside the three edges' planes.
        e1x, e1y, e1z = v1x - v0x, v1y - v0y, v1z - v0z
        e2x, e2y, e2z = v2x - v0x, v2y - v0y, v2z - v0z
        nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
        nn = nx * nx + ny * ny + nz * nz
        ha = (ax - v0x) * nx + (ay - v0y) * ny + (az - v0z) * nz
        hb = (bx - v0x) * nx + (by - v0y) * ny + (bz - v0z) * nz
        w = ha / (ha - hb)
        px, py, pz = ax + w * dx, ay + w * dy, az + w * dz
        inside = (((ha < 0.0) & (hb > 0.0)) | ((hb < 0.0) & (ha > 0.0))) & (nn > DEGENERATE_AREA2)
        for j in range(3):
            fx, fy, fz = t[3 * j, s], t[3 * j + 1, s], t[3 * j + 2, s]
            gx, gy, gz = t[(3 * j + 3) % 9, s], t[(3 * j + 4) % 9, s], t[(3 * j + 5) % 9, s]
            ex, ey, ez = gx - fx, gy - fy, gz - fz
            rx, ry, rz = px - fx, py - fy, pz - fz
            side = (ey * rz - ez * ry) * nx + (ez * rx - ex * rz) * ny + (ex * ry - ey * rx) * nz
            inside &= side >= 0.0
        h = ((px - v0x) * nx + (py - v0y) * ny + (pz - v0z) * nz) / nn
        best = (h * h) * nn if inside else np.inf
        cx, cy, cz, sx, sy, sz, u, region = px - h * nx, py - h * ny, pz - h * nz, px, py, pz, w, REGION_FACE
        # 2: each vertex against the segment.
        for j in range(3):
            vx, vy, vz = t[3 * j, s], t[3 * j + 1, s], t[3 * j + 2, s]
            w = min(max(((vx - ax) * dx + (vy - ay) * dy + (vz - az) * dz) * inv_dd, 0.0), 1.0)
            px, py, pz = ax + w * dx, ay + w * dy, az + w * dz
            d2 = (vx - px) ** 2 + (vy - py) ** 2 + (vz - pz) ** 2
            best, cx, cy, cz, sx, sy, sz, u, region = _better(
                d2 < best, d2, vx, vy, vz, px, py, pz, w, REGION_V0 + j, (best, cx, cy, cz, sx, sy, sz, u, region)
            )
        # 3: each edge against the segment, both points interior.
        for j in range(3):
            fx, fy, fz = t[3 * j, s], t[3 * j + 1, s], t[3 * j + 2, s]
            ex, ey, ez = t[(3 * j + 3) % 9, s] - fx, t[(3 * j + 4) % 9, s] - fy, t[(3 * j + 5) % 9, s] - fz
            qx, qy, qz = dy * ez - dz * ey, dz * ex - dx * ez, dx * ey - dy * ex  # d x e
            mx, my, mz = qy * ez - qz * ey, qz * ex - qx * ez, qx * ey - qy * ex  # (d x e) x e
            den = dx * mx + dy * my + dz * mz
            w = ((fx - ax) * mx + (fy - ay) * my + (fz - az) * mz) / den
            px, py, pz = ax + w * dx, ay + w * dy, az + w * dz
            v = ((px - fx) * ex + (py - fy) * ey + (pz - fz) * ez) / (ex * ex + ey * ey + ez * ez)
            x, y, z = fx + v * ex, fy + v * ey, fz + v * ez
            d2 = (px - x) ** 2 + (py - y) ** 2 + (pz - z) ** 2
            better = (den != 0.0) & (w > 0.0) & (w < 1.0) & (v > 0.0) & (v < 1.0) & (d2 < best)
            best, cx, cy, cz, sx, sy, sz, u, region = _better(
                better, d2, x, y, z, px, py, pz, w, REGION_E01 + j, (best, cx, cy, cz, sx, sy, sz, u, region)
            )
        # Rows at compile-time offsets from one base (as closest_on_triangles): with a
        # column offset too, LLVM cannot tell the rows' stores apart and does not vectorise.
        out[k], out[RUN + k], out[2 * RUN + k] = cx, cy, cz
        out[3 * RUN + k], out[4 * RUN + k], out[5 * RUN + k] = sx, sy, sz
        out[6 * RUN + k], out[7 * RUN + k], out[8 * RUN + k] = u, best, region


# Margin of the span test, as a fraction of the segment: far above the rounding of a
# vertex's parameter (~1e-15 at the coordinates ctfix accepts).
SPAN_EPS = 1e-9


@njit(cache=True, error_model="numpy")
def _within_span(ax, ay, az, dx, dy, dz, t, s0, n):
    """Whether every vertex of the triangles in slots ``[s0, s0 + n)`` projects strictly
    inside segment ``a + u d`` (``0 < u < 1`` by :data:`SPAN_EPS`; ``d`` nonzero).

    Then each triangle's closest pair to the segment is its closest pair to the segment's
    line: at a closest pair of the line and the triangle, the line's point is the
    projection of the triangle's point, whose parameter lies between its vertices' (the
    projection is affine). Neither end can then be closer than a pair inside, and
    :func:`_interior_pairs` alone finds the pair (a shaft lying along a surface, its ends
    far from the triangles near it, skips both ends' point tests).
    """
    inv = 1.0 / (dx * dx + dy * dy + dz * dz)
    lo, hi = SPAN_EPS, 1.0 - SPAN_EPS
    outside = 0
    for k in range(n):  # vectorised: a count, not an early exit
        s = s0 + k
        u0 = ((t[0, s] - ax) * dx + (t[1, s] - ay) * dy + (t[2, s] - az) * dz) * inv
        u1 = ((t[3, s] - ax) * dx + (t[4, s] - ay) * dy + (t[5, s] - az) * dz) * inv
        u2 = ((t[6, s] - ax) * dx + (t[7, s] - ay) * dy + (t[8, s] - az) * dz) * inv
        outside += (min(u0, u1, u2) <= lo) | (max(u0, u1, u2) >= hi)
    return outside == 0


@njit(cache=True)
def _run_pairs(ax, ay, az, bx, by, bz, limit, t, s0, s1, scratch):
    """The closest pair of segment ab and each triangle in slots ``[s0, s1)`` (at most
    :data:`RUN`), into ``scratch[2]``'s rows (as :func:`_interior_pairs`'s, state in row
    9: ``DROPPED`` for a triangle surely beyond ``limit`` (squared distance), else
    ``SETTLED``).

    A run whose triangles all lie within the segment's span (:func:`_within_span`) goes
    to :func:`_interior_pairs` alone. Otherwise both ends are tested against all the
    triangles at once with the point query's branch-free test (``b`` only when a
    triangle waits for it), :func:`_settle_a` and :func:`_settle_b` settle what they
    can, and :func:`_interior_pairs` looks for pairs inside the segment for the rest,
    over the span that holds them when they fill :data:`SPAN_FILL` of it, else one at
    a time.
    """
    n = min(s1 - s0, RUN)
    dx, dy, dz = bx - ax, by - ay, bz - az
    d_len = np.sqrt(dx * dx + dy * dy + dz * dz)
    pa, pb, pair, inner, one = scratch[0], scratch[1], scratch[2], scratch[3], scratch[4]
    if d_len > 0.0 and _within_span(ax, ay, az, dx, dy, dz, t, s0, n):
        _interior_pairs(ax, ay, az, bx, by, bz, t, s0, s0 + n, pair)
        for k in range(n):
            pair[9 * RUN + k] = SETTLED
        return
    closest_on_triangles(ax, ay, az, t, s0, s0 + n, pa)
    _fix_flagged(ax, ay, az, t, s0, n, pa)
    if _settle_a(ax, ay, az, dx, dy, dz, d_len, limit, t, s0, n, pa, pair) == 0:
        return
    closest_on_triangles(bx, by, bz, t, s0, s0 + n, pb)
    _fix_flagged(bx, by, bz, t, s0, n, pb)
    count, first, end = _settle_b(bx, by, bz, dx, dy, dz, d_len, limit, t, s0, n, pa, pb, pair)
    if count == 0:
        return
    # Interior pairs land in column k - first of ``inner``.
    if count >= SPAN_FILL * (end - first):
        _interior_pairs(ax, ay, az, bx, by, bz, t, s0 + first, s0 + end, inner)
    else:
        for k in range(first, end):
            if pair[9 * RUN + k] == INTERIOR:
                _interior_pairs(ax, ay, az, bx, by, bz, t, s0 + k, s0 + k + 1, one)
                for r in range(PAIR_ROWS - 1):
                    inner[r * RUN + k - first] = one[r * RUN]
    for k in range(first, end):
        if pair[9 * RUN + k] == INTERIOR:
            if inner[7 * RUN + k - first] < pair[7 * RUN + k]:  # else the closer end's (ties: the end's)
                for r in range(PAIR_ROWS - 1):
                    pair[r * RUN + k] = inner[r * RUN + k - first]
            pair[9 * RUN + k] = SETTLED


@njit(cache=True)
def closest_segment_triangle(ax, ay, az, bx, by, bz, t, s):
    """Closest points between segment ab and triangle ``t[:, s]``, exact in float64.

    What :func:`segment_features_kernel` computes for each triangle
    (:func:`_run_pairs` over this one). Allocates its scratch (the kernel does not).

    Returns
    -------
    tuple
        ``(cx, cy, cz, sx, sy, sz, u, d2, region)``: closest point on the triangle, on the
        segment, the segment parameter of ``s``, the squared distance and the region code
        (``REGION_*`` of :mod:`ctfix.covtree.geometry`) of the feature holding ``c``.
    """
    scratch = segment_workspace()
    _run_pairs(ax, ay, az, bx, by, bz, np.inf, t, s, s + 1, scratch)
    p = scratch[2]
    return p[0], p[RUN], p[2 * RUN], p[3 * RUN], p[4 * RUN], p[5 * RUN], p[6 * RUN], p[7 * RUN], int(p[8 * RUN])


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


# Slack of the ball test (mm): it keeps every triangle its rounding could misjudge.
BALL_SLACK_MM = 1e-9


@njit(cache=True, error_model="numpy")
def _near_slots(ax, ay, az, dx, dy, dz, reach, tri, s0, n, slots, flags):
    """The slots of ``[s0, s0 + n)`` whose triangle's ball (centred at its centroid,
    through its farthest vertex) comes within ``reach`` of segment ``a + u d``, in
    order, into ``slots`` (``flags``: (RUN,) scratch); returns how many (a SIMD loop for
    the balls' gaps, then a branch-free compaction).

    The ball holds the triangle, so a triangle whose ball is beyond ``reach`` is too: a
    shaft lying along a surface meets boxes of many triangles and the balls of few.
    """
    dd = dx * dx + dy * dy + dz * dz
    inv = 1.0 / dd if dd > 0.0 else 0.0
    for k in range(n):  # vectorised: no dependence between triangles
        s = s0 + k
        cx = (tri[0, s] + tri[3, s] + tri[6, s]) * (1.0 / 3.0)
        cy = (tri[1, s] + tri[4, s] + tri[7, s]) * (1.0 / 3.0)
        cz = (tri[2, s] + tri[5, s] + tri[8, s]) * (1.0 / 3.0)
        e0 = (tri[0, s] - cx) ** 2 + (tri[1, s] - cy) ** 2 + (tri[2, s] - cz) ** 2
        e1 = (tri[3, s] - cx) ** 2 + (tri[4, s] - cy) ** 2 + (tri[5, s] - cz) ** 2
        e2 = (tri[6, s] - cx) ** 2 + (tri[7, s] - cy) ** 2 + (tri[8, s] - cz) ** 2
        u = min(max(((cx - ax) * dx + (cy - ay) * dy + (cz - az) * dz) * inv, 0.0), 1.0)
        ex, ey, ez = cx - (ax + u * dx), cy - (ay + u * dy), cz - (az + u * dz)
        flags[k] = np.sqrt(ex * ex + ey * ey + ez * ez) - np.sqrt(max(e0, e1, e2))
    m = 0
    for k in range(n):  # the compaction, branch-free
        slots[m] = s0 + k
        m += flags[k] <= reach
    return m


@njit(cache=True, error_model="numpy")
def _scan_segment_run(ax, ay, az, bx, by, bz, limit, start, end, tri, tri_feat, seen, scratch, out_f, out_i, count):
    """Record the features of the triangles in slots ``[start, end)`` (:func:`_run_pairs`
    per run of :data:`RUN`); returns the count.

    As the point query's ``_scan_run``: a near triangle's row (both closest points,
    parameter, squared distance; feature, slot, region) is written at ``count``, which
    advances only when its feature is new, without a branch (it could not be predicted).
    :func:`_finish_segment_rows` completes the rows. Only the triangles whose ball comes
    within the limit (:func:`_near_slots`) are tested exactly, gathered into a run of
    their own, in slot order (so a feature is still reported from its first triangle).
    """
    cap = out_f.shape[0] - 1
    pair = scratch[2]
    near_tri = scratch[5, : 9 * RUN].reshape((9, RUN))
    slots, flags = scratch[6, :RUN].view(np.int64), scratch[6, RUN : 2 * RUN]
    reach = np.sqrt(limit) + BALL_SLACK_MM
    dx, dy, dz = bx - ax, by - ay, bz - az
    for s0 in range(start, end, RUN):
        n = _near_slots(ax, ay, az, dx, dy, dz, reach, tri, s0, min(s0 + RUN, end) - s0, slots, flags)
        if n == 0:
            continue
        for k in range(n):
            s = slots[k]
            for r in range(9):
                near_tri[r, k] = tri[r, s]
        _run_pairs(ax, ay, az, bx, by, bz, limit, near_tri, 0, n, scratch)
        for k in range(n):
            d2 = pair[7 * RUN + k]
            near = (pair[9 * RUN + k] != DROPPED) & (d2 <= limit)
            s = np.uint64(slots[k])
            region = np.uint64(pair[8 * RUN + k])
            feature = np.uint64(tri_feat[s, region])
            was = seen[feature]
            seen[feature] = was | near
            row = np.uint64(min(count, cap))
            out_f[row, 0], out_f[row, 1], out_f[row, 2], out_f[row, 3] = pair[k], pair[RUN + k], pair[2 * RUN + k], d2
            out_f[row, 7], out_f[row, 8], out_f[row, 9] = pair[3 * RUN + k], pair[4 * RUN + k], pair[5 * RUN + k]
            out_f[row, 10] = pair[6 * RUN + k]
            out_i[row, 0], out_i[row, 1], out_i[row, 2] = feature, s, region
            count += near & (not was)
    return count


@njit(cache=True)
def _finish_segment_rows(count, feat_normals, offsets, perm, seen, out_f, out_i):
    """Complete the rows :func:`_scan_segment_run` recorded and clear their ``seen`` flags:
    distance, constraint normal and ``(feature, kind, id within kind, face)``."""
    for row in range(min(count, out_f.shape[0] - 1)):
        feature, s, region = out_i[row, 0], out_i[row, 1], out_i[row, 2]
        seen[feature] = False
        d = np.sqrt(out_f[row, 3])
        out_f[row, 3] = d
        out_f[row, 11] = feat_normals[feature, 0]
        out_f[row, 12] = feat_normals[feature, 1]
        out_f[row, 13] = feat_normals[feature, 2]
        if region == REGION_FACE or d <= ON_SURFACE_MM:
            out_f[row, 4] = out_f[row, 11]
            out_f[row, 5] = out_f[row, 12]
            out_f[row, 6] = out_f[row, 13]
        else:
            inv = 1.0 / d
            out_f[row, 4] = (out_f[row, 7] - out_f[row, 0]) * inv
            out_f[row, 5] = (out_f[row, 8] - out_f[row, 1]) * inv
            out_f[row, 6] = (out_f[row, 9] - out_f[row, 2]) * inv
        kind = 2 * (region >= 1) - (region >= 4)  # face 0, vertex 1-3 -> 2, edge 4-6 -> 1
        out_i[row, 1], out_i[row, 2], out_i[row, 3] = kind, feature - offsets[kind], perm[s]
    if count >= out_f.shape[0]:
        seen[:] = False  # features past the capacity were not kept: clear them all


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
    closest point (:func:`_scan_segment_run`); a feature found through several triangles is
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
        From :func:`segment_outputs` (``cap + 1`` rows); rows as in the module notes.

    Returns
    -------
    int
        Number of features; when it exceeds ``cap`` only the first ``cap`` are written
        (call again with larger buffers).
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
                ax, ay, az, bx, by, bz, limit, run_start, run_end, tri, tri_feat, seen, scratch, out_f, out_i, count
            )
            run_start, run_end = start, end
    count = _scan_segment_run(
        ax, ay, az, bx, by, bz, limit, run_start, run_end, tri, tri_feat, seen, scratch, out_f, out_i, count
    )
    _finish_segment_rows(count, feat_normals, offsets, perm, seen, out_f, out_i)
    return count
