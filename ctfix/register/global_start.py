"""Global start without fiducials: many well-spread rotations, short ICP, best residual.

The rotations are a super-Fibonacci spiral on the unit quaternions (Alexa, CVPR 2022),
which covers SO(3) evenly; each start rotates the points about their centroid and puts
that centroid on the mesh's, runs a short ICP on a subsample, and is scored by its
robust residual. Open3D's FPFH + RANSAC adds one more candidate where it finds one.
"""

from __future__ import annotations

import numpy as np

from ctfix.covtree import CovarianceTree
from ctfix.mesh import apply_transform
from ctfix.process import open3d
from ctfix.register.icp import ICPParams, icp, signed_residuals
from ctfix.register.transform import from_rt

PHI = np.sqrt(2.0)
PSI = 1.533751168755204288118041


def spread_rotations(n: int) -> np.ndarray:
    """(n, 3, 3) rotations evenly spread over SO(3) (super-Fibonacci spirals)."""
    out = np.empty((n, 3, 3))
    for i in range(n):
        s = i + 0.5
        r, R = np.sqrt(s / n), np.sqrt(1.0 - s / n)
        a, b = 2 * np.pi * s / PHI, 2 * np.pi * s / PSI
        x, y, z, w = r * np.sin(a), r * np.cos(a), R * np.sin(b), R * np.cos(b)
        out[i] = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    return out


def robust_score(tree: CovarianceTree, points: np.ndarray, T: np.ndarray, scale_mm: float) -> float:
    """Mean of the truncated squared residuals: small for a good fit, outliers capped."""
    _, _, r = signed_residuals(tree, apply_transform(T, points))
    cap = (3.0 * scale_mm) ** 2
    return float(np.mean(np.minimum(r**2, cap)))


def fpfh_candidate(tree: CovarianceTree, points: np.ndarray, seed: int = 0) -> np.ndarray | None:
    """Open3D FPFH + RANSAC initial ``T_mesh_from_points``, or None when it finds none."""
    o3d = open3d()

    from ctfix.mesh.sampling import surface_samples

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)

    mesh_pts = surface_samples(tree.mesh, 20000, seed)[-20000:]
    diag = float(np.linalg.norm(np.ptp(mesh_pts, axis=0)))
    voxel = max(diag / 60.0, 1.0)

    def cloud(p):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        pc = pc.voxel_down_sample(voxel)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
        feat = o3d.pipelines.registration.compute_fpfh_feature(
            pc, o3d.geometry.KDTreeSearchParamHybrid(radius=6 * voxel, max_nn=100)
        )
        return pc, feat

    src, src_f = cloud(points)
    dst, dst_f = cloud(mesh_pts)
    if len(src.points) < 5:
        return None
    o3d.utility.random.seed(seed)
    reg = o3d.pipelines.registration
    result = reg.registration_ransac_based_on_feature_matching(
        src,
        dst,
        src_f,
        dst_f,
        True,
        3 * voxel,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [reg.CorrespondenceCheckerBasedOnDistance(3 * voxel)],
        reg.RANSACConvergenceCriteria(20000, 0.999),
    )
    return np.asarray(result.transformation) if result.fitness > 0 else None


def candidates(
    tree: CovarianceTree,
    points: np.ndarray,
    n_rotations: int = 72,
    subsample: int = 80,
    use_fpfh: bool = True,
    seed: int = 0,
    scale_mm: float = 0.5,
) -> list[tuple[float, np.ndarray]]:
    """Scored candidate ``T_mesh_from_points`` from every start, best first."""
    rng = np.random.default_rng(seed)
    sub = points if len(points) <= subsample else points[rng.choice(len(points), subsample, replace=False)]
    c_pts, c_mesh = points.mean(axis=0), tree.mesh.vertices.mean(axis=0)
    starts = [from_rt(R, c_mesh - R @ c_pts) for R in spread_rotations(n_rotations)]
    if use_fpfh:
        T = fpfh_candidate(tree, points, seed)
        if T is not None:
            starts.append(T)
    short = ICPParams(max_iterations=12, point_to_point_iterations=8)
    scored = []
    for T0 in starts:
        T = icp(tree, sub, T0, short).T
        scored.append((robust_score(tree, sub, T, scale_mm), T))
    scored.sort(key=lambda s: s[0])
    return scored


__all__ = ["spread_rotations", "candidates", "robust_score", "fpfh_candidate"]
