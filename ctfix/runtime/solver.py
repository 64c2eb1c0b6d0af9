"""QP back ends behind one small interface, with a fail-safe result.

Each control tick solves

    minimize   || W (J dq - dx) ||^2 + dq' E dq
    subject to lower <= A dq <= upper      (lower == upper: an equality row)

with ``dq`` the joint increment (N,). ``solve`` never raises on a bad problem: an
infeasible, failed or non-finite solve returns ``dq = 0`` with the reason, which is the
fail-safe the controller commands.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numba import njit

from ctfix.runtime import qp

INF = 1e30


@dataclass
class SolveResult:
    """Attributes: ``dq`` (n,), ``ok``, ``status`` (text), ``iterations``."""

    dq: np.ndarray
    ok: bool
    status: str
    iterations: int = 0


def _finite(*arrays) -> bool:
    # Infinite bounds are allowed (an open side); NaN anywhere, or infinite matrix data, is not.
    H, f, A, lower, upper = arrays
    return bool(
        np.isfinite(H).all()
        and np.isfinite(f).all()
        and np.isfinite(A).all()
        and not np.isnan(lower).any()
        and not np.isnan(upper).any()
    )


def _fail(n: int, status: str) -> SolveResult:
    return SolveResult(np.zeros(n), False, status)


@njit(cache=True)
def quadratic_cost(J: np.ndarray, dx: np.ndarray, W: np.ndarray, E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hessian and linear term of ``||W (J dq - dx)||^2 + dq' E dq`` as ``0.5 x'Hx + f'x``."""
    WJ = W @ J
    H = 2.0 * (WJ.T @ WJ + E)
    f = -2.0 * (WJ.T @ (W @ dx))
    return H, f


class ActiveSetSolver:
    """Exact dense dual active-set QP (DAQP): the right tool for 5 variables.

    DAQP accepts a row violated by up to ``primal_tol`` (its default 1e-6, in its own row
    scaling); its ``dq`` is then not the exact optimum (5e-5 off, measured on a mesh tick).
    """

    name = "daqp"

    def __init__(self, n: int, max_rows: int = 64, primal_tol: float = 1e-6):
        import daqp  # noqa: F401  (fail at construction, not at the first tick)

        self.n = n
        self.primal_tol = primal_tol

    def solve(self, H, f, A, lower, upper) -> SolveResult:
        import daqp

        if not _finite(H, f, A, lower, upper):
            return _fail(self.n, "non-finite problem data")
        m = len(upper)
        if m == 0:
            A, lower, upper = np.zeros((1, self.n)), np.array([-INF]), np.array([INF])
            m = 1
        sense = (lower == upper).astype(np.int32) * 5
        x, _, flag, info = daqp.solve(
            H,
            f,
            np.ascontiguousarray(A),
            np.minimum(upper, INF),
            np.maximum(lower, -INF),
            sense,
            primal_tol=self.primal_tol,
        )
        if flag != 1:
            reason = {
                -1: "infeasible",
                -2: "cycling",
                -3: "unbounded",
                -4: "iteration limit",
                -5: "non-convex",
                -6: "initial point infeasible",
            }.get(flag, f"exit flag {flag}")
            return _fail(self.n, f"daqp: {reason}")
        if not np.isfinite(x).all():
            return _fail(self.n, "daqp: non-finite solution")
        return SolveResult(np.asarray(x, float), True, "optimal", int(info.get("iterations", 0)))


class OSQPSolver:
    """OSQP, set up once with a padded constraint block so the sparsity never changes.

    Unused rows carry zeros and infinite bounds; every tick updates values, bounds and
    the linear term in place and warm starts from the previous solution.
    """

    name = "osqp"

    def __init__(self, n: int, max_rows: int = 64, eps: float = 1e-7):
        import osqp

        self.n, self.max_rows = n, max_rows
        self._osqp = osqp
        self.eps = eps
        self._solver = None
        # Fixed dense patterns as explicit CSC entries (scipy would drop stored zeros):
        # the constraint block column by column, and the Hessian's upper triangle.
        self._A_indices = np.tile(np.arange(max_rows), n)
        self._A_indptr = np.arange(0, max_rows * n + 1, max_rows)
        cols = [np.arange(j + 1) for j in range(n)]
        self._P_rows = np.concatenate(cols)
        self._P_cols = np.concatenate([np.full(j + 1, j) for j in range(n)])
        self._P_indptr = np.concatenate([[0], np.cumsum([j + 1 for j in range(n)])])

    def solve(self, H, f, A, lower, upper) -> SolveResult:
        m = len(upper)
        if m > self.max_rows:
            return _fail(self.n, f"osqp: {m} rows exceed the padded {self.max_rows}")
        if not _finite(H, f, A, lower, upper):
            return _fail(self.n, "non-finite problem data")
        A_pad = np.zeros((self.max_rows, self.n))
        A_pad[:m] = A
        hi = np.full(self.max_rows, np.inf)
        lo = np.full(self.max_rows, -np.inf)
        hi[:m], lo[:m] = upper, lower
        A_data = A_pad.T.ravel()
        P_data = H[self._P_rows, self._P_cols]
        if self._solver is None:
            self._solver = self._osqp.OSQP()
            self._solver.setup(
                sp.csc_matrix((P_data, self._P_rows, self._P_indptr), shape=(self.n, self.n)),
                f,
                sp.csc_matrix((A_data, self._A_indices, self._A_indptr), shape=A_pad.shape),
                lo,
                hi,
                verbose=False,
                eps_abs=self.eps,
                eps_rel=self.eps,
                polishing=False,
                warm_starting=True,
                max_iter=4000,
            )
        else:
            self._solver.update(q=f, l=lo, u=hi, Px=P_data, Ax=A_data)
        res = self._solver.solve(raise_error=False)
        status = str(res.info.status)
        if "solved" not in status.lower() or "inaccurate" in status.lower():
            return _fail(self.n, f"osqp: {status}")
        x = np.asarray(res.x, float)
        if not np.isfinite(x).all():
            return _fail(self.n, "osqp: non-finite solution")
        return SolveResult(x, True, "optimal", int(res.info.iter))


class NumbaSolver:
    """:func:`ctfix.runtime.qp.solve_qp_kernel`: DAQP's dual active-set method compiled with numba.

    The kernel the compiled tick can call directly. Its workspace is allocated once, and
    grown if a tick brings more than ``max_rows`` rows.
    """

    name = "numba"

    def __init__(self, n: int, max_rows: int = 64):
        self.n, self.max_rows = n, max_rows
        self.work = qp.make_workspace(n, max_rows)
        self._open_lo, self._open_hi = np.full(n, -np.inf), np.full(n, np.inf)

    def solve(self, H, f, A, lower, upper) -> SolveResult:
        m = len(upper)
        if m > self.max_rows:
            self.max_rows = m
            self.work = qp.make_workspace(self.n, m)
        c = np.ascontiguousarray
        status, iterations = qp.solve_qp_kernel(
            self.work,
            c(H),
            c(f),
            c(A).reshape(m, self.n),
            c(lower),
            c(upper),
            self._open_lo,
            self._open_hi,
            qp.MAX_ITER,
            False,
        )
        if status != qp.OPTIMAL:
            text = qp.STATUS_TEXT[status]
            return _fail(self.n, text if status == qp.NON_FINITE else f"numba qp: {text}")
        return SolveResult(self.work.x.copy(), True, "optimal", int(iterations))


SOLVERS = {"daqp": ActiveSetSolver, "osqp": OSQPSolver, "numba": NumbaSolver}


def make_solver(name: str, n: int, max_rows: int = 64):
    """A solver by name: ``"numba"`` (the default, :mod:`ctfix.runtime.qp`), ``"daqp"`` or ``"osqp"``."""
    if name not in SOLVERS:
        raise ValueError(f"unknown solver {name!r} (known: {', '.join(SOLVERS)})")
    return SOLVERS[name](n, max_rows)
