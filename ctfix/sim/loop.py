"""The compiled simulation loop: the hand, the tick and the robot in one numba call.

:func:`ctfix.sim.run.drive` runs a :class:`~ctfix.runtime.tick.CompiledController` on the
Mark I here (:func:`applies`): per tick the simulated hand's pull and push, the admittance,
:func:`~ctfix.runtime.tick.tick_kernel`, the joint clip and the real robot's tip, with no
Python between ticks. An arm's kinematics (Pinocchio) and the reference controller run the
Python loop instead; both loops give the same trajectory (tests/test_sim_loop.py).

A tick's time here is the compiled tick's alone, read from ``CLOCK_MONOTONIC`` just before
and after it: what a compiled real-time loop would wait for. The Python loop's figure also
counts :meth:`~ctfix.runtime.tick.CompiledController.tick`'s unpacking and result record,
a few microseconds (what ``ctfix serve`` pays per request).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from ctfix.runtime.control import FIXTURE
from ctfix.runtime.robot.markI import MarkI, _orientation_kernel, _tip_kernel
from ctfix.runtime.tick import KINEMATICS_FAILED, OK, CompiledController, _to_mesh, tick_kernel

# What the loop kernel returns besides a buffer size (negative, see tick_kernel).
DONE, REAL_KINEMATICS_FAILED = 0, 1
_CLOCK_MONOTONIC = 1  # Linux's clockid_t


@intrinsic
def _monotonic_ns(typingctx):
    """``clock_gettime(CLOCK_MONOTONIC)`` in ns, from compiled code (linked by name, so cacheable)."""

    def codegen(context, builder, signature, args):
        i32, i64 = ir.IntType(32), ir.IntType(64)
        timespec = ir.LiteralStructType([i64, i64])
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(i32, [i32, timespec.as_pointer()]), "clock_gettime"
        )
        ts = cgutils.alloca_once(builder, timespec)
        builder.call(fn, [ir.Constant(i32, _CLOCK_MONOTONIC), ts])
        zero = ir.Constant(i32, 0)
        sec = builder.load(builder.gep(ts, [zero, zero]))
        nsec = builder.load(builder.gep(ts, [zero, ir.Constant(i32, 1)]))
        return builder.add(builder.mul(sec, ir.Constant(i64, 1_000_000_000)), nsec)

    return types.int64(), codegen


class Schedule(NamedTuple):
    """A scenario's segments as arrays (:class:`~ctfix.sim.scenarios.Segment`; zeros for
    what a segment lacks), mesh frame."""

    t_end: np.ndarray  # (S,) s
    target: np.ndarray  # (S, 3) mm
    speed: np.ndarray  # (S,) mm/s
    velocity: np.ndarray  # (S, 3) mm/s
    force_n: np.ndarray  # (S, 3)
    torque_nmm: np.ndarray  # (S, 3)


class Hand(NamedTuple):
    """The simulation around the controller: the placement, the admittance, the real robot."""

    T_mesh_from_robot: np.ndarray  # (4, 4)
    R_robot_from_mesh: np.ndarray  # (3, 3)
    admittance: np.ndarray  # (2,) mm/s per N, rad/s per N mm
    tracked: bool  # the controller is given the real tip
    shaft_length: float  # mm, 0: no shaft recorded
    real_rail_xy: np.ndarray
    real_lengths: np.ndarray  # (3,) arm, wrist, tool, mm
    real_q_min: np.ndarray
    real_q_max: np.ndarray


class LoopState(NamedTuple):
    """Where the loop stands, kept across calls (a buffer grown, the loop resumed)."""

    q: np.ndarray  # (N,)
    counters: np.ndarray  # (3,) int64: the next tick, the segment, the mode (1: fixture)
    segment_start: np.ndarray  # (1,) s


class LoopLog(NamedTuple):
    """Per tick (ticks first), as :class:`~ctfix.sim.run.Trace` records them."""

    q: np.ndarray  # (n, N)
    tip: np.ndarray  # (n, 3) mesh frame
    shaft_end: np.ndarray  # (n, 3) mesh frame
    mode: np.ndarray  # (n,) 1: fixture
    rows: np.ndarray  # (n,) int64
    tick_ns: np.ndarray  # (n,) int64
    fail: np.ndarray  # (n,) bool
    engaged: np.ndarray  # (n, F) bool
    counted: np.ndarray  # (n,) bool: the controller counted the tick (its model's kinematics held)


@njit(cache=True)
def _matvec(R, x):
    out = np.empty(3)
    for r in range(3):
        out[r] = R[r, 0] * x[0] + R[r, 1] * x[1] + R[r, 2] * x[2]
    return out


@njit(cache=True)
def loop_kernel(n, schedule, hand, state, log, robot, p, mesh, mem, ws):
    """Run ticks ``state.counters[0]`` .. ``n - 1`` of :func:`ctfix.sim.run.drive` on the Mark I.

    Parameters
    ----------
    n : int
        Ticks in the simulation.
    schedule : Schedule
    hand : Hand
    state : LoopState
        Read and written.
    log : LoopLog
        Written for each tick run.
    robot, p, mesh, mem, ws
        The controller's bundles (:meth:`~ctfix.runtime.tick.CompiledController.bundles`).

    Returns
    -------
    int
        :data:`DONE`; :data:`REAL_KINEMATICS_FAILED` (the real robot left its workspace;
        ``state.q`` is where); or negative: the fixture buffers need ``-code`` rows
        (grow them and call again: the tick is run again).
    """
    q = state.q
    i, seg, mode = state.counters[0], state.counters[1], state.counters[2]
    seg_start = state.segment_start[0]
    rail, lengths = hand.real_rail_xy, hand.real_lengths
    arm, wrist, tool = lengths[0], lengths[1], lengths[2]
    R = hand.R_robot_from_mesh
    dx = np.empty(6)
    F = log.engaged.shape[1]
    code = DONE
    while i < n:
        t = i * p.dt
        while seg < schedule.t_end.shape[0] - 1 and t >= schedule.t_end[seg]:
            seg_start = schedule.t_end[seg]
            seg += 1
        tip_true, ok = _tip_kernel(q, rail, arm, wrist, tool)
        if not ok:
            code = REAL_KINEMATICS_FAILED
            break
        tip_mesh = _to_mesh(hand.T_mesh_from_robot, tip_true)
        pull = schedule.target[seg] + schedule.velocity[seg] * (t - seg_start) - tip_mesh
        dist = np.sqrt(pull[0] * pull[0] + pull[1] * pull[1] + pull[2] * pull[2])
        speed = schedule.speed[seg] * min(1.0, dist / 2.0)  # the hand eases off near its goal
        pull_robot = _matvec(R, pull)
        push = _matvec(R, schedule.force_n[seg])
        twist = _matvec(R, schedule.torque_nmm[seg])
        for r in range(3):
            force = pull_robot[r] / max(dist, 1e-9) * speed / hand.admittance[0] + push[r]
            dx[r] = p.dt * (hand.admittance[0] * force)
            dx[3 + r] = p.dt * (hand.admittance[1] * twist[r])
        t0 = _monotonic_ns()
        tick_code, rows, engaged, _, _, _, _, _ = tick_kernel(
            q, dx, tip_true, hand.tracked, None, robot, p, mesh, mem, ws
        )
        t1 = _monotonic_ns()
        if tick_code < 0:
            code = tick_code
            break
        counted = tick_code != KINEMATICS_FAILED
        if counted:
            mode = 1 if engaged else 0
        for j in range(q.shape[0]):
            q[j] = min(max(q[j] + mem.dq[j], hand.real_q_min[j]), hand.real_q_max[j])
        log.q[i] = q
        log.mode[i] = mode
        log.rows[i] = rows if counted else 0
        log.tick_ns[i] = t1 - t0
        log.fail[i] = tick_code != OK
        log.counted[i] = counted
        for k in range(F):
            log.engaged[i, k] = counted and mem.engaged[k]
        tip_true, ok = _tip_kernel(q, rail, arm, wrist, tool)
        if not ok:
            i += 1
            code = REAL_KINEMATICS_FAILED
            break
        log.tip[i] = _to_mesh(hand.T_mesh_from_robot, tip_true)
        if hand.shaft_length > 0.0:
            axis_end = tip_true + hand.shaft_length * _orientation_kernel(q[3], q[4])[:, 2]
            log.shaft_end[i] = _to_mesh(hand.T_mesh_from_robot, axis_end)
        else:
            log.shaft_end[i] = log.tip[i]
        i += 1
    state.counters[0], state.counters[1], state.counters[2] = i, seg, mode
    state.segment_start[0] = seg_start
    return code


def applies(controller, place) -> bool:
    """Whether :func:`run` can drive this simulation: a compiled controller on the Mark I,
    with the Mark I as the real robot."""
    return isinstance(controller, CompiledController) and type(controller.robot) is MarkI and type(place.real) is MarkI


def schedule_of(scenario) -> Schedule:
    """A scenario's segments as :class:`Schedule` arrays."""
    segs = scenario.segments

    def rows(name):
        return np.array(
            [np.zeros(3) if getattr(s, name) is None else np.asarray(getattr(s, name), float) for s in segs]
        )

    return Schedule(
        np.array([s.t_end for s in segs], float),
        np.array([np.asarray(s.target, float) for s in segs]),
        np.array([s.speed for s in segs], float),
        rows("velocity"),
        rows("force_n"),
        rows("torque_nmm"),
    )


def run(controller: CompiledController, place, scenario, n: int, tracked: bool = True) -> LoopLog:
    """``n`` ticks of the scenario in :func:`loop_kernel`; the controller's switch logs
    are brought up to date after.

    Parameters
    ----------
    controller : CompiledController
        On the Mark I (:func:`applies`).
    place : ctfix.sim.run.Placement
    scenario : ctfix.sim.scenarios.Scenario
    n : int
    tracked : bool
        Give the controller the real tip each tick (:attr:`ctfix.sim.run.SimConfig.tracked`).

    Returns
    -------
    LoopLog

    Raises
    ------
    ValueError
        The real robot left its workspace, as :meth:`MarkI.tip` says.
    """
    control = controller.config
    real: MarkI = place.real
    g = real.geometry
    hand = Hand(
        np.ascontiguousarray(place.T_mesh_from_robot, float),
        np.ascontiguousarray(place.T_robot_from_mesh[:3, :3], float),
        np.array([control.admittance_mm_s_per_n, control.admittance_rad_s_per_nmm], float),
        bool(tracked),
        float(control.shaft_length_mm),
        real.rail_xy,
        np.array([g.arm_mm, g.wrist_mm, g.tool_mm], float),
        real.q_min,
        real.q_max,
    )
    N, F = controller.n_joints, len(controller.fixture_names)
    log = LoopLog(
        np.zeros((n, N)),
        np.zeros((n, 3)),
        np.zeros((n, 3)),
        np.zeros(n, np.int8),
        np.zeros(n, np.int64),
        np.zeros(n, np.int64),
        np.zeros(n, np.bool_),
        np.zeros((n, F), np.bool_),
        np.zeros(n, np.bool_),
    )
    state = LoopState(
        np.array(place.q0, float), np.array([0, 0, 1 if controller.mode == FIXTURE else 0], np.int64), np.zeros(1)
    )
    schedule = schedule_of(scenario)
    while True:
        code = loop_kernel(n, schedule, hand, state, log, *controller.bundles())
        if code >= 0:
            break
        controller.grow_buffers(-code)
    done = int(state.counters[0])
    controller.replay(log.mode[:done], log.engaged[:done], log.counted[:done])
    if code == REAL_KINEMATICS_FAILED:
        real.tip(state.q)  # raises the real robot's own error
        raise RuntimeError("the compiled loop and MarkI.tip disagree on the workspace")
    return log


__all__ = ["applies", "run", "loop_kernel", "Schedule", "Hand", "LoopState", "LoopLog"]
