"""Exact closest point on a triangle, with the feature it lies on (numba, float64)."""

from __future__ import annotations

import numpy as np
from numba import njit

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
        u, x, y, z = _segment(px, py, pz, t[s, 3 * a], t[s, 3 * a + 1], t[s, 3 * a + 2], t[s, 3 * b], t[s, 3 * b + 1],
                              t[s, 3 * b + 2])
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


@njit(cache=True)
def closest_on_triangle(px, py, pz, t, s):
    """Closest point on triangle ``t[s]`` (9 floats: a, b, c) to p, and its region code.

    Ericson, Real-Time Collision Detection, 5.1.5: Voronoi regions of the vertices,
    then the edges, then the face. Zero-area triangles are handled as their edges. The
    triangle array and row are passed, not a row view: a view costs a reference-count
    round trip per triangle, a third of the test's time in the tree's scans.

    Returns
    -------
    tuple
        ``(cx, cy, cz, region)`` with region one of the ``REGION_*`` codes.
    """
    ax, ay, az = t[s, 0], t[s, 1], t[s, 2]
    abx, aby, abz = t[s, 3] - ax, t[s, 4] - ay, t[s, 5] - az
    acx, acy, acz = t[s, 6] - ax, t[s, 7] - ay, t[s, 8] - az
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
    bpx, bpy, bpz = px - t[s, 3], py - t[s, 4], pz - t[s, 5]
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return t[s, 3], t[s, 4], t[s, 5], REGION_V1
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return ax + v * abx, ay + v * aby, az + v * abz, REGION_E01
    cpx, cpy, cpz = px - t[s, 6], py - t[s, 7], pz - t[s, 8]
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return t[s, 6], t[s, 7], t[s, 8], REGION_V2
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return ax + w * acx, ay + w * acy, az + w * acz, REGION_E20
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        bx, by, bz = t[s, 3], t[s, 4], t[s, 5]
        return bx + w * (t[s, 6] - bx), by + w * (t[s, 7] - by), bz + w * (t[s, 8] - bz), REGION_E12
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    return ax + abx * v + acx * w, ay + aby * v + acy * w, az + abz * v + acz * w, REGION_FACE
