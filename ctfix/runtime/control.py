"""The per-tick loop: fixtures, switching, recovery, solve, fail safe.

Each tick the handle wrench (cooperative mode) or a commanded tip pose (teleoperation)
gives a desired tool displacement; the controller stacks the rows of every fixture and
the joint limits and solves

    minimize   || W (J dq - dx) ||^2 + dq' E dq   subject to   lower <= A dq <= upper

W weighs rotation against translation and E damps the rotational joints more than the
delta stage, which keeps a 6-DOF fixture from answering a tip constraint with a jerk of
the wrist. A failed or infeasible solve commands ``dq = 0`` and says why.

Any robot of :class:`~ctfix.runtime.robot.base.Robot` with N <= 7 joints is driven the
same way: every row is on its (6, N) Jacobian. An arm other than the Mark I takes
``E = arm_damping I`` (damped least squares: near a singularity the smallest singular
values of ``W J`` fall below ``sqrt(arm_damping)`` and the damping, not the task, bounds
``dq``; the tick reports the manipulability ``sqrt(det(J_p J_p'))`` it saw), slows each
joint before its position limit (``joint_slow_zone``,
:class:`~ctfix.runtime.virtual_fixtures.limits.JointLimits`), and with N > 6 adds a
posture term on the null space of ``J``: ``null_space_weight ||P (dq - g dt (q_home - q))||^2``
with ``P = I - (WJ)' (WJ (WJ)' + arm_damping I)^-1 WJ``, the (damped) projector onto the
joint motions the task does not see, ``g = null_space_gain_per_s``. It leaves the task
untouched (``W J P = arm_damping (WJ (WJ)' + arm_damping I)^-1 W J``, ~0 away from a
singularity) and pulls the self-motion back toward the home posture with time constant
``1 / g``, so a 7-joint arm does not drift in its null space.

A fixture may defer rows that this tick's motion is unlikely to reach (``Rows.lazy``),
and a tick with more rows than ``max_rows`` defers its loosest: the QP is solved
without them, the deferred rows the solution violates are added and it is solved
again, until none is violated. A solution of the smaller problem that satisfies every deferred
row is the optimum of the whole problem, whose feasible set it contains, so this is
exact; the QP stays small when a burr and margin put hundreds of features in reach.

Near a slow zone the solution is scaled down until the tip's linear displacement
``|J_p dq|`` is within the zone's speed cap. Every fixture row that ``dq = 0``
satisfies (``lower <= 0 <= upper``: a clear keep-out or keep-in row, a joint limit, a
held rotation) also holds for ``alpha dq`` with ``0 <= alpha <= 1``, since
``alpha a <= max(a, 0) <= upper`` and likewise for ``lower``; so the cap is exact (to
first order in ``dq``) and cannot break a fixture. Only a recovery push, which ``dq = 0``
violates, is slowed with the rest: the tip still moves out, at the capped speed.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from ctfix.runtime.robot.markI import MarkI
from ctfix.runtime.solver import make_solver, quadratic_cost
from ctfix.runtime.tool import ToolModel, tool_of
from ctfix.runtime.virtual_fixtures.base import Rows, TickState, VirtualFixture, mark_i_rotation_lock
from ctfix.runtime.virtual_fixtures.limits import JointLimits, tool_speed_rows

FREE, FIXTURE = "free", "fixture"
# Rows whose gap exceeds this many times the tick's expected tip motion (the commanded
# translation plus a recovery push), over eta, are deferred: solved without, checked after.
LAZY_REACH_FACTOR = 2.0
# A tool point that moved farther than this many times the last tick's reach bound (plus
# the slack, for rounding and the bound's first-order error) did not get there by the
# commanded motion: the reported pose jumped, and the tick stops the robot.
JUMP_FACTOR, JUMP_SLACK_MM = 1.5, 0.01
#: The most joints the controller drives (a redundant 7-joint arm such as the Panda).
MAX_JOINTS = 7


@dataclass(frozen=True)
class ControlConfig:
    """Controller settings (mm, rad, s, N).

    Attributes
    ----------
    rate_hz : float
        Control rate; the tick deadline is its period.
    admittance_mm_s_per_n : float
        Tip speed per newton on the handle.
    admittance_rad_s_per_nmm : float
        Tool angular speed per newton-millimetre of handle torque.
    v_max_mm_s : float
        Recovery push-out speed limit, and the speed cap at a slow zone's outer edge.
    tool_radius_mm, shaft_radius_mm, shaft_length_mm : float
        The guarded tool (:attr:`tool`): the burr kept clear of every fixture surface
        and the shaft capsule behind it, :class:`~ctfix.runtime.tool.ToolModel`'s
        ``burr_radius_mm``, ``shaft_radius_mm`` and ``shaft_length_mm``, checked as one
        (:meth:`with_tool` sets all three from a model). With a shaft length above 0
        every keep-out mesh fixture also keeps the shaft its radius plus the fixture's
        margin away; 0 (the default) guards the tip alone, exactly as without a shaft.
    eta : float
        Fraction of the clearance the tip may close per tick.
    rotation_weight_mm_per_rad : float
        Task weight of orientation error against tip error.
    damping : tuple of float
        The Mark I's per-joint regularisation ``E`` (mm^2 per mm^2, per rad^2).
    arm_damping : float
        ``E`` of every joint of any other robot, mm^2 per joint unit^2 (module notes).
    joint_slow_zone : float
        Any robot but the Mark I: within this distance of a position limit (joint units)
        a joint is slowed, to 0 at the limit
        (:class:`~ctfix.runtime.virtual_fixtures.limits.JointLimits`).
    null_space_weight : float
        Weight of the posture term of a robot with more than 6 joints, mm^2 per rad^2
        (module notes; 0: none).
    null_space_gain_per_s : float
        How fast that term pulls the self-motion back toward home, 1/s.
    solver : str
        ``"numba"`` (:mod:`ctfix.runtime.qp`, exact active set; with the Mark I and one mesh
        fixture set :func:`~ctfix.runtime.tick.make_controller` runs the whole tick
        compiled), ``"daqp"`` or ``"osqp"`` (this reference controller).
    max_rows : int
        Constraint rows the solver is padded to (OSQP) and the most a tick may use.
    max_recovery_mm : float
        Deepest past a fixture's margin the tool may be pushed back from at the recovery
        speed; deeper (on the forbidden side by more than this), the tick stops the robot.
    max_tool_speed_mm_s : float
        Tool speed limit per axis of the robot base frame, at the tip and at every point of
        the shaft (:func:`~ctfix.runtime.virtual_fixtures.limits.tool_speed_rows`). It bounds
        how far the tool can move in one tick, so the fixtures need rows only for the
        features within that reach. At least ``v_max_mm_s``, the recovery pushes' speed.
    """

    rate_hz: float = 1000.0
    admittance_mm_s_per_n: float = 10.0
    admittance_rad_s_per_nmm: float = 0.002
    v_max_mm_s: float = 50.0
    tool_radius_mm: float = 0.0
    shaft_radius_mm: float = 0.0
    shaft_length_mm: float = 0.0
    eta: float = 0.9
    rotation_weight_mm_per_rad: float = 100.0
    damping: tuple = (1e-6, 1e-6, 1e-6, 10.0, 10.0)
    arm_damping: float = 1.0
    joint_slow_zone: float = 0.1
    null_space_weight: float = 100.0
    null_space_gain_per_s: float = 2.0
    solver: str = "numba"
    max_rows: int = 256
    max_recovery_mm: float = 2.0
    max_tool_speed_mm_s: float = 100.0

    def __post_init__(self):
        # The tool's sizes are checked as a ToolModel's: a one-line ValueError naming the field.
        _ = self.tool
        if not (0.0 < self.eta <= 1.0):
            raise ValueError(f"eta must be in (0, 1], not {self.eta}")
        # The compiled tick writes the joint and tool-speed rows before it checks capacity.
        if self.max_rows < MAX_JOINTS + 7:
            raise ValueError(f"max_rows must be at least {MAX_JOINTS + 7}, not {self.max_rows}")
        # A recovery push moves the tool at up to v_max: the speed limit must leave room for it.
        if not (math.isfinite(self.max_tool_speed_mm_s) and self.max_tool_speed_mm_s >= self.v_max_mm_s):
            raise ValueError(
                f"max_tool_speed_mm_s must be finite and at least v_max_mm_s ({self.v_max_mm_s:g}), "
                f"not {self.max_tool_speed_mm_s}"
            )

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def tool(self) -> ToolModel:
        """The guarded tool: the burr of ``tool_radius_mm`` and the shaft."""
        return tool_of(self)

    def with_tool(self, tool: ToolModel) -> "ControlConfig":
        """This configuration guarding ``tool`` (its burr and its shaft)."""
        return replace(
            self,
            tool_radius_mm=tool.burr_radius_mm,
            shaft_radius_mm=tool.shaft_radius_mm,
            shaft_length_mm=tool.shaft_length_mm,
        )


def _defer_loosest(A, lower, upper, lazy: Rows | None, keep: int) -> tuple:
    """Keep every two-sided row and the ``keep`` tightest one-sided rows (smallest
    ``upper``: recovery pushes first); defer the rest with ``lazy``.

    A one-sided row ``A dq <= upper`` with ``upper >= 0`` holds at ``dq = 0``, as every
    deferred row must (:class:`~ctfix.runtime.virtual_fixtures.base.Rows`); the controller adds back any
    that the solution violates, so deferring is exact.
    """
    one_sided = np.isneginf(lower) & (upper >= 0.0)
    candidates = np.flatnonzero(one_sided)
    if len(candidates) <= keep:
        return A, lower, upper, lazy
    order = candidates[np.argsort(upper[candidates], kind="stable")]
    deferred = np.zeros(len(upper), bool)
    deferred[order[keep:]] = True
    extra = Rows(A[deferred], lower[deferred], upper[deferred])
    lazy = extra if lazy is None else Rows.stack([extra, lazy])
    return A[~deferred], lower[~deferred], upper[~deferred], lazy


def jump_reason(point: int, moved_mm: float, reach_mm: float) -> str:
    """Why a tick stops: tool point ``point`` (0 the tip, 1 the shaft end) moved
    ``moved_mm`` since the last tick, beyond the ``reach_mm`` the joint speed limits allow."""
    what = "tool tip" if point == 0 else "shaft end"
    return (
        f"{what} moved {moved_mm:.3f} mm since the last tick, more than the {reach_mm:.3f} mm "
        "the joint speed limits allow: the reported pose jumped"
    )


@dataclass
class TickResult:
    """One tick's command and what the fixtures saw.

    Attributes
    ----------
    dq : numpy.ndarray
        (N,) joint increment to command (zeros on a fail-safe stop).
    mode : str
        ``"free"`` or ``"fixture"``.
    rows, status, fail_safe, elapsed_s, recovering
        Constraint rows solved, the solver's status, whether ``dq`` was zeroed, the
        tick's compute time, whether any fixture is pushing the tool back out.
    clearance_mm : float
        Smallest clearance (distance beyond tool radius and margin, positive = safe)
        over the fixtures that saw a feature near the tool or have the tool in their
        slow zone, ``inf`` when none did.
    nearest_fixture : int
        Index of that fixture in :attr:`FixtureController.fixture_names`, -1 when none.
    clearances_mm : numpy.ndarray
        One clearance per entry of :attr:`FixtureController.fixture_names` (``inf``
        where the fixture did not look), or None on a stop before the fixtures ran.
    engaged : numpy.ndarray
        Per fixture, whether it constrained this tick (or None, as ``clearances_mm``).
    speed_cap_mm_s : float
        The slow zones' tip speed cap this tick, ``inf`` for none.
    shaft_clearances_mm : numpy.ndarray or None
        With a guarded shaft, its clearance per entry of
        :attr:`FixtureController.fixture_names` as the fixtures saw it at the tick's
        start (``inf`` where a fixture did not look or does not hold the shaft).
    manipulability : float
        ``sqrt(det(J_p J_p'))`` of the tip's linear Jacobian at the tick (mm^3 per joint
        unit^3): near 0 the robot is near a singularity; nan where not computed (a stop
        before the kinematics).
    """

    dq: np.ndarray
    mode: str
    rows: int
    status: str
    fail_safe: bool
    elapsed_s: float
    recovering: bool = False
    clearance_mm: float = np.inf
    nearest_fixture: int = -1
    clearances_mm: np.ndarray | None = None
    engaged: np.ndarray | None = None
    speed_cap_mm_s: float = np.inf
    shaft_clearances_mm: np.ndarray | None = None
    manipulability: float = math.nan


def _copy_or_fill(out: np.ndarray | None, value: np.ndarray | None, fill) -> None:
    if out is not None:
        if value is None:
            out.fill(fill)
        else:
            np.copyto(out, value)


@njit(cache=True)
def manipulability(Jp: np.ndarray) -> float:
    """``sqrt(det(J_p J_p'))`` of a (3, N) linear Jacobian (Yoshikawa's measure), 0 at a singularity."""
    M = Jp @ Jp.T
    det = (
        M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1])
        - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
        + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0])
    )
    return math.sqrt(max(det, 0.0))


@dataclass
class Switch:
    """A logged change between free motion and fixture mode."""

    tick: int
    time_s: float
    from_mode: str
    to_mode: str


@dataclass
class FixtureSwitch:
    """A logged change of one fixture between free and engaged: which structure engaged."""

    tick: int
    time_s: float
    fixture: int
    name: str
    from_mode: str
    to_mode: str


class FixtureController:
    """Turns handle wrenches into joint increments that respect every fixture.

    Parameters
    ----------
    robot : Robot
        The controller's kinematic model (may differ from the real robot): the Mark I
        or any :class:`~ctfix.runtime.robot.base.Robot` with at most :data:`MAX_JOINTS` joints.
    fixtures : list
        Fixture objects (see :mod:`ctfix.runtime.virtual_fixtures`); joint limits are always added. An
        object guarding several regions (:class:`~ctfix.runtime.virtual_fixtures.mesh.MeshFixtures`)
        counts as one fixture per region in :attr:`fixture_names`, clearances and the
        switch log.
    config : ControlConfig
    switch_log : int, optional
        Keep only the newest this many entries of each switch log (a long-running
        server); default: all.

    Attributes
    ----------
    fixture_names : list of str
        One name per fixture region, in the order of ``TickResult.clearances_mm``.
    switches : list or collections.deque of Switch
        Changes between free motion and fixture mode (a deque of at most ``switch_log``).
    fixture_switches : list or collections.deque of FixtureSwitch
        Changes of each region between free and engaged.

    Raises
    ------
    ValueError
        A robot with more than :data:`MAX_JOINTS` joints, or Mark I damping of the wrong length.
    """

    def __init__(self, robot, fixtures: list, config: ControlConfig = ControlConfig(), switch_log: int | None = None):
        n = int(robot.n_joints)
        if not 1 <= n <= MAX_JOINTS:
            raise ValueError(f"the controller drives 1 to {MAX_JOINTS} joints, not {n} ({robot.name})")
        self.robot = robot
        self.n_joints = n
        self.fixtures = list(fixtures)
        self.config = config
        mark_i = isinstance(robot, MarkI)
        self.limits = JointLimits(robot.q_min, robot.q_max, robot.qdot_max, 0.0 if mark_i else config.joint_slow_zone)
        self.solver = make_solver(config.solver, n, config.max_rows)
        w = config.rotation_weight_mm_per_rad
        self.W = np.diag([1.0, 1.0, 1.0, w, w, w])
        self.E = np.diag(np.asarray(config.damping, float) if mark_i else np.full(n, config.arm_damping))
        if self.E.shape != (n, n):
            raise ValueError(f"damping needs {n} values, not {len(config.damping)}")
        self._rotation_lock = mark_i_rotation_lock() if mark_i else None
        # The posture term of a redundant arm (module notes): its home, or None.
        self._q_home = robot.home() if n > 6 and config.null_space_weight > 0.0 else None
        self.mode = FREE
        self.switches: list[Switch] | deque = [] if switch_log is None else deque(maxlen=switch_log)
        self.fixture_switches: list[FixtureSwitch] | deque = [] if switch_log is None else deque(maxlen=switch_log)
        self.ticks = 0
        for f in self.fixtures:
            if not isinstance(f, VirtualFixture):
                raise TypeError(f"{type(f).__name__} is not a VirtualFixture (ctfix.runtime.virtual_fixtures.base)")
        self.fixture_names = [n for f in self.fixtures for n in f.names]
        self._engaged = np.zeros(len(self.fixture_names), bool)
        # The last tick's tip and shaft end (robot frame) and how far each could move (mm).
        self._last_points: np.ndarray | None = None
        self._last_reach = np.zeros(2)

    def result_buffer(self) -> TickResult:
        """A :class:`TickResult` whose arrays :meth:`tick_into` overwrites each tick."""
        F = len(self.fixture_names)
        return TickResult(
            np.zeros(self.n_joints),
            self.mode,
            0,
            "no tick yet",
            True,
            0.0,
            clearances_mm=np.full(F, np.inf),
            engaged=np.zeros(F, bool),
            shaft_clearances_mm=np.full(F, np.inf) if self.config.shaft_length_mm > 0.0 else None,
        )

    def tick_into(self, q: np.ndarray, dx_desired: np.ndarray, out: TickResult) -> TickResult:
        """:meth:`tick` (no tracked tip), its result written into ``out``.

        ``out`` comes from :meth:`result_buffer`: its arrays are overwritten, never
        replaced. Where :meth:`tick` gives no clearances or engagement (a stop before the
        fixtures ran), ``out`` holds ``inf`` and False. Here the result is computed by
        :meth:`tick` and copied; :class:`~ctfix.runtime.tick.CompiledController` writes it
        in place, allocating no array.

        Returns
        -------
        TickResult
            ``out``.
        """
        res = self.tick(q, dx_desired)
        np.copyto(out.dq, res.dq)
        _copy_or_fill(out.clearances_mm, res.clearances_mm, np.inf)
        _copy_or_fill(out.engaged, res.engaged, False)
        _copy_or_fill(out.shaft_clearances_mm, res.shaft_clearances_mm, np.inf)
        out.mode, out.rows, out.status, out.fail_safe = res.mode, res.rows, res.status, res.fail_safe
        out.elapsed_s, out.recovering, out.clearance_mm = res.elapsed_s, res.recovering, res.clearance_mm
        out.nearest_fixture, out.speed_cap_mm_s, out.manipulability = (
            res.nearest_fixture,
            res.speed_cap_mm_s,
            res.manipulability,
        )
        return out

    def desired_from_wrench(self, wrench: np.ndarray) -> np.ndarray:
        """Admittance: (6,) force N and torque N mm to a (6,) tool displacement this tick."""
        w = np.asarray(wrench, float)
        c = self.config
        return c.dt * np.concatenate([c.admittance_mm_s_per_n * w[:3], c.admittance_rad_s_per_nmm * w[3:]])

    def desired_from_pose(self, q: np.ndarray, T_target: np.ndarray) -> np.ndarray:
        """Teleoperation: displacement toward a commanded tip pose, capped at v_max."""
        T = self.robot.pose(q)
        dp = T_target[:3, 3] - T[:3, 3]
        step = self.config.v_max_mm_s * self.config.dt
        dp *= min(1.0, step / max(np.linalg.norm(dp), 1e-12))
        R_err = T_target[:3, :3] @ T[:3, :3].T
        angle = np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))
        axis = np.array([R_err[2, 1] - R_err[1, 2], R_err[0, 2] - R_err[2, 0], R_err[1, 0] - R_err[0, 1]])
        rot = axis / (2 * np.sin(angle)) * angle if angle > 1e-9 else 0.5 * axis
        return np.concatenate([dp, rot])

    def tick(self, q: np.ndarray, dx_desired: np.ndarray, tip_measured: np.ndarray | None = None) -> TickResult:
        """One control tick.

        Parameters
        ----------
        q : numpy.ndarray
            (N,) measured joint positions.
        dx_desired : numpy.ndarray
            (6,) desired tip displacement (mm) and rotation vector (rad) this tick.
        tip_measured : numpy.ndarray, optional
            Tracked tip position; without it the model's forward kinematics is used.

        Returns
        -------
        TickResult
            ``dq`` to command (zeros on a fail-safe stop).
        """
        t0 = time.perf_counter()
        c = self.config
        q = np.asarray(q, float)
        dx_desired = np.asarray(dx_desired, float)
        axis = None
        try:
            if tip_measured is None or c.shaft_length_mm > 0.0:
                tip, axis, J = self.robot.kinematics(q)
            else:
                J = self.robot.jacobian(q)
            if tip_measured is not None:
                tip = np.asarray(tip_measured, float)
        except (ValueError, np.linalg.LinAlgError) as exc:
            return self._stop(t0, f"kinematics failed: {exc}", 0)
        state = TickState(
            q=q,
            tip=tip,
            J=J,
            dt=c.dt,
            v_max=c.v_max_mm_s,
            tool_radius=c.tool_radius_mm,
            eta=c.eta,
            qdot_max=self.robot.qdot_max,
            near_mm=LAZY_REACH_FACTOR * (float(np.linalg.norm(dx_desired[:3])) + c.v_max_mm_s * c.dt) / c.eta,
            max_recovery_mm=c.max_recovery_mm,
            tool_step_mm=c.max_tool_speed_mm_s * c.dt,
            rotation_lock=self._rotation_lock,
        )
        if c.shaft_length_mm > 0.0:
            state.axis = axis
            state.shaft_length, state.shaft_radius = c.shaft_length_mm, c.shaft_radius_mm
        jump = self._jump(state)
        parts = [f.rows(state) for f in self.fixtures]
        if len(parts) == 1 and parts[0].clearances is not None:
            clearances, engaged_each = parts[0].clearances, parts[0].engaged_members
        else:
            clearances = np.array(
                [v for p in parts for v in ((p.clearance,) if p.clearances is None else p.clearances)], float
            )
            engaged_each = np.array(
                [v for p in parts for v in ((p.engaged,) if p.engaged_members is None else p.engaged_members)], bool
            )
        clearance = min((p.clearance for p in parts), default=np.inf)
        nearest = int(clearances.argmin()) if clearance < np.inf else -1
        engaged = any(p.engaged for p in parts)
        recovering = any(p.recovering for p in parts)
        mode = FIXTURE if engaged else FREE
        if mode != self.mode:
            self.switches.append(Switch(self.ticks, self.ticks * c.dt, self.mode, mode))
            self.mode = mode
        self._log_fixture_switches(engaged_each)
        rows = Rows.stack([self.limits.rows(state), tool_speed_rows(state)] + parts)
        self.ticks += 1
        report = (clearance, nearest, clearances, engaged_each)
        stop = jump or next((p.stop for p in parts if p.stop is not None), None)
        if stop is not None:
            return self._stop(t0, stop, len(rows), *report)
        H, f = quadratic_cost(J, dx_desired, self.W, self.E)
        if self._q_home is not None:
            H, f = self._with_posture(H, f, J, q)
        A, lower, upper, lazy = rows.A, rows.lower, rows.upper, rows.lazy
        if len(upper) > c.max_rows:
            A, lower, upper, lazy = _defer_loosest(A, lower, upper, lazy, c.max_rows // 2)
        result = self.solver.solve(H, f, A, lower, upper)
        # Each round adds the deferred rows the solution violates (at least one), so the
        # loop ends with a solution that satisfies every row: the whole problem's optimum.
        while result.ok and lazy is not None:
            add = lazy.A @ result.dq > lazy.upper
            if not add.any():
                break
            A, lower, upper = np.vstack([A, lazy.A[add]]), np.r_[lower, lazy.lower[add]], np.r_[upper, lazy.upper[add]]
            lazy = None if add.all() else Rows(lazy.A[~add], lazy.lower[~add], lazy.upper[~add])
            if len(upper) > c.max_rows:
                reason = f"{len(upper)} constraint rows bind at once, more than max_rows={c.max_rows}"
                return self._stop(t0, reason, len(upper), *report)
            result = self.solver.solve(H, f, A, lower, upper)
        if not result.ok:
            return self._stop(t0, result.status, len(upper), *report)
        dq = result.dq
        cap = rows.speed_cap_mm_s
        if cap < np.inf:
            dp = J[:3] @ dq
            speed = math.sqrt(dp @ dp) / c.dt  # np.linalg.norm costs more than the rest of this
            if speed > cap:
                dq = dq * (cap / speed)  # exact for every row dq = 0 satisfies (module notes)
        for fixture in self.fixtures:
            dq = fixture.refine(self.robot, q, dq)
        elapsed = time.perf_counter() - t0
        return TickResult(
            dq,
            mode,
            len(upper),
            result.status,
            False,
            elapsed,
            recovering,
            clearance,
            nearest,
            *report[2:],
            cap,
            self._shaft_clearances(parts) if c.shaft_length_mm > 0.0 else None,
            manipulability(J[:3]),
        )

    def _with_posture(self, H: np.ndarray, f: np.ndarray, J: np.ndarray, q: np.ndarray) -> tuple:
        """``H, f`` plus the null-space posture term ``w ||P (dq - g dt (q_home - q))||^2`` (module notes)."""
        c = self.config
        WJ = self.W @ J
        P = np.eye(self.n_joints) - WJ.T @ np.linalg.solve(WJ @ WJ.T + c.arm_damping * np.eye(6), WJ)
        PtP = P.T @ P
        target = (c.null_space_gain_per_s * c.dt) * (self._q_home - q)
        return H + 2.0 * c.null_space_weight * PtP, f - 2.0 * c.null_space_weight * (PtP @ target)

    def _jump(self, state: TickState) -> str | None:
        """Why the tool points cannot have got here from the last tick, or None; records
        this tick's points and reach for the next.

        Between two ticks the tip moves by at most the last tick's reach bound
        (:meth:`~ctfix.runtime.virtual_fixtures.base.TickState.joint_reach_mm`: the joint speed
        limits, not the tool speed limit, so a robot that lags a tick is not taken for a
        jump), the shaft's far end by the shaft's. A pose that moved farther was not reached by the
        commanded motion (a glitch, a wrong joint order, a robot that moved on its own).
        """
        if state.qdot_max is None:
            return None
        points = [state.tip]
        reach = [state.joint_reach_mm()]
        if state.has_shaft:
            points.append(state.tip - state.shaft_length * np.asarray(state.axis, float))
            reach.append(state.shaft_joint_reach_mm())
        points = np.array(points)
        last, last_reach = self._last_points, self._last_reach
        self._last_points, self._last_reach = points, np.array(reach)
        if last is None or len(last) != len(points):
            return None
        moved = np.sqrt(((points - last) ** 2).sum(axis=1))
        allowed = JUMP_FACTOR * last_reach + JUMP_SLACK_MM
        k = int(np.argmax(moved - allowed))
        if moved[k] <= allowed[k]:
            return None
        return jump_reason(k, moved[k], last_reach[k])

    def _shaft_clearances(self, parts: list[Rows]) -> np.ndarray:
        # A fixture without shaft rows (a plane, an axis) holds only the tip: inf for each of its regions.
        out = []
        for f, p in zip(self.fixtures, parts):
            n = len(f.names)
            out.extend(p.shaft_clearances if p.shaft_clearances is not None else [np.inf] * n)
        return np.asarray(out, float)

    def _log_fixture_switches(self, engaged: np.ndarray) -> None:
        if engaged.tobytes() == self._engaged.tobytes():  # the usual tick: cheaper than comparing arrays
            return
        for k in np.flatnonzero(engaged != self._engaged):
            was, now = (FIXTURE, FREE) if self._engaged[k] else (FREE, FIXTURE)
            self.fixture_switches.append(
                FixtureSwitch(self.ticks, self.ticks * self.config.dt, int(k), self.fixture_names[k], was, now)
            )
        self._engaged = np.array(engaged, bool)

    def _stop(
        self,
        t0: float,
        reason: str,
        n_rows: int,
        clearance: float = np.inf,
        nearest: int = -1,
        clearances: np.ndarray | None = None,
        engaged: np.ndarray | None = None,
    ) -> TickResult:
        elapsed = time.perf_counter() - t0
        return TickResult(
            np.zeros(self.n_joints),
            self.mode,
            n_rows,
            reason,
            True,
            elapsed,
            False,
            clearance,
            nearest,
            clearances,
            engaged,
        )
