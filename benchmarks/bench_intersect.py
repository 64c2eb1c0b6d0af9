"""Self-intersecting face pairs: ctfix's grid check beside Open3D's in the same run.

Meshes, generated here: icospheres of 80 mm radius with every vertex moved by Gaussian
noise (0.3 of the mean edge length), which folds a few faces through their neighbours.
Anchor: Open3D ``TriangleMesh.get_self_intersecting_triangles`` (legacy, tests every
pair of faces), timed up to 82k faces. Its count is printed beside ours: it skips pairs
that share a vertex, so it misses the folds around one that ctfix counts.

    .venv/bin/python benchmarks/bench_intersect.py
"""

from __future__ import annotations

import time

import numpy as np
import open3d as o3d
import trimesh

from ctfix.mesh.intersect import self_intersecting_pairs

ANCHOR_MAX_FACES = 100_000  # Open3D's all-pairs test takes minutes beyond this


def noisy_sphere(subdivisions: int, rng) -> tuple[np.ndarray, np.ndarray]:
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=80.0)
    edge = float(s.edges_unique_length.mean())
    return s.vertices + rng.normal(0.0, 0.3 * edge, s.vertices.shape), s.faces


def main() -> None:
    rng = np.random.default_rng(0)
    self_intersecting_pairs(*noisy_sphere(2, rng))  # compile outside the timing
    print(f"{'faces':>9s} {'pairs':>7s} {'O3D pairs':>9s} {'ctfix s':>9s} {'Open3D s':>9s} {'O3D/ctfix':>9s}")
    for sub in (5, 6, 7, 8):
        v, f = noisy_sphere(sub, rng)
        t = time.perf_counter()
        ours = self_intersecting_pairs(v, f)
        t_ours = time.perf_counter() - t
        t_o3d, n_o3d = float("nan"), -1
        if len(f) <= ANCHOR_MAX_FACES:
            mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
            t = time.perf_counter()
            theirs = np.asarray(mesh.get_self_intersecting_triangles())
            t_o3d = time.perf_counter() - t
            n_o3d = len(np.unique(np.sort(theirs, axis=1), axis=0))
        print(f"{len(f):9d} {len(ours):7d} {n_o3d:9d} {t_ours:9.3f} {t_o3d:9.2f} {t_o3d / t_ours:9.0f}")


if __name__ == "__main__":
    main()
