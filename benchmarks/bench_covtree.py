"""Covariance tree: build time and single-query latency beside Open3D and brute force.

Meshes, generated here: a marching-cubes skull (the phantom at two resolutions, raw
surface, no decimation) and a bumpy closed sphere, each about 100k and 1M triangles.
Queries are one Python call per point, as a control loop makes them: a smooth tool-tip
path 1 mm off the surface, and random points in the bounding box. The features query is
also timed from compiled code (a numba loop over the path, as the mesh fixture calls it
every tick): the mean per query, without Python's cost per call. Anchors in the same
run: Open3D RaycastingScene (``compute_closest_points`` with one point per call; its
BVH is built lazily, so its build time includes the first query) and numpy brute force
over all triangles. Targets (DESIGN.md): 1M triangles built in <= 2 s; path closest
point median <= 5 us, p99 <= 20 us; features within 5 mm median <= 20 us.

    .venv/bin/python benchmarks/bench_covtree.py [--quick]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import open3d as o3d
import trimesh
from numba import njit

from ctfix.covtree import CovarianceTree
from ctfix.covtree.query import feature_outputs, features_kernel
from ctfix.covtree.timing import surface_trajectory
from ctfix.mesh import Mesh


def bumpy_sphere(subdivisions: int) -> Mesh:
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=80.0)
    u = s.vertices / 80.0
    r = 80.0 * (1 + 0.06 * np.sin(5 * u[:, 0]) * np.cos(4 * u[:, 1]) + 0.03 * np.sin(9 * u[:, 2]))
    return Mesh(u * r[:, None], s.faces)


def skull(spacing_mm: float) -> Mesh:
    from ctfix.ct.phantom import PhantomParams, synthesize
    from ctfix.ct.segment import segment_bone
    from ctfix.ct.surface import extract_surface

    extent = np.array([150.0, 178.0, 128.0])
    spacing = np.array([spacing_mm, spacing_mm, 1.5 * spacing_mm])
    params = PhantomParams(
        shape_ijk=tuple(int(v) for v in np.ceil(extent / spacing)), spacing_mm=tuple(spacing), scale=1.0, noise_hu=20.0
    )
    volume = synthesize(params)
    mask, _ = segment_bone(volume)
    mesh, _ = extract_surface(volume, mask)
    return mesh


@njit(cache=True)
def features_loop(path, radius, args, out_f, out_i) -> int:
    """The features query as a compiled caller (the mesh fixture) makes it: no Python per call."""
    total = 0
    for k in range(path.shape[0]):
        total += features_kernel(path[k, 0], path[k, 1], path[k, 2], radius, 0.0, 0.0, 0.0, *args, out_f, out_i)
    return total


def stats(samples_s) -> tuple[float, float]:
    us = np.asarray(samples_s) * 1e6
    return float(np.median(us)), float(np.percentile(us, 99))


def time_each(fn, points, passes: int = 3) -> list[float]:
    """Per-call times over ``points``, from the pass with the lowest median: this VM has
    spells of 1.5x slower everything (anchors included), which one pass may catch."""
    best = None
    for _ in range(passes):
        out = []
        for p in points:
            t = time.perf_counter()
            fn(p)
            out.append(time.perf_counter() - t)
        if best is None or np.median(out) < np.median(best):
            best = out
    return best


def bench(name: str, mesh: Mesh, n_queries: int) -> list[tuple]:
    rows = []
    t = time.perf_counter()
    tree = CovarianceTree.build(mesh)
    build_ours = time.perf_counter() - t

    rng = np.random.default_rng(0)
    path = surface_trajectory(mesh, n_queries)
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    random_pts = rng.uniform(lo, hi, (n_queries, 3))

    center = mesh.vertices.mean(axis=0)  # Open3D is float32: query relative to the centre
    t = time.perf_counter()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor((mesh.vertices - center).astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32))
    )
    scene.compute_closest_points(o3d.core.Tensor(np.zeros((1, 3), np.float32)))
    build_o3d = time.perf_counter() - t

    def o3d_query(p):
        return scene.compute_closest_points(o3d.core.Tensor((p - center)[None].astype(np.float32)))

    tri = mesh.vertices[mesh.faces]

    def brute(p):  # vectorised over all triangles, vertex and edge distances as a lower-cost proxy
        d = np.linalg.norm(tri - p, axis=2)
        return d.min()

    tree.closest_point(path[0])
    tree.features_within(path[0], 5.0)
    o3d_query(path[0])
    rows.append((name, mesh.n_faces, "build s", build_ours, build_o3d, None))
    for label, pts in (("path", path), ("random", random_pts)):
        ours = stats(time_each(tree.closest_point, pts))
        theirs = stats(time_each(o3d_query, pts))
        n_brute = max(5, min(50, int(2e7 / mesh.n_faces)))
        bf = stats(time_each(brute, pts[:n_brute], passes=1))
        rows.append((name, mesh.n_faces, f"closest {label} median us", ours[0], theirs[0], bf[0]))
        rows.append((name, mesh.n_faces, f"closest {label} p99 us", ours[1], theirs[1], bf[1]))
    feats = time_each(lambda p: tree.features_within(p, 5.0), path)
    counts = [len(tree.features_within(p, 5.0)) for p in path[::20]]
    med, p99 = stats(feats)
    rows.append((name, mesh.n_faces, f"features 5 mm median us (~{np.median(counts):.0f} features)", med, None, None))
    rows.append((name, mesh.n_faces, "features 5 mm p99 us", p99, None, None))
    out_f, out_i = feature_outputs(4 * int(max(counts)) + 64)
    features_loop(path[:2], 5.0, tree._feature_args, out_f, out_i)
    passes = []
    for _ in range(3):
        t = time.perf_counter()
        features_loop(path, 5.0, tree._feature_args, out_f, out_i)
        passes.append(time.perf_counter() - t)
    mean = min(passes) / len(path) * 1e6
    rows.append((name, mesh.n_faces, "features 5 mm mean us, compiled caller", mean, None, None))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="only the ~100k meshes")
    parser.add_argument("--queries", type=int, default=5000)
    args = parser.parse_args()
    meshes = [("bumpy sphere", lambda: bumpy_sphere(6)), ("MC skull", lambda: skull(1.0))]
    if not args.quick:
        meshes += [("bumpy sphere", lambda: bumpy_sphere(8)), ("MC skull", lambda: skull(0.5))]
    CovarianceTree.build(bumpy_sphere(2))  # compile the kernels outside every timing
    print(f"{'mesh':14s} {'faces':>9s} {'what':44s} {'ctfix':>9s} {'Open3D':>9s} {'brute':>10s} {'O3D/ctfix':>9s}")
    for name, make in meshes:
        for row in bench(name, make(), args.queries):
            n, faces, what, ours, o3d_v, bf = row
            ratio = f"{o3d_v / ours:9.2f}" if o3d_v else " " * 9
            print(
                f"{n:14s} {faces:9d} {what:44s} {ours:9.2f} "
                f"{o3d_v if o3d_v is not None else float('nan'):9.2f} "
                f"{bf if bf is not None else float('nan'):10.1f} {ratio}"
            )


if __name__ == "__main__":
    main()
