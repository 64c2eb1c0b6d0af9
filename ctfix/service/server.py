"""The robot endpoint: a ZeroMQ REP socket answering each tick request with a safe ``dq``.

:class:`TickService` is the policy, without sockets: it validates a request, resets the
controller after a pause, follows the request's ``dt``, runs the tick and maps the result
to a reply; it also swaps the registration when asked (:meth:`TickService.replace_registration`).
:class:`RobotEndpoint` is the transport: it binds the REP socket and answers every message
it receives, bounded in count and time.

The request path (receive, unpack, one tick, pack, send) works in place: ZeroMQ receives
into the service's preallocated request buffer (sized for the robot's N joints in protocol
version 2; version 1 is served to a 5-joint robot), whose ``q`` and wrench are aligned float64
views the controller reads directly; the admittance is computed into a preallocated
array; the reply is packed into a preallocated buffer that ZeroMQ sends from. Per request
the service builds no numpy array, message or record of its own and formats no log line
(only events are logged: pauses, refusals, fail-safe stops). What observers see of the
latest tick (:attr:`TickService.snapshot`, read by the Slicer link's thread) is written
into preallocated fields under a sequence counter (:class:`LatestTick`), never behind a
lock the tick loop could wait on.

Choices (docs/service.md explains them to a robot programmer):

- **dt**: each request's ``dt`` is honoured. When it differs from the dt the controller
  was built for, the controller is rebuilt for it (tens of microseconds: the fixtures and
  their trees are kept), which scales the admittance, the joint increment limits and the
  recovery step to the period the robot really runs at. The change is counted.
- **pause**: when no tick was served for ``gap_s`` (100 ms), the next one starts from a
  fresh controller (free mode, no warm start), the pause is logged and counted.
- **bad request**: status 4, ``dq = 0``; the controller does not see it. A request for
  another joint count than the robot's is one: its reply (in the layout of the request's
  version, for the robot's N) and one log line say so.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import struct
import sys
import threading
import time
from dataclasses import dataclass, replace
from typing import Callable, NamedTuple
from urllib.parse import urlsplit

import numpy as np
import zmq

from ctfix.errors import InputError
from ctfix.runtime.control import FIXTURE, FREE, FixtureController
from ctfix.runtime.tick import make_controller
from ctfix.runtime.virtual_fixtures.mesh import MeshFixtures
from ctfix.service.protocol import (
    DEFAULT_ROBOT_ADDRESS,
    HEADER,
    HEADER_2,
    KIND_TICK,
    MAGIC,
    N_JOINTS,
    REPLY_TAIL,
    VERSION,
    VERSION_1,
    BadRequest,
    Status,
    decode_request,
    default_version,
    message_buffer,
    reply_size,
    reply_tail_offset,
    request_size,
    values_offset,
)
from ctfix.service.source import registration_problem, rigid

logger = logging.getLogger("ctfix.service")

GAP_RESET_S = 0.1
DT_MAX_S = 0.1
# How far past its joint limits a reported position may be (the Mark I's mm, mm, mm, rad,
# rad; an arm's 1 mm per prismatic and 0.02 rad per revolute joint): after a calibration
# jump the robot may sit slightly outside, and the joint-limit rows only let it move back;
# farther out, the numbers are not a pose of this robot.
Q_TOLERANCE = np.array([1.0, 1.0, 1.0, 0.02, 0.02])
PRISMATIC_TOLERANCE_MM, REVOLUTE_TOLERANCE_RAD = 1.0, 0.02
# A handle force/torque sensor reads a few hundred newtons at most (an ATI Mini45 saturates
# at 580 N); beyond these the wrench is a unit error or garbage, not a push.
MAX_FORCE_N = 1000.0
MAX_TORQUE_NMM = 1.0e5
# A registration this close to the current one (any entry, mm or rotation) is the same
# one come back through OpenIGTLink's float32.
UNCHANGED_TOLERANCE = 1e-4
_LOGGED = 20  # bad requests and fail-safe stops logged one by one; after that every 1000th
# The controller's switch logs keep their newest entries only: a server runs for hours.
SWITCH_LOG = 1000
# While the endpoint serves, another thread holding the GIL (the Slicer link packing a
# frame, a registration being rebuilt) is asked to hand it over after this long, not
# after CPython's default 5 ms: a reply waits at most about this for any other thread.
SWITCH_INTERVAL_S = 1e-4
_SMALLEST_DT_S = 5e-324  # dt must be > 0: the smallest positive double is the inclusive bound


@dataclass
class ServiceCounts:
    """What the service has seen since it started."""

    ticks: int = 0
    bad_requests: int = 0
    gaps: int = 0
    dt_changes: int = 0
    deadline_misses: int = 0
    fail_safe_stops: int = 0
    registrations_taken: int = 0
    registrations_refused: int = 0


@dataclass(frozen=True)
class Snapshot:
    """The latest served tick, as an observer in another thread reads it
    (:meth:`LatestTick.read`: whole, never half of one tick and half of the next).

    Attributes
    ----------
    seq : int
        The tick's sequence number.
    time_s : float
        When it was served (the service's clock).
    q : numpy.ndarray or None
        (N,) joint positions it was served at; None before the first tick.
    status : Status
    mode : str
        ``"free"`` or ``"fixture"``.
    clearance_mm : float
        Smallest clearance, ``inf`` when no fixture is near.
    nearest : int
        Index of the nearest fixture, -1 when none.
    engaged : tuple of int
        Indices of the fixtures that saw a feature near the tool.
    reason : str
        The solver's status, or why the tick was a fail-safe stop.
    ticks_since_reset : int
        Ticks served by the current controller (1 on the first tick after a reset).
    T_mesh_from_robot : numpy.ndarray
        The registration the tick used.
    """

    seq: int
    time_s: float
    q: np.ndarray | None
    status: Status
    mode: str
    clearance_mm: float
    nearest: int
    engaged: tuple
    reason: str
    ticks_since_reset: int
    T_mesh_from_robot: np.ndarray


class LatestTick:
    """The newest served tick, handed from the tick loop to other threads without a lock
    and without allocating (a sequence lock).

    The writer bumps :attr:`version` to an odd number, overwrites the preallocated
    fields and bumps it to even again; a reader copies the fields and keeps the copy
    only when the version was even and unchanged across it. A reader never makes the
    writer wait, and a slow reader only ever sees the newest tick: there is no queue.

    Parameters
    ----------
    n_fixtures : int
        Fixtures whose engagement is recorded.
    n_joints : int
        The robot's joint count.
    """

    # numbers[]: seq, time_s, status, fixture mode (1) or free (0), clearance_mm, nearest, ticks_since_reset
    def __init__(self, n_fixtures: int, n_joints: int = N_JOINTS):
        self.version = 0
        self.numbers = np.zeros(7)
        self.numbers[4], self.numbers[5] = math.inf, -1.0
        self.q = np.zeros(n_joints)
        self.engaged = np.zeros(n_fixtures, bool)
        self.reason = "no tick yet"
        self.served = False

    def write(self, seq, time_s, q, status, result, ticks_since_reset) -> None:
        """Publish a tick: ``q`` (N,) array, ``result`` its
        :class:`~ctfix.runtime.control.TickResult`."""
        self.version += 1
        n = self.numbers
        n[0], n[1], n[2], n[3] = seq, time_s, status, result.mode == FIXTURE
        n[4], n[5], n[6] = result.clearance_mm, result.nearest_fixture, ticks_since_reset
        np.copyto(self.q, q)
        if result.engaged is None:
            self.engaged.fill(False)
        else:
            np.copyto(self.engaged, result.engaged)
        self.reason = result.status
        self.served = True
        self.version += 1

    def read(self, T_mesh_from_robot: np.ndarray) -> Snapshot:
        """A consistent copy, as a :class:`Snapshot` with this registration."""
        while True:
            version = self.version
            if version % 2 == 0:
                numbers, q, engaged = self.numbers.tolist(), self.q.copy(), self.engaged.copy()
                reason, served = self.reason, self.served
                if self.version == version:
                    break
            time.sleep(0)  # a write is under way in the tick loop's thread: let it finish
        seq, time_s, status, fixture, clearance, nearest, since_reset = numbers
        return Snapshot(
            int(seq),
            time_s,
            q if served else None,
            Status(int(status)),
            FIXTURE if fixture else FREE,
            clearance,
            int(nearest),
            tuple(np.flatnonzero(engaged).tolist()),
            reason,
            int(since_reset),
            T_mesh_from_robot,
        )


class TickService:
    """Turns tick requests into replies with a :class:`FixtureController`.

    Parameters
    ----------
    controller : FixtureController
        Built for the configured rate (e.g. by :func:`controller_from_source`); its
        robot, fixtures and configuration are used, not its state. Fixtures are named by
        its ``fixture_names``.
    T_mesh_from_robot : numpy.ndarray
        The registration the controller's fixtures were built with.
    rebuild : callable, optional
        ``rebuild(T_mesh_from_robot) -> FixtureController`` with the same fixtures under
        another registration; without it :meth:`replace_registration` refuses.
    gap_s : float
        A pause longer than this resets the controller.
    clock : callable
        Monotonic time in seconds (tests pass their own).

    Attributes
    ----------
    n_joints : int
        The robot's joint count N.
    request_buffer : numpy.ndarray
        The request message buffer (uint8, the larger of a version-1 and a version-2
        request for N joints) that :meth:`handle_into` reads; receive into it.
    reply_buffer : numpy.ndarray
        The last reply written (uint8, a version-1 or version-2 reply for N joints; one
        preallocated buffer per version): what :meth:`handle_into` returns; send it.
    latest : LatestTick
        The newest served tick, for other threads (:attr:`snapshot` reads it).
    """

    def __init__(
        self,
        controller: FixtureController,
        T_mesh_from_robot: np.ndarray,
        rebuild: Callable[[np.ndarray], FixtureController] | None = None,
        gap_s: float = GAP_RESET_S,
        clock: Callable[[], float] = time.perf_counter,
    ):
        self.robot = controller.robot
        self.config = controller.config
        n = self.n_joints = self.robot.n_joints
        self._q_tolerance = q_tolerance(self.robot)
        # Bounds of a request's numbers (dt, q, wrench), inclusive; NaN fails every one.
        q_lo = (self.robot.q_min - self._q_tolerance).tolist()
        q_hi = (self.robot.q_max + self._q_tolerance).tolist()
        wrench_max = [MAX_FORCE_N] * 3 + [MAX_TORQUE_NMM] * 3
        self._lo = (_SMALLEST_DT_S, *q_lo, *(-v for v in wrench_max))
        self._hi = (DT_MAX_S, *q_hi, *wrench_max)
        self.fixture_names = list(controller.fixture_names)
        self.counts = ServiceCounts()
        self.gap_s = gap_s
        self.clock = clock
        self._rebuild = rebuild
        # The tick loop and a registration swap from the Slicer link's thread take turns here.
        self._lock = threading.Lock()
        self._fixtures = list(controller.fixtures)
        self._dt_s = self.config.dt
        self._last_tick_s: float | None = None
        # Version 1 is served to a 5-joint robot; version 2 to any. Per version: the
        # request size, its numbers' struct, q and wrench views into the one request
        # buffer, and its own reply buffer with its dq view and tail offset.
        versions = (VERSION_1, VERSION) if n == N_JOINTS else (VERSION,)
        self.request_buffer = message_buffer(max(request_size(n, v) for v in versions))
        self._layouts = {}
        for v in versions:
            start = values_offset(v)
            values = self.request_buffer[start : start + 8 * (1 + n + 6)].view(np.float64)
            reply, tail = message_buffer(reply_size(n, v)), reply_tail_offset(n, v)
            self._layouts[v] = _Layout(
                request_size(n, v),
                struct.Struct(f"<{1 + n + 6}d"),
                start,
                values[1 : 1 + n],
                values[1 + n :],
                reply,
                reply[start:tail].view(np.float64),
                tail,
            )
        # Refusals of what is not a request of a served version are answered in the
        # robot's own layout (version 1 for 5 joints, as before version 2).
        self._refusal_version = default_version(n)
        self._bad_v1 = message_buffer(reply_size(N_JOINTS, VERSION_1))
        self.reply_buffer = self._layouts[self._refusal_version].reply
        self._dx = np.zeros(6)
        self._gains = np.zeros(6)
        self.controller = self._fresh_controller()
        self.latest = LatestTick(len(self.fixture_names), n)
        self._T_mesh_from_robot = np.array(T_mesh_from_robot, float)

    @property
    def registration_uncertainty(self) -> str | None:
        """What the margins are inflated for (a fixture set with ``[registration]``: its
        covariance, or after a registration from Slicer its ``fallback_tre_mm``), or None."""
        return next((f.uncertainty for f in self._fixtures if isinstance(f, MeshFixtures) and f.uncertainty), None)

    @property
    def snapshot(self) -> Snapshot:
        """The latest served tick (a consistent copy; safe from any thread)."""
        return self.latest.read(self._T_mesh_from_robot)

    def warm_up(self) -> float:
        """Run one throwaway tick at the robot's home pose, so the first real tick does not
        pay for loading the compiled kernels (tens of ms); returns its time in seconds."""
        t0 = time.perf_counter()
        make_controller(self.robot, self._fixtures, self.config).tick(self.robot.home(), np.zeros(6))
        return time.perf_counter() - t0

    # -- requests --------------------------------------------------------------------------
    def handle_into(self, nbytes: int) -> np.ndarray:
        """Answer the request in :attr:`request_buffer` (a message of ``nbytes`` bytes,
        more than the buffer holds when it was truncated) with a reply in its version's
        preallocated reply buffer, which is returned and becomes :attr:`reply_buffer`
        (never raises on bad input)."""
        buffer = self.request_buffer
        if nbytes < HEADER_2.size:
            return self.refuse(f"request is {nbytes} bytes, shorter than a header")
        magic, version, kind, seq = HEADER.unpack_from(buffer)
        layout = self._layouts.get(version)
        if magic != MAGIC or layout is None or nbytes != layout.size or kind != KIND_TICK:
            return self._refuse_request(nbytes)
        if version == VERSION:
            _, _, _, _, n, reserved = HEADER_2.unpack_from(buffer)
            if n != self.n_joints or reserved:
                return self._refuse_request(nbytes)
        for value, lo, hi in zip(layout.values.unpack_from(buffer, layout.start), self._lo, self._hi):
            if not lo <= value <= hi:
                return self._refuse_request(nbytes)
        with self._lock:
            self._serve(seq, version, layout)
        return layout.reply

    def handle(self, data: bytes) -> bytes:
        """Answer one request message with one reply message (never raises on bad input):
        :meth:`handle_into` on a copy of ``data``."""
        size = min(len(data), len(self.request_buffer))
        self.request_buffer[:size] = np.frombuffer(data, np.uint8, size)
        return self.handle_into(len(data)).tobytes()

    def refuse(self, reason: str, seq: int = 0, version: int | None = None) -> np.ndarray:
        """Count and log a bad request; write its reply (status 4, ``dq = 0``, clearance
        ``nan``) in ``version``'s layout (default: the robot's own) and return it (it
        becomes :attr:`reply_buffer`)."""
        self.counts.bad_requests += 1
        count = self.counts.bad_requests
        if count <= _LOGGED or count % 1000 == 0:
            more = " (from now on every 1000th is logged)" if count == _LOGGED else ""
            logger.warning("bad request %d (seq %d): %s%s", count, seq, reason, more)
        version = self._refusal_version if version is None else version
        if version == VERSION_1 and VERSION_1 not in self._layouts:
            # A version-1 request to a robot of other than 5 joints: answered in its layout.
            reply, dq_at, tail = self._bad_v1, values_offset(VERSION_1), reply_tail_offset(N_JOINTS, VERSION_1)
            HEADER.pack_into(reply, 0, MAGIC, VERSION_1, Status.BAD_REQUEST, seq)
        else:
            layout = self._layouts[version]
            reply, dq_at, tail = layout.reply, layout.start, layout.tail
            if version == VERSION:
                HEADER_2.pack_into(reply, 0, MAGIC, VERSION, Status.BAD_REQUEST, seq, self.n_joints, 0)
            else:
                HEADER.pack_into(reply, 0, MAGIC, VERSION_1, Status.BAD_REQUEST, seq)
        reply[dq_at:tail] = 0
        REPLY_TAIL.pack_into(reply, tail, math.nan, -1, 0, 0.0)
        self.reply_buffer = reply
        return reply

    def _refuse_request(self, nbytes: int) -> np.ndarray:
        """Refuse the request in the buffer, saying why (off the hot path: it may allocate)."""
        data = self.request_buffer[: min(nbytes, len(self.request_buffer))].tobytes()
        if nbytes > len(data):
            data += b"\0" * (nbytes - len(data))  # truncated by the receive: only its size matters
        version = HEADER.unpack_from(data)[1] if len(data) >= HEADER.size else None
        answer = version if version in (VERSION_1, VERSION) else None
        try:
            request = decode_request(data)
        except BadRequest as exc:
            return self.refuse(exc.reason, exc.seq, answer)
        if len(request.q) != self.n_joints:
            why = (
                f"version-{version} request carries {len(request.q)} joints; {self.robot.name} has "
                f"{self.n_joints}" + (" (send version 2)" if version == VERSION_1 else "")
            )
            return self.refuse(why, request.seq, answer)
        values = (request.dt_s, *request.q.tolist(), *request.wrench.tolist())
        j = next(i for i, (v, lo, hi) in enumerate(zip(values, self._lo, self._hi)) if not lo <= v <= hi)
        if j == 0:
            why = f"dt {request.dt_s:g} s is outside (0, {DT_MAX_S:g}]"
        elif j <= self.n_joints:
            k = j - 1
            why = (
                f"q[{k}] = {values[j]:g} is outside the joint limits [{self.robot.q_min[k]:g}, "
                f"{self.robot.q_max[k]:g}] by more than {self._q_tolerance[k]:g}"
            )
        else:
            wrench = [round(v, 3) for v in values[1 + self.n_joints :]]
            why = f"wrench {wrench} exceeds {MAX_FORCE_N:g} N or {MAX_TORQUE_NMM:g} N mm"
        return self.refuse(why, request.seq, answer)

    def _serve(self, seq: int, version: int, layout: "_Layout") -> None:
        now = self.clock()
        dt_s = layout.values.unpack_from(self.request_buffer, layout.start)[0]
        if self._last_tick_s is not None and now - self._last_tick_s > self.gap_s:
            self.counts.gaps += 1
            logger.info(
                "no tick for %.0f ms (> %.0f ms): seq %d starts from a clean controller",
                1e3 * (now - self._last_tick_s),
                1e3 * self.gap_s,
                seq,
            )
            self.controller = self._fresh_controller()
        if dt_s != self._dt_s:
            self.counts.dt_changes += 1
            logger.debug("dt %.6g s -> %.6g s: controller rebuilt for it", self._dt_s, dt_s)
            self._dt_s = dt_s
            self.controller = self._fresh_controller()
        # The controller's admittance (FixtureController.desired_from_wrench), computed in
        # place in the same order of operations: dt * (gain * wrench), bit for bit.
        np.multiply(layout.wrench, self._gains, out=self._dx)
        np.multiply(self._dx, self._tick_dt_s, out=self._dx)
        q = layout.q
        result = self.controller.tick_into(q, self._dx, self._result)
        if result.fail_safe:
            status = Status.FAIL_SAFE
            self.counts.fail_safe_stops += 1
            n = self.counts.fail_safe_stops
            if n <= _LOGGED or n % 1000 == 0:
                logger.warning("seq %d: fail-safe stop %d: %s", seq, n, result.status)
        elif result.recovering:
            status = Status.RECOVERING
        elif result.mode == FIXTURE:
            status = Status.ENGAGED
        else:
            status = Status.FREE
        self.counts.ticks += 1
        self._since_reset += 1
        done = self.clock()
        if done - now > dt_s:
            self.counts.deadline_misses += 1
        self._last_tick_s = done
        reply = layout.reply
        if version == VERSION:
            HEADER_2.pack_into(reply, 0, MAGIC, VERSION, status, seq, self.n_joints, 0)
        else:
            HEADER.pack_into(reply, 0, MAGIC, VERSION_1, status, seq)
        np.copyto(layout.reply_dq, result.dq)
        REPLY_TAIL.pack_into(
            reply,
            layout.tail,
            result.clearance_mm,
            result.nearest_fixture,
            result.rows,
            result.elapsed_s * 1e6,
        )
        self.reply_buffer = reply
        self.latest.write(seq, done, q, status, result, self._since_reset)

    def _fresh_controller(self) -> FixtureController:
        """A controller with no history, for the current fixtures and dt."""
        self._since_reset = 0
        config = self.config if self._dt_s == self.config.dt else replace(self.config, rate_hz=1.0 / self._dt_s)
        controller = make_controller(self.robot, self._fixtures, config, SWITCH_LOG)
        self._result = controller.result_buffer()  # each tick is written into it
        self._tick_dt_s = config.dt
        self._gains[:3] = config.admittance_mm_s_per_n
        self._gains[3:] = config.admittance_rad_s_per_nmm
        return controller

    # -- registration ----------------------------------------------------------------------
    def replace_registration(self, T_mesh_from_robot: np.ndarray) -> tuple[bool, str]:
        """Guard the same structures under a new registration, if no fixture is engaged.

        Refused while the last tick had a fixture engaged (or was pushing the tool out),
        and when the new registration would engage one at the last served pose: a
        registration must not move a structure onto the tool. Called from another thread
        than the tick loop; the new fixtures are built first, then swapped in between two
        ticks (holding the tick loop for one probe tick at most).

        Returns
        -------
        taken : bool
            False also for a registration equal to the current one (to float32), which
            is answered ``"registration unchanged"``.
        message : str
            Why, in one line.
        """
        problem = registration_problem(T_mesh_from_robot)
        if problem is None and self._rebuild is None:
            problem = "this server has no way to rebuild its fixtures"
        if problem is not None:
            return self._registration_refused(problem)
        T = rigid(T_mesh_from_robot)
        if np.abs(T - self.snapshot.T_mesh_from_robot).max() < UNCHANGED_TOLERANCE:
            # A viewer echoing the transform it was sent back to us (float32 and all) must
            # not start a ping-pong of broadcasts.
            return False, "registration unchanged"
        try:
            fixtures = list(self._rebuild(T).fixtures)
        except InputError as exc:  # e.g. a set that cannot guard a registration without a covariance
            return self._registration_refused(exc.message)
        with self._lock:
            snap = self.snapshot
            if snap.mode == FIXTURE or snap.status == Status.RECOVERING:
                names = ", ".join(self.fixture_names[i] for i in snap.engaged) or "a fixture"
                return self._registration_refused(
                    f"{names} engaged (clearance {snap.clearance_mm:.3f} mm); move the tool clear first"
                )
            problem = None if snap.q is None else self._would_engage(fixtures, snap.q)
            if problem:
                return self._registration_refused(problem)
            self._fixtures = fixtures
            self.controller = self._fresh_controller()
            self._T_mesh_from_robot = T
            self.counts.registrations_taken += 1
        logger.info("registration replaced (translation %s mm)", np.round(T[:3, 3], 3).tolist())
        return True, "registration taken"

    def _would_engage(self, fixtures: list, q: np.ndarray) -> str | None:
        """Why ``fixtures`` would hold the tool at ``q``, or None (called holding the lock:
        the trees' query buffers are shared with the fixtures in use)."""
        probe = make_controller(self.robot, fixtures, self.controller.config)
        res = probe.tick(q, np.zeros(6))
        if res.fail_safe:
            return f"at the tool's current pose: {res.status}"
        if res.mode == FIXTURE or res.recovering:
            name = self.fixture_names[res.nearest_fixture] if res.nearest_fixture >= 0 else "a fixture"
            return f"it would put {name} {res.clearance_mm:.3f} mm from the tool at its current pose"
        return None

    def _registration_refused(self, why: str) -> tuple[bool, str]:
        self.counts.registrations_refused += 1
        logger.warning("registration refused: %s", why)
        return False, f"registration refused: {why}"


class _Layout(NamedTuple):
    """One protocol version's request and reply, preallocated for the robot's N joints."""

    size: int  # request bytes
    values: struct.Struct  # the request's dt, q, wrench
    start: int  # offset of the float64 fields (request and reply alike)
    q: np.ndarray  # view into the request buffer
    wrench: np.ndarray  # view into the request buffer
    reply: np.ndarray  # the reply buffer
    reply_dq: np.ndarray  # view into it
    tail: int  # offset of the reply's fields after dq


def q_tolerance(robot) -> np.ndarray:
    """How far past each joint limit a reported position may be (see :data:`Q_TOLERANCE`)."""
    kinds = getattr(robot, "joint_types", None)
    if kinds is None:
        return Q_TOLERANCE.copy()
    return np.array([PRISMATIC_TOLERANCE_MM if k == "prismatic" else REVOLUTE_TOLERANCE_RAD for k in kinds])


def is_loopback_host(host: str) -> bool:
    """Whether ``host`` (a name or an IP address) only reaches this machine."""
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def is_loopback_address(address: str) -> bool:
    """Whether a ZeroMQ address (``tcp://host:port``, ``ipc://``, ``inproc://``) is local."""
    parts = urlsplit(address)
    if parts.scheme in ("ipc", "inproc"):
        return True
    return parts.scheme == "tcp" and is_loopback_host(parts.hostname or "")


class RobotEndpoint:
    """The ZeroMQ REP socket a robot's control loop sends its ticks to.

    Parameters
    ----------
    service : TickService
    address : str
        Where to bind, e.g. ``tcp://127.0.0.1:5555`` (``tcp://127.0.0.1:*``: any free port;
        :attr:`address` is the one bound).

    Raises
    ------
    zmq.ZMQError
        The address cannot be bound (in use, malformed, not an interface of this machine).
    """

    # Larger messages make ZeroMQ drop the sender's connection instead of handing Python
    # an arbitrary buffer: a request is 108 bytes (version 1), 76 + 8 N (version 2).
    MAX_MESSAGE_BYTES = 4096

    def __init__(self, service: TickService, address: str = DEFAULT_ROBOT_ADDRESS):
        self.service = service
        self._context = zmq.Context()
        self._socket = self._context.socket(zmq.REP)
        self._socket.linger = 0
        self._socket.setsockopt(zmq.MAXMSGSIZE, self.MAX_MESSAGE_BYTES)
        try:
            self._socket.bind(address)
        except zmq.ZMQError:
            self.close()
            raise
        self.address = self._socket.getsockopt_string(zmq.LAST_ENDPOINT)
        self.answered = 0

    def run(
        self,
        stop: threading.Event,
        max_requests: int | None = None,
        duration_s: float | None = None,
        poll_ms: int = 50,
    ) -> int:
        """Answer requests until ``stop`` is set, ``max_requests`` were answered or
        ``duration_s`` has passed; the stop is seen within ``poll_ms``.

        Returns
        -------
        int
            Requests answered in this call.
        """
        deadline = math.inf if duration_s is None else time.monotonic() + duration_s
        limit = math.inf if max_requests is None else max_requests
        answered = 0
        sock, service = self._socket, self.service
        request = service.request_buffer
        sock.rcvtimeo = poll_ms  # a receive timeout costs less per request than a poll before it
        interval = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        try:
            while answered < limit and not stop.is_set() and time.monotonic() < deadline:
                try:
                    nbytes = sock.recv_into(request)
                except zmq.Again:
                    continue
                if sock.get(zmq.RCVMORE):
                    parts = 1
                    while sock.get(zmq.RCVMORE):
                        sock.recv()
                        parts += 1
                    reply = service.refuse(f"{parts}-part message, not one frame")
                else:
                    reply = service.handle_into(nbytes)
                sock.send(reply)
                answered += 1
        finally:
            sys.setswitchinterval(interval)
        self.answered += answered
        return answered

    def close(self) -> None:
        self._socket.close(linger=0)
        self._context.term()
