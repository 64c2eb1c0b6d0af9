"""The compiled QP (ctfix.runtime.qp) beside DAQP on the control tick's problems, in one run.

Problems are built as the controller builds them: ``H, f = quadratic_cost(J, dx, W, E)``
with the controller's W and E, from the Mark I's Jacobian at random joint states (5
variables) or a synthetic 7-joint arm's (damping 1e-2 on every joint); rows are the
joint increment limits plus the fixture rows of a contact patch: ``-n . J_p dq <= eta d``
for normals spread around one direction, a third of them near-duplicates (1e-9 apart)
as a surface's faces, edges and vertices give, clearances 0-1.5 mm; the hand pushes into
the patch. 10, 50 and 250 rows in all.

Each problem is solved by

- ``daqp.solve`` (DAQP's Python API, arrays prepared beforehand) and DAQP's own
  ``setup_time + solve_time`` (the time inside the solve);
- ``solve_qp_kernel`` called from Python, and timed inside compiled code (a clock read
  around each call, as the compiled tick will call it);
- the two back ends the controller calls, ``ActiveSetSolver.solve`` (DAQP) and
  ``NumbaSolver.solve``;

interleaved problem by problem so that both see the same machine load. The optima are
compared (DAQP at primal_tol 1e-10; see tests/test_qp.py for why not its default).

    .venv/bin/python benchmarks/bench_qp.py [--problems 200] [--repeats 20]
"""

from __future__ import annotations

import argparse
import ctypes
import time

import daqp
import numpy as np
from numba import njit

from ctfix.runtime import qp
from ctfix.runtime.control import ControlConfig
from ctfix.runtime.robot import MarkI
from ctfix.runtime.solver import ActiveSetSolver, NumbaSolver, quadratic_cost

_libc = ctypes.CDLL(None)
_clock_gettime = _libc.clock_gettime
_clock_gettime.argtypes = [ctypes.c_int, ctypes.c_void_p]
_clock_gettime.restype = ctypes.c_int
CLOCK_MONOTONIC = 1


@njit  # not cached: it calls libc through ctypes
def _now_ns(timespec):
    _clock_gettime(CLOCK_MONOTONIC, timespec.ctypes.data)
    return timespec[0] * 1_000_000_000 + timespec[1]


@njit
def time_inside(ws, H, f, A, lower, upper, lo, hi, out_ns, timespec):
    """Solve ``len(out_ns)`` times, each timed in compiled code (ns); returns the last status."""
    status = 0
    for k in range(out_ns.shape[0]):
        t0 = _now_ns(timespec)
        status, _ = qp.solve_qp_kernel(ws, H, f, A, lower, upper, lo, hi, qp.MAX_ITER, False)
        out_ns[k] = _now_ns(timespec) - t0
    return status


def seven_joint_jacobian(rng):
    """A 6x7 arm-like Jacobian: unit joint axes, lever arms of 100-600 mm."""
    axes = rng.normal(size=(3, 7))
    axes /= np.linalg.norm(axes, axis=0)
    levers = rng.normal(size=(3, 7))
    levers *= rng.uniform(100.0, 600.0, 7) / np.linalg.norm(levers, axis=0)
    return np.vstack([np.cross(axes.T, levers.T).T, axes])


def tick_problem(rng, n, rows, control=ControlConfig()):
    """One control tick's QP with ``rows`` rows in all (joint limits first)."""
    dt = control.dt
    if n == 5:
        robot = MarkI()
        q = robot.home() + np.r_[rng.uniform(-30, 30, 3), rng.uniform(-2.5, 2.5), rng.uniform(-0.9, 0.9)]
        J, E, step = robot.jacobian(q), np.diag(control.damping), robot.qdot_max * dt
    else:
        J, E, step = seven_joint_jacobian(rng), 1e-2 * np.eye(n), np.full(n, 2.0 * dt)
    w = control.rotation_weight_mm_per_rad
    W = np.diag([1.0, 1.0, 1.0, w, w, w])
    center = rng.normal(size=3)
    center /= np.linalg.norm(center)
    push = -center * rng.uniform(5.0, 50.0) * dt + rng.normal(0, 0.005, 3)
    dx = np.r_[push, rng.normal(0, 1e-4, 3)]
    H, f = quadratic_cost(J, dx, W, E)
    k = rows - n
    normals = center + 0.3 * rng.normal(size=(k, 3))
    dup = rng.random(k) < 1 / 3
    src = rng.integers(0, k, k)
    normals[dup] = normals[src[dup]] + 1e-9 * rng.normal(size=(int(dup.sum()), 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    clearance = np.where(rng.random(k) < 0.3, rng.uniform(0.0, 0.01, k), rng.uniform(0.0, 1.5, k))
    A = np.vstack([np.eye(n), -normals @ J[:3]])
    lower = np.r_[-step, np.full(k, -np.inf)]
    upper = np.r_[step, control.eta * clearance]
    return np.ascontiguousarray(H), np.ascontiguousarray(f), np.ascontiguousarray(A), lower, upper


def wall_us(call, args, repeats):
    """(repeats,) wall times of ``call(*args)`` from Python, us, and the last result."""
    out = np.empty(repeats)
    for r in range(repeats):
        t = time.perf_counter()
        result = call(*args)
        out[r] = time.perf_counter() - t
    return out * 1e6, result


def bench_size(n, rows, problems, repeats, rng):
    times = {key: [] for key in ("daqp_py", "daqp_in", "numba_py", "numba_in", "daqp_backend", "numba_backend")}
    worst, iterations, daqp_iterations, statuses = 0.0, [], [], set()
    ws = qp.make_workspace(n, rows)
    open_lo, open_hi = np.full(n, -np.inf), np.full(n, np.inf)
    daqp_backend, numba_backend = ActiveSetSolver(n), NumbaSolver(n, rows)
    timespec = np.zeros(2, np.int64)
    inside_ns = np.zeros(repeats, np.int64)
    for _ in range(problems):
        H, f, A, lower, upper = tick_problem(rng, n, rows)
        sense = (lower == upper).astype(np.int32) * 5
        bu, bl = np.minimum(upper, qp.INF), np.maximum(lower, -qp.INF)
        x_ref, _, flag, info = daqp.solve(H, f, A, bu, bl, sense, primal_tol=1e-10)
        daqp_iterations.append(int(info["iterations"]))
        status, it = qp.solve_qp_kernel(ws, H, f, A, lower, upper, open_lo, open_hi, qp.MAX_ITER, False)
        statuses.add((int(status), int(flag)))
        if status == qp.OPTIMAL and flag == 1:
            worst = max(worst, float(np.abs(ws.x - x_ref).max()))
        iterations.append(int(it))
        inside = np.empty(repeats)
        for r in range(repeats):
            t, (*_, info) = wall_us(daqp.solve, (H, f, A, bu, bl, sense), 1)
            times["daqp_py"].append(t)
            inside[r] = (info["setup_time"] + info["solve_time"]) * 1e6
        times["daqp_in"].append(inside)
        args = (ws, H, f, A, lower, upper, open_lo, open_hi, qp.MAX_ITER, False)
        times["numba_py"].append(wall_us(qp.solve_qp_kernel, args, repeats)[0])
        time_inside(ws, H, f, A, lower, upper, open_lo, open_hi, inside_ns, timespec)
        times["numba_in"].append(inside_ns / 1e3)
        times["daqp_backend"].append(wall_us(daqp_backend.solve, (H, f, A, lower, upper), repeats)[0])
        times["numba_backend"].append(wall_us(numba_backend.solve, (H, f, A, lower, upper), repeats)[0])
    return {k: np.concatenate(v) for k, v in times.items()}, worst, (iterations, daqp_iterations), statuses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", type=int, default=200, help="Problems per size.")
    parser.add_argument("--repeats", type=int, default=20, help="Timed solves per problem and method.")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    bench_size(5, 10, 2, 2, rng)  # compile
    bench_size(7, 10, 2, 2, rng)
    labels = (
        ("daqp_py", "DAQP, daqp.solve from Python"),
        ("numba_py", "numba, solve_qp_kernel from Python"),
        ("daqp_in", "DAQP, inside (setup + solve)"),
        ("numba_in", "numba, inside (timed in compiled code)"),
        ("daqp_backend", "DAQP back end (ActiveSetSolver)"),
        ("numba_backend", "numba back end (NumbaSolver)"),
    )
    pairs = (("Python API", "numba_py", "daqp_py"), ("inside", "numba_in", "daqp_in"))
    pairs += (("back end", "numba_backend", "daqp_backend"),)
    print(f"{args.problems} problems per size x {args.repeats} solves per method; times in us")
    for n in (5, 7):
        for rows in (10, 50, 250):
            times, worst, iterations, statuses = bench_size(n, rows, args.problems, args.repeats, rng)
            mine, theirs = iterations
            print(
                f"\n{n} variables, {rows} rows: iterations median / max numba {np.median(mine):.0f} / {max(mine)}, "
                f"DAQP {np.median(theirs):.0f} / {max(theirs)}; max |x - x_daqp| {worst:.1e}; "
                f"(numba, DAQP) statuses {sorted(statuses)}"
            )
            print(f"  {'':40s} {'median':>8s} {'p99':>8s}")
            for key, label in labels:
                t = times[key]
                print(f"  {label:40s} {np.median(t):8.2f} {np.percentile(t, 99):8.2f}")
            for what, mine, theirs in pairs:
                med = np.median(times[mine]) / np.median(times[theirs])
                p99 = np.percentile(times[mine], 99) / np.percentile(times[theirs], 99)
                print(f"  numba / DAQP, {what:10s}: median {med:.2f}, p99 {p99:.2f}")


if __name__ == "__main__":
    main()
