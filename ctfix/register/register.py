"""Register a point cloud to the mesh and judge the result.

``register`` chooses the method: paired fiducials when given (then surface ICP from
there), otherwise ICP from the given start and, unless that passes the verdict, ICP
restarted from its answer turned a little, then the global start. A registration that
fails its verdict says why; ``ctfix register`` then exits non-zero, and the runtime is
never handed it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ctfix.bounds import coordinate_refusal
from ctfix.covtree import CovarianceTree
from ctfix.errors import InputError
from ctfix.mesh import apply_transform
from ctfix.register.global_start import candidates, robust_score
from ctfix.register.icp import ICPParams, ICPResult, icp, robust_weights, signed_residuals
from ctfix.register.paired import check_fiducials, fle_from_fre, fre, paired_point, predicted_tre
from ctfix.register.transform import covariance_record, from_rt, rotation_about, rotation_angle_deg
from ctfix.register.uncertainty import fuse_registrations, icp_covariance, paired_covariance

METHODS = ("auto", "fiducials", "icp", "kiss-icp")
# The steps :func:`register` reports to its ``progress`` callback.
STEPS = ("icp", "global check")
# Restarts of a failed local answer: turned by this much about six axes, in rounds.
RESTART_DEG = 15.0
RESTART_ROUNDS = 3


@dataclass(frozen=True)
class VerdictParams:
    """Pass/fail thresholds.

    Attributes
    ----------
    inlier_mm : float
        A point within this distance of the mesh is an inlier.
    min_inlier_fraction : float
    max_rms_mm : float
        Largest inlier residual RMS accepted.
    ambiguity_ratio : float
        A distinct solution with as many inliers (within 5 points in 100) and an inlier
        RMS within this factor of the best makes the result ambiguous (e.g. a symmetric
        phantom).
    ambiguity_deg, ambiguity_mm : float
        How far apart two solutions must be to count as distinct.
    """

    inlier_mm: float = 1.0
    min_inlier_fraction: float = 0.8
    max_rms_mm: float = 0.6
    ambiguity_ratio: float = 1.25
    ambiguity_deg: float = 5.0
    ambiguity_mm: float = 3.0


@dataclass
class Registration:
    """Result of :func:`register` (``T_mesh_from_points`` maps points onto the mesh)."""

    T_mesh_from_points: np.ndarray
    method: str
    passed: bool
    reasons: list[str]
    residuals_mm: np.ndarray
    inlier: np.ndarray
    rms_mm: float
    inlier_fraction: float
    iterations: int
    converged: bool
    ambiguous: bool
    fre_mm: float | None = None
    predicted_tre_mm: list | None = None
    timings_s: dict = field(default_factory=dict)
    # The 6x6 error covariance (ctfix.register.uncertainty), about ``about_mm``; None when
    # too few points carry weight to estimate it (a failed registration).
    covariance: np.ndarray | None = None
    about_mm: np.ndarray | None = None
    covariance_method: str | None = None
    covariance_details: dict = field(default_factory=dict)

    def covariance_record(self) -> dict | None:
        """The ``"covariance"`` entry of ``T_mesh_from_points.json``, or None."""
        if self.covariance is None:
            return None
        return covariance_record(self.covariance, self.about_mm, self.covariance_method)

    def summary(self) -> dict:
        return {
            "method": self.method,
            "passed": self.passed,
            "reasons": self.reasons,
            "residual_rms_mm": self.rms_mm,
            "inlier_fraction": self.inlier_fraction,
            "iterations": self.iterations,
            "converged": self.converged,
            "ambiguous": self.ambiguous,
            "fre_mm": self.fre_mm,
            "predicted_tre_mm": self.predicted_tre_mm,
            "timings_s": self.timings_s,
            "T_mesh_from_points": self.T_mesh_from_points.tolist(),
            "covariance": self.covariance_record(),
            "covariance_details": self.covariance_details,
        }


# A real partial scan covers far more than 1 % of the mesh; a cloud this many times
# larger than the mesh is not of it (or not in millimetres).
MAX_CLOUD_TO_MESH = 250.0


def check_points(points: np.ndarray, mesh_vertices_mm: np.ndarray, source=None) -> None:
    """Refuse clouds no registration can use, and clouds in the wrong unit.

    Parameters
    ----------
    points : numpy.ndarray
        (N, 3) the cloud, in its own frame.
    mesh_vertices_mm : numpy.ndarray
        (V, 3) the mesh it is registered to, mm.
    source : path, optional
        The points file, named in the messages.

    Raises
    ------
    InputError
        Fewer than 3 points, non-finite values, coordinates beyond
        :data:`ctfix.bounds.MAX_COORDINATE_MM`, all points coincident, a cloud under 1 %
        of the mesh's size (100 to 4000 times smaller: metres against millimetres) or
        more than :data:`MAX_CLOUD_TO_MESH` times larger.
    """
    points = np.asarray(points, float)
    if len(points) < 3:
        raise InputError(source, f"{len(points)} point(s): at least 3 are needed")
    if not np.isfinite(points).all():
        raise InputError(source, "points contain NaN or infinite coordinates")
    refusal = coordinate_refusal(points, "points")
    if refusal:
        raise InputError(source, refusal)
    extent = float(np.linalg.norm(np.ptp(points, axis=0)))
    mesh_extent = float(np.linalg.norm(np.ptp(mesh_vertices_mm, axis=0)))
    if extent == 0.0:
        raise InputError(source, f"all {len(points)} points coincide")
    ratio = mesh_extent / extent
    if 100 < ratio < 4000:  # metres against millimetres shrink a cloud a thousandfold
        raise InputError(
            source,
            f"the cloud spans {extent:.3g} units, the mesh {mesh_extent:.3g} mm: the points "
            "look like metres; multiply them by 1000",
        )
    if ratio >= 4000:
        raise InputError(
            source,
            f"the cloud spans {extent:.3g} units, {ratio:.3g} times less than the mesh's {mesh_extent:.3g} mm: "
            "not points on it in millimetres (nor in metres)",
        )
    if ratio * MAX_CLOUD_TO_MESH < 1:
        raise InputError(
            source,
            f"the cloud spans {extent:.3g} mm, {1 / ratio:.3g} times the mesh's {mesh_extent:.3g} mm: "
            "not points on it in millimetres (micrometres?)",
        )


def _verdict(tree, points, T, params: VerdictParams, converged, ambiguous_with=None):
    """Residuals, inliers and the reasons (if any) the registration fails."""
    _, _, r = signed_residuals(tree, apply_transform(T, points))
    inlier = np.abs(r) <= params.inlier_mm
    frac = float(inlier.mean())
    rms = float(np.sqrt(np.mean(r[inlier] ** 2))) if inlier.any() else float("inf")
    reasons = []
    if frac < params.min_inlier_fraction:
        reasons.append(
            f"only {100 * frac:.0f}% of points within {params.inlier_mm} mm of the mesh "
            f"(need {100 * params.min_inlier_fraction:.0f}%): no overlap or a wrong pose"
        )
    if rms > params.max_rms_mm:
        reasons.append(f"inlier residual RMS {rms:.3f} mm exceeds {params.max_rms_mm} mm")
    if not converged:
        reasons.append("ICP did not converge")
    if ambiguous_with is not None:
        reasons.append(
            f"ambiguous: another pose {ambiguous_with[0]:.1f} deg / {ambiguous_with[1]:.1f} mm away "
            "fits almost as well (symmetric phantom?); add fiducials"
        )
    return r, inlier, frac, rms, reasons


def _distinct(T_a, T_b, points, params: VerdictParams) -> tuple[float, float] | None:
    angle = rotation_angle_deg(T_a[:3, :3] @ T_b[:3, :3].T)
    shift = float(np.max(np.linalg.norm(apply_transform(T_a, points) - apply_transform(T_b, points), axis=1)))
    return (angle, shift) if angle > params.ambiguity_deg or shift > params.ambiguity_mm else None


def _kiss_icp(tree: CovarianceTree, points: np.ndarray, T0: np.ndarray) -> np.ndarray:
    """kiss-icp's ``align_points_to_map`` on a voxel map of dense mesh samples.

    Raises
    ------
    InputError
        kiss-icp is not installed (it is a comparison method, in the ``bench`` extra).
    """
    try:
        from kiss_icp.mapping import VoxelHashMap
        from kiss_icp.registration import Registration as KissRegistration
    except ImportError:
        raise InputError(
            None, "method kiss-icp needs the kiss-icp package: install the bench extra (pip install 'ctfix[bench]')"
        ) from None

    from ctfix.mesh.sampling import surface_samples

    samples = surface_samples(tree.mesh, 200_000)
    # kiss-icp searches the voxels around each point: 2 mm voxels give it a few
    # millimetres of reach on a head-sized map, with a matching robust kernel.
    voxel = 2.0
    vmap = VoxelHashMap(voxel_size=voxel, max_distance=1e6, max_points_per_voxel=20)
    vmap.add_points(samples)
    reg = KissRegistration(max_num_iterations=500, convergence_criterion=1e-5, max_num_threads=2)
    return np.asarray(
        reg.align_points_to_map(points, vmap, T0, max_correspondance_distance=3 * voxel, kernel=voxel / 3)
    )


def _local_restarts(
    tree: CovarianceTree,
    points: np.ndarray,
    local: ICPResult,
    reasons: list,
    icp_params: ICPParams,
    verdict: VerdictParams,
) -> tuple[ICPResult, list]:
    """Basin hopping from a failed local answer (``reasons``: its verdict's): full ICP
    restarted from the best pose so far turned by :data:`RESTART_DEG` about +-x, +-y,
    +-z through the registered points' centroid, for up to :data:`RESTART_ROUNDS`
    rounds, until the best (robust score) passes the verdict or a round finds nothing
    better. Returns the best and its verdict's reasons.

    ICP from 30 degrees off on the truncated head CT's cap stopped 6-13 degrees from the
    answer in 7 of 16 simulated scans; one round reached it in all 16, and three rounds
    made that benchmark's 60-degree starts succeed 20 of 20 times (one round: 17).
    """
    scale = max(icp_params.min_scale_mm, 0.5)
    best, best_score = local, robust_score(tree, points, local.T, scale)
    for _ in range(RESTART_ROUNDS):
        base = best.T
        c = apply_transform(base, points).mean(axis=0)
        improved = False
        for axis in np.vstack([np.eye(3), -np.eye(3)]):
            R = rotation_about(axis, np.deg2rad(RESTART_DEG))
            restarted = icp(tree, points, from_rt(R, c - R @ c) @ base, icp_params)
            score = robust_score(tree, points, restarted.T, scale)
            if score < best_score:
                best, best_score, improved = restarted, score, True
        if not improved:
            break
        reasons = _verdict(tree, points, best.T, verdict, best.converged)[4]
        if not reasons:
            break
    return best, reasons


def _global_check(
    tree,
    points,
    local: ICPResult,
    quick: bool,
    icp_params: ICPParams,
    verdict: VerdictParams,
    n_rotations: int,
    use_fpfh: bool,
    seed: int,
) -> tuple[ICPResult, tuple | None]:
    """Best of the local answer and the refined global candidates, and an ambiguity."""
    scale = max(icp_params.min_scale_mm, 0.5)
    scored = candidates(
        tree,
        points,
        n_rotations=24 if quick else n_rotations,
        use_fpfh=use_fpfh,
        seed=seed,
        scale_mm=scale,
        subsample=60 if quick else 80,
    )
    pool = [(robust_score(tree, points, local.T, scale), local)]
    for _, T in scored[: 3 if quick else 5]:
        refined = icp(tree, points, T, icp_params)
        pool.append((robust_score(tree, points, refined.T, scale), refined))
    pool.sort(key=lambda s: s[0])
    best = pool[0][1]
    _, _, best_frac, best_rms, _ = _verdict(tree, points, best.T, verdict, True)
    for _, other in pool[1:]:
        far = _distinct(best.T, other.T, points, verdict)
        if far is None:
            continue
        _, _, frac, rms, _ = _verdict(tree, points, other.T, verdict, True)
        # Distinct and nearly as good on the measures the verdict itself uses.
        if frac >= max(verdict.min_inlier_fraction, best_frac - 0.05) and rms <= verdict.ambiguity_ratio * best_rms:
            return best, far
    return best, None


def register(
    tree: CovarianceTree,
    points: np.ndarray,
    method: str = "auto",
    fiducials_mesh: dict | None = None,
    fiducials_points: dict | None = None,
    T_init: np.ndarray | None = None,
    targets_mesh: np.ndarray | None = None,
    icp_params: ICPParams = ICPParams(),
    verdict: VerdictParams = VerdictParams(),
    n_rotations: int = 72,
    use_fpfh: bool = True,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> Registration:
    """Register ``points`` (their own frame, mm) to the mesh of ``tree``.

    Parameters
    ----------
    method : str
        ``auto``, ``fiducials``, ``icp`` (from ``T_init``, identity by default) or
        ``kiss-icp`` (from ``T_init``).
    fiducials_mesh, fiducials_points : dict, optional
        Label -> (3,) in the mesh and the points frames; matched by label.
    targets_mesh : numpy.ndarray, optional
        (K, 3) targets for the predicted TRE (fiducial registrations).
    progress : callable, optional
        Called with ``"icp"`` and, for ``auto`` without fiducials, ``"global check"``
        as each begins (:data:`STEPS`).

    Raises
    ------
    InputError
        Unusable points or fiducials, unknown method.
    """
    if method not in METHODS:
        raise InputError(None, f"unknown method {method!r} (known: {', '.join(METHODS)})")
    points = np.asarray(points, float)
    check_points(points, tree.mesh.vertices)
    timings: dict = {}
    T0 = np.eye(4) if T_init is None else np.asarray(T_init, float)
    fre_mm = tre_pred = None
    fiducial_part = T_fiducials = None
    used = method
    have_fiducials = fiducials_mesh is not None and fiducials_points is not None
    if method == "fiducials" and not have_fiducials:
        raise InputError(None, "method 'fiducials' needs fiducials in both frames")
    t0 = time.perf_counter()
    if have_fiducials and method in ("auto", "fiducials"):
        missing = sorted(set(fiducials_mesh) ^ set(fiducials_points))
        if missing:
            raise InputError(None, f"fiducial labels do not match between the files: {', '.join(missing)}")
        labels = sorted(fiducials_mesh)
        fm = np.array([fiducials_mesh[k] for k in labels])
        fp = np.array([fiducials_points[k] for k in labels])
        check_fiducials(fm, "mesh fiducials")
        check_fiducials(fp, "point fiducials")
        T0 = T_fiducials = paired_point(fm, fp)
        fre_mm = fre(fm, fp, T0)
        fle_mm = fle_from_fre(fre_mm, len(labels))
        if targets_mesh is not None and len(labels) > 2:
            tre_pred = predicted_tre(fm, targets_mesh, fle_mm).tolist()
        fiducial_part = paired_covariance(fm, fle_mm)
        used = "fiducials+icp"
    timings["initial_s"] = time.perf_counter() - t0

    ambiguous_with = None
    notify = progress or (lambda step: None)
    notify("icp")
    t0 = time.perf_counter()
    if method == "kiss-icp":
        # kiss-icp reports no convergence; the verdict's residual checks judge it.
        result = ICPResult(_kiss_icp(tree, points, T0), 0, True, np.zeros(0), np.zeros(0))
    else:
        result = icp(tree, points, T0, icp_params)
    timings["icp_s"] = time.perf_counter() - t0
    r, inlier, frac, rms, reasons = _verdict(tree, points, result.T, verdict, result.converged)
    if method == "auto" and not have_fiducials:
        # A local answer may be a minimum near the answer (restarts from it turned a
        # little), a minimum that looks fine, or one of two poses that a symmetric
        # phantom allows: compare it with a global search, a quick one when it passes,
        # the full one (FPFH too) when it does not.
        notify("global check")
        t0 = time.perf_counter()
        restarted = bool(reasons)
        if restarted:
            result, reasons = _local_restarts(tree, points, result, reasons, icp_params, verdict)
        quick = not reasons
        result, ambiguous_with = _global_check(
            tree, points, result, quick, icp_params, verdict, n_rotations, use_fpfh and not quick, seed
        )
        timings["global_s"] = time.perf_counter() - t0
        used = ("icp+restarts+global-check" if restarted else "icp+global-check") if quick else "global+icp"
        r, inlier, frac, rms, reasons = _verdict(tree, points, result.T, verdict, result.converged, ambiguous_with)
    t0 = time.perf_counter()
    covariance = about = cov_method = None
    details: dict = {}
    weights = robust_weights(r, icp_params)
    T = result.T
    if (weights > 0).sum() >= 7:
        covariance, about, details = icp_covariance(tree, points, T, weights)
        cov_method = "surface point-to-plane"
        if fiducial_part is not None:
            # ICP alone ignores the fiducials: fusing both estimates is what earns their
            # summed information (along a direction the surface leaves loose, ICP stays
            # wherever it stalled, however well the fiducials fix it).
            T, covariance, about = fuse_registrations(T, (covariance, about), T_fiducials, fiducial_part)
            cov_method = "paired fiducials + surface point-to-plane"
            r, inlier, frac, rms, reasons = _verdict(tree, points, T, verdict, result.converged, ambiguous_with)
    timings["covariance_s"] = time.perf_counter() - t0
    return Registration(
        T,
        used,
        not reasons,
        reasons,
        r,
        inlier,
        rms,
        frac,
        result.iterations,
        result.converged,
        ambiguous_with is not None,
        fre_mm,
        tre_pred,
        timings,
        covariance,
        about,
        cov_method,
        details,
    )
