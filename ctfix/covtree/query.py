"""Query kernels (numba, float64, no allocation): closest point and features near p.

Per-slot triangle data is stored in slot order for locality: ``tri`` (9, M) vertex
coordinates (see :mod:`ctfix.covtree.geometry`) and ``tri_feat`` (M, 7) global feature
ids ``[face, v0, v1, v2, e01, e12, e20]``, so a region code indexes ``tri_feat``
directly. ``stack`` is a caller-owned (depth + 2, 2) float64 scratch array of (node,
box d^2).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ctfix.covtree.geometry import REGION_FACE, RUN, RUN_ROWS, closest_on_triangle, closest_on_triangles

ON_SURFACE_MM = 1e-12
# The features query tests every triangle of a subtree this small rather than
# descending: the SIMD test of a run costs less than the node visits it saves.
SCAN_SLOTS = 32
# Runs are widened to multiples of this many slots so the SIMD loop has no scalar tail;
# the extra triangles are tested like any other (their features are real, if near).
ALIGN_SLOTS = 8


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
    if 0 <= warm < tri.shape[1]:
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
        slot, region, feature = closest_point_kernel(
            points[k, 0], points[k, 1], points[k, 2], start, nodes_f, nodes_i, tri, tri_feat, feat_normals, stack, row
        )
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


def feature_workspace(n_features: int) -> tuple:
    """Scratch for :func:`features_kernel`: ``(seen, scratch)``.

    ``n_features`` is the mesh's faces + edges + vertices; ``seen`` is all False between
    calls, so one workspace serves every caller of a tree (one at a time).
    """
    return np.zeros(n_features, np.bool_), np.empty(RUN_ROWS * RUN)


def feature_outputs(capacity: int) -> tuple:
    """Output buffers for :func:`features_kernel`: ``(out_f, out_i)``.

    ``capacity`` features fit; each buffer holds one more row, which absorbs writes past
    the capacity.
    """
    return np.empty((capacity + 1, 7)), np.empty((capacity + 1, 4), np.int64)


@njit(cache=True, error_model="numpy")
def _scan_run(px, py, pz, radius, hx, hy, hz, start, end, tri, tri_feat, seen, scratch, out_f, out_i, count):
    """Record the features of the triangles in slots ``[start, end)``; returns the count.

    A near triangle's row (closest point, distance; feature, slot, region) is written at
    ``count``, which advances only when its feature is new: that is not a branch, since
    it cannot be predicted. Far triangles are skipped with one, which predicts well
    (they come in runs of neighbouring slots). :func:`_finish_rows` completes the rows.
    """
    cap = out_f.shape[0] - 1
    start -= start % ALIGN_SLOTS
    end = min(end + (-end) % ALIGN_SLOTS, tri.shape[1])
    for s0 in range(start, end, RUN):
        s1 = min(s0 + RUN, end)
        closest_on_triangles(px, py, pz, tri, s0, s1, scratch)
        for k in range(s1 - s0):
            s = np.uint64(s0 + k)
            region = int(scratch[4 * RUN + k])
            if region < 0:  # zero-area or a sliver: the scalar test decides
                x, y, z, region = closest_on_triangle(px, py, pz, tri, s)
                scratch[k], scratch[RUN + k], scratch[2 * RUN + k] = x, y, z
                scratch[3 * RUN + k] = np.sqrt((px - x) ** 2 + (py - y) ** 2 + (pz - z) ** 2)
            if radius >= 0.0:
                near = scratch[3 * RUN + k] <= radius
            else:
                near = (
                    (abs(px - scratch[k]) <= hx)
                    & (abs(py - scratch[RUN + k]) <= hy)
                    & (abs(pz - scratch[2 * RUN + k]) <= hz)
                )
            if not near:
                continue
            feature = np.uint64(tri_feat[s, np.uint64(region)])
            was = seen[feature]
            seen[feature] = True
            row = np.uint64(min(count, cap))
            for j in range(4):
                out_f[row, j] = scratch[j * RUN + k]
            out_i[row, 0], out_i[row, 1], out_i[row, 2] = feature, s, region
            count += not was
    return count


@njit(cache=True)
def _finish_rows(px, py, pz, count, feat_normals, offsets, perm, seen, out_f, out_i):
    """Complete the rows :func:`_scan_run` recorded and clear their ``seen`` flags.

    Each row gets its constraint normal and ``(feature, kind, id within kind, face)``,
    once per feature rather than once per triangle that found it.
    """
    for row in range(min(count, out_f.shape[0] - 1)):
        feature, s, region = out_i[row, 0], np.uint64(out_i[row, 1]), out_i[row, 2]
        f = np.uint64(feature)
        seen[f] = False
        d = out_f[row, 3]
        if region == REGION_FACE or d <= ON_SURFACE_MM:
            out_f[row, 4] = feat_normals[f, 0]
            out_f[row, 5] = feat_normals[f, 1]
            out_f[row, 6] = feat_normals[f, 2]
        else:
            inv = 1.0 / d  # one division, not three
            out_f[row, 4] = (px - out_f[row, 0]) * inv
            out_f[row, 5] = (py - out_f[row, 1]) * inv
            out_f[row, 6] = (pz - out_f[row, 2]) * inv
        kind = 2 * (region >= 1) - (region >= 4)  # face 0, vertex 1-3 -> 2, edge 4-6 -> 1
        out_i[row, 1], out_i[row, 2], out_i[row, 3] = kind, feature - offsets[kind], perm[s]
    if count >= out_f.shape[0]:
        seen[:] = False  # features past the capacity were not kept: clear them all


@njit(cache=True)
def features_kernel(
    px,
    py,
    pz,
    radius,
    hx,
    hy,
    hz,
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
    """Every feature whose closest point to p lies within a ball or an axis-aligned box.

    Each triangle near p contributes the feature holding its closest point to p; a
    feature found through several triangles is reported once. A node whose box lies
    wholly inside the ball (or box), or that holds at most :data:`SCAN_SLOTS`
    triangles, has all its triangles tested without visiting its children (a subtree's
    triangles are one contiguous slot range); adjacent ranges are tested as one run.

    Parameters
    ----------
    radius : float
        Ball radius in mm, or a negative value to use the box ``|c - p| <= (hx, hy, hz)``.
    offsets : numpy.ndarray
        (3,) first global feature id of faces, edges and vertices.
    perm : numpy.ndarray
        Face id of each slot.
    seen, scratch, out_f, out_i : numpy.ndarray
        From :func:`feature_workspace` and :func:`feature_outputs`. ``seen`` (one flag
        per feature) is all False between calls. ``out_f`` (cap + 1, 7): closest point (3), distance, constraint
        normal (3): the face normal for a face interior, else (p - c) / |p - c|, or the
        pseudonormal when p is on it. ``out_i`` (cap + 1, 4): global feature id, feature
        kind, feature id within its kind, face of the triangle that found it.

    Returns
    -------
    int
        Number of features; when it exceeds ``cap`` only the first ``cap`` are written.
    """
    limit = radius * radius if radius >= 0.0 else hx * hx + hy * hy + hz * hz
    count = 0
    run_start = run_end = 0
    stack[0, 0] = 0.0
    top = 1
    while top > 0:
        top -= 1
        node = np.uint64(stack[top, 0])
        near2, far2 = _box_near_far(nodes_f, node, px, py, pz)
        if near2 > limit:
            continue
        start, end = nodes_i[node, 0], nodes_i[node, 1]
        if nodes_i[node, 2] >= 0 and end - start > SCAN_SLOTS:
            inside = far2 <= limit if radius >= 0.0 else _box_in_travel_box(nodes_f, node, px, py, pz, hx, hy, hz)
            if not inside:
                stack[top, 0] = nodes_i[node, 2]
                stack[top + 1, 0] = nodes_i[node, 3]
                top += 2
                continue
        if end == run_start:
            run_start = start
        elif start == run_end:
            run_end = end
        else:
            count = _scan_run(
                px, py, pz, radius, hx, hy, hz, run_start, run_end, tri, tri_feat, seen, scratch, out_f, out_i, count
            )
            run_start, run_end = start, end
    count = _scan_run(
        px, py, pz, radius, hx, hy, hz, run_start, run_end, tri, tri_feat, seen, scratch, out_f, out_i, count
    )
    _finish_rows(px, py, pz, count, feat_normals, offsets, perm, seen, out_f, out_i)
    return count
