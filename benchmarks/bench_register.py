"""Registration success, TRE and time per initial rotation: ctfix beside Open3D and kiss-icp.

Data: 200 digitizer points on the cranial cap with 0.25 mm (3D RMS) noise, offset 10 mm
and rotated by 5..180 degrees about a random axis, on the phantom skull (``ctfix
segment data/phantom_head.nii.gz``) and on a mesh from ../shared/data when present.
Methods, all started from the identity in the same run: ctfix ``auto`` (ICP on exact
closest points of the outer surface, checked by a global start) and ctfix ``icp`` alone;
Open3D point-to-plane ICP and generalized ICP against 100k mesh samples with normals;
kiss-icp ``align_points_to_map`` on a voxel map of the same samples. Success: TRE at
intracranial targets below 1 mm. Targets (DESIGN.md): TRE <= 0.15 mm, 100 % success to
60 degrees, <= 10 ms per registration once the tree is built (Open3D point-to-plane: 67 %
at 60 degrees, 62 ms).

    .venv/bin/python benchmarks/bench_register.py [--trials 20]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from ctfix.covtree import CovarianceTree
from ctfix.ct.chain import run_chain
from ctfix.mesh import load_mesh
from ctfix.mesh.sampling import surface_samples
from ctfix.register.register import _kiss_icp, register
from ctfix.register.scan import outer_faces, outer_surface, simulate_scan, tre

ANGLES = (5, 15, 30, 45, 60, 90, 180)
ROOT = Path(__file__).resolve().parents[1]


def open3d_methods(mesh):
    samples = surface_samples(mesh, 100_000)[-100_000:]
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(samples))
    target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3.0, max_nn=30))
    reg = o3d.pipelines.registration
    crit = reg.ICPConvergenceCriteria(max_iteration=100)

    def run(points, estimator):
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        if isinstance(estimator, reg.TransformationEstimationForGeneralizedICP):
            src.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=10.0, max_nn=30))
            return np.asarray(
                reg.registration_generalized_icp(src, target, 20.0, np.eye(4), estimator, crit).transformation
            )
        return np.asarray(reg.registration_icp(src, target, 20.0, np.eye(4), estimator, crit).transformation)

    return {
        "Open3D point-to-plane": lambda p: run(p, reg.TransformationEstimationPointToPlane()),
        "Open3D generalized ICP": lambda p: run(p, reg.TransformationEstimationForGeneralizedICP()),
    }


def bench_mesh(name, mesh, trials):
    tree = CovarianceTree.build(outer_surface(mesh))
    methods = {
        "ctfix auto": lambda p: register(tree, p).T_mesh_from_points,
        "ctfix icp": lambda p: register(tree, p, method="icp").T_mesh_from_points,
        **open3d_methods(mesh),
        "kiss-icp": lambda p: _kiss_icp(tree, p, np.eye(4)),
    }
    reachable = outer_faces(mesh)  # once: every scan below is of this mesh
    register(tree, simulate_scan(mesh, seed=0, reachable=reachable).points)  # compile outside the timing
    print(f"\n{name}: {mesh.n_faces} faces, {trials} trials per angle")
    print(f"{'method':24s} " + " ".join(f"{a:>5d}deg" for a in ANGLES) + "   TRE med mm   time med ms")
    for label, fn in methods.items():
        rates, tres, times = [], [], []
        for angle in ANGLES:
            ok = 0
            for seed in range(trials):
                scan = simulate_scan(
                    mesh, rotation_deg=angle, offset_mm=10.0, seed=1000 * angle + seed, reachable=reachable
                )
                t = time.perf_counter()
                T = fn(scan.points)
                times.append(time.perf_counter() - t)
                e = np.median(tre(T, scan.T_points_from_mesh, scan.targets_mesh))
                if e < 1.0:
                    ok += 1
                    tres.append(e)
            rates.append(100.0 * ok / trials)
        print(
            f"{label:24s} "
            + " ".join(f"{r:7.0f}%" for r in rates)
            + f"   {np.median(tres) if tres else float('nan'):10.3f}   {1e3 * np.median(times):11.1f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        run_chain(ROOT / "data" / "phantom_head.nii.gz", Path(tmp) / "seg")
        bench_mesh("phantom skull", load_mesh(Path(tmp) / "seg" / "bone.ply"), args.trials)
        shared = ROOT.parent / "shared" / "data" / "ct" / "head_ct.nii.gz"
        if shared.exists():
            run_chain(shared, Path(tmp) / "real")
            bench_mesh("head_ct.nii.gz (real CT)", load_mesh(Path(tmp) / "real" / "bone.ply"), args.trials)


if __name__ == "__main__":
    main()
