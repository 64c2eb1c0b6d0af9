"""Mesh topology and validity: closed 2-manifolds, components, enclosed volumes,
duplicate, degenerate and unreferenced faces and vertices."""

from __future__ import annotations

import manifold3d
import numpy as np
from numba import njit

from ctfix.mesh.core import Mesh
from ctfix.union_find import root_labels, union


def to_manifold(mesh: Mesh) -> manifold3d.Manifold:
    """manifold3d's view of the mesh; its status is NoError only for a closed 2-manifold."""
    return manifold3d.Manifold(
        manifold3d.Mesh(
            vert_properties=np.asarray(mesh.vertices, np.float32), tri_verts=np.asarray(mesh.faces, np.uint32)
        )
    )


@njit(cache=True)
def unpaired_half_edges(faces, n_vertices):
    """Half-edges that do not pair: ``(3 M,)`` bool, half-edge ``3 f + e`` running from
    corner ``e`` of face ``f`` to corner ``e + 1``.

    A half-edge pairs when its edge is walked exactly twice, once each way: anything else
    is an open edge, an edge of more than two faces, neighbours that wind the same way, or
    a face's edge from a vertex to itself.
    """
    m = 3 * faces.shape[0]
    keys = np.empty(m, np.int64)  # the edge, either way
    forward = np.empty(m, np.bool_)
    for f in range(faces.shape[0]):
        for e in range(3):
            a, b = faces[f, e], faces[f, (e + 1) % 3]
            keys[3 * f + e] = min(a, b) * np.int64(n_vertices) + max(a, b)
            forward[3 * f + e] = a < b
    order = np.argsort(keys)
    bad = np.ones(m, np.bool_)
    start = 0
    while start < m:
        end = start + 1
        while end < m and keys[order[end]] == keys[order[start]]:
            end += 1
        if end - start == 2:
            i, j = order[start], order[start + 1]
            if forward[i] != forward[j]:
                bad[i] = bad[j] = False
        start = end
    return bad


def half_edges_paired(faces: np.ndarray, n_vertices: int) -> bool:
    """Every half-edge pairs (:func:`unpaired_half_edges`): closed, edge-manifold, consistently wound."""
    return not unpaired_half_edges(np.ascontiguousarray(faces), int(n_vertices)).any()


def is_closed_manifold(mesh: Mesh) -> bool:
    """Every edge in exactly two faces, winding consistent, and manifold3d accepts it.

    The index test (each directed edge once, its reverse once) comes first: manifold3d
    merges coincident vertices before checking, so it passes a mesh whose index topology
    still has open edges.
    """
    if mesh.n_faces == 0 or not half_edges_paired(mesh.faces, len(mesh.vertices)):
        return False
    return to_manifold(mesh).status() == manifold3d.Error.NoError


@njit(cache=True)
def _components_kernel(faces, n_vertices):
    parent = np.arange(n_vertices)
    for f in range(faces.shape[0]):
        for e in range(1, 3):
            union(parent, faces[f, 0], faces[f, e])
    vertex_label, _ = root_labels(parent)
    labels = np.empty(faces.shape[0], np.int64)
    for f in range(faces.shape[0]):
        labels[f] = vertex_label[faces[f, 0]]
    return labels


def face_components(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Connected components of a triangle mesh: ``(count, label per face)``.

    Labels are ``0 .. count - 1`` over the components that have faces.
    """
    if len(faces) == 0:
        return 0, np.zeros(0, np.int64)
    labels = _components_kernel(np.ascontiguousarray(faces), int(n_vertices))
    used, labels = np.unique(labels, return_inverse=True)
    return len(used), labels.ravel()


@njit(cache=True, inline="always")
def _triple_product(v, a, b, c):
    """a . (b x c) of three vertex rows, without row views (each would cost a refcount)."""
    return (
        v[a, 0] * (v[b, 1] * v[c, 2] - v[b, 2] * v[c, 1])
        + v[a, 1] * (v[b, 2] * v[c, 0] - v[b, 0] * v[c, 2])
        + v[a, 2] * (v[b, 0] * v[c, 1] - v[b, 1] * v[c, 0])
    )


@njit(cache=True)
def _volumes_kernel(vertices, faces, labels, n):
    six_v = np.zeros(n)
    for f in range(faces.shape[0]):
        six_v[labels[f]] += _triple_product(vertices, faces[f, 0], faces[f, 1], faces[f, 2])
    return six_v / 6.0


def signed_volumes(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """Enclosed volume of each of ``n`` labelled components (negative when inward-facing)."""
    return _volumes_kernel(
        np.ascontiguousarray(vertices, np.float64),
        np.ascontiguousarray(faces),
        np.ascontiguousarray(labels, np.int64),
        int(n),
    )


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume of a closed mesh (negative when its faces point inward), in unit^3."""
    faces = np.ascontiguousarray(faces)
    return float(signed_volumes(vertices, faces, np.zeros(len(faces), np.int64), 1)[0])


@njit(cache=True)
def _sorted_face_keys(faces, n_vertices):
    keys = np.empty(faces.shape[0], np.int64)
    even = np.empty(faces.shape[0], np.bool_)
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        lo, hi = min(a, min(b, c)), max(a, max(b, c))
        mid = a + b + c - lo - hi
        keys[f] = (lo * np.int64(n_vertices) + mid) * n_vertices + hi
        # Winding parity: rotated to start at its smallest vertex, the face is "even"
        # when the middle vertex comes next.
        nxt = b if lo == a else (c if lo == b else a)
        even[f] = nxt == mid
    return keys, even


@njit(cache=True)
def _keep_unique_faces(keys, even, order):
    keep = np.zeros(len(keys), np.bool_)
    start = 0
    while start < len(order):
        stop, n_even = start, 0
        while stop < len(order) and keys[order[stop]] == keys[order[start]]:
            n_even += even[order[stop]]
            stop += 1
        # One of identical faces is kept; a fin (both windings present) goes entirely.
        if n_even == 0 or n_even == stop - start:
            keep[order[start]] = True
        start = stop
    return keep


def drop_duplicate_faces(faces: np.ndarray) -> tuple[np.ndarray, int]:
    """Keep one of each set of identical faces; remove both sides of a zero-volume fin.

    Two faces on the same three vertices with opposite winding are a sheet folded onto
    itself (edge collapse leaves them where a thin tube was): keeping one would leave an
    open flap, removing both closes the surface.
    """
    if len(faces) == 0:
        return faces, 0
    n = int(faces.max()) + 1
    if n >= 2**21:  # the int64 key of a sorted triple would overflow: compare rows
        key = np.sort(faces, axis=1)
        _, keys = np.unique(key, axis=0, return_inverse=True)
        _, even = _sorted_face_keys(np.ascontiguousarray(faces), n)
        keys = keys.ravel().astype(np.int64)
    else:
        keys, even = _sorted_face_keys(np.ascontiguousarray(faces), n)
    keep = _keep_unique_faces(keys, even, np.argsort(keys, kind="stable"))
    dropped = int(len(faces) - keep.sum())
    return (faces[keep] if dropped else faces), dropped


@njit(cache=True)
def _nondegenerate_kernel(vertices, faces):
    good = np.empty(faces.shape[0], np.bool_)
    for f in range(faces.shape[0]):
        i, j, k = faces[f, 0], faces[f, 1], faces[f, 2]
        if i == j or j == k or i == k:
            good[f] = False
            continue
        ux, uy, uz = vertices[j, 0] - vertices[i, 0], vertices[j, 1] - vertices[i, 1], vertices[j, 2] - vertices[i, 2]
        wx, wy, wz = vertices[k, 0] - vertices[i, 0], vertices[k, 1] - vertices[i, 1], vertices[k, 2] - vertices[i, 2]
        cx, cy, cz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
        good[f] = cx * cx + cy * cy + cz * cz > 1e-24
    return good


def nondegenerate_faces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M,) bool: the face has three distinct vertex ids and |ab x ac| > 1e-12 (unit^2)."""
    return _nondegenerate_kernel(np.ascontiguousarray(vertices, np.float64), np.ascontiguousarray(faces))


def drop_degenerate_faces(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
    good = nondegenerate_faces(vertices, faces)
    bad = int((~good).sum())
    return (faces[good] if bad else faces), bad


def drop_unreferenced(vertices: np.ndarray, faces: np.ndarray) -> Mesh:
    used = np.zeros(len(vertices), bool)
    used[faces] = True
    if used.all():
        return Mesh(vertices, faces)  # no copy of a mesh that needs none
    new_index = np.cumsum(used) - 1
    return Mesh(vertices[used], new_index[faces])
