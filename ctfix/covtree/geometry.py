"""Exact closest point on a triangle, with the feature it lies on (numba, float64).

Triangles are stored column-wise: ``t`` is (9, M), rows ``ax ay az bx by bz cx cy cz``,
so that :func:`closest_on_triangles` can test a run of consecutive triangles with SIMD
loads; :func:`closest_on_triangle` tests one.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Triangles per call of closest_on_triangles; its output rows are this far apart.
RUN = 64
# Rows of its output: closest point (x, y, z), distance, region code.
RUN_ROWS = 5

# Region codes: which feature of the triangle holds the closest point.
REGION_FACE = 0
REGION_V0, REGION_V1, REGION_V2 = 1, 2, 3
REGION_E01, REGION_E12, REGION_E20 = 4, 5, 6


@njit(cache=True, inline="always")
def _segment(px, py, pz, ax, ay, az, bx, by, bz):
    """Closest point on segment ab: (t in [0, 1], x, y, z)."""
    dx, dy, dz = bx - ax, by - ay, bz - az
    den = dx * dx + dy * dy + dz * dz
    t = 0.0
    if den > 0.0:
        t = ((px - ax) * dx + (py - ay) * dy + (pz - az) * dz) / den
        t = min(max(t, 0.0), 1.0)
    return t, ax + t * dx, ay + t * dy, az + t * dz


@njit(cache=True)
def _degenerate_triangle(px, py, pz, t, s):
    # A zero-area triangle is three segments; its closest point is on one of them.
    best = np.inf
    cx = cy = cz = 0.0
    region = REGION_V0
    for k in range(3):
        a, b = k, (k + 1) % 3
        u, x, y, z = _segment(
            px, py, pz, t[3 * a, s], t[3 * a + 1, s], t[3 * a + 2, s], t[3 * b, s], t[3 * b + 1, s], t[3 * b + 2, s]
        )
        d2 = (px - x) ** 2 + (py - y) ** 2 + (pz - z) ** 2
        if d2 < best:
            best, cx, cy, cz = d2, x, y, z
            if u <= 0.0:
                region = REGION_V0 + a
            elif u >= 1.0:
                region = REGION_V0 + b
            else:
                region = REGION_E01 + k
    return cx, cy, cz, region


@njit(cache=True, inline="always")
def _corner_and_edges(t, s):
    """Vertex a and edges ab, ac of triangle s."""
    ax, ay, az = t[0, s], t[1, s], t[2, s]
    return ax, ay, az, t[3, s] - ax, t[4, s] - ay, t[5, s] - az, t[6, s] - ax, t[7, s] - ay, t[8, s] - az


@njit(cache=True)
def closest_on_triangle(px, py, pz, t, s):
    """Closest point on triangle ``t[:, s]`` (a, b, c) to p, and its region code.

    Ericson, Real-Time Collision Detection, 5.1.5: Voronoi regions of the vertices,
    then the edges, then the face. Zero-area triangles are handled as their edges. The
    triangle array and column are passed, not a view: a view costs a reference-count
    round trip per triangle.

    Returns
    -------
    tuple
        ``(cx, cy, cz, region)`` with region one of the ``REGION_*`` codes.
    """
    ax, ay, az, abx, aby, abz, acx, acy, acz = _corner_and_edges(t, s)
    nx = aby * acz - abz * acy
    ny = abz * acx - abx * acz
    nz = abx * acy - aby * acx
    if nx * nx + ny * ny + nz * nz <= 1e-24:
        return _degenerate_triangle(px, py, pz, t, s)
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return ax, ay, az, REGION_V0
    bpx, bpy, bpz = px - t[3, s], py - t[4, s], pz - t[5, s]
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return t[3, s], t[4, s], t[5, s], REGION_V1
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return ax + v * abx, ay + v * aby, az + v * abz, REGION_E01
    cpx, cpy, cpz = px - t[6, s], py - t[7, s], pz - t[8, s]
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return t[6, s], t[7, s], t[8, s], REGION_V2
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return ax + w * acx, ay + w * acy, az + w * acz, REGION_E20
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        bx, by, bz = t[3, s], t[4, s], t[5, s]
        return bx + w * (t[6, s] - bx), by + w * (t[7, s] - by), bz + w * (t[8, s] - bz), REGION_E12
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    return ax + abx * v + acx * w, ay + aby * v + acy * w, az + abz * v + acz * w, REGION_FACE


@njit(cache=True, inline="always")
def _take(holds, nv, nw, den, region, state):
    """``(nv, nw, den, region)`` if ``holds``, else ``state``: a select, not a branch."""
    return (
        (nv if holds else state[0]),
        (nw if holds else state[1]),
        (den if holds else state[2]),
        (region if holds else state[3]),
    )


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def closest_on_triangles(px, py, pz, t, s0, s1, out):
    """Closest points on the triangles in slots ``[s0, s1)`` (at most :data:`RUN`) to p.

    Ericson's region tests (as in :func:`closest_on_triangle`, in the same order, so
    ties go the same way) written as selects, not branches, so the loop compiles to SIMD
    code: the regions of neighbouring triangles are unpredictable and a mispredicted
    branch cost more than the whole test. ``d3..d6`` come from ``d1, d2`` and the
    triangle's Gram matrix, and products may be fused (``contract``), which rounds
    differently from Ericson's direct dot products: a point on a region boundary may be
    given the neighbouring region, at the same closest point. Divisions by zero in
    unselected lanes are harmless (``error_model="numpy"``).

    Parameters
    ----------
    t : numpy.ndarray
        (9, M) triangle vertices, mm.
    out : numpy.ndarray
        (RUN_ROWS * RUN,) flat, so that its rows are compile-time offsets (numba then
        vectorises the stores): for the k-th triangle, row r at ``r * RUN + k``: closest
        point (rows 0-2), distance (3) and the region code as a float (4), or -1 for a
        zero-area triangle or a sliver, left to :func:`closest_on_triangle`.
    """
    for k in range(min(s1 - s0, RUN)):  # never past ``out``: numba does not check
        # An unsigned index has no negative-index wraparound, so the loads are affine
        # in k and LLVM emits vector loads rather than gathers (the tests 1.3x faster).
        s = np.uint64(s0 + k)
        ax, ay, az, abx, aby, abz, acx, acy, acz = _corner_and_edges(t, s)
        d00 = abx * abx + aby * aby + abz * abz
        d01 = abx * acx + aby * acy + abz * acz
        d11 = acx * acx + acy * acy + acz * acz
        # |ab x ac|^2 from the Gram matrix (Lagrange's identity), cheaper than the cross
        # product; its rounding error is ~1e-16 d00 d11, so this flags every triangle
        # the scalar test calls zero-area, and slivers too (which it handles exactly).
        zero_area = d00 * d11 - d01 * d01 <= 1e-12 * (d00 * d11) + 1e-24
        apx, apy, apz = px - ax, py - ay, pz - az
        d1 = abx * apx + aby * apy + abz * apz
        d2 = acx * apx + acy * apy + acz * apz
        d3, d4 = d1 - d00, d2 - d01
        d5, d6 = d1 - d01, d2 - d11
        vc = d1 * d4 - d3 * d2
        vb = d5 * d2 - d1 * d6
        va = d3 * d6 - d5 * d4
        # The point is a + (nv ab + nw ac) / den. Ericson's tests are applied last to
        # first, so the first that holds decides.
        state = (vb, vc, va + vb + vc, REGION_FACE)
        state = _take((va <= 0.0) & (d4 >= d3) & (d5 >= d6), d5 - d6, d4 - d3, (d4 - d3) + (d5 - d6), REGION_E12, state)
        state = _take((vb <= 0.0) & (d2 >= 0.0) & (d6 <= 0.0), 0.0, d2, d2 - d6, REGION_E20, state)
        state = _take((d6 >= 0.0) & (d5 <= d6), 0.0, 1.0, 1.0, REGION_V2, state)
        state = _take((vc <= 0.0) & (d1 >= 0.0) & (d3 <= 0.0), d1, 0.0, d1 - d3, REGION_E01, state)
        state = _take((d3 >= 0.0) & (d4 <= d3), 1.0, 0.0, 1.0, REGION_V1, state)
        nv, nw, den, region = _take((d1 <= 0.0) & (d2 <= 0.0), 0.0, 0.0, 1.0, REGION_V0, state)
        region = -1 if zero_area else region
        inv = 1.0 / den
        v = nv * inv
        w = nw * inv
        x = ax + abx * v + acx * w
        y = ay + aby * v + acy * w
        z = az + abz * v + acz * w
        dx, dy, dz = px - x, py - y, pz - z
        out[k] = x
        out[RUN + k] = y
        out[2 * RUN + k] = z
        out[3 * RUN + k] = np.sqrt(dx * dx + dy * dy + dz * dz)
        out[4 * RUN + k] = region
