"""Mesh topology for exact signs and feature ids: edges, adjacency, pseudonormals.

Every face, edge and vertex has an id. Global feature ids are laid out as
``[faces | edges | vertices]`` so one array holds every feature's normal: the face
normal, the edge pseudonormal (sum of its faces' normals) and the angle-weighted vertex
pseudonormal of Baerentzen and Aanaes (2005). With those, the sign of
``(p - c) . n`` at the closest point ``c`` is exact inside/outside on a watertight,
consistently wound mesh.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

FEATURE_FACE, FEATURE_EDGE, FEATURE_VERTEX = 0, 1, 2
FEATURE_NAMES = {FEATURE_FACE: "face", FEATURE_EDGE: "edge", FEATURE_VERTEX: "vertex"}
DEGENERATE_AREA2 = 1e-24  # |cross|^2 below this (mm^4) is a zero-area face


@dataclass
class MeshTopology:
    """Feature ids, adjacency and normals of a triangle mesh.

    Attributes
    ----------
    edges : numpy.ndarray
        (E, 2) vertex ids, sorted within each row.
    face_edges : numpy.ndarray
        (M, 3) edge ids of the face's sides v0-v1, v1-v2, v2-v0.
    edge_faces : numpy.ndarray
        (E, 2) the first two faces on each edge (-1 where there are fewer).
    edge_face_count : numpy.ndarray
        (E,) faces on each edge: 2 on a closed manifold, 1 on a boundary, more where
        non-manifold.
    feature_normals : numpy.ndarray
        (M + E + N, 3) normals by global feature id: unit face normals (zero for
        degenerate faces), edge pseudonormals, vertex angle-weighted pseudonormals;
        ``face_normals``, ``edge_normals`` and ``vertex_normals`` are views of it.
    degenerate_faces : numpy.ndarray
        Ids of zero-area faces (they contribute only their edges and vertices).
    duplicate_faces : numpy.ndarray
        Ids of faces on the same three vertices as an earlier face.
    watertight : bool
        Every edge in exactly two faces, traversed once in each direction.
    signed_volume_mm3 : float
        Volume the faces enclose, by the divergence theorem: positive when they wind
        counter-clockwise seen from outside (outward normals), negative when the mesh is
        inside out. Meaningful on a watertight mesh.
    """

    edges: np.ndarray
    face_edges: np.ndarray
    edge_faces: np.ndarray
    edge_face_count: np.ndarray
    feature_normals: np.ndarray
    degenerate_faces: np.ndarray
    duplicate_faces: np.ndarray
    watertight: bool
    signed_volume_mm3: float

    @property
    def inside_out(self) -> bool:
        """Watertight but wound inward: every signed distance has the wrong sign."""
        return self.watertight and self.signed_volume_mm3 < 0.0

    @property
    def n_faces(self) -> int:
        return len(self.face_edges)

    @property
    def n_edges(self) -> int:
        return len(self.edges)

    @property
    def n_vertices(self) -> int:
        return len(self.feature_normals) - self.n_faces - self.n_edges

    @property
    def face_normals(self) -> np.ndarray:
        return self.feature_normals[: self.n_faces]

    @property
    def edge_normals(self) -> np.ndarray:
        return self.feature_normals[self.n_faces : self.n_faces + self.n_edges]

    @property
    def vertex_normals(self) -> np.ndarray:
        return self.feature_normals[self.n_faces + self.n_edges :]

    def global_feature_id(self, kind: np.ndarray, local_id: np.ndarray) -> np.ndarray:
        offsets = np.array([0, self.n_faces, self.n_faces + self.n_edges])
        return offsets[np.asarray(kind)] + np.asarray(local_id)

    @classmethod
    def from_mesh(cls, vertices: np.ndarray, faces: np.ndarray) -> "MeshTopology":
        """Compute the topology of a validated mesh (see ``CovarianceTree.build``)."""
        vertices = np.ascontiguousarray(vertices, np.float64)
        faces = np.ascontiguousarray(faces, np.int64)
        (edges, face_edges, edge_faces, edge_face_count, normals, degenerate, duplicate, watertight, volume) = (
            _topology_kernel(vertices, faces, DEGENERATE_AREA2)
        )
        return cls(
            edges=edges,
            face_edges=face_edges,
            edge_faces=edge_faces,
            edge_face_count=edge_face_count,
            feature_normals=normals,
            degenerate_faces=np.flatnonzero(degenerate),
            duplicate_faces=np.flatnonzero(duplicate),
            watertight=bool(watertight),
            signed_volume_mm3=float(volume),
        )


@njit(cache=True)
def _normalize_rows(v):
    for i in range(v.shape[0]):
        n = np.sqrt(v[i, 0] ** 2 + v[i, 1] ** 2 + v[i, 2] ** 2)
        if n > 0.0:
            v[i, 0] /= n
            v[i, 1] /= n
            v[i, 2] /= n


@njit(cache=True)
def _topology_kernel(vertices, faces, degenerate_area2):
    m, n = faces.shape[0], vertices.shape[0]
    # Undirected edges: bucket the face sides by their smaller vertex (a counting sort,
    # linear time), then match the larger vertex within each small bucket.
    lo_count = np.zeros(n + 1, np.int64)
    for f in range(m):
        for k in range(3):
            lo_count[min(faces[f, k], faces[f, (k + 1) % 3]) + 1] += 1
    for v in range(n):
        lo_count[v + 1] += lo_count[v]
    fill = lo_count[:-1].copy()
    slots = np.empty(3 * m, np.int64)
    for f in range(m):
        for k in range(3):
            a = min(faces[f, k], faces[f, (k + 1) % 3])
            slots[fill[a]] = 3 * f + k
            fill[a] += 1
    face_edges = np.empty((m, 3), np.int64)
    e = 0
    for v in range(n):
        begin, stop = lo_count[v], lo_count[v + 1]
        for i in range(begin, stop):
            si = slots[i]
            fi, ki = si // 3, si % 3
            hi_i = max(faces[fi, ki], faces[fi, (ki + 1) % 3])
            match = -1
            for j in range(begin, i):
                sj = slots[j]
                fj, kj = sj // 3, sj % 3
                if max(faces[fj, kj], faces[fj, (kj + 1) % 3]) == hi_i:
                    match = face_edges[fj, kj]
                    break
            if match < 0:
                match = e
                e += 1
            face_edges[fi, ki] = match
    # One array of normals by global feature id: faces, then edges, then vertices.
    normals = np.zeros((m + e + n, 3))
    face_normals = normals[:m]
    edge_normals = normals[m : m + e]
    vertex_normals = normals[m + e :]
    degenerate = np.zeros(m, np.bool_)
    volume6 = 0.0  # six times the enclosed volume, as tetrahedra from vertex 0 (not the
    # origin: far-off coordinates would cancel digits)
    for f in range(m):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        ux, uy, uz = vertices[b, 0] - vertices[a, 0], vertices[b, 1] - vertices[a, 1], vertices[b, 2] - vertices[a, 2]
        wx, wy, wz = vertices[c, 0] - vertices[a, 0], vertices[c, 1] - vertices[a, 1], vertices[c, 2] - vertices[a, 2]
        nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
        volume6 += (
            (vertices[a, 0] - vertices[0, 0]) * nx
            + (vertices[a, 1] - vertices[0, 1]) * ny
            + (vertices[a, 2] - vertices[0, 2]) * nz
        )
        a2 = nx * nx + ny * ny + nz * nz
        if a2 <= degenerate_area2:
            degenerate[f] = True
            continue
        ln = np.sqrt(a2)
        nx, ny, nz = nx / ln, ny / ln, nz / ln
        face_normals[f, 0], face_normals[f, 1], face_normals[f, 2] = nx, ny, nz
        # Angle-weighted vertex pseudonormals (Baerentzen and Aanaes 2005).
        for k in range(3):
            v0, v1, v2 = faces[f, k], faces[f, (k + 1) % 3], faces[f, (k + 2) % 3]
            px, py, pz = (
                vertices[v1, 0] - vertices[v0, 0],
                vertices[v1, 1] - vertices[v0, 1],
                vertices[v1, 2] - vertices[v0, 2],
            )
            qx, qy, qz = (
                vertices[v2, 0] - vertices[v0, 0],
                vertices[v2, 1] - vertices[v0, 1],
                vertices[v2, 2] - vertices[v0, 2],
            )
            den = np.sqrt((px * px + py * py + pz * pz) * (qx * qx + qy * qy + qz * qz))
            cosang = (px * qx + py * qy + pz * qz) / den if den > 0 else 1.0
            ang = np.arccos(min(max(cosang, -1.0), 1.0))
            vertex_normals[v0, 0] += ang * nx
            vertex_normals[v0, 1] += ang * ny
            vertex_normals[v0, 2] += ang * nz
    _normalize_rows(vertex_normals)

    edges = np.empty((e, 2), np.int64)
    edge_faces = np.full((e, 2), -1, np.int64)
    edge_face_count = np.zeros(e, np.int64)
    edge_forward = np.zeros(e, np.int64)
    for f in range(m):
        for k in range(3):
            eid = face_edges[f, k]
            a, b = faces[f, k], faces[f, (k + 1) % 3]
            edges[eid, 0], edges[eid, 1] = min(a, b), max(a, b)
            if edge_face_count[eid] < 2:
                edge_faces[eid, edge_face_count[eid]] = f
            edge_face_count[eid] += 1
            if a < b:
                edge_forward[eid] += 1
            edge_normals[eid, 0] += face_normals[f, 0]
            edge_normals[eid, 1] += face_normals[f, 1]
            edge_normals[eid, 2] += face_normals[f, 2]
    _normalize_rows(edge_normals)
    # A closed, consistently wound surface uses every edge once in each direction.
    watertight = m > 0
    for i in range(e):
        if edge_face_count[i] != 2 or edge_forward[i] != 1:
            watertight = False
            break

    # Duplicate faces: same sorted vertex triple as an earlier face.
    fkeys = np.empty((m, 3), np.int64)
    for f in range(m):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        lo, hi = min(a, min(b, c)), max(a, max(b, c))
        fkeys[f, 0], fkeys[f, 1], fkeys[f, 2] = lo, a + b + c - lo - hi, hi
    forder = np.argsort(fkeys[:, 0] * n + fkeys[:, 1])
    duplicate = np.zeros(m, np.bool_)
    i = 0
    while i < m:
        j = i + 1
        while j < m and fkeys[forder[j], 0] == fkeys[forder[i], 0] and fkeys[forder[j], 1] == fkeys[forder[i], 1]:
            j += 1
        for u in range(i, j):
            for w in range(i, u):
                if fkeys[forder[u], 2] == fkeys[forder[w], 2]:
                    duplicate[max(forder[u], forder[w])] = True
        i = j
    return (edges, face_edges, edge_faces, edge_face_count, normals, degenerate, duplicate, watertight, volume6 / 6.0)
