"""Point-to-plane ICP against exact closest points on the mesh (covariance tree).

Correspondences are the exact closest points on the triangles, not mesh vertices. The
first iterations use closed-form point-to-point steps, which tolerate large initial
rotations; then point-to-plane Gauss-Newton steps converge quadratically near the
answer. A Tukey biweight, with its scale from the median absolute residual, discounts
outliers.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from ctfix.covtree import CovarianceTree
from ctfix.mesh import apply_transform
from ctfix.register.paired import paired_point
from ctfix.register.transform import from_rt, rotation_about

CYCLE_MM = 0.05
SETTLED_MM = 0.1
# Point-to-point steps converge linearly: once one moves no point by more than this, the
# pose is close enough for Gauss-Newton's quadratic convergence.
HANDOVER_MM = 1.0


@dataclass(frozen=True)
class ICPParams:
    """ICP settings.

    Attributes
    ----------
    max_iterations : int
    point_to_point_iterations : int
        At most this many leading closed-form point-to-point steps (robust to large
        rotations); they stop early once a step moves no point more than 1 mm.
    tol_mm, tol_deg : float
        Stop when a step moves no point more than ``tol_mm`` and turns less than
        ``tol_deg``.
    min_scale_mm : float
        Floor of the robust kernel's scale (the expected noise level).
    tukey_c : float
        Tukey biweight cut-off in units of the scale.
    """

    max_iterations: int = 60
    point_to_point_iterations: int = 6
    tol_mm: float = 5e-3
    tol_deg: float = 1e-3
    min_scale_mm: float = 0.25
    tukey_c: float = 4.685


@dataclass
class ICPResult:
    """Attributes: ``T`` (4x4 T_mesh_from_points), ``iterations``, ``converged``,
    ``residuals`` (N,) signed distances after the last step, ``weights`` (N,)."""

    T: np.ndarray
    iterations: int
    converged: bool
    residuals: np.ndarray
    weights: np.ndarray


def robust_weights(r: np.ndarray, params: ICPParams) -> np.ndarray:
    """Tukey biweights of signed residuals ``r`` (mm), scale ``1.4826 MAD`` floored at
    ``params.min_scale_mm``."""
    scale = max(1.4826 * float(np.median(np.abs(r))), params.min_scale_mm)
    u = r / (params.tukey_c * scale)
    return np.where(np.abs(u) < 1.0, (1.0 - u**2) ** 2, 0.0)


def signed_residuals(tree: CovarianceTree, x: np.ndarray, warm: np.ndarray | None = None):
    """Closest points, outward unit directions and signed distances of points ``x``."""
    cp = tree.closest_points(x, warm)
    diff = x - cp["point"]
    dist = cp["distance"]
    n = np.where(dist[:, None] > 1e-9, diff / np.maximum(dist, 1e-300)[:, None], cp["normal"])
    sign = np.where(np.einsum("ij,ij->i", diff, cp["normal"]) < 0, -1.0, 1.0)
    return cp["point"], n * sign[:, None], dist * sign


def icp(tree: CovarianceTree, points: np.ndarray, T_init: np.ndarray, params: ICPParams = ICPParams()) -> ICPResult:
    """Refine ``T_mesh_from_points`` from ``T_init``.

    Parameters
    ----------
    tree : CovarianceTree
        Over the mesh (mm).
    points : numpy.ndarray
        (N, 3) points in their own frame, mm.
    T_init : numpy.ndarray
        Initial 4x4 ``T_mesh_from_points``.
    """
    points = np.asarray(points, float)
    T = np.asarray(T_init, float).copy()
    warm = np.full(len(points), -1, np.int64)
    converged = False
    moved = np.inf
    it = 0
    w = np.ones(len(points))
    costs: list[float] = []
    recent: deque = deque(maxlen=4)
    damping = 1.0
    gauss_newton = 0  # Gauss-Newton steps taken; point-to-point steps come first
    small_steps = 0
    for it in range(1, params.max_iterations + 1):
        x = apply_transform(T, points)
        c, n, r = signed_residuals(tree, x, warm)
        w = robust_weights(r, params)
        if w.sum() < 3:
            break
        cost = float(w @ r**2)
        if gauss_newton > 2:
            if abs(costs[-1] - cost) <= 1e-9 * max(cost, 1e-12):
                converged = True  # a fixed point
                break
            if abs(costs[-2] - cost) <= 1e-7 * max(cost, 1e-12):
                # A two-step cycle of points trading faces across edges: within CYCLE_MM
                # either pose will do; otherwise the Gauss-Newton step overshoots, so halve it.
                if moved < CYCLE_MM:
                    converged = True
                    break
                damping *= 0.5
        costs.append(cost)
        if not gauss_newton and it <= params.point_to_point_iterations and moved >= HANDOVER_MM:
            step = paired_point(c, x, w)
        else:
            gauss_newton += 1
            # Gauss-Newton on sum w (n . (dtheta x (x - m) + dt) + r)^2, linearised about
            # the weighted centroid m so rotation and translation are well conditioned.
            m = (w @ x) / w.sum()
            A = np.hstack([np.cross(x - m, n), n])
            Aw = A * w[:, None]
            H = A.T @ Aw + 1e-9 * np.eye(6)
            delta = damping * np.linalg.solve(H, -Aw.T @ r)
            angle = float(np.linalg.norm(delta[:3]))
            R = rotation_about(delta[:3], angle) if angle > 0 else np.eye(3)
            step = from_rt(R, m + delta[3:] - R @ m)
        T = step @ T
        recent.append(T)
        moved = float(np.linalg.norm(apply_transform(step, x) - x, axis=1).max())
        turned = float(np.degrees(np.arccos(np.clip((np.trace(step[:3, :3]) - 1) / 2, -1, 1))))
        if gauss_newton and moved < params.tol_mm and turned < params.tol_deg:
            converged = True
            break
        # Points trading faces across edges make the cost jitter without a clean cycle:
        # three Gauss-Newton steps in a row that each move no point by CYCLE_MM settle it.
        small_steps = small_steps + 1 if gauss_newton and moved < CYCLE_MM else 0
        if small_steps >= 3:
            converged = True
            break
    if not converged and len(recent) == recent.maxlen:
        # Still cycling at the iteration limit (points trading faces across edges): the
        # answer is settled if the last poses all lie within CYCLE_MM of each other.
        spread = max(
            float(np.linalg.norm(apply_transform(a, points) - apply_transform(b, points), axis=1).max())
            for a in recent
            for b in recent
        )
        converged = spread < CYCLE_MM
    # A last step that moves no point by more than SETTLED_MM (well inside the noise) is
    # settled too: the verdict's residual checks judge the rest.
    converged = converged or moved < SETTLED_MM
    _, _, r = signed_residuals(tree, apply_transform(T, points), warm)
    return ICPResult(T, it, converged, r, robust_weights(r, params))
