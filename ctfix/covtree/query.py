"""Query kernels (numba, float64, no allocation): closest point and features near p.

Per-slot triangle data is stored in slot order for locality: ``tri`` (M, 9) vertex
coordinates and ``tri_feat`` (M, 7) global feature ids ``[face, v0, v1, v2, e01, e12,
e20]``, so a region code from :func:`closest_on_triangle` indexes ``tri_feat`` directly.
``stack`` is a caller-owned (depth + 2, 2) float64 scratch array of (node, box d^2).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ctfix.covtree.geometry import REGION_FACE, closest_on_triangle

ON_SURFACE_MM = 1e-12


@njit(cache=True, inline="always")
def _box_near_far(nodes_f, node, px, py, pz):
    """Squared distances from p to the nearest and the farthest point of the node's box."""
    near2 = 0.0
    far2 = 0.0
    for r in range(3):
        q = nodes_f[node, 3 * r] * px + nodes_f[node, 3 * r + 1] * py + nodes_f[node, 3 * r + 2] * pz
        lo = nodes_f[node, 9 + r]
        hi = nodes_f[node, 12 + r]
        if q < lo:
            near2 += (lo - q) * (lo - q)
        elif q > hi:
            near2 += (q - hi) * (q - hi)
        far = max(q - lo, hi - q)
        far2 += far * far
    return near2, far2


@njit(cache=True, inline="always")
def _box_d2(nodes_f, node, px, py, pz):
    """Squared distance from p to the node's box (inlined: the unused far term is dropped)."""
    return _box_near_far(nodes_f, node, px, py, pz)[0]


@njit(cache=True)
def closest_point_kernel(px, py, pz, warm, nodes_f, nodes_i, tri, tri_feat, feat_normals, stack, out):
    """Exact closest point on the mesh to p.

    Parameters
    ----------
    px, py, pz : float
        Query point, mm.
    warm : int
        Slot of a triangle likely near p (e.g. the previous answer), or -1.
    out : numpy.ndarray
        (8,) receives closest point (3), distance, signed distance, feature normal (3).

    Returns
    -------
    tuple of int
        ``(slot, region, feature_id)``.
    """
    best = np.inf
    slot, region = -1, 0
    cx = cy = cz = 0.0
    if 0 <= warm < tri.shape[0]:
        x, y, z, reg = closest_on_triangle(px, py, pz, tri, warm)
        best = (px - x) ** 2 + (py - y) ** 2 + (pz - z) ** 2
        slot, region, cx, cy, cz = warm, reg, x, y, z
    stack[0, 0] = 0.0
    stack[0, 1] = _box_d2(nodes_f, 0, px, py, pz)
    top = 1
    while top > 0:
        top -= 1
        if stack[top, 1] >= best:
            continue
        node = int(stack[top, 0])
        left = nodes_i[node, 2]
        if left < 0:
            for s in range(nodes_i[node, 0], nodes_i[node, 1]):
                x, y, z, reg = closest_on_triangle(px, py, pz, tri, s)
                d2 = (px - x) ** 2 + (py - y) ** 2 + (pz - z) ** 2
                if d2 < best:
                    best, slot, region, cx, cy, cz = d2, s, reg, x, y, z
            continue
        right = nodes_i[node, 3]
        dl = _box_d2(nodes_f, left, px, py, pz)
        dr = _box_d2(nodes_f, right, px, py, pz)
        near, d_near, far, d_far = (left, dl, right, dr) if dl <= dr else (right, dr, left, dl)
        # Push the farther child first so the nearer one is searched first.
        if d_far < best:
            stack[top, 0], stack[top, 1] = far, d_far
            top += 1
        if d_near < best:
            stack[top, 0], stack[top, 1] = near, d_near
            top += 1
    feature = tri_feat[slot, region]
    dist = np.sqrt(best)
    nx, ny, nz = feat_normals[feature, 0], feat_normals[feature, 1], feat_normals[feature, 2]
    side = (px - cx) * nx + (py - cy) * ny + (pz - cz) * nz
    out[0], out[1], out[2], out[3] = cx, cy, cz, dist
    out[4] = dist if side >= 0.0 else -dist
    out[5], out[6], out[7] = nx, ny, nz
    return slot, region, feature


@njit(cache=True)
def closest_points_kernel(points, warm, nodes_f, nodes_i, tri, tri_feat, feat_normals, stack, out_f, out_i):
    """Batch closest points.

    ``warm`` (K,) holds a slot per point to start from (-1: the previous point's answer,
    which suits a path); ICP passes each point's slot from the previous iteration.
    ``out_f`` (K, 8) as in :func:`closest_point_kernel`; ``out_i`` (K, 3) slot, region,
    feature id.
    """
    previous = -1
    row = np.empty(8)
    for k in range(points.shape[0]):
        start = warm[k] if warm[k] >= 0 else previous
        slot, region, feature = closest_point_kernel(points[k, 0], points[k, 1], points[k, 2], start, nodes_f,
                                                     nodes_i, tri, tri_feat, feat_normals, stack, row)
        out_f[k] = row
        out_i[k, 0], out_i[k, 1], out_i[k, 2] = slot, region, feature
        previous = slot


@njit(cache=True, inline="always")
def _box_in_travel_box(nodes_f, node, px, py, pz, hx, hy, hz):
    """Whether the node's box lies wholly within the axis-aligned box ``p +- h``."""
    h = (hx, hy, hz)
    pw = (px, py, pz)
    for i in range(3):
        # The box's extent along world axis i: centre and half-width of its rotated frame.
        centre = 0.0
        half = 0.0
        for r in range(3):
            axis = nodes_f[node, 3 * r + i]
            centre += axis * 0.5 * (nodes_f[node, 9 + r] + nodes_f[node, 12 + r])
            half += abs(axis) * 0.5 * (nodes_f[node, 12 + r] - nodes_f[node, 9 + r])
        if abs(centre - pw[i]) + half > h[i]:
            return False
    return True


@njit(cache=True)
def features_kernel(px, py, pz, radius, hx, hy, hz, nodes_f, nodes_i, tri, tri_feat, feat_normals,
                    offsets, perm, stamp, stack, out_f, out_i):
    """Every feature whose closest point to p lies within a ball or an axis-aligned box.

    Each triangle near p contributes the feature holding its closest point to p; a
    feature found through several triangles is reported once (``stamp`` holds, per
    feature, the id of the last query that reported it; ``stamp[-1]`` is the counter).
    A node whose box lies wholly inside the ball (or box) has all its triangles scanned
    without visiting its children: a subtree's triangles are one contiguous slot range.

    Parameters
    ----------
    radius : float
        Ball radius in mm, or a negative value to use the box ``|c - p| <= (hx, hy, hz)``.
    offsets : numpy.ndarray
        (3,) first global feature id of faces, edges and vertices.
    perm : numpy.ndarray
        Face id of each slot.
    out_f : numpy.ndarray
        (cap, 7): closest point (3), distance, constraint normal (3): the face normal for
        a face interior, else (p - c) / |p - c|, or the pseudonormal when p is on it.
    out_i : numpy.ndarray
        (cap, 4): global feature id, feature kind, feature id within its kind, face of
        the triangle that found it.

    Returns
    -------
    int
        Number of features; when it exceeds ``cap`` only the first ``cap`` are written.
    """
    use_ball = radius >= 0.0
    limit = radius * radius if use_ball else hx * hx + hy * hy + hz * hz
    stamp[-1] += 1
    query = stamp[-1]
    count = 0
    cap = out_f.shape[0]
    stack[0, 0] = 0.0
    top = 1
    while top > 0:
        top -= 1
        node = int(stack[top, 0])
        near2, far2 = _box_near_far(nodes_f, node, px, py, pz)
        if near2 > limit:
            continue
        left = nodes_i[node, 2]
        inside = far2 <= limit if use_ball else _box_in_travel_box(nodes_f, node, px, py, pz, hx, hy, hz)
        if left >= 0 and not inside:
            stack[top, 0] = left
            stack[top + 1, 0] = nodes_i[node, 3]
            top += 2
            continue
        for s in range(nodes_i[node, 0], nodes_i[node, 1]):
            x, y, z, reg = closest_on_triangle(px, py, pz, tri, s)
            dx, dy, dz = px - x, py - y, pz - z
            d2 = dx * dx + dy * dy + dz * dz
            if use_ball:
                if d2 > limit:
                    continue
            elif abs(dx) > hx or abs(dy) > hy or abs(dz) > hz:
                continue
            feature = tri_feat[s, reg]
            if stamp[feature] == query:
                continue
            stamp[feature] = query
            if count < cap:
                d = np.sqrt(d2)
                out_f[count, 0], out_f[count, 1], out_f[count, 2], out_f[count, 3] = x, y, z, d
                if reg == REGION_FACE or d <= ON_SURFACE_MM:
                    out_f[count, 4] = feat_normals[feature, 0]
                    out_f[count, 5] = feat_normals[feature, 1]
                    out_f[count, 6] = feat_normals[feature, 2]
                else:
                    out_f[count, 4], out_f[count, 5], out_f[count, 6] = dx / d, dy / d, dz / d
                kind = 2 if feature >= offsets[2] else (1 if feature >= offsets[1] else 0)
                out_i[count, 0], out_i[count, 1] = feature, kind
                out_i[count, 2], out_i[count, 3] = feature - offsets[kind], perm[s]
            count += 1
    return count
