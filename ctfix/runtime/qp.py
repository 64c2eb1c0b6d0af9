"""Dense dual active-set QP for the control tick: a few unknowns, hundreds of rows.

Solves

    minimize   0.5 x'Hx + f'x
    subject to lower <= A x <= upper       (lower == upper: an equality row)
               lo <= x <= hi               (simple bounds)

for ``n <= ~10`` unknowns and ``H`` symmetric positive definite. A side at or beyond
``INF`` (1e30, DAQP's convention) or infinite is open. The method is DAQP's (Arnström
et al. 2022), a dual active-set method in the form of Goldfarb and Idnani (1983): with
``H = R'R`` and ``u = R x + R^-T f`` the problem becomes the least-distance problem
``min 0.5 |u|^2`` subject to ``M u <= d``, ``M = A R^-1``. From the unconstrained
optimum it adds the most violated row (checked in ``x``, as a distance, so a row enters
the least-distance problem only when it joins the working set), solves for the working
set's multipliers exactly, steps back and drops a row whose multiplier would turn
negative, and stops when no row is violated beyond a tolerance. The working set's
normals are kept as an orthogonal factorisation ``N' = Q T`` updated by Givens
rotations, so a row that depends on the working set (a duplicate, a parallel or implied
row) shows no component outside their span and is exchanged by a dual step instead of
being factorised; a dependent violated row whose dual step nothing blocks proves the
problem infeasible (Farkas).

:func:`solve_qp_kernel` is compiled (``njit``) and can be called from other compiled
code; it allocates nothing, works in a :class:`QPWorkspace` made once by
:func:`make_workspace`, never raises and returns a status. :func:`solve_qp` is the
Python convenience wrapper.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numba.experimental import structref

INF = 1e30
OPTIMAL = 1
INFEASIBLE = -1
ITERATION_LIMIT = -4
NOT_CONVEX = -5
NON_FINITE = -10
WRONG_SIZE = -11
STATUS_TEXT = {
    OPTIMAL: "optimal",
    INFEASIBLE: "infeasible",
    ITERATION_LIMIT: "iteration limit",
    NOT_CONVEX: "H is not positive definite",
    NON_FINITE: "non-finite problem data",
    WRONG_SIZE: "rows or unknowns do not fit the workspace",
}
MAX_ITER = 1000

# A row is violated when it exceeds its bound by more than this times 1 + |bound|: far
# below any tolerance the runtime cares about, far above the rounding of a dot product of
# the runtime's magnitudes.
PRIMAL_TOL = 1e-11
# A multiplier below -DUAL_TOL blocks (it is stepped back to zero and its row dropped).
DUAL_TOL = 1e-12
# A row whose normal has a relative component below this outside the working set's span
# is treated as dependent on it (an angle of 1e-9 rad between parallel rows).
DEP_TOL = 1e-9
# Coefficients of a dependent row below this fraction of the largest do not block.
ZERO_TOL = 1e-12

# Row flags: which sides are finite, and equality rows (multiplier of either sign, never dropped).
_UP, _LO, _EQ = 1, 2, 4


_FIELDS = (
    "x", "y", "slot_row", "slot_side", "state", "R", "x_free", "inv_norm", "flags", "At", "ax", "in_set",
    "rhs", "Q", "T", "lam", "lam_star", "u", "pend", "w", "dvec",
)  # fmt: skip


@structref.register
class _QPWorkspaceType(types.StructRef):
    def preprocess_fields(self, fields):
        return tuple((name, types.unliteral(typ)) for name, typ in fields)


class QPWorkspace(structref.StructRefProxy):
    """Preallocated arrays of one solver instance (see :func:`make_workspace`).

    One reference-counted object (a numba structref), so passing it between compiled
    functions costs one reference-count update, not one per array. From Python its
    arrays are plain attributes sharing the compiled code's buffers.

    Rows are addressed by id: ``i`` for row ``i`` of ``A`` (``0 <= i < capacity``) and
    ``capacity + j`` for the simple bound on ``x[j]``. The working set keeps these ids
    from one solve to the next (warm start).

    Attributes
    ----------
    x : numpy.ndarray
        (n,) the solution after an optimal solve, zeros otherwise.
    y : numpy.ndarray
        (capacity + n,) multipliers by row id, ``H x + f + A' y[:m] + y[capacity:] = 0``:
        positive on an upper bound, negative on a lower bound, zero when inactive.
    slot_row, slot_side : numpy.ndarray
        The working set after the solve: row ids and sides (+1 upper, -1 lower).
    state : numpy.ndarray
        int64 ``[working set size]``.
    R, x_free, inv_norm, flags, At, ax, in_set : numpy.ndarray
        The problem: Cholesky factor ``H = R'R``, unconstrained optimum, inverse row
        norms, open sides and equalities (0: the row constrains nothing), ``A``
        transposed (so that ``A x`` vectorises), ``A x``, working-set flags.
    rhs, Q, T, lam, lam_star, u, pend, w, dvec : numpy.ndarray
        The working set in the least-distance problem: its rows' bounds there, the
        factorisation ``N' = Q T`` of their normals ``R^-T a`` (signed), multipliers, the
        point ``u``, the pending row's normal, scratch.
    """


structref.define_proxy(QPWorkspace, _QPWorkspaceType, list(_FIELDS))


def make_workspace(n: int, capacity: int) -> QPWorkspace:
    """Allocate a workspace for ``n`` unknowns and up to ``capacity`` rows.

    Parameters
    ----------
    n : int
        Number of unknowns.
    capacity : int
        Most general rows (``A``'s rows) a solve may pass.

    Returns
    -------
    QPWorkspace

    Raises
    ------
    ValueError
        If ``n < 1`` or ``capacity < 0``.
    """
    if n < 1 or capacity < 0:
        raise ValueError(f"a QP workspace needs n >= 1 and capacity >= 0, not n={n}, capacity={capacity}")
    rows = capacity + n
    arrays = dict(
        x=np.zeros(n),
        y=np.zeros(rows),
        slot_row=np.zeros(n, np.int64),
        slot_side=np.zeros(n),
        state=np.zeros(1, np.int64),
        R=np.zeros((n, n)),
        x_free=np.zeros(n),
        inv_norm=np.zeros(rows),
        flags=np.zeros(rows, np.int64),
        At=np.zeros((n, capacity)),
        ax=np.zeros(capacity),
        in_set=np.zeros(rows, np.bool_),
        rhs=np.zeros(n),
        Q=np.zeros((n, n)),
        T=np.zeros((n, n)),
        lam=np.zeros(n),
        lam_star=np.zeros(n),
        u=np.zeros(n),
        pend=np.zeros(n),
        w=np.zeros(n),
        dvec=np.zeros(n),
    )
    ws = QPWorkspace(*(arrays[name] for name in _FIELDS))
    vars(ws).update(arrays)  # the same buffers, readable from Python without a compiled call
    return ws


# Helpers are inlined into their callers (numba IR inlining). error_model="numpy": no
# exception paths (a division by zero gives inf, which the finiteness checks catch).
_inline = njit(cache=True, error_model="numpy", inline="always")


@_inline
def _cholesky(H, R):
    # H = R'R with R upper triangular, from H's upper triangle; False unless clearly positive definite.
    n = H.shape[0]
    for j in range(n):
        s = H[j, j]
        for k in range(j):
            s -= R[k, j] * R[k, j]
        if not (s > 1e-14 * abs(H[j, j]) and s > 0.0):
            return False
        rjj = math.sqrt(s)
        R[j, j] = rjj
        for i in range(j + 1, n):
            t = H[j, i]
            for k in range(j):
                t -= R[k, j] * R[k, i]
            R[j, i] = t / rjj
        for i in range(j):
            R[j, i] = 0.0
    return True


@_inline
def _row_flags(lb, ub):
    flags = 0
    if ub < INF:
        flags |= _UP
    if lb > -INF:
        flags |= _LO
    if lb == ub:
        flags |= _EQ
    return flags


@_inline
def _setup(ws, H, f, A, lower, upper, lo, hi):
    # Checks, row flags and norms, A transposed, the Cholesky factor and the
    # unconstrained optimum. Returns a status.
    flags, inv_norm, At, in_set, y = ws.flags, ws.inv_norm, ws.At, ws.in_set, ws.y
    R, xf = ws.R, ws.x_free
    n = xf.shape[0]
    m = A.shape[0]
    cap = flags.shape[0] - n
    if H.shape[0] != n or H.shape[1] != n or f.shape[0] != n or lo.shape[0] != n or hi.shape[0] != n:
        return WRONG_SIZE
    if m > cap or A.shape[1] != n or lower.shape[0] != m or upper.shape[0] != m:
        return WRONG_SIZE
    bad = False
    for i in range(n):
        bad |= not math.isfinite(f[i]) or math.isnan(lo[i]) or math.isnan(hi[i])
        for j in range(n):
            bad |= not math.isfinite(H[i, j])
    crossed = False
    for i in range(m):
        s = 0.0
        for k in range(n):
            s += A[i, k] * A[i, k]
            At[k, i] = A[i, k]
        lb, ub = lower[i], upper[i]
        bad |= not math.isfinite(s) or math.isnan(lb) or math.isnan(ub)
        crossed |= lb > ub or lb >= INF or ub <= -INF
        fl = _row_flags(lb, ub)
        in_set[i] = False
        y[i] = 0.0
        if s == 0.0:
            # A zero row constrains nothing, or rules out every x.
            crossed |= (fl & _UP != 0 and ub < -PRIMAL_TOL) or (fl & _LO != 0 and lb > PRIMAL_TOL)
            fl = 0
        flags[i] = fl
        inv_norm[i] = 1.0 / math.sqrt(s) if fl != 0 else 0.0
    for j in range(n):
        crossed |= lo[j] > hi[j] or lo[j] >= INF or hi[j] <= -INF
        flags[cap + j] = _row_flags(lo[j], hi[j])
        inv_norm[cap + j] = 1.0
        in_set[cap + j] = False
        y[cap + j] = 0.0
    if bad:
        return NON_FINITE
    if crossed:
        return INFEASIBLE
    if not _cholesky(H, R):
        return NOT_CONVEX
    # x_free = -H^-1 f = -R^-1 R^-T f
    for j in range(n):
        s = f[j]
        for k in range(j):
            s -= R[k, j] * xf[k]
        xf[j] = s / R[j, j]
    for j in range(n - 1, -1, -1):
        s = xf[j]
        for k in range(j + 1, n):
            s -= R[j, k] * xf[k]
        xf[j] = s / R[j, j]
    for j in range(n):
        xf[j] = -xf[j]
    return OPTIMAL


@_inline
def _rotate(Q, i, c, s):
    # Q <- Q G' on columns i, i+1 (a Givens rotation applied to the factor's other side).
    for r in range(Q.shape[0]):
        a, b = Q[r, i], Q[r, i + 1]
        Q[r, i] = c * a + s * b
        Q[r, i + 1] = -s * a + c * b


@_inline
def _violation(excess, bound, inv_norm):
    # How far (a distance in x) a side is violated beyond tolerance, or -1.
    return excess * inv_norm if excess > PRIMAL_TOL * (1.0 + abs(bound)) else -1.0


@njit(cache=True, error_model="numpy")
def solve_qp_kernel(ws, H, f, A, lower, upper, lo, hi, max_iter, warm):
    """Solve one QP in ``ws`` (compiled; callable from other ``njit`` code).

    Parameters
    ----------
    ws : QPWorkspace
        From :func:`make_workspace`; holds the solution ``ws.x`` and multipliers ``ws.y``.
    H : numpy.ndarray
        (n, n) symmetric positive definite; only the upper triangle is read.
    f : numpy.ndarray
        (n,) linear term.
    A : numpy.ndarray
        (m, n) rows, ``m <= capacity``.
    lower, upper : numpy.ndarray
        (m,) row bounds; ``<= -INF`` / ``>= INF`` (or infinite) is open; equal: equality.
    lo, hi : numpy.ndarray
        (n,) simple bounds on ``x``, open as for rows.
    max_iter : int
        Most iterations (each adds a row to the working set, drops one, or finds the optimum).
    warm : bool
        Start from the working set the previous solve in ``ws`` ended with (row ids as
        in :class:`QPWorkspace`); the result is the same optimum, usually sooner.

    Returns
    -------
    status : int
        :data:`OPTIMAL`, :data:`INFEASIBLE`, :data:`ITERATION_LIMIT`, :data:`NOT_CONVEX`,
        :data:`NON_FINITE` or :data:`WRONG_SIZE` (:data:`STATUS_TEXT`); ``ws.x`` is zero
        unless optimal.
    iterations : int
    """
    # One function, every array bound once: a helper call binding arrays costs a
    # reference-count update per array, which would dominate the iterations.
    x, state, R, xf, flags, At, ax, in_set = ws.x, ws.state, ws.R, ws.x_free, ws.flags, ws.At, ws.ax, ws.in_set
    inv_norm, rhs, Q, T, lam, lam_star = ws.inv_norm, ws.rhs, ws.Q, ws.T, ws.lam, ws.lam_star
    slot_row, slot_side, u, pend, z, d = ws.slot_row, ws.slot_side, ws.u, ws.pend, ws.w, ws.dvec
    n = x.shape[0]
    cap = flags.shape[0] - n
    m = A.shape[0]
    q_prev = min(state[0], n) if warm else 0
    state[0] = 0
    status = _setup(ws, H, f, A, lower, upper, lo, hi)
    if status != OPTIMAL:
        for i in range(n):
            x[i] = 0.0
        return status, 0
    for i in range(n):
        x[i] = xf[i]
        for k in range(n):
            Q[i, k] = 1.0 if i == k else 0.0
            T[i, k] = 0.0
    q, status, singular, warm_next, it = 0, ITERATION_LIMIT, False, 0, 0
    pend_row, pend_side, pend_rhs, pend_norm, pend_lam = -1, 0.0, 0.0, 0.0, 0.0
    while it < max_iter:
        it += 1
        drop = -1
        re_entry = warm_next < q_prev
        if re_entry:
            # Re-enter the previous working set, a row per pass, with multiplier 0 (dual
            # feasible). Slots are compacted in place: slot warm_next is read before the
            # append below writes slot q <= warm_next.
            pend_row, pend_side, pend_lam = slot_row[warm_next], slot_side[warm_next], 0.0
            warm_next += 1
            if pend_row < 0 or (m <= pend_row < cap) or pend_row >= cap + n or in_set[pend_row]:
                continue
            if not flags[pend_row] & (_UP if pend_side > 0.0 else _LO):
                continue
        elif not singular:
            # The working set's equality-constrained optimum: with z = T^-T rhs, u = Q1 z,
            # multipliers lam_star = -T^-1 z and x = R^-1 u + x_free.
            for i in range(q):
                s = rhs[i]
                for k in range(i):
                    s -= T[k, i] * z[k]
                z[i] = s / T[i, i]
            for i in range(q - 1, -1, -1):
                s = -z[i]
                for k in range(i + 1, q):
                    s -= T[i, k] * lam_star[k]
                lam_star[i] = s / T[i, i]
            for r in range(n):
                s = 0.0
                for i in range(q):
                    s += Q[r, i] * z[i]
                u[r] = s
            for j in range(n - 1, -1, -1):
                s = u[j]
                for k in range(j + 1, n):
                    s -= R[j, k] * (x[k] - xf[k])
                x[j] = s / R[j, j] + xf[j]
            # An inequality multiplier below zero: step from lam toward lam_star until the
            # first reaches zero, and drop its row.
            alpha = 1.0
            for j in range(q):
                if not (flags[slot_row[j]] & _EQ) and lam_star[j] < -DUAL_TOL:
                    ratio = lam[j] / (lam[j] - lam_star[j])
                    if drop < 0 or ratio < alpha:
                        drop, alpha = j, ratio
            if drop >= 0:
                for j in range(q):
                    lam[j] += alpha * (lam_star[j] - lam[j])
            else:
                for j in range(q):
                    lam[j] = lam_star[j] if flags[slot_row[j]] & _EQ else max(lam_star[j], 0.0)
                # The row outside the working set most violated at x (a distance in x).
                for i in range(m):
                    ax[i] = 0.0
                for k in range(n):
                    xk = x[k]
                    for i in range(m):
                        ax[i] += At[k, i] * xk
                best, pend_row, pend_side, pend_lam = 0.0, -1, 0.0, 0.0
                for idx in range(m + n):
                    row = idx if idx < m else cap + idx - m
                    if flags[row] == 0 or in_set[row]:
                        continue
                    if idx < m:
                        a_x, lb, ub = ax[idx], lower[idx], upper[idx]
                    else:
                        a_x, lb, ub = x[idx - m], lo[idx - m], hi[idx - m]
                    dist = _violation(a_x - ub, ub, inv_norm[row])  # an open side never counts
                    if dist > best:
                        best, pend_row, pend_side = dist, row, 1.0
                    dist = _violation(lb - a_x, lb, inv_norm[row])
                    if dist > best:
                        best, pend_row, pend_side = dist, row, -1.0
                if pend_row < 0:
                    status = OPTIMAL
                    break
        else:
            # The pending row's normal is N' r for the working set's normals N (d = Q' normal):
            # raising its multiplier by t and lowering theirs by t r keeps u and raises the
            # dual objective by t times its violation, until an inequality multiplier
            # reaches zero. If none can, the violated row is a non-negative combination of
            # rows that hold with equality: no x satisfies them all (Farkas).
            r = lam_star
            for i in range(q - 1, -1, -1):
                s = d[i]
                for k in range(i + 1, q):
                    s -= T[i, k] * r[k]
                r[i] = s / T[i, i]
            rmax = 0.0
            for j in range(q):
                rmax = max(rmax, abs(r[j]))
            t = 0.0
            for j in range(q):
                if not (flags[slot_row[j]] & _EQ) and r[j] > ZERO_TOL * rmax:
                    ratio = lam[j] / r[j]
                    if drop < 0 or ratio < t:
                        drop, t = j, ratio
            if drop < 0:
                status = INFEASIBLE
                break
            for j in range(q):
                lam[j] -= t * r[j]
            lam[drop] = 0.0
            pend_lam += t
        if drop >= 0:
            # Drop slot `drop`: shift T's columns left, restore the triangle by Givens rotations.
            in_set[slot_row[drop]] = False
            for col in range(drop, q - 1):
                for i in range(q):
                    T[i, col] = T[i, col + 1]
                slot_row[col], slot_side[col] = slot_row[col + 1], slot_side[col + 1]
                rhs[col], lam[col] = rhs[col + 1], lam[col + 1]
            for i in range(q):
                T[i, q - 1] = 0.0
            for i in range(drop, q - 1):
                a, b = T[i, i], T[i + 1, i]
                if b != 0.0:
                    rr = math.hypot(a, b)
                    c, sn = a / rr, b / rr
                    for col in range(i, q - 1):
                        ta, tb = T[i, col], T[i + 1, col]
                        T[i, col] = c * ta + sn * tb
                        T[i + 1, col] = -sn * ta + c * tb
                    T[i + 1, i] = 0.0
                    _rotate(Q, i, c, sn)
            q -= 1
            if not singular:
                continue
        else:
            # A new pending row: its least-distance normal side * R^-T a and bound side * (b - a x_free).
            i = pend_row
            if i < cap:
                b = upper[i] if pend_side > 0.0 else lower[i]
            else:
                b = hi[i - cap] if pend_side > 0.0 else lo[i - cap]
            a_xf, norm2 = 0.0, 0.0
            for j in range(n):
                a = (A[i, j] if i < cap else (1.0 if j == i - cap else 0.0)) * pend_side
                a_xf += a * xf[j]
                s = a
                for k in range(j):
                    s -= R[k, j] * pend[k]
                pend[j] = s / R[j, j]
                norm2 += pend[j] * pend[j]
            pend_rhs, pend_norm = pend_side * b - a_xf, math.sqrt(norm2)
        # Append the pending row if it is independent of the working set (its normal has a
        # component outside their span); else the next pass takes a dual step with d = Q' normal.
        for i in range(n):
            s = 0.0
            for k in range(n):
                s += Q[k, i] * pend[k]
            d[i] = s
        z2 = 0.0
        for i in range(q, n):
            z2 += d[i] * d[i]
        singular = not math.sqrt(z2) > DEP_TOL * pend_norm
        if singular:
            singular = not re_entry  # a previous row the set now implies is left out
            continue
        for i in range(n - 1, q, -1):
            if d[i] != 0.0:
                rr = math.hypot(d[i - 1], d[i])
                c, sn = d[i - 1] / rr, d[i] / rr
                d[i - 1], d[i] = rr, 0.0
                _rotate(Q, i - 1, c, sn)
        for i in range(n):
            T[i, q] = d[i] if i <= q else 0.0
        slot_row[q], slot_side[q], rhs[q], lam[q] = pend_row, pend_side, pend_rhs, pend_lam
        in_set[pend_row] = True
        q += 1
    if status == OPTIMAL:
        for i in range(n):
            if not math.isfinite(x[i]):
                status = NON_FINITE
    if status == OPTIMAL:
        for j in range(q):
            ws.y[slot_row[j]] = slot_side[j] * lam[j]
        state[0] = q
    else:
        for i in range(n):
            x[i] = 0.0
    return status, it


def solve_qp(
    H: np.ndarray,
    f: np.ndarray,
    A: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    lo: np.ndarray | None = None,
    hi: np.ndarray | None = None,
    max_iter: int = MAX_ITER,
) -> tuple[np.ndarray, int, int]:
    """Solve ``min 0.5 x'Hx + f'x`` s.t. ``lower <= A x <= upper``, ``lo <= x <= hi``.

    Parameters
    ----------
    H : numpy.ndarray
        (n, n) symmetric positive definite.
    f : numpy.ndarray
        (n,)
    A : numpy.ndarray
        (m, n); m may be 0.
    lower, upper : numpy.ndarray
        (m,) bounds; infinite or beyond ``INF`` is open, ``lower == upper`` an equality.
    lo, hi : numpy.ndarray, optional
        (n,) simple bounds (default open).
    max_iter : int
        Most working-set changes.

    Returns
    -------
    x : numpy.ndarray
        (n,) the optimum, zeros unless ``status == OPTIMAL``.
    status : int
        See :data:`STATUS_TEXT`.
    iterations : int
    """
    H = np.ascontiguousarray(H, float)
    n = H.shape[0]
    A = np.ascontiguousarray(np.reshape(A, (-1, n)), float)
    ws = make_workspace(n, A.shape[0])
    lo = np.full(n, -np.inf) if lo is None else np.ascontiguousarray(lo, float)
    hi = np.full(n, np.inf) if hi is None else np.ascontiguousarray(hi, float)
    status, iterations = solve_qp_kernel(
        ws,
        H,
        np.ascontiguousarray(f, float),
        A,
        np.ascontiguousarray(lower, float),
        np.ascontiguousarray(upper, float),
        lo,
        hi,
        max_iter,
        False,
    )
    return ws.x.copy(), int(status), int(iterations)
