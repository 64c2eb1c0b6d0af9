"""The registration's uncertainty: a 6x6 covariance of its error, for every method.

Model (docs/method.md): the true position of a mesh-frame point ``x`` is
``x + w x (x - c) + v``, with ``(w, v)`` zero-mean with covariance ``S`` (order
:data:`ORDER`, radians and millimetres) and ``c = about_mm``. The displacement at ``x`` is
then ``J theta`` with ``J = [-[x - c]_x, I]``, so its covariance is ``J S J^T``.

Methods: paired fiducials (first-order, Danilchenko and Fitzpatrick 2011; reproduces the
Fitzpatrick, West and Maurer 1998 predicted TRE), surface ICP (point-to-plane information
at convergence with a spatial-correlation design effect and a profile check along its
weakest directions), and their combination (summed information about one centre).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from ctfix.covtree import CovarianceTree
from ctfix.errors import InputError
from ctfix.mesh import apply_transform
from ctfix.register.icp import signed_residuals
from ctfix.register.transform import from_rt, rotation_about

# The ICP profile check: each principal direction is probed at PROFILE_T standard
# deviations; the cost must rise by PROFILE_T^2 (chi-square units) there, as a quadratic
# bowl with the claimed curvature would.
PROFILE_T = 3.0
PROFILE_ROUNDS = 8
_unit = np.random.default_rng(0).normal(size=(40, 6))
PROFILE_DIRECTIONS = np.vstack([np.eye(6), -np.eye(6), _unit / np.linalg.norm(_unit, axis=1, keepdims=True)])
# Prior standard deviations that keep a direction no data constrains finite (and large):
# rotation in radians, translation in multiples of the registered points' extent.
PRIOR_ROTATION_RAD = 1.0
PRIOR_TRANSLATION_EXTENTS = 1.0
# Grid of the tabulated radius quantile (surface_radius_quantiles_mm).
TABLE_SIZE = 17


def skew(vectors: np.ndarray) -> np.ndarray:
    """Cross-product matrices ``[a]_x`` (``[a]_x b = a x b``) of (..., 3) vectors: (..., 3, 3)."""
    a = np.asarray(vectors, float)
    z = np.zeros(a.shape[:-1])
    return np.stack(
        [
            np.stack([z, -a[..., 2], a[..., 1]], -1),
            np.stack([a[..., 2], z, -a[..., 0]], -1),
            np.stack([-a[..., 1], a[..., 0], z], -1),
        ],
        -2,
    )


def displacement_jacobian(points_mm: np.ndarray, about_mm: np.ndarray) -> np.ndarray:
    """``J = [-[x - c]_x, I]`` at each point: (N, 3, 6), displacement per (w, v).

    Parameters
    ----------
    points_mm : numpy.ndarray
        (N, 3) mesh-frame points.
    about_mm : numpy.ndarray
        (3,) the covariance's centre ``c``.
    """
    x = np.atleast_2d(np.asarray(points_mm, float))
    J = np.empty((len(x), 3, 6))
    J[:, :, :3] = -skew(x - np.asarray(about_mm, float))
    J[:, :, 3:] = np.eye(3)
    return J


def displacement_covariance(covariance: np.ndarray, about_mm: np.ndarray, points_mm: np.ndarray) -> np.ndarray:
    """Covariance of the registration's displacement at each point, ``J S J^T``.

    Parameters
    ----------
    covariance : numpy.ndarray
        (6, 6) in :data:`ORDER`, rad and mm, about ``about_mm``.
    about_mm : numpy.ndarray
        (3,) its centre.
    points_mm : numpy.ndarray
        (N, 3) mesh-frame points.

    Returns
    -------
    numpy.ndarray
        (N, 3, 3) mm^2.
    """
    J = displacement_jacobian(points_mm, about_mm)
    return np.einsum("nij,jk,nlk->nil", J, np.asarray(covariance, float), J)


def normal_sigma_mm(
    covariance: np.ndarray, about_mm: np.ndarray, points_mm: np.ndarray, normals: np.ndarray
) -> np.ndarray:
    """Standard deviation of the displacement along each normal, ``sqrt(n^T J S J^T n)``.

    Parameters
    ----------
    covariance, about_mm : numpy.ndarray
        The registration's (6, 6) covariance and its (3,) centre.
    points_mm : numpy.ndarray
        (N, 3) mesh-frame points, e.g. a structure mesh's vertices.
    normals : numpy.ndarray
        (N, 3) directions at them (normalised here).

    Returns
    -------
    numpy.ndarray
        (N,) mm.
    """
    x = np.atleast_2d(np.asarray(points_mm, float))
    n = np.atleast_2d(np.asarray(normals, float))
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    # n^T J = [((x - c) x n)^T, n^T]: n . (w x q) = w . (q x n).
    g = np.hstack([np.cross(x - np.asarray(about_mm, float), n), n])
    return np.sqrt(np.maximum(np.einsum("ni,ij,nj->n", g, np.asarray(covariance, float), g), 0.0))


def recentre(covariance: np.ndarray, about_mm: np.ndarray, new_about_mm: np.ndarray) -> np.ndarray:
    """The same error expressed about another centre (the displacements are unchanged).

    ``w x (x - c) + v = w x (x - c') + v'`` with ``v' = v - [c' - c]_x w``.
    """
    M = np.eye(6)
    M[3:, :3] = -skew(np.asarray(new_about_mm, float) - np.asarray(about_mm, float))
    return M @ np.asarray(covariance, float) @ M.T


def paired_covariance(
    fiducials_mesh: np.ndarray, fle: float | np.ndarray, about_mm: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """First-order covariance of an unweighted paired-point registration.

    Linearising the least-squares fit about the true pose, the error is
    ``theta = -(A^T A)^-1 A^T e`` with ``A_i = J(f_i)`` and ``e_i`` the i-th fiducial's
    localisation error in the mesh frame (both spaces' FLE summed), so
    ``S = (A^T A)^-1 (sum_i A_i^T W_i A_i) (A^T A)^-1``: Danilchenko and Fitzpatrick's
    (2011) anisotropic, inhomogeneous form for uniform weighting. With isotropic FLE its
    RMS displacement at a target is exactly :func:`ctfix.register.paired.predicted_tre`.

    Parameters
    ----------
    fiducials_mesh : numpy.ndarray
        (N, 3) fiducials in the mesh frame, mm (N >= 3, not collinear).
    fle : float or numpy.ndarray
        The 3D RMS FLE in mm (isotropic, e.g. :func:`ctfix.register.paired.fle_from_fre`),
        or a (3, 3) covariance shared by every fiducial, or (N, 3, 3) one per fiducial, mm^2.
    about_mm : numpy.ndarray, optional
        (3,) the centre (default: the fiducials' centroid).

    Returns
    -------
    covariance : numpy.ndarray
        (6, 6) in :data:`ORDER`.
    about_mm : numpy.ndarray
        (3,).
    """
    f = np.asarray(fiducials_mesh, float)
    c = f.mean(axis=0) if about_mm is None else np.asarray(about_mm, float)
    fle = np.asarray(fle, float)
    if fle.ndim == 0:
        W = np.broadcast_to(np.eye(3) * float(fle) ** 2 / 3.0, (len(f), 3, 3))
    else:
        W = np.broadcast_to(fle, (len(f), 3, 3))
    A = displacement_jacobian(f, c)
    H_inv = np.linalg.inv(np.einsum("nji,njk->ik", A, A))
    meat = np.einsum("nji,njk,nkl->il", A, W, A)
    S = H_inv @ meat @ H_inv
    return 0.5 * (S + S.T), c


def _pose_step(theta: np.ndarray, about_mm: np.ndarray) -> np.ndarray:
    """The rigid motion ``x -> R(w)(x - c) + c + v`` (mesh frame) for ``theta = (w, v)``."""
    angle = float(np.linalg.norm(theta[:3]))
    R = rotation_about(theta[:3], angle) if angle > 0 else np.eye(3)
    return from_rt(R, about_mm + theta[3:] - R @ about_mm)


def _truncated_cost(tree: CovarianceTree, x: np.ndarray, tau_mm: float) -> float:
    _, _, r = signed_residuals(tree, x)
    return float(np.sum(np.minimum(r**2, tau_mm**2)))


def correlation_design_effect(
    points_mm: np.ndarray, residuals_mm: np.ndarray, weights: np.ndarray, bandwidth_mm: float
) -> float:
    """Variance inflation for spatially correlated residuals (a design effect, >= 1).

    ``1 + max(0, sum_{i != j} K_ij w_i w_j r_i r_j / sum_i w_i^2 r_i^2)`` with the Bartlett
    kernel ``K = max(0, 1 - d_ij / h)``: the ratio of the spatial HAC (Conley 1999) to the
    independent estimate of the variance of the weighted residual sum. Independent
    residuals give about 1; residuals that share a sign over patches of size ~h (a biased
    segmentation, a warped surface) give about the number of points per patch.

    Parameters
    ----------
    points_mm : numpy.ndarray
        (N, 3) the registered points.
    residuals_mm, weights : numpy.ndarray
        (N,) their signed residuals and robust weights.
    bandwidth_mm : float
        ``h``.
    """
    from scipy.spatial import cKDTree

    wr = np.asarray(weights, float) * np.asarray(residuals_mm, float)
    base = float(wr @ wr)
    if base <= 0.0:
        return 1.0
    pairs = cKDTree(points_mm).query_pairs(bandwidth_mm, output_type="ndarray")
    if len(pairs) == 0:
        return 1.0
    d = np.linalg.norm(points_mm[pairs[:, 0]] - points_mm[pairs[:, 1]], axis=1)
    cross = 2.0 * float(np.sum((1.0 - d / bandwidth_mm) * wr[pairs[:, 0]] * wr[pairs[:, 1]]))
    return 1.0 + max(0.0, cross / base)


def icp_covariance(
    tree: CovarianceTree,
    points: np.ndarray,
    T_mesh_from_points: np.ndarray,
    weights: np.ndarray,
    about_mm: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Covariance of a point-to-plane surface registration at its converged pose.

    1. Information: ``H = A^T W A`` with one row ``[((p - c) x n)^T, n^T]`` per point
       (closest point ``p``, outward normal ``n``, ICP's robust weight ``w``); the
       M-estimator's sandwich ``s^2 H^-1 (A^T W^2 A) H^-1``, ``s^2`` the weighted residual
       variance with 6 degrees of freedom removed.
    2. Spatial correlation: times :func:`correlation_design_effect` with a bandwidth of
       three median nearest-neighbour spacings (at least 5 mm).
    3. Prior: independent zero-mean priors of :data:`PRIOR_ROTATION_RAD` and
       :data:`PRIOR_TRANSLATION_EXTENTS` times the points' extent keep a direction that
       no point constrains (a flat patch's sliding) finite and large.
    4. Profile check: along each principal direction (rotation scaled by the points' RMS
       radius) the truncated cost is evaluated at +-3 standard deviations; where the
       lower side rises by less than 9 (in units of ``s^2``), the cost is flatter than
       the linearisation claims (sliding, a stall in a shallow basin, several minima)
       and that variance grows by ``9 / rise`` until it does (at most
       :data:`PROFILE_ROUNDS` rounds, never beyond the prior).

    Parameters
    ----------
    tree : CovarianceTree
        Over the mesh registered to.
    points : numpy.ndarray
        (N, 3) the points in their own frame.
    T_mesh_from_points : numpy.ndarray
        The registration.
    weights : numpy.ndarray
        (N,) ICP's final robust weights (0 for outliers).
    about_mm : numpy.ndarray, optional
        (3,) the centre (default: the weighted centroid of the registered points).

    Returns
    -------
    covariance : numpy.ndarray
        (6, 6) in :data:`ORDER`.
    about_mm : numpy.ndarray
        (3,).
    details : dict
        ``residual_sd_mm``, ``design_effect``, ``profile_inflation`` (per principal
        direction), ``points_used``.
    """
    x = apply_transform(np.asarray(T_mesh_from_points, float), np.asarray(points, float))
    w = np.asarray(weights, float)
    use = w > 0
    if use.sum() < 7:
        raise InputError(None, f"{int(use.sum())} points carry weight: at least 7 are needed for a covariance")
    x, w = x[use], w[use]
    cp, n, r = signed_residuals(tree, x)
    c = (w @ cp) / w.sum() if about_mm is None else np.asarray(about_mm, float)
    A = np.hstack([np.cross(cp - c, n), n])
    H = A.T @ (A * w[:, None])
    meat = A.T @ (A * (w**2)[:, None])
    s2 = float(w @ r**2) / max(float(w.sum()) - 6.0, 1.0)
    spacing = float(np.median(_nearest_spacing(x)))
    deff = correlation_design_effect(x, r, w, max(5.0, 3.0 * spacing))
    extent = float(np.linalg.norm(np.ptp(x, axis=0)))
    prior_info = np.diag([PRIOR_ROTATION_RAD**-2] * 3 + [(PRIOR_TRANSLATION_EXTENTS * extent) ** -2] * 3)
    # Information form, so a singular H (a flat patch) stays well defined with the prior.
    ridge = 1e-12 * np.trace(meat) * np.eye(6)
    info = H @ np.linalg.solve(meat + ridge, H) / (s2 * deff)
    info = 0.5 * (info + info.T) + prior_info
    S = np.linalg.inv(info)
    S, rounds = _profile_check(tree, x, c, S, s2 * deff, prior_info)
    details = {
        "residual_sd_mm": float(np.sqrt(s2)),
        "design_effect": deff,
        "profile_rounds": rounds,
        "points_used": int(use.sum()),
    }
    return 0.5 * (S + S.T), c, details


def _profile_check(
    tree: CovarianceTree, x: np.ndarray, c: np.ndarray, S: np.ndarray, s2: float, prior_info: np.ndarray
) -> tuple[np.ndarray, int]:
    """Grow ``S`` wherever the truncated cost is flatter than ``S`` claims (icp_covariance, 4).

    In whitened coordinates (``S = L L^T``, ``theta = L z``) a quadratic bowl at the
    optimum rises by ``t^2`` at ``z = t u`` for every unit ``u``. The cost is evaluated at
    ``t = PROFILE_T`` along :data:`PROFILE_DIRECTIONS` (the 12 whitened axes and 40 fixed
    random directions); each direction whose rise (in units of ``s2``) falls short adds
    ``(t^2 / rise - 1) u u^T`` (``rise`` floored at ``t^2 / 16``) to the whitened covariance.
    Rounds repeat at the grown scale until every direction rises enough, for at most
    :data:`PROFILE_ROUNDS`; the variance never exceeds the prior's in any direction.

    Returns the grown covariance and the number of rounds that grew it.
    """
    tau = max(1.0, 4.0 * np.sqrt(s2))
    c0 = _truncated_cost(tree, x, tau)
    prior_cov = np.linalg.inv(prior_info)
    rounds = 0
    for _ in range(PROFILE_ROUNDS):
        L = np.linalg.cholesky(S)
        grow = np.zeros((6, 6))
        for u in PROFILE_DIRECTIONS:
            theta = PROFILE_T * (L @ u)
            rise = (_truncated_cost(tree, apply_transform(_pose_step(theta, c), x), tau) - c0) / s2
            if rise < PROFILE_T**2:
                grow += (PROFILE_T**2 / max(rise, PROFILE_T**2 / 16.0) - 1.0) * np.outer(u, u)
        if not grow.any():
            break
        rounds += 1
        S = L @ (np.eye(6) + grow) @ L.T
        # Never beyond the prior: clip the eigenvalues of S relative to the prior's metric.
        P = np.linalg.cholesky(prior_cov)
        lam, V = np.linalg.eigh(np.linalg.solve(P, np.linalg.solve(P, S).T))
        S = P @ (V * np.minimum(lam, 1.0)) @ V.T @ P.T
        S = 0.5 * (S + S.T)
    return S, rounds


def _nearest_spacing(x: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree

    d, _ = cKDTree(x).query(x, k=2)
    return d[:, 1]


def combined_covariance(*parts: tuple[np.ndarray, np.ndarray], about_mm: np.ndarray | None = None) -> np.ndarray:
    """Covariance of independent registrations of the same pose combined: their
    information matrices summed, each first expressed about one centre.

    Parameters
    ----------
    *parts : tuple of (covariance, about_mm)
        (6, 6) covariances and their (3,) centres.
    about_mm : numpy.ndarray, optional
        (3,) the common centre (default: the first part's).
    """
    c = np.asarray(parts[0][1] if about_mm is None else about_mm, float)
    info = sum(np.linalg.inv(recentre(S, a, c)) for S, a in parts)
    S = np.linalg.inv(info)
    return 0.5 * (S + S.T)


def _sphere_nodes(n: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """Squared direction cosines (n*n, 3) and weights (n*n,) averaging over the unit sphere's
    first octant: Gauss-Legendre in cos(theta), midpoints in phi (periodic, spectrally exact)."""
    g, wg = np.polynomial.legendre.leggauss(n)
    ct, wct = 0.5 * (g + 1), 0.5 * wg
    phi = (np.arange(n) + 0.5) * (0.5 * np.pi / n)
    st2 = 1 - ct**2
    e = np.stack(
        [np.outer(st2, np.cos(phi) ** 2).ravel(), np.outer(st2, np.sin(phi) ** 2).ravel(), np.repeat(ct**2, n)], 1
    )
    return e, np.repeat(wct, n) / n


_NODES = _sphere_nodes()


def _chi2_3_cdf_pdf(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from scipy.special import erf

    root = np.sqrt(np.maximum(y, 0.0))
    pdf = root * np.exp(-0.5 * y) / np.sqrt(2 * np.pi)
    return erf(root / np.sqrt(2)) - 2 * pdf, pdf


def radius_cdf(eigenvalues: np.ndarray, radius_mm: np.ndarray) -> np.ndarray:
    """``P(|d| <= radius)`` for ``d ~ N(0, C)``, ``C`` with (..., 3) eigenvalues ``eigenvalues``.

    Exact up to quadrature (agrees with Imhof's 1961 inversion to 1e-10): writing
    ``d = C^(1/2) rho u`` with ``u`` uniform on the sphere and ``rho ~ chi(3)``
    independent, ``|d|^2 = rho^2 u^T L u``, so ``P = E_u[F_chi2(3)(r^2 / (u^T L u))]``: a smooth
    average over directions, taken with a 48 x 48 product rule on one octant (the integrand
    is even in each coordinate).
    """
    return _radius_cdf_pdf(np.asarray(eigenvalues, float), np.asarray(radius_mm, float) ** 2)[0]


def _radius_cdf_pdf(lam: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CDF of ``|d|^2`` at ``x`` and its derivative in ``x``."""
    e, w = _NODES
    s = np.maximum(lam @ e.T, 1e-300)  # (..., nodes): u^T L u
    F, f = _chi2_3_cdf_pdf(x[..., None] / s)
    return F @ w, (f / s) @ w


def radius_quantiles_mm(covariances_3x3: np.ndarray, probability: float) -> np.ndarray:
    """The radius each displacement stays within with ``probability`` (exact, :func:`radius_cdf`).

    Solved for ``r^2`` by Newton's method inside the bracket ``[l1 chi2_1(p), l1 chi2_3(p)]``
    (``l1`` the largest eigenvalue), bisecting when a step leaves it, to 1e-11 relative.

    Parameters
    ----------
    covariances_3x3 : numpy.ndarray
        (N, 3, 3) or (3, 3) displacement covariances, mm^2.
    probability : float
        In (0, 1).

    Returns
    -------
    numpy.ndarray
        (N,) mm (a scalar array for one matrix).
    """
    from scipy.stats import chi2

    C = np.asarray(covariances_3x3, float)
    lam = np.clip(np.linalg.eigvalsh(C.reshape(-1, 3, 3)), 0.0, None)
    top = lam[:, -1]
    out = np.zeros(len(lam))
    ok = top > 0
    lam, top = lam[ok] / top[ok, None], top[ok]
    lo = np.full(len(lam), chi2.ppf(probability, 1))
    hi = np.full(len(lam), chi2.ppf(probability, 3))
    x = 0.5 * (lo + hi)
    for _ in range(60):
        F, f = _radius_cdf_pdf(lam, x)
        below = F < probability
        lo, hi = np.where(below, x, lo), np.where(below, hi, x)
        step = x - (F - probability) / np.maximum(f, 1e-300)
        inside = (step >= lo) & (step <= hi)
        x_new = np.where(inside, step, 0.5 * (lo + hi))
        if np.all(np.abs(x_new - x) <= 1e-11 * x):
            x = x_new
            break
        x = x_new
    out[ok] = np.sqrt(top * x)
    return out.reshape(C.shape[:-2])


@lru_cache(maxsize=8)
def _quantile_table(probability: float, n: int = TABLE_SIZE) -> np.ndarray:
    """``x[i, j]``: the ``probability`` quantile of ``z1^2 + a_i z2^2 + b_j z3^2``, ``a, b``
    on ``linspace(0, 1, n)`` (symmetric in ``a, b``)."""
    grid = np.linspace(0.0, 1.0, n)
    a, b = np.meshgrid(grid, grid, indexing="ij")
    diag = np.zeros((n * n, 3, 3))
    diag[:, 0, 0], diag[:, 1, 1], diag[:, 2, 2] = 1.0, a.ravel(), b.ravel()
    return (radius_quantiles_mm(diag, probability) ** 2).reshape(n, n)


def surface_radius_quantiles_mm(covariances_3x3: np.ndarray, probability: float) -> np.ndarray:
    """:func:`radius_quantiles_mm` for many covariances (a structure's vertices), tabulated.

    The quantile is ``sqrt(l1 x(l2/l1, l3/l1))`` for eigenvalues ``l1 >= l2 >= l3``;
    ``x`` is computed exactly on a :data:`TABLE_SIZE` squared grid once per probability
    and interpolated bilinearly: within 5e-4 relative of the exact radius (measured on
    random covariances in tests/test_registration_uncertainty.py).

    Parameters
    ----------
    covariances_3x3 : numpy.ndarray
        (N, 3, 3) mm^2.
    probability : float

    Returns
    -------
    numpy.ndarray
        (N,) mm.
    """
    lam = np.clip(np.linalg.eigvalsh(np.asarray(covariances_3x3, float).reshape(-1, 3, 3)), 0.0, None)[:, ::-1]
    top = lam[:, 0]
    safe = np.where(top > 0, top, 1.0)
    table = _quantile_table(float(probability))
    n = len(table)
    u = np.clip(lam[:, 1] / safe, 0, 1) * (n - 1)
    v = np.clip(lam[:, 2] / safe, 0, 1) * (n - 1)
    i, j = np.minimum(u.astype(int), n - 2), np.minimum(v.astype(int), n - 2)
    fu, fv = u - i, v - j
    x = (
        table[i, j] * (1 - fu) * (1 - fv)
        + table[i + 1, j] * fu * (1 - fv)
        + table[i, j + 1] * (1 - fu) * fv
        + table[i + 1, j + 1] * fu * fv
    )
    return np.where(top > 0, np.sqrt(top * x), 0.0)


def tre_quantiles_mm(
    covariance: np.ndarray,
    about_mm: np.ndarray,
    points_mm: np.ndarray,
    probabilities: tuple[float, ...] = (0.95, 0.99),
    tabulated: bool = False,
) -> dict[float, np.ndarray]:
    """The TRE (radius of the 3D displacement) each point stays within, per probability.

    Parameters
    ----------
    covariance, about_mm : numpy.ndarray
        The registration's (6, 6) covariance and its (3,) centre.
    points_mm : numpy.ndarray
        (N, 3) mesh-frame targets or surface vertices.
    probabilities : tuple of float
    tabulated : bool
        Use :func:`surface_radius_quantiles_mm` (many points) instead of the exact
        :func:`radius_quantiles_mm`.

    Returns
    -------
    dict
        probability -> (N,) mm.
    """
    C = displacement_covariance(covariance, about_mm, points_mm)
    solve = surface_radius_quantiles_mm if tabulated else radius_quantiles_mm
    return {p: np.atleast_1d(solve(C, p)) for p in probabilities}


def fuse_registrations(
    T_a: np.ndarray, part_a: tuple[np.ndarray, np.ndarray], T_b: np.ndarray, part_b: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two independent estimates of one ``T_mesh_from_points`` combined (information filter).

    With ``theta_b`` the motion from ``T_a`` to ``T_b`` about ``c`` (``T_b = step(theta_b)
    T_a``), the fused pose is ``step(theta) T_a`` with ``theta = (I_a + I_b)^-1 I_b
    theta_b`` and covariance ``(I_a + I_b)^-1``, ``I`` the inverse covariances about ``c``
    (first order in the two poses' difference).

    Parameters
    ----------
    T_a, T_b : numpy.ndarray
        The two 4x4 registrations.
    part_a, part_b : tuple of (covariance, about_mm)
        Their (6, 6) covariances and (3,) centres.

    Returns
    -------
    T : numpy.ndarray
        The fused 4x4.
    covariance : numpy.ndarray
        (6, 6) about ``about_mm``.
    about_mm : numpy.ndarray
        ``part_a``'s centre.
    """
    c = np.asarray(part_a[1], float)
    E = np.asarray(T_b, float) @ np.linalg.inv(np.asarray(T_a, float))
    R = E[:3, :3]
    angle = float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    w = axis * (0.5 * angle / np.sin(angle)) if angle > 1e-12 else 0.5 * axis
    theta_b = np.concatenate([w, apply_transform(E, c[None])[0] - c])
    info_a = np.linalg.inv(part_a[0])
    info_b = np.linalg.inv(recentre(part_b[0], part_b[1], c))
    S = np.linalg.inv(info_a + info_b)
    theta = S @ info_b @ theta_b
    return _pose_step(theta, c) @ np.asarray(T_a, float), 0.5 * (S + S.T), c
