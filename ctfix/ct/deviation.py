"""Distances between two surfaces, for error bounds and accuracy checks."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ctfix.mesh import Mesh
from ctfix.mesh.sampling import surface_samples
from ctfix.process import open3d


class DistanceField:
    """Unsigned distance to a mesh (Open3D RaycastingScene; float32, ~1e-5 mm at 100 mm).

    Parameters
    ----------
    meshes : Mesh or sequence of Mesh
        Surfaces to measure against (their union).
    """

    def __init__(self, meshes):
        o3d = open3d()

        if isinstance(meshes, Mesh):
            meshes = [meshes]
        self._tensor = o3d.core.Tensor
        self.scene = o3d.t.geometry.RaycastingScene()
        # Open3D works in float32: measure relative to a centre to keep precision.
        self.center = np.mean(np.vstack([m.vertices for m in meshes]), axis=0)
        for m in meshes:
            # from_numpy shares the arrays (add_triangles copies them into Embree), so a
            # CT-sized mesh is not held three times while the scene is built.
            self.scene.add_triangles(
                o3d.core.Tensor.from_numpy((m.vertices - self.center).astype(np.float32)),
                o3d.core.Tensor.from_numpy(np.ascontiguousarray(m.faces, np.uint32)),
            )

    def _query(self, points_lps_mm: np.ndarray):
        return self._tensor((np.asarray(points_lps_mm) - self.center).astype(np.float32))

    def distance(self, points_lps_mm: np.ndarray) -> np.ndarray:
        return self.scene.compute_distance(self._query(points_lps_mm)).numpy().astype(np.float64)

    def inside(self, points_lps_mm: np.ndarray) -> np.ndarray:
        """Whether points lie inside the closed surface(s), by ray-crossing parity."""
        return self.scene.compute_occupancy(self._query(points_lps_mm), nsamples=3).numpy() > 0.5


def _summary(d: np.ndarray) -> dict:
    return {
        "max_mm": float(d.max()),
        "mean_mm": float(d.mean()),
        "p95_mm": float(np.percentile(d, 95)),
        "rms_mm": float(np.sqrt(np.mean(d**2))),
    }


def reference_points(reference, n_samples: int, max_points: int = 200_000, seed: int = 1) -> np.ndarray:
    """Points standing for a reference surface in a deviation measure: face samples plus
    its vertices, at most ``max_points`` in all (a random subset of the vertices)."""
    refs = [reference] if isinstance(reference, Mesh) else list(reference)
    rng = np.random.default_rng(seed)
    out = []
    for r in refs:
        pts = surface_samples(r, n_samples // len(refs), seed)
        if len(pts) > max_points // len(refs):
            pts = pts[rng.choice(len(pts), max_points // len(refs), replace=False)]
        out.append(pts)
    return np.vstack(out)


class Deviation(NamedTuple):
    """Sampled distances between a mesh and a reference, both ways (mm)."""

    mesh_points: np.ndarray  # (P, 3) the mesh's vertices and face samples
    to_reference: np.ndarray  # (P,) each one's distance to the reference
    reference_points: np.ndarray  # (Q, 3) the reference's (reference_points)
    from_reference: np.ndarray  # (Q,) each one's distance to the mesh

    def summary(self) -> dict:
        """``to_reference`` and ``from_reference`` summaries (max, mean, p95, rms in mm),
        ``hausdorff_mm`` (larger max), ``mean_mm`` (mean of both directions)."""
        return {
            "to_reference": _summary(self.to_reference),
            "from_reference": _summary(self.from_reference),
            "hausdorff_mm": float(max(self.to_reference.max(), self.from_reference.max())),
            "mean_mm": float(0.5 * (self.to_reference.mean() + self.from_reference.mean())),
        }

    def points_beyond(self, bound_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """The sampled points of either side farther than ``bound_mm`` from the other, and
        their distances."""
        far_to, far_from = self.to_reference > bound_mm, self.from_reference > bound_mm
        points = np.vstack([self.mesh_points[far_to], self.reference_points[far_from]])
        return points, np.concatenate([self.to_reference[far_to], self.from_reference[far_from]])


def sampled_distances(
    mesh: Mesh,
    reference,
    n_samples: int = 100_000,
    seed: int = 0,
    reference_field: DistanceField | None = None,
    reference_samples: np.ndarray | None = None,
) -> Deviation:
    """The samples behind :func:`surface_deviation` and their distances (same parameters)."""
    field_ref = reference_field or DistanceField(reference)
    if reference_samples is None:
        reference_samples = reference_points(reference, n_samples, seed=seed + 1)
    points = surface_samples(mesh, n_samples, seed)
    from_reference = DistanceField(mesh).distance(reference_samples)
    return Deviation(points, field_ref.distance(points), reference_samples, from_reference)


def surface_deviation(
    mesh: Mesh,
    reference,
    n_samples: int = 100_000,
    seed: int = 0,
    reference_field: DistanceField | None = None,
    reference_samples: np.ndarray | None = None,
) -> dict:
    """Symmetric deviation between ``mesh`` and ``reference`` surface(s).

    Parameters
    ----------
    mesh : Mesh
        The mesh under test; all its vertices and ``n_samples`` face samples are measured.
    reference : Mesh or sequence of Mesh
        The reference surface (e.g. the raw marching-cubes mesh, or the true surfaces).
    n_samples : int
        Face samples added to each side's vertices.
    reference_field, reference_samples : optional
        A prebuilt field of ``reference`` and its points (:func:`reference_points`), to
        save recomputing them when many meshes are compared with one reference.

    Returns
    -------
    dict
        ``to_reference`` and ``from_reference`` summaries (max, mean, p95, rms in mm),
        ``hausdorff_mm`` (larger max), ``mean_mm`` (mean of both directions).
    """
    return sampled_distances(mesh, reference, n_samples, seed, reference_field, reference_samples).summary()
