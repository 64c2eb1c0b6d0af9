"""The compiled tick: one numba call per control tick for any robot and a mesh fixture set.

:class:`~ctfix.runtime.control.FixtureController` is the readable reference: it asks each
fixture for its rows in Python, stacks them and calls a QP back end. For the common case,
one :class:`~ctfix.runtime.virtual_fixtures.mesh.MeshFixtures` (a single mesh or a whole fixture set) on
the Mark I or an arm, :class:`CompiledController` runs the same tick in one compiled call
(:func:`tick_kernel`): the tool points from the joints, every tree's query, the tip and
shaft rows, the side, start and jump rules, the joint limits, the QP (:mod:`ctfix.runtime.qp`,
exact dual active set), the lazy rows, the slow-zone cap and the recovery decisions.
Only the switch logs (which change rarely) and the result record are Python. The
controller gives the same ``dq`` as the reference to 1e-9 (tests/test_compiled_tick.py).

The kernel takes its arrays in a few bundles (named tuples): the robot, an arm's
kinematics, the cost, the fixture set's packed trees and buffers, the side and jump
memory, and the QP workspace.
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np
from numba import njit

from ctfix.runtime import qp
from ctfix.runtime.control import (
    FIXTURE,
    FREE,
    JUMP_FACTOR,
    JUMP_SLACK_MM,
    LAZY_REACH_FACTOR,
    ControlConfig,
    FixtureController,
    Switch,
    TickResult,
    jump_reason,
    manipulability,
)
from ctfix.runtime.robot.markI import MarkI, _jacobian_kernel, _orientation_kernel, _tip_kernel
from ctfix.runtime.solver import quadratic_cost
from ctfix.runtime.virtual_fixtures.base import SQRT3, too_deep_reason
from ctfix.runtime.virtual_fixtures.limits import _bounds, _limit_bounds
from ctfix.runtime.virtual_fixtures.mesh import (
    FixtureReport,
    KernelBuffers,
    MeshFixtures,
    PackArrays,
    SideMemory,
    ToolQuery,
    mesh_set_kernel,
)

# What the kernel's first return value says.
OK, STOPPED_DEEP, JUMPED, TOO_MANY_ROWS, QP_FAILED, KINEMATICS_FAILED = 0, 1, 2, 3, 4, 5


class RobotArrays(NamedTuple):
    """The robot's limits and, for the Mark I, its geometry (``lengths`` is arm, wrist,
    tool, mm; an arm's kinematics come in per tick as :class:`Kinematics`)."""

    rail_xy: np.ndarray
    lengths: np.ndarray
    q_min: np.ndarray
    q_max: np.ndarray
    qdot_max: np.ndarray
    slow_zone: np.ndarray  # (N,) joint-limit slow zone (JointLimits; zeros: plain bounds)
    q_home: np.ndarray  # (N,) the posture term's target (ControlConfig.null_space_weight)


class Kinematics(NamedTuple):
    """An arm's tip (3,), tool axis (3,) and (6, N) Jacobian at this tick, robot frame
    (:meth:`~ctfix.runtime.robot.base.Robot.kinematics`); unused for the Mark I, whose
    kinematics the tick computes itself."""

    tip: np.ndarray
    axis: np.ndarray
    J: np.ndarray


class TickParams(NamedTuple):
    """The controller's settings (:class:`~ctfix.runtime.control.ControlConfig`) as numbers."""

    dt: float
    v_max: float
    tool_radius: float
    eta: float
    shaft_length: float
    shaft_radius: float
    max_recovery: float
    tool_step: float
    travel_box: float
    ball: bool
    max_rows: int
    W: np.ndarray
    E: np.ndarray
    null_weight: float  # the posture term's weight (0: none)
    null_gain: float  # its gain, 1/s
    arm_damping: float  # the damping of its null-space projector


class MeshSet(NamedTuple):
    """A :class:`~ctfix.runtime.virtual_fixtures.mesh.MeshFixtures`' transform, packed trees,
    buffers and side memory, and the rows held back this tick."""

    T_mesh_from_robot: np.ndarray
    R_robot_from_mesh: np.ndarray
    arrays: PackArrays
    buffers: KernelBuffers
    side: SideMemory
    order: np.ndarray  # (len(A_out),) int64: the rows held back this tick


class TickMemory(NamedTuple):
    """What one tick leaves for the next: the tool points, their reach, the outputs."""

    last_points: np.ndarray  # (2, 3) tip and shaft end, robot frame
    last_reach: np.ndarray  # (2,)
    last_valid: np.ndarray  # (1,) bool
    dq: np.ndarray  # (N,)
    clearances: np.ndarray  # (F,)
    engaged: np.ndarray  # (F,) bool
    shaft_clearances: np.ndarray  # (F,)
    A_qp: np.ndarray  # (max_rows, N)
    lower_qp: np.ndarray
    upper_qp: np.ndarray
    info: np.ndarray  # (4,) float: a jump's distance, the reach it exceeded, which point; the manipulability
    far: np.ndarray  # (3, N): the shaft's far end's linear Jacobian
    unbounded: np.ndarray  # (2, N): -inf and inf, the QP's variable bounds


@njit(cache=True)
def _reach(Jp, qdot_max, dt):
    total = 0.0
    for j in range(Jp.shape[1]):
        total += dt * (abs(Jp[0, j]) + abs(Jp[1, j]) + abs(Jp[2, j])) * qdot_max[j]
    return total


@njit(cache=True)
def _to_mesh(T, x):
    out = np.empty(3)
    for r in range(3):
        out[r] = T[r, 0] * x[0] + T[r, 1] * x[1] + T[r, 2] * x[2] + T[r, 3]
    return out


@njit(cache=True)
def tick_kernel(q, dx, tip_measured, use_measured, kin, robot, p, mesh, mem, ws):
    """One control tick, as :meth:`~ctfix.runtime.control.FixtureController.tick` with one mesh fixture set.

    Parameters
    ----------
    q : numpy.ndarray
        (N,) joint positions.
    dx : numpy.ndarray
        (6,) desired tip displacement (mm) and rotation vector (rad).
    tip_measured : numpy.ndarray
        (3,) tracked tip, used when ``use_measured``.
    kin : Kinematics or None
        An arm's kinematics at ``q``; ``None``: the Mark I's, computed here.
    robot : RobotArrays
    p : TickParams
    mesh : MeshSet
    mem : TickMemory
        Read and written: ``mem.dq`` receives the command.
    ws : ctfix.runtime.qp.QPWorkspace
        For ``p.max_rows`` rows.

    Returns
    -------
    code : int
        :data:`OK`, or why ``dq`` is zero (:data:`STOPPED_DEEP`: ``stop`` is the fixture;
        :data:`JUMPED`: ``mem.info`` holds the move, its bound and the point;
        :data:`TOO_MANY_ROWS`, :data:`QP_FAILED`, :data:`KINEMATICS_FAILED`); negative:
        the fixture buffers need ``-code`` rows (grow them and tick again).
    rows : int
        Rows solved.
    engaged, recovering : bool
    clearance, cap : float
        Smallest clearance; the slow zones' speed cap.
    stop : int
        The fixture too deep to recover from, or -1.
    qp_status : int
        The last QP's status (:data:`ctfix.runtime.qp.OPTIMAL` when solved).
    """
    N = q.shape[0]
    for j in range(N):
        mem.dq[j] = 0.0
    if kin is None:
        arm, wrist, tool = robot.lengths[0], robot.lengths[1], robot.lengths[2]
        tip, ok = _tip_kernel(q, robot.rail_xy, arm, wrist, tool)
        J, ok_j = _jacobian_kernel(q, robot.rail_xy, arm, wrist, tool)
        if not (ok and ok_j):
            return KINEMATICS_FAILED, 0, False, False, np.inf, np.inf, -1, 0
        R = _orientation_kernel(q[3], q[4])
        axis = np.empty(3)
        for r in range(3):
            axis[r] = -R[r, 2]
    else:
        tip, axis, J = kin.tip.copy(), kin.axis, kin.J
    if use_measured:
        tip = tip_measured.copy()
    Jp = J[:3]
    mem.info[3] = manipulability(Jp)
    dt, eta = p.dt, p.eta
    # The joint limits' reach bounds the jump rule; the tool speed limit's, when smaller, the rows.
    joint_reach = _reach(Jp, robot.qdot_max, dt)
    speed_reach = SQRT3 * p.tool_step
    reach = min(joint_reach, speed_reach)
    half = max(p.travel_box, 1.5 * reach, reach / eta)  # as MeshFixtures.rows
    near = LAZY_REACH_FACTOR * (math.sqrt(dx[0] * dx[0] + dx[1] * dx[1] + dx[2] * dx[2]) + p.v_max * dt) / eta
    pm = _to_mesh(mesh.T_mesh_from_robot, tip)
    has_shaft = p.shaft_length > 0.0
    end = tip - p.shaft_length * axis
    shaft_joint_reach = 0.0
    far = mem.far
    if has_shaft:
        for j in range(J.shape[1]):
            wx, wy, wz = J[3, j], J[4, j], J[5, j]
            far[0, j] = Jp[0, j] + p.shaft_length * (axis[1] * wz - axis[2] * wy)
            far[1, j] = Jp[1, j] + p.shaft_length * (axis[2] * wx - axis[0] * wz)
            far[2, j] = Jp[2, j] + p.shaft_length * (axis[0] * wy - axis[1] * wx)
        shaft_joint_reach = max(joint_reach, _reach(far, robot.qdot_max, dt))
        shaft_b = _to_mesh(mesh.T_mesh_from_robot, end)
        shaft_bound = min(shaft_joint_reach, speed_reach) / eta
    else:
        shaft_b, shaft_bound = pm, 0.0
    tool_query = ToolQuery(
        pm,
        half,
        mesh.R_robot_from_mesh,
        Jp,
        p.tool_radius,
        eta,
        p.v_max * dt,
        near,
        reach / eta,
        p.ball,
        p.v_max,
        shaft_b,
        J,
        axis,
        p.shaft_length,
        p.shaft_radius,
        shaft_bound,
        p.max_recovery,
    )
    report = FixtureReport(mem.clearances, mem.engaged, mem.shaft_clearances)
    n, n_lazy, clearance, cap, recovering, stop = mesh_set_kernel(
        tool_query, mesh.arrays, mesh.buffers, mesh.side, report
    )
    if n < 0:
        return n, 0, False, False, clearance, cap, -1, 0
    engaged = n + n_lazy > 0 or stop >= 0
    if not engaged:
        for k in range(mem.engaged.shape[0]):
            engaged |= mem.engaged[k]
    # The jump rule (ctfix.runtime.control.FixtureController._jump), after the rows so that a
    # buffer overflow's second call sees the same history.
    jumped = False
    if mem.last_valid[0]:
        worst = -np.inf
        for k in range(2 if has_shaft else 1):
            x = tip if k == 0 else end
            moved = math.sqrt(
                (x[0] - mem.last_points[k, 0]) ** 2
                + (x[1] - mem.last_points[k, 1]) ** 2
                + (x[2] - mem.last_points[k, 2]) ** 2
            )
            excess = moved - (JUMP_FACTOR * mem.last_reach[k] + JUMP_SLACK_MM)
            if excess > worst:  # the point that exceeded its bound the most
                worst = excess
                mem.info[0], mem.info[1], mem.info[2] = moved, mem.last_reach[k], k
        jumped = worst > 0.0
    for r in range(3):
        mem.last_points[0, r] = tip[r]
        mem.last_points[1, r] = end[r]
    mem.last_reach[0], mem.last_reach[1] = joint_reach, shaft_joint_reach
    mem.last_valid[0] = True
    # Rows as the reference counts them (a fixture too deep to recover from gives none).
    n_speed = 6 if has_shaft else 3
    m = N + n_speed + (0 if stop >= 0 else n)
    if jumped:
        return JUMPED, m, engaged, recovering, clearance, cap, -1, 0
    if stop >= 0:
        return STOPPED_DEEP, m, engaged, True, clearance, cap, stop, 0
    # Rows: the joint limits (two-sided), then the fixture's. ``pending`` lists the rows of
    # A_out held back: the fixture's deferred ones (at its end) and, past max_rows, the
    # loosest one-sided rows (largest gap; recovery pushes are never held back), exact as
    # ctfix.runtime.control._defer_loosest.
    A_out, upper_out, pending = mesh.buffers.A_out, mesh.buffers.upper_out, mesh.order
    step_l = robot.qdot_max * dt
    if robot.slow_zone.any():
        # JointLimits' slow zone: a joint near a position limit moves toward it by at most
        # step * distance / zone.
        zone = np.maximum(robot.slow_zone, step_l)
        toward_min = step_l * np.minimum(np.maximum((q - robot.q_min) / zone, 0.0), 1.0)
        toward_max = step_l * np.minimum(np.maximum((robot.q_max - q) / zone, 0.0), 1.0)
        lower_l, upper_l = _bounds(q, robot.q_min, robot.q_max, toward_min, toward_max)
    else:
        lower_l, upper_l = _limit_bounds(q, robot.q_min, robot.q_max, step_l)
    A, lower, upper = mem.A_qp, mem.lower_qp, mem.upper_qp
    capacity = A.shape[0]
    for j in range(N):
        for c in range(N):
            A[j, c] = 1.0 if j == c else 0.0
        lower[j], upper[j] = lower_l[j], upper_l[j]
    # The tool speed limit (ctfix.runtime.virtual_fixtures.limits.tool_speed_rows): the tip's
    # linear rows, then the shaft's far end's.
    for r in range(n_speed):
        for c in range(N):
            A[N + r, c] = Jp[r, c] if r < 3 else far[r - 3, c]
        lower[N + r], upper[N + r] = -p.tool_step, p.tool_step
    n_pending = 0
    for i in range(A_out.shape[0] - n_lazy, A_out.shape[0]):
        pending[n_pending] = i
        n_pending += 1
    held = np.zeros(n, np.bool_)
    if N + n_speed + n > p.max_rows:
        count = 0
        for i in range(n):
            if upper_out[i] >= 0.0:
                count += 1
        budget = p.max_rows // 2
        if count > budget:
            idx = np.empty(count, np.int64)
            vals = np.empty(count)
            count = 0
            for i in range(n):
                if upper_out[i] >= 0.0:
                    idx[count], vals[count] = i, upper_out[i]
                    count += 1
            ranked = idx[np.argsort(vals, kind="mergesort")]
            for r in range(budget, count):
                held[ranked[r]] = True
                pending[n_pending] = ranked[r]
                n_pending += 1
    rows = N + n_speed
    for i in range(n):
        if held[i]:
            continue
        if rows >= capacity:
            return TOO_MANY_ROWS, rows + 1, engaged, recovering, clearance, cap, -1, 0
        for c in range(N):
            A[rows, c] = A_out[i, c]
        lower[rows], upper[rows] = -qp.INF, upper_out[i]
        rows += 1
    H, f = quadratic_cost(J, dx, p.W, p.E)
    if p.null_weight > 0.0:
        # The posture term (ctfix.runtime.control.FixtureController._with_posture).
        WJ = p.W @ J
        P = np.eye(N) - WJ.T @ np.linalg.solve(WJ @ WJ.T + p.arm_damping * np.eye(6), WJ)
        PtP = P.T @ P
        target = (p.null_gain * dt) * (robot.q_home - q)
        H, f = H + 2.0 * p.null_weight * PtP, f - 2.0 * p.null_weight * (PtP @ target)
    lo, hi = mem.unbounded[0], mem.unbounded[1]
    status, _ = qp.solve_qp_kernel(ws, H, f, A[:rows], lower[:rows], upper[:rows], lo, hi, qp.MAX_ITER, False)
    # Each round adds the held-back rows the solution violates (at least one), until none is.
    while status == qp.OPTIMAL and n_pending > 0:
        added = 0
        k = 0
        while k < n_pending:
            i = pending[k]
            a = 0.0
            for c in range(N):
                a += A_out[i, c] * ws.x[c]
            if a > upper_out[i]:
                if rows >= p.max_rows or rows >= capacity:
                    return TOO_MANY_ROWS, rows + 1, engaged, recovering, clearance, cap, -1, status
                for c in range(N):
                    A[rows, c] = A_out[i, c]
                lower[rows], upper[rows] = -qp.INF, upper_out[i]
                rows += 1
                added += 1
                n_pending -= 1
                pending[k] = pending[n_pending]
            else:
                k += 1
        if added == 0:
            break
        status, _ = qp.solve_qp_kernel(ws, H, f, A[:rows], lower[:rows], upper[:rows], lo, hi, qp.MAX_ITER, False)
    if status != qp.OPTIMAL:
        return QP_FAILED, rows, engaged, recovering, clearance, cap, -1, status
    for j in range(N):
        mem.dq[j] = ws.x[j]
    if cap < np.inf:
        dpx, dpy, dpz = 0.0, 0.0, 0.0
        for j in range(N):
            dpx += Jp[0, j] * mem.dq[j]
            dpy += Jp[1, j] * mem.dq[j]
            dpz += Jp[2, j] * mem.dq[j]
        speed = math.sqrt(dpx * dpx + dpy * dpy + dpz * dpz) / dt
        if speed > cap:
            for j in range(N):
                mem.dq[j] *= cap / speed  # exact for every row dq = 0 satisfies (ctfix.runtime.control)
    return OK, rows, engaged, recovering, clearance, cap, -1, status


# The compiled tick's entry points by argument layout (_layout): one per robot kind and tool.
_ENTRIES: dict = {}


def _layout(value):
    """What numba's type of ``value`` depends on, cheaply: the structure of named tuples,
    each array's dtype, dimensions, contiguity and flags, and other values' types."""
    if isinstance(value, np.ndarray):
        f = value.flags
        return (value.dtype.str, value.ndim, f.c_contiguous, f.f_contiguous, f.writeable, f.aligned)
    if isinstance(value, tuple):
        return (type(value), *(_layout(v) for v in value))
    if isinstance(value, qp.QPWorkspace):
        return tick_kernel.typeof_pyval(value)
    return type(value)


def compilable(robot, fixtures: list, config: ControlConfig) -> bool:
    """Whether :class:`CompiledController` can run this controller: one
    :class:`~ctfix.runtime.virtual_fixtures.mesh.MeshFixtures` (any number of trees) and no
    other fixture, and the ``numba`` solver (:mod:`ctfix.runtime.qp`; ``daqp`` and
    ``osqp`` run the reference), on the Mark I or any robot with ``kinematics(q)``."""
    return (
        config.solver == "numba"
        and (type(robot) is MarkI or hasattr(robot, "kinematics"))
        and len(fixtures) == 1
        and isinstance(fixtures[0], MeshFixtures)
    )


class CompiledController(FixtureController):
    """:class:`~ctfix.runtime.control.FixtureController` with its tick in one compiled call.

    Same parameters, attributes, switch logs and results; the QP is :mod:`ctfix.runtime.qp`.
    The Mark I's kinematics run inside the compiled tick; another robot's
    (``robot.kinematics(q)``, Pinocchio for a URDF arm) are computed first and passed in.

    Raises
    ------
    ValueError
        When :func:`compilable` is false.
    """

    def __init__(self, robot, fixtures: list, config: ControlConfig = ControlConfig(), switch_log: int | None = None):
        if not compilable(robot, fixtures, config):
            raise ValueError("the compiled tick runs one mesh fixture set with the numba solver")
        super().__init__(robot, fixtures, config, switch_log)
        N = self.n_joints
        self._mark_i = type(robot) is MarkI
        if self._mark_i:
            g = robot.geometry
            rail_xy, lengths = robot.rail_xy, np.array([g.arm_mm, g.wrist_mm, g.tool_mm])
        else:
            rail_xy, lengths = np.zeros((3, 2)), np.zeros(3)
        self._robot = RobotArrays(
            rail_xy,
            lengths,
            np.asarray(robot.q_min, float),
            np.asarray(robot.q_max, float),
            np.asarray(robot.qdot_max, float),
            self.limits.slow_zone,
            np.zeros(N) if self._q_home is None else np.asarray(self._q_home, float),
        )
        c = config
        set_ = self.fixtures[0]
        self._params = TickParams(
            c.dt,
            c.v_max_mm_s,
            c.tool_radius_mm,
            c.eta,
            c.shaft_length_mm,
            c.shaft_radius_mm,
            c.max_recovery_mm,
            c.max_tool_speed_mm_s * c.dt,
            set_.travel_box_mm,
            set_.travel_ball,
            c.max_rows,
            self.W,
            self.E,
            0.0 if self._q_home is None else c.null_space_weight,
            c.null_space_gain_per_s,
            c.arm_damping,
        )
        F = len(self.fixture_names)
        self._memory = TickMemory(
            np.zeros((2, 3)),
            np.zeros(2),
            np.zeros(1, np.bool_),
            np.zeros(N),
            np.empty(F),
            np.zeros(F, np.bool_),
            np.empty(F),
            np.zeros((c.max_rows, N)),
            np.zeros(c.max_rows),
            np.zeros(c.max_rows),
            np.zeros(4),
            np.zeros((3, N)),
            np.stack([np.full(N, -qp.INF), np.full(N, qp.INF)]),
        )
        self._qp = qp.make_workspace(N, c.max_rows)
        self._no_tip = np.zeros(3)
        self._entry = None
        self._bind()

    def _bind(self) -> None:
        """The fixture set's arrays as the kernel's bundle (again after its buffers grew)."""
        f = self.fixtures[0]
        if f.buffers.A_out.shape[1] != self.n_joints:
            f.fit_joints(self.n_joints)  # the kernel writes n_joints columns and checks none
        self._mesh = MeshSet(
            f.T_mesh_from_robot,
            f.R_robot_from_mesh,
            f.arrays,
            f.buffers,
            f.side,
            np.zeros(len(f.buffers.upper_out), np.int64),
        )

    def bundles(self) -> tuple:
        """``(robot, params, mesh, memory, workspace)``: :func:`tick_kernel`'s arguments
        after the tick's own, for a compiled caller (:mod:`ctfix.sim.loop`)."""
        return self._robot, self._params, self._mesh, self._memory, self._qp

    def grow_buffers(self, rows: int) -> None:
        """Room for twice ``rows`` fixture rows (a compiled caller's tick asked for ``rows``)."""
        self.fixtures[0]._grow(2 * rows)
        self._bind()
        self._entry = None

    def replay(self, fixture_mode: np.ndarray, engaged: np.ndarray, counted: np.ndarray) -> None:
        """Bring the switch logs and tick count up to date over ticks a compiled caller ran.

        Parameters
        ----------
        fixture_mode : numpy.ndarray
            (ticks,) true where the tick was in fixture mode.
        engaged : numpy.ndarray
            (ticks, F) bool, per fixture.
        counted : numpy.ndarray
            (ticks,) bool: false where the model's kinematics failed (:meth:`tick` counts
            no such tick).
        """
        for i in np.flatnonzero(counted):
            mode = FIXTURE if fixture_mode[i] else FREE
            if mode != self.mode:
                self.switches.append(Switch(self.ticks, self.ticks * self.config.dt, self.mode, mode))
                self.mode = mode
            self._log_fixture_switches(engaged[i])
            self.ticks += 1

    def _step(self, q, dx_desired, tip_measured) -> tuple:
        """The compiled tick and the switch logs: the kernel's outputs, and the reason for a
        stop before the fixtures ran (else None)."""
        q = np.ascontiguousarray(q, dtype=np.float64)
        dx = np.ascontiguousarray(dx_desired, dtype=np.float64)
        N = self.n_joints
        if q.shape != (N,) or dx.shape != (6,):
            raise ValueError(f"q must be ({N},) and dx_desired (6,), not {q.shape} and {dx.shape}")
        measured = tip_measured is not None
        tip = np.ascontiguousarray(tip_measured, dtype=np.float64) if measured else self._no_tip
        kin = None
        if not self._mark_i:
            try:
                # C-contiguous float64, the layout the cached entry point was compiled for.
                kin = Kinematics(*(np.ascontiguousarray(a, dtype=np.float64) for a in self.robot.kinematics(q)))
            except (ValueError, np.linalg.LinAlgError) as exc:
                return KINEMATICS_FAILED, 0, False, np.inf, np.inf, -1, 0, f"kinematics failed: {exc}"
        mem = self._memory
        while True:
            args = (q, dx, tip, measured, kin, self._robot, self._params, self._mesh, mem, self._qp)
            code, rows, engaged, recovering, clearance, cap, stop, status = self._call(args)
            if code >= 0:
                break
            self.grow_buffers(-code)
        if code == KINEMATICS_FAILED:
            why = "kinematics failed: delta stage configuration outside the workspace"
            return code, 0, False, clearance, cap, -1, status, why
        mode = FIXTURE if engaged else FREE
        if mode != self.mode:
            self.switches.append(Switch(self.ticks, self.ticks * self.config.dt, self.mode, mode))
            self.mode = mode
        self._log_fixture_switches(mem.engaged)
        self.ticks += 1
        return code, rows, recovering, clearance, cap, stop, status, None

    def tick(self, q: np.ndarray, dx_desired: np.ndarray, tip_measured: np.ndarray | None = None) -> TickResult:
        t0 = time.perf_counter()
        code, rows, recovering, clearance, cap, stop, status, early = self._step(q, dx_desired, tip_measured)
        if early is not None:
            return self._stop(t0, early, 0)
        mem = self._memory
        clearances, engaged_each = mem.clearances.copy(), mem.engaged.copy()
        nearest = int(clearances.argmin()) if clearance < np.inf else -1
        if code != OK:
            reason = self._reason(code, stop, status, clearances, rows)
            return self._stop(t0, reason, rows, clearance, nearest, clearances, engaged_each)
        shaft = mem.shaft_clearances.copy() if self.config.shaft_length_mm > 0.0 else None
        return TickResult(
            mem.dq.copy(),
            self.mode,
            rows,
            qp.STATUS_TEXT.get(status, str(status)),
            False,
            time.perf_counter() - t0,
            recovering,
            clearance,
            nearest,
            clearances,
            engaged_each,
            cap,
            shaft,
            float(mem.info[3]),
        )

    def tick_into(self, q: np.ndarray, dx_desired: np.ndarray, out: TickResult) -> TickResult:
        """:meth:`tick` written into ``out`` (from :meth:`result_buffer`) without allocating an array."""
        t0 = time.perf_counter()
        code, rows, recovering, clearance, cap, stop, status, early = self._step(q, dx_desired, None)
        mem = self._memory
        out.mode, out.rows, out.recovering, out.speed_cap_mm_s = self.mode, rows, recovering, np.inf
        if early is not None:
            out.dq.fill(0.0)
            out.clearances_mm.fill(np.inf)
            out.engaged.fill(False)
            if out.shaft_clearances_mm is not None:
                out.shaft_clearances_mm.fill(np.inf)
            out.status, out.fail_safe, out.clearance_mm, out.nearest_fixture = early, True, np.inf, -1
            out.recovering, out.manipulability = False, math.nan
            out.elapsed_s = time.perf_counter() - t0
            return out
        np.copyto(out.clearances_mm, mem.clearances)
        np.copyto(out.engaged, mem.engaged)
        out.clearance_mm = clearance
        out.nearest_fixture = int(mem.clearances.argmin()) if clearance < np.inf else -1
        if code != OK:
            out.dq.fill(0.0)
            out.status = self._reason(code, stop, status, mem.clearances, rows)
            out.fail_safe, out.recovering = True, False
            out.manipulability = math.nan
            if out.shaft_clearances_mm is not None:
                out.shaft_clearances_mm.fill(np.inf)
        else:
            np.copyto(out.dq, mem.dq)
            out.status, out.fail_safe, out.speed_cap_mm_s = qp.STATUS_TEXT.get(status, str(status)), False, cap
            out.manipulability = float(mem.info[3])
            if out.shaft_clearances_mm is not None:
                np.copyto(out.shaft_clearances_mm, mem.shaft_clearances)
        out.elapsed_s = time.perf_counter() - t0
        return out

    def _call(self, args: tuple):
        # Numba's dispatcher types every argument on every call, and for named tuples of
        # arrays that costs tens of microseconds: the compiled entry point for the bundles'
        # types (fixed: tick() makes q, dx and the tip C-contiguous float64) is looked up
        # once and called directly; it still unboxes them. Controllers built later with the
        # same layout (serve rebuilds one per pause or registration) find it by the
        # arguments' layout, a fraction of the dispatcher's typing.
        if self._entry is not None:
            return self._entry(*args)
        key = _layout(args)
        entry = _ENTRIES.get(key)
        if entry is None:
            result = tick_kernel(*args)
            _ENTRIES[key] = self._entry = tick_kernel.overloads[
                tuple(tick_kernel.typeof_pyval(a) for a in args)
            ].entry_point
            return result
        self._entry = entry
        return entry(*args)

    def _reason(self, code: int, stop: int, status: int, clearances: np.ndarray, rows: int) -> str:
        """The same one-line reasons as the reference controller's."""
        if code == STOPPED_DEEP:
            return too_deep_reason(-clearances[stop], self.fixture_names[stop], self.config.max_recovery_mm)
        if code == JUMPED:
            moved, reach, which = self._memory.info[:3]
            return jump_reason(int(which), moved, reach)
        if code == TOO_MANY_ROWS:
            return f"{rows} constraint rows bind at once, more than max_rows={self.config.max_rows}"
        return f"numba qp: {qp.STATUS_TEXT.get(status, str(status))}"


def make_controller(
    robot, fixtures: list, config: ControlConfig = ControlConfig(), switch_log: int | None = None
) -> FixtureController:
    """The compiled controller where it applies (:func:`compilable`), else the reference
    (``switch_log``: see :class:`~ctfix.runtime.control.FixtureController`)."""
    if compilable(robot, fixtures, config):
        return CompiledController(robot, fixtures, config, switch_log)
    return FixtureController(robot, fixtures, config, switch_log)
