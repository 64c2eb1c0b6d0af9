"""Tree construction (numba): covariance frames, oriented boxes, mean splits.

Layout, all flat arrays:

- ``nodes_f`` (n, 15) float64: rows 0-8 the node frame R (row-major; its rows are the
  principal axes of the triangles' centroids, largest variance first, right-handed),
  9-11 and 12-14 the box minimum and maximum of ``R @ v`` over every vertex of the
  node's triangles. A point's squared distance to the box is exact in that frame.
- ``nodes_i`` (n, 4) int64: first and one-past-last slot of the node's triangles,
  then the left and right child (-1 for a leaf).
- ``perm`` (M,): face id at each slot; a node's triangles are a contiguous slot range.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _jacobi_eigen(a, vecs):
    """Eigen-decompose symmetric 3x3 ``a`` in place (cyclic Jacobi); columns of ``vecs``.

    Allocation-free: the build calls it once per node, and a LAPACK call with its
    temporaries costs more than the rest of the node's work.
    """
    for r in range(3):
        for c in range(3):
            vecs[r, c] = 1.0 if r == c else 0.0
    for _ in range(32):
        off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
        scale = a[0, 0] * a[0, 0] + a[1, 1] * a[1, 1] + a[2, 2] * a[2, 2]
        if off <= 1e-30 * scale or off == 0.0:
            break
        for p, q in ((0, 1), (0, 2), (1, 2)):
            apq = a[p, q]
            if apq == 0.0:
                continue
            theta = (a[q, q] - a[p, p]) / (2.0 * apq)
            t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + np.sqrt(theta * theta + 1.0))
            c = 1.0 / np.sqrt(t * t + 1.0)
            s = t * c
            for k in range(3):
                akp, akq = a[k, p], a[k, q]
                a[k, p], a[k, q] = c * akp - s * akq, s * akp + c * akq
            for k in range(3):
                apk, aqk = a[p, k], a[q, k]
                a[p, k], a[q, k] = c * apk - s * aqk, s * apk + c * aqk
            for k in range(3):
                vkp, vkq = vecs[k, p], vecs[k, q]
                vecs[k, p], vecs[k, q] = c * vkp - s * vkq, s * vkp + c * vkq


@njit(cache=True)
def _frame(cent, start, end, cov, vecs, frame):
    """Principal axes of the centroids in [start, end) into ``frame`` rows; returns the mean."""
    n = end - start
    mx = my = mz = 0.0
    for s in range(start, end):
        mx += cent[s, 0]
        my += cent[s, 1]
        mz += cent[s, 2]
    mx, my, mz = mx / n, my / n, mz / n
    cxx = cxy = cxz = cyy = cyz = czz = 0.0
    for s in range(start, end):
        dx, dy, dz = cent[s, 0] - mx, cent[s, 1] - my, cent[s, 2] - mz
        cxx += dx * dx
        cxy += dx * dy
        cxz += dx * dz
        cyy += dy * dy
        cyz += dy * dz
        czz += dz * dz
    cov[0, 0], cov[0, 1], cov[0, 2] = cxx, cxy, cxz
    cov[1, 0], cov[1, 1], cov[1, 2] = cxy, cyy, cyz
    cov[2, 0], cov[2, 1], cov[2, 2] = cxz, cyz, czz
    _jacobi_eigen(cov, vecs)
    # Order by decreasing eigenvalue; the third axis is the cross product (right-handed).
    i0, i1, i2 = 0, 1, 2
    if cov[i0, i0] < cov[i1, i1]:
        i0, i1 = i1, i0
    if cov[i1, i1] < cov[i2, i2]:
        i1, i2 = i2, i1
    if cov[i0, i0] < cov[i1, i1]:
        i0, i1 = i1, i0
    for k in range(3):
        frame[0, k] = vecs[k, i0]
        frame[1, k] = vecs[k, i1]
    frame[2, 0] = frame[0, 1] * frame[1, 2] - frame[0, 2] * frame[1, 1]
    frame[2, 1] = frame[0, 2] * frame[1, 0] - frame[0, 0] * frame[1, 2]
    frame[2, 2] = frame[0, 0] * frame[1, 1] - frame[0, 1] * frame[1, 0]
    return mx, my, mz


@njit(cache=True, inline="always")
def _swap(i, j, proj, perm, cent, tri):
    proj[i], proj[j] = proj[j], proj[i]
    perm[i], perm[j] = perm[j], perm[i]
    for a in range(3):
        cent[i, a], cent[j, a] = cent[j, a], cent[i, a]
    for a in range(9):
        tri[a, i], tri[a, j] = tri[a, j], tri[a, i]


@njit(cache=True)
def build_tree(vertices, faces, leaf_size):
    """Build the tree over the triangles of a mesh (vertices (N, 3), faces (M, 3)).

    Returns
    -------
    tuple
        ``(nodes_f, nodes_i, perm, depth, tri_slots)``; ``tri_slots`` (9, M) holds the
        triangles' vertices column by column in slot order, which the queries read.
    """
    m = faces.shape[0]
    # Triangles and centroids are kept in slot order and swapped along with ``perm``,
    # so every pass over a node reads memory sequentially.
    tri = np.empty((9, m))
    cent = np.empty((m, 3))
    for f in range(m):
        for v in range(3):
            for a in range(3):
                tri[3 * v + a, f] = vertices[faces[f, v], a]
        for a in range(3):
            cent[f, a] = (tri[a, f] + tri[3 + a, f] + tri[6 + a, f]) / 3.0
    perm = np.arange(m)
    # Untouched capacity costs no memory; only the rows written are ever resident.
    cap = max(2 * m - 1, 1)
    nodes_f = np.empty((cap, 15))
    nodes_i = np.empty((cap, 4), dtype=np.int64)
    nodes_i[0, 0], nodes_i[0, 1], nodes_i[0, 2], nodes_i[0, 3] = 0, m, -1, -1
    n_nodes = 1
    work = np.empty((cap, 2), dtype=np.int64)  # (node, depth); only depth + 2 rows are used
    work[0, 0], work[0, 1] = 0, 0
    top, depth = 1, 0
    proj = np.empty(m)
    cov, vecs, frame = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    lo, hi = np.empty(3), np.empty(3)
    while top > 0:
        top -= 1
        node, level = work[top, 0], work[top, 1]
        depth = max(depth, level)
        start, end = nodes_i[node, 0], nodes_i[node, 1]
        mx, my, mz = _frame(cent, start, end, cov, vecs, frame)
        for r in range(3):
            lo[r], hi[r] = np.inf, -np.inf
        for s in range(start, end):
            for v in range(3):
                x, y, z = tri[3 * v, s], tri[3 * v + 1, s], tri[3 * v + 2, s]
                for r in range(3):
                    q = frame[r, 0] * x + frame[r, 1] * y + frame[r, 2] * z
                    lo[r] = min(lo[r], q)
                    hi[r] = max(hi[r], q)
        for r in range(3):
            for c in range(3):
                nodes_f[node, 3 * r + c] = frame[r, c]
            nodes_f[node, 9 + r] = lo[r]
            nodes_f[node, 12 + r] = hi[r]
        count = end - start
        if count <= leaf_size:
            continue
        # Split at the mean along the first axis (in-place two-pointer partition).
        split = frame[0, 0] * mx + frame[0, 1] * my + frame[0, 2] * mz
        for s in range(start, end):
            proj[s] = frame[0, 0] * cent[s, 0] + frame[0, 1] * cent[s, 1] + frame[0, 2] * cent[s, 2]
        i, j = start, end - 1
        while i <= j:
            if proj[i] < split:
                i += 1
            else:
                _swap(i, j, proj, perm, cent, tri)
                j -= 1
        mid = i
        if mid == start or mid == end:
            # All centroids on one side (coincident centroids): split by count instead.
            order = start + np.argsort(proj[start:end])
            perm[start:end] = perm[order]
            cent[start:end] = cent[order]
            tri[:, start:end] = tri[:, order]
            mid = start + count // 2
        left, right = n_nodes, n_nodes + 1
        n_nodes += 2
        nodes_i[node, 2], nodes_i[node, 3] = left, right
        nodes_i[left, 0], nodes_i[left, 1], nodes_i[left, 2], nodes_i[left, 3] = start, mid, -1, -1
        nodes_i[right, 0], nodes_i[right, 1], nodes_i[right, 2], nodes_i[right, 3] = mid, end, -1, -1
        work[top, 0], work[top, 1] = left, level + 1
        work[top + 1, 0], work[top + 1, 1] = right, level + 1
        top += 2
    return nodes_f[:n_nodes], nodes_i[:n_nodes], perm, depth, tri


def slot_features(faces, face_edges, perm, n_faces, n_edges, n_vertices):
    """(M, 7) global feature ids per slot: face, its vertices, its edges (see query).

    int32 when every id fits (half the memory and cache traffic of int64; the query
    kernels take either).
    """
    fits = n_faces + n_edges + n_vertices <= np.iinfo(np.int32).max
    out = np.empty((perm.shape[0], 7), np.int32 if fits else np.int64)
    _fill_slot_features(faces, face_edges, perm, n_faces, n_edges, out)
    return out


@njit(cache=True)
def _fill_slot_features(faces, face_edges, perm, n_faces, n_edges, out):
    for s in range(perm.shape[0]):
        f = perm[s]
        out[s, 0] = f
        for k in range(3):
            out[s, 1 + k] = faces[f, k] + n_faces + n_edges
            out[s, 4 + k] = face_edges[f, k] + n_faces
