"""Points on a mesh surface: area-weighted samples of its faces."""

from __future__ import annotations

import numpy as np

from ctfix.mesh.core import Mesh, triangle_normals


def face_areas(vertices: np.ndarray, faces: np.ndarray, chunk: int = 1 << 18) -> np.ndarray:
    """(M,) triangle areas, unit^2."""
    # In chunks: a (faces, 3, 3) gather of a CT-sized mesh would be ~100 MB per million faces.
    area = np.empty(len(faces))
    for s in range(0, len(faces), chunk):
        tri = vertices[faces[s : s + chunk]]
        area[s : s + chunk] = 0.5 * np.linalg.norm(triangle_normals(tri), axis=1)
    return area


def sample_faces(mesh: Mesh, weights: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniform within faces drawn with probability proportional to ``weights``.

    Returns
    -------
    points : numpy.ndarray
        (n, 3), in the mesh's frame.
    face : numpy.ndarray
        (n,) the face each point lies on.
    """
    face = rng.choice(len(weights), size=n, p=weights / weights.sum())
    r1, r2 = rng.random(n), rng.random(n)
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    t = mesh.vertices[mesh.faces[face]]
    return t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0]), face


def surface_samples(mesh: Mesh, n_samples: int, seed: int = 0) -> np.ndarray:
    """All vertices plus ``n_samples`` area-uniform points on the faces, (N, 3) LPS mm."""
    rng = np.random.default_rng(seed)
    area = face_areas(mesh.vertices, mesh.faces)
    if n_samples <= 0 or area.sum() <= 0:
        return mesh.vertices.copy()
    pts, _ = sample_faces(mesh, area, n_samples, rng)
    return np.vstack([mesh.vertices, pts])
