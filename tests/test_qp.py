"""The compiled dual active-set QP (ctfix.runtime.qp) against DAQP, an independent KKT check and the controller."""

import re

import daqp
import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from numba import njit
from scipy.optimize import nnls
from test_runtime import tree_of

from ctfix.covtree import CovarianceTree
from ctfix.mesh import Mesh
from ctfix.runtime import qp
from ctfix.runtime.control import ControlConfig, FixtureController
from ctfix.runtime.robot import MarkI
from ctfix.runtime.robot.markI import MarkIGeometry
from ctfix.runtime.solver import ActiveSetSolver, make_solver
from ctfix.runtime.virtual_fixtures import MeshFixture, Plane
from ctfix.sim.run import Placement, SimConfig, drive
from ctfix.sim.scenarios import make_scenario

TOL = 1e-9
KINDS = ("plain", "equalities", "duplicates", "near_parallel", "infinite", "controller_hessian")


# -- problems ----------------------------------------------------------------------------
def random_hessian(rng, n, controller_like=False):
    if controller_like:  # 2 (WJ'WJ + E) as the controller builds it: stiff rotation rows, tiny damping
        J = rng.normal(size=(6, n)) * np.r_[np.ones(3), 0.01 * np.ones(3)][:, None]
        J[:3] *= rng.uniform(1.0, 50.0, n)
        W = np.diag([1.0, 1.0, 1.0, 100.0, 100.0, 100.0])
        E = np.diag(np.r_[np.full(min(n, 3), 1e-6), np.full(n - min(n, 3), 10.0)])
        return 2.0 * ((W @ J).T @ (W @ J) + E)
    L = rng.normal(size=(n, n))
    return L @ L.T + rng.uniform(0.05, 1.0) * np.eye(n)


def random_problem(rng, n, m, kind="plain", max_equalities=None):
    """A feasible QP (a known point x0 satisfies every row) whose unconstrained optimum is cut off.

    ``kind`` adds what the runtime's rows have: equality rows, exact and scaled duplicates
    with equal or looser bounds, near-parallel rows, sides open as inf or as 1e30.
    """
    H = random_hessian(rng, n, kind == "controller_hessian")
    x0 = rng.normal(size=n)
    f = -H @ (x0 + 3.0 * rng.normal(size=n))  # the unconstrained optimum lies away from x0
    A = rng.normal(size=(m, n))
    ax = A @ x0
    upper = ax + rng.exponential(0.3, m) * (rng.random(m) > 0.2)  # some rows active at x0: degenerate
    lower = ax - rng.exponential(0.3, m)
    lower[rng.random(m) < 0.6] = -np.inf
    if kind == "infinite":
        upper[rng.random(m) < 0.3] = np.inf
        lower[rng.random(m) < 0.3] = -qp.INF
        upper[rng.random(m) < 0.2] = 2 * qp.INF
    if kind == "equalities" and m:
        k = rng.integers(1, n) if max_equalities is None else min(max_equalities, m)
        eq = rng.choice(m, size=min(k, m), replace=False)
        lower[eq] = upper[eq] = ax[eq]
    if kind in ("duplicates", "near_parallel") and m:
        src = rng.integers(0, m, size=m // 2 + 1)
        if kind == "duplicates":
            scale = np.where(rng.random(len(src)) < 0.5, 1.0, rng.uniform(0.1, 10.0, len(src)))
            extra = A[src] * scale[:, None]
            up_extra = upper[src] * scale + np.where(rng.random(len(src)) < 0.5, 0.0, rng.exponential(0.1, len(src)))
            lo_extra = lower[src] * scale
        else:
            extra = A[src] + 1e-9 * rng.normal(size=(len(src), n))
            slack = rng.uniform(-1e-10, 1e-10, len(src))
            up_extra = extra @ x0 + np.maximum(upper[src] - ax[src], 0.0) + np.abs(slack)
            lo_extra = np.full(len(src), -np.inf)
        A, upper, lower = np.vstack([A, extra]), np.r_[upper, up_extra], np.r_[lower, lo_extra]
        order = rng.permutation(len(upper))
        A, upper, lower = A[order], upper[order], lower[order]
    return H, f, A, lower, upper


def daqp_solve(H, f, A, lower, upper, primal_tol=1e-10):
    """DAQP as the controller calls it, at a tolerance tight enough to compare optima.

    (At 1e-12 DAQP called one feasible problem here infeasible; at its default 1e-6 its x
    can be off by more than 1e-9: test_daqp_at_its_default_tolerance_can_miss_the_optimum.)
    """
    m = len(upper)
    if m == 0:
        A, lower, upper = np.zeros((1, len(f))), np.array([-qp.INF]), np.array([qp.INF])
    sense = (lower == upper).astype(np.int32) * 5
    x, _, flag, _ = daqp.solve(
        H, f, np.ascontiguousarray(A), np.minimum(upper, qp.INF), np.maximum(lower, -qp.INF), sense,
        primal_tol=primal_tol,
    )  # fmt: skip
    return np.asarray(x), flag


def solve_with_multipliers(H, f, A, lower, upper, lo=None, hi=None):
    n, m = len(f), len(upper)
    ws = qp.make_workspace(n, m)
    lo = np.full(n, -np.inf) if lo is None else lo
    hi = np.full(n, np.inf) if hi is None else hi
    status, _ = qp.solve_qp_kernel(ws, H, f, np.ascontiguousarray(A), lower, upper, lo, hi, qp.MAX_ITER, False)
    return ws.x.copy(), status, ws.y[:m].copy(), ws.y[m : m + n].copy()


# -- the independent KKT check -------------------------------------------------------------
def objective_scale(H, f, x):
    return 1.0 + abs(0.5 * x @ H @ x) + abs(f @ x)


def kkt_residuals(H, f, A, lower, upper, x, tol_active=TOL):
    """Primal infeasibility, stationarity and complementarity, the last two relative.

    The multipliers are not the solver's: they are the best non-negative ones (scipy's NNLS)
    on the rows the point holds at a bound, upper sides with +a, lower sides with -a.
    Stationarity is relative to ``1 + |f| + |Hx|``, complementarity (multiplier times
    slack, a cost) to ``1 + |objective terms|``.
    """
    ax = A @ x
    up_open, lo_open = upper >= qp.INF, lower <= -qp.INF
    viol = max(
        float(np.max(np.where(up_open, -np.inf, ax - upper), initial=0.0)),
        float(np.max(np.where(lo_open, -np.inf, lower - ax), initial=0.0)),
    )
    up_act = ~up_open & (np.abs(ax - upper) <= tol_active * (1 + np.abs(np.where(up_open, 0, upper))))
    lo_act = ~lo_open & (np.abs(ax - lower) <= tol_active * (1 + np.abs(np.where(lo_open, 0, lower))))
    g = H @ x + f
    C = np.hstack([A[up_act].T, -A[lo_act].T])
    if C.shape[1]:
        y, _ = nnls(C, -g, maxiter=50 * C.shape[1])
        stat = np.abs(g + C @ y).max()
        slack = np.r_[upper[up_act] - ax[up_act], ax[lo_act] - lower[lo_act]]
        comp = float(np.max(np.abs(y * slack)))
    else:
        stat, comp = np.abs(g).max(), 0.0
    return viol, stat / (1.0 + np.abs(f).max() + np.abs(H @ x).max()), comp / objective_scale(H, f, x)


def check_own_multipliers(H, f, A, lower, upper, x, y_rows, y_bounds=None, lo=None, hi=None):
    """The solver's multipliers: right signs, zero off their bounds, and H x + f + A'y = 0."""
    ax = A @ x
    g = H @ x + f + A.T @ y_rows + (0.0 if y_bounds is None else y_bounds)
    assert np.abs(g).max() <= TOL * (1.0 + np.abs(f).max() + np.abs(H @ x).max()), np.abs(g).max()
    eq, cost = lower == upper, TOL * objective_scale(H, f, x)
    at_up, at_lo = y_rows > 0, y_rows < 0
    assert np.all(upper[at_up] < qp.INF) and np.all(lower[at_lo] > -qp.INF)
    assert np.all(np.abs(y_rows[at_up] * (upper[at_up] - ax[at_up])) <= cost)
    assert np.all(np.abs(y_rows[at_lo] * (ax[at_lo] - lower[at_lo])) <= cost)
    assert not np.any(y_rows[(ax < upper - 1e-6) & (ax > lower + 1e-6) & ~eq])  # clear of both bounds: none
    if y_bounds is not None:
        assert np.all(np.abs(y_bounds[y_bounds > 0] * (hi - x)[y_bounds > 0]) <= cost)
        assert np.all(np.abs(y_bounds[y_bounds < 0] * (x - lo)[y_bounds < 0]) <= cost)


def sizes(rng, count):
    return [(int(rng.integers(2, 8)), int(rng.integers(0, 301))) for _ in range(count)]


# -- against DAQP ---------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_same_optimum_as_daqp_on_random_feasible_problems(kind):
    rng = np.random.default_rng(KINDS.index(kind))
    worst, constrained = 0.0, 0
    for n, m in sizes(rng, 40):
        H, f, A, lower, upper = random_problem(rng, n, m, kind)
        x, status, _ = qp.solve_qp(H, f, A, lower, upper)
        assert status == qp.OPTIMAL, (n, m, qp.STATUS_TEXT[status])
        x_daqp, flag = daqp_solve(H, f, A, lower, upper)
        assert flag == 1, (n, m, flag)
        worst = max(worst, np.abs(x - x_daqp).max())
        constrained += np.abs(x - np.linalg.solve(H, -f)).max() > 1e-6
    assert worst <= TOL, worst
    assert constrained >= 35  # the rows, not the cost alone, decide nearly every optimum


def test_simple_bounds_are_rows_of_the_identity_and_match_daqp():
    rng = np.random.default_rng(7)
    for n, m in sizes(rng, 30):
        H, f, A, lower, upper = random_problem(rng, n, m)
        x_free = np.linalg.solve(H, -f)
        lo = x_free + rng.uniform(-1.0, 0.5, n)
        lo[0] = x_free[0] + 0.1  # the box leaves out the unconstrained optimum
        hi = lo + rng.uniform(0.1, 1.0, n)
        lo[1:][rng.random(n - 1) < 0.3] = -np.inf
        # The bounds alone (the rows' feasible point need not lie inside them); DAQP takes
        # simple bounds as the first entries of its bound vectors.
        x, status, _ = qp.solve_qp(H, f, np.zeros((0, n)), np.zeros(0), np.zeros(0), lo, hi)
        x_rows, status_rows, _ = qp.solve_qp(H, f, np.eye(n), lo, hi)
        x_daqp, _, flag, _ = daqp.solve(
            H, f, np.zeros((0, n)), np.minimum(hi, qp.INF), np.maximum(lo, -qp.INF), np.zeros(n, np.int32),
            primal_tol=1e-10,
        )  # fmt: skip
        assert status == status_rows == qp.OPTIMAL and flag == 1
        assert np.abs(x - np.linalg.solve(H, -f)).max() > 1e-3  # a bound binds
        np.testing.assert_allclose(x, x_rows, atol=TOL)
        np.testing.assert_allclose(x, x_daqp, atol=TOL)


def test_daqp_at_its_default_tolerance_can_miss_the_optimum():
    # Why the comparisons pass DAQP primal_tol=1e-10: at its default 1e-6 it accepts a row
    # violated by less than that. Here the second row is violated by 5e-7 at the optimum of
    # the first alone, which DAQP finds first (a controller tick showed the same, dq 5e-5 off).
    H, f = np.eye(2), -np.array([0.0, 1.0])
    A = np.array([[0.0, 1.0], [np.sin(np.pi / 3), 0.5]])
    lower, upper = np.full(2, -np.inf), np.array([0.0, -5e-7])
    x, status, _ = qp.solve_qp(H, f, A, lower, upper)
    assert status == qp.OPTIMAL and max(kkt_residuals(H, f, A, lower, upper, x)) <= 1e-15
    np.testing.assert_allclose(x, daqp_solve(H, f, A, lower, upper)[0], atol=1e-15)
    x_default, flag = daqp_solve(H, f, A, lower, upper, primal_tol=1e-6)
    assert flag == 1 and (A @ x_default - upper).max() > 4e-7 and np.abs(x_default - x).max() > 1e-7


# -- KKT ----------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_kkt_conditions_hold(kind):
    rng = np.random.default_rng(100 + KINDS.index(kind))
    for n, m in sizes(rng, 25):
        # Up to n + 3 equalities, all through x0: consistent, and beyond n redundant.
        H, f, A, lower, upper = random_problem(rng, n, m, kind, max_equalities=n + 3 if kind == "equalities" else None)
        x, status, y_rows, _ = solve_with_multipliers(H, f, A, lower, upper)
        assert status == qp.OPTIMAL, (n, m, qp.STATUS_TEXT[status])
        viol, stat, comp = kkt_residuals(H, f, A, lower, upper, x)
        assert viol <= TOL and stat <= TOL and comp <= TOL, (n, m, viol, stat, comp)
        check_own_multipliers(H, f, A, lower, upper, x, y_rows)


def test_kkt_with_simple_bounds_and_rows():
    rng = np.random.default_rng(11)
    for n, m in sizes(rng, 25):
        H, f, A, lower, upper = random_problem(rng, n, m, "duplicates")
        x_any, status, _ = qp.solve_qp(np.eye(n), np.zeros(n), A, lower, upper)  # a feasible point: bounds around it
        assert status == qp.OPTIMAL
        lo, hi = x_any - rng.uniform(0, 0.5, n), x_any + rng.uniform(0, 0.5, n)
        x, status, y_rows, y_bounds = solve_with_multipliers(H, f, A, lower, upper, lo, hi)
        assert status == qp.OPTIMAL
        A_all = np.vstack([A, np.eye(n)])
        viol, stat, comp = kkt_residuals(H, f, A_all, np.r_[lower, lo], np.r_[upper, hi], x)
        assert viol <= TOL and stat <= TOL and comp <= TOL, (viol, stat, comp)
        check_own_multipliers(H, f, A, lower, upper, x, y_rows, y_bounds, lo, hi)


# -- infeasible and bad input ---------------------------------------------------------------
def farkas_infeasible(rng, n, m):
    """A feasible problem plus rows a_i x <= b_i and -(sum c_i a_i) x <= b with c > 0, b < -sum c_i b_i.

    Adding the last row to the c-weighted others gives 0 <= b + sum c_i b_i < 0: no x.
    """
    H, f, A, lower, upper = random_problem(rng, n, m)
    k = int(rng.integers(1, n + 2))
    rows = rng.normal(size=(k, n))
    b = rng.normal(size=k)
    c = rng.uniform(0.1, 2.0, k)
    last = -(c @ rows)
    b_last = -(c @ b) - rng.uniform(1e-4, 1.0)
    A = np.vstack([A, rows, last])
    upper = np.r_[upper, b, b_last]
    lower = np.r_[lower, np.full(k + 1, -np.inf)]
    order = rng.permutation(len(upper))
    return H, f, A[order], lower[order], upper[order]


def test_infeasible_problems_are_reported_and_daqp_agrees():
    rng = np.random.default_rng(5)
    for n, m in sizes(rng, 40):
        H, f, A, lower, upper = farkas_infeasible(rng, n, m)
        x, status, _ = qp.solve_qp(H, f, A, lower, upper)
        _, flag = daqp_solve(H, f, A, lower, upper)
        assert status == qp.INFEASIBLE and flag == -1, (n, m, status, flag)
        assert np.all(x == 0.0)


@pytest.mark.parametrize(
    "case",
    ["crossed bounds", "inconsistent equalities", "parallel rows apart", "violated zero row", "bound against row"],
)
def test_small_infeasible_cases(case):
    H, f = np.eye(3), np.ones(3)
    lo = hi = None
    if case == "crossed bounds":
        A, lower, upper = np.eye(3), np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.5, 1.0])
    elif case == "inconsistent equalities":
        A = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 1.0]])
        lower = upper = np.array([1.0, 1.0 + 1e-6, 0.0])
    elif case == "parallel rows apart":
        A = np.array([[1.0, 2.0, 3.0], [-2.0, -4.0, -6.0]])
        lower, upper = np.full(2, -np.inf), np.array([1.0, -2.0 - 1e-6])
    elif case == "violated zero row":
        A, lower, upper = np.zeros((1, 3)), np.array([0.5]), np.array([np.inf])
    else:
        A, lower, upper = np.array([[1.0, 0.0, 0.0]]), np.array([2.0]), np.array([np.inf])
        lo, hi = np.full(3, -np.inf), np.array([1.0, np.inf, np.inf])
    x, status, _ = qp.solve_qp(H, f, A, lower, upper, lo, hi)
    assert status == qp.INFEASIBLE and np.all(x == 0.0)


@pytest.mark.parametrize(
    "case, expected",
    [
        ("nan in H", qp.NON_FINITE),
        ("inf in A", qp.NON_FINITE),
        ("nan in f", qp.NON_FINITE),
        ("nan bound", qp.NON_FINITE),
        ("indefinite H", qp.NOT_CONVEX),
        ("singular H", qp.NOT_CONVEX),
        ("too many rows", qp.WRONG_SIZE),
        ("wrong n", qp.WRONG_SIZE),
    ],
)
def test_bad_input_is_a_status_never_an_exception(case, expected):
    rng = np.random.default_rng(0)
    H, f, A, lower, upper = random_problem(rng, 4, 20)
    ws = qp.make_workspace(4, 20)
    if case == "nan in H":
        H[1, 2] = np.nan
    elif case == "inf in A":
        A[3, 1] = np.inf
    elif case == "nan in f":
        f[0] = np.nan
    elif case == "nan bound":
        upper[5] = np.nan
    elif case == "indefinite H":
        H = np.diag([1.0, -1.0, 1.0, 1.0])
    elif case == "singular H":
        H = np.diag([1.0, 0.0, 1.0, 1.0])
    elif case == "too many rows":
        ws = qp.make_workspace(4, 10)
    else:
        ws = qp.make_workspace(3, 20)
    ws.x[:] = 7.0
    status, _ = qp.solve_qp_kernel(ws, H, f, A, lower, upper, np.full(4, -np.inf), np.full(4, np.inf), 100, False)
    assert status == expected
    assert np.all(ws.x == 0.0)


def test_iteration_limit_is_reported():
    rng = np.random.default_rng(2)
    H, f, A, lower, upper = random_problem(rng, 7, 200)
    x, status, iterations = qp.solve_qp(H, f, A, lower, upper)
    assert status == qp.OPTIMAL and iterations > 3
    x, status, used = qp.solve_qp(H, f, A, lower, upper, max_iter=3)
    assert status == qp.ITERATION_LIMIT and used == 3 and np.all(x == 0.0)


# -- warm start, compiled callers, no allocation ----------------------------------------------
def test_warm_start_reaches_the_same_optimum():
    rng = np.random.default_rng(9)
    for n, m in sizes(rng, 20):
        H, f, A, lower, upper = random_problem(rng, n, m, "duplicates")
        m = len(upper)
        lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
        ws = qp.make_workspace(n, m)
        status, cold_iterations = qp.solve_qp_kernel(ws, H, f, A, lower, upper, lo, hi, qp.MAX_ITER, False)
        x_cold = ws.x.copy()
        assert status == qp.OPTIMAL
        status, warm_iterations = qp.solve_qp_kernel(ws, H, f, A, lower, upper, lo, hi, qp.MAX_ITER, True)
        # The same problem: re-entering its working set, one pass per row, then the optimality check.
        assert status == qp.OPTIMAL and warm_iterations == ws.state[0] + 1 <= cold_iterations
        np.testing.assert_allclose(ws.x, x_cold, atol=TOL)
        # The next tick: moved bounds and cost, fewer rows; the old set is only a start.
        f2 = f + 0.3 * rng.normal(size=n)
        keep = m - m // 3
        upper2 = upper[:keep] + 0.05 * rng.random(keep)
        status, _ = qp.solve_qp_kernel(ws, H, f2, A[:keep], lower[:keep], upper2, lo, hi, qp.MAX_ITER, True)
        x_ref, status_ref, _ = qp.solve_qp(H, f2, A[:keep], lower[:keep], upper2)
        assert status == status_ref == qp.OPTIMAL
        np.testing.assert_allclose(ws.x, x_ref, atol=TOL)


@njit(cache=True)
def _solve_many(ws, H, F, A, lower, upper, lo, hi, X):
    # A compiled caller, as the per-tick kernel will be.
    worst = 1
    for k in range(F.shape[0]):
        # qp.MAX_ITER, not a literal: a literal int would be an overload of its own, the
        # whole kernel compiled again for this test.
        status, _ = qp.solve_qp_kernel(ws, H, F[k], A, lower, upper, lo, hi, qp.MAX_ITER, k > 0)
        worst = min(worst, status)
        X[k] = ws.x
    return worst


def test_callable_from_compiled_code():
    rng = np.random.default_rng(4)
    H, f, A, lower, upper = random_problem(rng, 5, 120, "duplicates")
    F = f + 0.2 * rng.normal(size=(10, 5))
    X = np.zeros((10, 5))
    lo, hi = np.full(5, -np.inf), np.full(5, np.inf)
    assert _solve_many(qp.make_workspace(5, len(upper)), H, F, A, lower, upper, lo, hi, X) == qp.OPTIMAL
    for k in range(10):
        np.testing.assert_allclose(X[k], daqp_solve(H, F[k], A, lower, upper)[0], atol=TOL)


def test_the_kernel_allocates_nothing():
    # Compiled afresh (cached code cannot be inspected). The helpers are inlined, so the
    # kernel's own function calls nothing but reference counting, hypot and sqrt.
    fresh = njit(qp.solve_qp_kernel.py_func, error_model="numpy")
    H, f, A, lower, upper = random_problem(np.random.default_rng(1), 3, 5)
    fresh(qp.make_workspace(3, 5), H, f, A, lower, upper, np.full(3, -np.inf), np.full(3, np.inf), 100, False)
    ir = next(iter(fresh.inspect_llvm().values()))
    body = re.search(r"define [^\n]*@_ZN5ctfix7runtime2qp15solve_qp_kernel.*?\n}\n", ir, re.S).group(0)
    called = set(re.findall(r"call [^@]*@([\w.$]+)\(", body))
    intrinsics = {c for c in called if c.startswith("llvm.")}
    assert called and called <= {"NRT_incref", "NRT_decref", "hypot", "sqrt"} | intrinsics, called


# -- properties ------------------------------------------------------------------------------
problems = st.tuples(st.integers(2, 7), st.integers(0, 80), st.integers(0, 2**32 - 1), st.sampled_from(KINDS))


@settings(max_examples=40, deadline=None)
@given(spec=problems)
def test_property_kkt(spec):
    n, m, seed, kind = spec
    H, f, A, lower, upper = random_problem(np.random.default_rng(seed), n, m, kind)
    x, status, _ = qp.solve_qp(H, f, A, lower, upper)
    assert status == qp.OPTIMAL
    viol, stat, comp = kkt_residuals(H, f, A, lower, upper, x)
    assert viol <= TOL and stat <= TOL and comp <= TOL


@settings(max_examples=30, deadline=None)
@given(spec=problems, copies=st.integers(1, 30), scale=st.floats(1e-3, 1e3), loosen=st.floats(0.0, 1.0))
def test_property_redundant_rows_change_nothing(spec, copies, scale, loosen):
    n, m, seed, kind = spec
    rng = np.random.default_rng(seed)
    H, f, A, lower, upper = random_problem(rng, n, max(m, 1), kind)
    x, status, _ = qp.solve_qp(H, f, A, lower, upper)
    assert status == qp.OPTIMAL
    # Copies of rows, scaled, some loosened (implied by their originals), and the rows shuffled.
    src = rng.integers(0, len(upper), copies)
    loose = np.where(rng.random(copies) < 0.5, loosen, 0.0)
    A2 = np.vstack([A, scale * A[src]])
    upper2 = np.r_[upper, scale * upper[src] + loose]
    lower2 = np.r_[lower, scale * lower[src] - loose]
    order = rng.permutation(len(upper2))
    x2, status2, _ = qp.solve_qp(H, f, A2[order], lower2[order], upper2[order])
    assert status2 == qp.OPTIMAL
    np.testing.assert_allclose(x2, x, atol=TOL * max(1.0, np.abs(x).max()))


@settings(max_examples=30, deadline=None)
@given(spec=problems)
def test_property_same_as_daqp(spec):
    n, m, seed, kind = spec
    H, f, A, lower, upper = random_problem(np.random.default_rng(seed), n, m, kind)
    x, status, _ = qp.solve_qp(H, f, A, lower, upper)
    x_daqp, flag = daqp_solve(H, f, A, lower, upper)
    assert status == qp.OPTIMAL and flag == 1
    np.testing.assert_allclose(x, x_daqp, atol=TOL)


# -- the controller's problems ------------------------------------------------------------------
class Twin:
    """Two controllers fed the same states: the trajectory follows the first, every dq is compared."""

    def __init__(self, reference: FixtureController, other: FixtureController):
        self.reference, self.other, self.config = reference, other, reference.config
        self.fixture_names = reference.fixture_names
        self.worst, self.ticks, self.max_rows, self.stops = 0.0, 0, 0, 0

    def desired_from_wrench(self, wrench):
        return self.reference.desired_from_wrench(wrench)

    def tick(self, q, dx, tip_measured=None):
        a = self.reference.tick(q, dx, tip_measured)
        b = self.other.tick(q, dx, tip_measured)
        assert a.fail_safe == b.fail_safe and a.rows == b.rows, (a.status, b.status)
        self.worst = max(self.worst, float(np.abs(a.dq - b.dq).max()))
        self.ticks += 1
        self.max_rows = max(self.max_rows, a.rows)
        self.stops += a.fail_safe
        return a


def bumpy_tree():
    if "bumpy" not in _TREES:
        s = trimesh.creation.icosphere(subdivisions=4, radius=20.0)  # 5k faces, ~1 mm edges
        u = s.vertices / 20.0
        r = 20.0 * (1 + 0.06 * np.sin(5 * u[:, 0]) * np.cos(4 * u[:, 1]) + 0.03 * np.sin(9 * u[:, 2]))
        _TREES["bumpy"] = CovarianceTree.build(Mesh(u * r[:, None], s.faces))
    return _TREES["bumpy"]


_TREES: dict = {}


@pytest.mark.parametrize(
    "mesh, scenario, seed, control",
    [
        ("notch", "random", 0, dict(tool_radius_mm=0.5)),
        ("notch", "corner", 1, dict()),
        ("bumpy", "random", 0, dict(tool_radius_mm=1.5)),
        ("bumpy", "lever", 1, dict(tool_radius_mm=1.0, shaft_radius_mm=1.5, shaft_length_mm=60.0)),
    ],
)
def test_controller_gives_daqps_dq_along_a_trajectory(mesh, scenario, seed, control):
    tree = bumpy_tree() if mesh == "bumpy" else tree_of(mesh)
    duration = 1.5
    config = SimConfig(scenario=scenario, duration_s=duration, seed=seed)
    control = ControlConfig(**control)
    plan = make_scenario(scenario, tree, duration, np.random.default_rng(seed), config.max_speed_mm_s, control.tool)
    place = Placement.at_start(plan, config, MarkIGeometry())

    def controller(solver):
        fixture = MeshFixture(tree, place.T_mesh_from_robot, config.travel_box_mm)
        return FixtureController(place.model, [fixture], ControlConfig(**{**control.__dict__, "solver": solver}))

    reference = controller("daqp")
    reference.solver = ActiveSetSolver(5, primal_tol=1e-10)  # see test_daqp_at_its_default_tolerance_can_miss_...
    twin = Twin(reference, controller("numba"))
    assert twin.other.solver.name == "numba"
    drive(twin, place, plan, config)
    assert twin.ticks == int(round(duration * control.rate_hz)) and twin.stops == 0
    assert twin.max_rows > 5  # fixture rows beside the 5 joint-limit rows
    assert twin.worst <= TOL, twin.worst


def test_numba_back_end_fail_safes():
    assert make_solver("numba", 5).name == "numba"
    robot = MarkI()
    q = robot.home()
    p = robot.tip(q)
    walls = [Plane(p + [0, 0, 1.0], [0, 0, 1.0]), Plane(p - [0, 0, 1.0], [0, 0, -1.0])]
    ctl = FixtureController(robot, walls, ControlConfig(solver="numba"))
    res = ctl.tick(q, ctl.desired_from_wrench(np.array([1.0, 0, 0, 0, 0, 0])))
    assert res.fail_safe and np.all(res.dq == 0) and "infeasible" in res.status
    ctl = FixtureController(robot, [], ControlConfig(solver="numba"))
    res = ctl.tick(q, np.array([np.nan, 0, 0, 0, 0, 0]))
    assert res.fail_safe and np.all(res.dq == 0) and "non-finite" in res.status
    solver = make_solver("numba", 5, max_rows=4)
    rng = np.random.default_rng(0)
    H, f, A, lower, upper = random_problem(rng, 5, 40)
    res = solver.solve(H, f, A, lower, upper)  # more rows than max_rows: the workspace grows
    assert res.ok
    np.testing.assert_allclose(res.dq, daqp_solve(H, f, A, lower, upper)[0], atol=TOL)
