"""Run a scenario: the controller drives a simulated robot (the Mark I, or any
:class:`~ctfix.runtime.robot.base.Robot`) against the fixtures."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ctfix.covtree import CovarianceTree
from ctfix.mesh import apply_transform
from ctfix.runtime.control import FIXTURE, ControlConfig, FixtureController
from ctfix.runtime.robot.base import Robot
from ctfix.runtime.robot.markI import MarkI, MarkIGeometry
from ctfix.runtime.tick import make_controller
from ctfix.runtime.virtual_fixtures import InsertionAxis, MeshFixture, Plane
from ctfix.runtime.virtual_fixtures.mesh import segment_clearance_mm
from ctfix.sim import loop
from ctfix.sim.scenarios import Scenario, make_scenario


@dataclass(frozen=True)
class SimConfig:
    """Simulation settings.

    Attributes
    ----------
    scenario : str
        One of :data:`~ctfix.sim.scenarios.SCENARIOS`.
    duration_s : float
    seed : int
    max_speed_mm_s : float
        Fastest free-motion speed the simulated hand asks for (``random``).
    calibration_error_mm : float
        Length errors of the real robot against the controller's model. With an error,
        the controller is given the tracked tip (``tracked``), as a navigated system
        would, and the error recovery brings a tip that slipped inside back out.
    tracked : bool
        Give the controller the true tip position each tick.
    travel_box_mm : float
        Smallest mesh fixture travel box half extent beyond the tool radius.
    start_fixture : str, optional
        ``forbidden`` with a fixture set: the fixture whose forbidden side the tool
        starts on (default: the first).
    start_depth_mm : float
        ``forbidden``: how far past the margin the tool starts.
    python_loop : bool
        Run the loop in Python, one ``controller.tick`` call per tick, where it would run
        compiled (:mod:`ctfix.sim.loop`); ``tick_us`` then also counts each call's Python.
    """

    scenario: str = "random"
    duration_s: float = 5.0
    seed: int = 0
    max_speed_mm_s: float = 50.0
    calibration_error_mm: float = 0.0
    tracked: bool = True
    travel_box_mm: float = 1.0
    start_fixture: str | None = None
    start_depth_mm: float = 1.0
    python_loop: bool = False


@dataclass
class SimResult:
    """Trajectory arrays (see :meth:`arrays`), metrics and the switch logs.

    With a guarded shaft (``ControlConfig.shaft_length_mm > 0``) ``shaft_end_mm`` (ticks
    x 3, mesh frame) is the far end of the shaft's axis (the near end is ``tip_mm``) and
    ``shaft_clearance_mm`` its clearance beyond shaft radius and margin
    (:func:`~ctfix.runtime.virtual_fixtures.mesh.segment_clearance_mm`): (ticks,) for one mesh, (ticks,
    fixtures) for a set, ``inf`` for keep-in fixtures, which do not hold the shaft.

    A fixture set's simulation (:func:`ctfix.sim.set_run.simulate_set`) also fills
    ``clearance_mm`` (ticks x fixtures: distance beyond margin + tool radius, positive
    is safe), ``fixture_names`` and ``fixture_switches``; its ``signed_distance_mm`` is
    the smallest clearance plus the tool radius, so that ``signed_distance_mm - r`` is
    the distance to the nearest margin in either kind of result. Simulated with a
    registration error, ``clearance_true_mm`` is the clearance beyond the plain margin
    against the structures' true pose: (ticks, fixtures), or (trials, ticks, fixtures).
    """

    t: np.ndarray
    q: np.ndarray
    tip_mm: np.ndarray
    signed_distance_mm: np.ndarray
    mode: np.ndarray
    active_rows: np.ndarray
    tick_us: np.ndarray
    fail_safe: np.ndarray
    lateral_mm: np.ndarray
    metrics: dict
    switches: list
    clearance_mm: np.ndarray | None = None
    fixture_names: list | None = None
    fixture_switches: list | None = None
    shaft_end_mm: np.ndarray | None = None
    shaft_clearance_mm: np.ndarray | None = None
    clearance_true_mm: np.ndarray | None = None

    def arrays(self) -> dict[str, np.ndarray]:
        extra = {}
        if self.clearance_mm is not None:
            extra = {"clearance_mm": self.clearance_mm, "fixture_names": np.array(self.fixture_names, dtype=str)}
        if self.clearance_true_mm is not None:
            extra["clearance_true_mm"] = self.clearance_true_mm
        if self.shaft_end_mm is not None:
            extra.update(shaft_end_mm=self.shaft_end_mm, shaft_clearance_mm=self.shaft_clearance_mm)
        return {
            "t": self.t,
            "q": self.q,
            "tip_mm": self.tip_mm,
            "signed_distance_mm": self.signed_distance_mm,
            "mode": self.mode,
            "active_rows": self.active_rows,
            "tick_us": self.tick_us,
            "fail_safe": self.fail_safe,
            "lateral_mm": self.lateral_mm,
            **extra,
        }


@dataclass
class Trace:
    """What the shared loop records every tick (see :func:`drive`); ``tip_mm`` in the mesh frame."""

    t: np.ndarray
    q: np.ndarray
    tip_mm: np.ndarray
    mode: np.ndarray
    rows: np.ndarray
    tick_us: np.ndarray
    fail: np.ndarray
    lateral: np.ndarray
    shaft_end_mm: np.ndarray
    engaged: np.ndarray  # (ticks, fixtures) bool


@dataclass
class Placement:
    """The simulated robot and where the meshes sit in its workspace.

    The meshes are placed by a translation that puts the scenario's start point at the
    real robot's home tip position.
    """

    model: Robot
    real: Robot
    q0: np.ndarray
    T_robot_from_mesh: np.ndarray
    T_mesh_from_robot: np.ndarray

    @classmethod
    def at_start(
        cls,
        scenario: Scenario,
        config: SimConfig,
        geometry: MarkIGeometry = MarkIGeometry(),
        robot: Robot | None = None,
    ) -> "Placement":
        """The Mark I of ``geometry`` (its real twin perturbed by the calibration error), or
        ``robot`` as both model and real robot, at its home pose.

        Raises
        ------
        ValueError
            A calibration error with a robot other than the Mark I.
        """
        if robot is None:
            model = MarkI(geometry)
            real = MarkI(
                geometry.perturbed(config.calibration_error_mm, config.seed)
                if config.calibration_error_mm
                else geometry
            )
        elif config.calibration_error_mm:
            raise ValueError(f"a calibration error perturbs the Mark I's geometry; {robot.name} has none to perturb")
        else:
            model = real = robot
        q = model.home()
        T_robot_from_mesh = np.eye(4)
        T_robot_from_mesh[:3, 3] = real.tip(q) - scenario.start
        return cls(model, real, q, T_robot_from_mesh, np.linalg.inv(T_robot_from_mesh))

    def to_mesh(self, p_robot: np.ndarray) -> np.ndarray:
        return apply_transform(self.T_mesh_from_robot, p_robot)


def drive(
    controller: FixtureController,
    place: Placement,
    scenario: Scenario,
    config: SimConfig,
    axis: InsertionAxis | None = None,
) -> Trace:
    """The simulation loop: the hand pulls the tip along the scenario, the controller answers.

    A compiled controller on the Mark I runs the whole loop compiled
    (:mod:`ctfix.sim.loop`) unless ``config.python_loop``; any other runs it here, one
    ``controller.tick`` per tick.

    Parameters
    ----------
    controller : FixtureController
    place : Placement
    scenario : Scenario
    config : SimConfig
    axis : InsertionAxis, optional
        Records the tip's lateral error from it.

    Returns
    -------
    Trace
    """
    control = controller.config
    dt = control.dt
    n = int(round(config.duration_s / dt))
    t = np.arange(n) * dt + dt
    if not config.python_loop and axis is None and loop.applies(controller, place):
        log = loop.run(controller, place, scenario, n, config.tracked)
        return Trace(
            t, log.q, log.tip, log.mode.astype(float), log.rows.astype(float), log.tick_ns / 1e3,
            log.fail.astype(float), np.zeros(n), log.shaft_end, log.engaged,
        )  # fmt: skip
    out = {k: np.zeros(n) for k in ("mode", "rows", "tick_us", "fail", "lateral")}
    q_log, tip_log, shaft_log = np.zeros((n, len(place.q0))), np.zeros((n, 3)), np.zeros((n, 3))
    engaged = np.zeros((n, len(controller.fixture_names)), bool)
    shaft_mm = control.shaft_length_mm
    real, q = place.real, place.q0
    seg, seg_start = 0, 0.0
    for i in range(n):
        t_i = i * dt
        while seg < len(scenario.segments) - 1 and t_i >= scenario.segments[seg].t_end:
            seg_start = scenario.segments[seg].t_end
            seg += 1
        segment = scenario.segments[seg]
        tip_true = real.tip(q)
        tip_mesh = place.to_mesh(tip_true)
        pull = segment.target_at(t_i, seg_start) - tip_mesh
        dist = np.linalg.norm(pull)
        speed = segment.speed * min(1.0, dist / 2.0)  # the hand eases off near its goal
        force = np.zeros(6)
        R = place.T_robot_from_mesh[:3, :3]
        force[:3] = (R @ pull) / max(dist, 1e-9) * speed / control.admittance_mm_s_per_n
        if segment.force_n is not None:  # the hand pushes the handle sideways (lever)
            force[:3] += R @ segment.force_n
        if segment.torque_nmm is not None:
            force[3:] = R @ segment.torque_nmm
        res = controller.tick(
            q, controller.desired_from_wrench(force), tip_measured=tip_true if config.tracked else None
        )
        q = np.clip(q + res.dq, real.q_min, real.q_max)
        tip_true = real.tip(q)
        out["mode"][i] = 1 if res.mode == FIXTURE else 0
        out["rows"][i] = res.rows
        out["tick_us"][i] = res.elapsed_s * 1e6
        out["fail"][i] = res.fail_safe
        if res.engaged is not None:
            engaged[i] = res.engaged
        if axis is not None:
            out["lateral"][i] = np.linalg.norm(axis.lateral_error(tip_true))
        q_log[i], tip_log[i] = q, place.to_mesh(tip_true)
        shaft_log[i] = place.to_mesh(tip_true - shaft_mm * real.tool_axis(q)) if shaft_mm > 0.0 else tip_log[i]
    return Trace(
        t, q_log, tip_log, out["mode"], out["rows"], out["tick_us"], out["fail"], out["lateral"], shaft_log, engaged
    )


def shaft_clearances(trace: Trace, trees, signs, offsets_mm) -> np.ndarray:
    """(ticks, fixtures) clearance of the recorded shaft from each keep-out fixture (inf for keep-in)."""
    out = np.full((len(trace.t), len(trees)), np.inf)
    for k, (tree, sign, offset) in enumerate(zip(trees, signs, offsets_mm)):
        if sign > 0:
            for i in range(len(trace.t)):
                out[i, k] = segment_clearance_mm(tree, trace.tip_mm[i], trace.shaft_end_mm[i], offset)
    return out


def shaft_metrics(shaft_clearance: np.ndarray, tip_clearance: np.ndarray, control: ControlConfig) -> dict:
    """The shaft's smallest clearance and how often it, not the burr, was nearest (both per tick minima)."""
    shaft, tip = shaft_clearance.reshape(len(shaft_clearance), -1).min(axis=1), tip_clearance
    return {
        "length_mm": control.shaft_length_mm,
        "radius_mm": control.shaft_radius_mm,
        "min_clearance_mm": float(shaft.min()),
        "ticks_shaft_nearest": int((shaft < tip).sum()),
        "ticks_within_1mm": int((shaft <= 1.0).sum()),
    }


def tick_metrics(trace: Trace) -> dict:
    """Tick time statistics, us."""
    return {
        "median": float(np.median(trace.tick_us)),
        "p99": float(np.percentile(trace.tick_us, 99)),
        "max": float(trace.tick_us.max()),
    }


def motion_metrics(trace: Trace, controller: FixtureController, config: SimConfig) -> dict:
    """Deadline misses, stops, switching, rows and path length: what every simulation reports."""
    control = controller.config
    return {
        "deadline_misses": int((trace.tick_us > control.dt * 1e6).sum()),
        "fail_safe_stops": int(trace.fail.sum()),
        "mode_switches": len(controller.switches),
        "fixture_fraction": float(trace.mode.mean()),
        "max_active_rows": int(trace.rows.max()),
        "path_length_mm": float(np.linalg.norm(np.diff(trace.tip_mm, axis=0), axis=1).sum()),
        "config": asdict(config),
        "control": asdict(control),
    }


def simulate(
    tree: CovarianceTree,
    config: SimConfig = SimConfig(),
    control: ControlConfig = ControlConfig(),
    geometry: MarkIGeometry = MarkIGeometry(),
    scenario: Scenario | None = None,
    T_true_from_registered: np.ndarray | None = None,
    robot: Robot | None = None,
) -> SimResult:
    """Simulate ``config.scenario`` (or the given ``scenario``) against the mesh of ``tree``.

    The robot is the Mark I of ``geometry``, or ``robot`` (model and real robot alike).

    With ``T_true_from_registered`` (the registration's error: the true mesh pose from
    the registered one), the fixture guards the registered mesh while the phantom sits at
    its true pose, and ``penetration_true_mm`` measures the tip against the truth: what
    the registered fixture really protects.

    The mesh is placed in the robot's workspace by a translation that puts the
    scenario's start point at the robot's home tip position; ``tip_mm`` is reported back
    in the mesh file's own coordinates.

    Returns
    -------
    SimResult
    """
    rng = np.random.default_rng(config.seed)
    if scenario is None:
        scenario = make_scenario(
            config.scenario, tree, config.duration_s, rng, config.max_speed_mm_s, control.tool, config.start_depth_mm
        )
    place = Placement.at_start(scenario, config, geometry, robot)
    model, q = place.model, place.q0
    home_tip = place.real.tip(q)
    fixtures: list = [MeshFixture(tree, place.T_mesh_from_robot, config.travel_box_mm)]
    axis = None
    if scenario.name == "insertion":
        axis = InsertionAxis(model.tip(q), model.tool_axis(q))
        fixtures.append(axis)
    elif scenario.name == "plane":
        fixtures.append(
            Plane(
                home_tip - np.array([0.0, 0.0, 5.0]),
                [0.0, 0.0, 1.0],
                lock_orientation=True,
                engage_mm=config.travel_box_mm,
            )
        )
    controller = make_controller(model, fixtures, control)
    n = int(round(config.duration_s / control.dt))
    E = np.eye(4) if T_true_from_registered is None else np.asarray(T_true_from_registered, float)
    trace = drive(controller, place, scenario, config, axis)
    sd = tree.closest_points(trace.tip_mm)["signed_distance"]
    sd_true = np.zeros(n)
    if T_true_from_registered is not None:
        sd_true = tree.closest_points(apply_transform(E, trace.tip_mm))["signed_distance"]
    r = control.tool_radius_mm
    shaft = None
    if control.shaft_length_mm > 0.0:
        shaft = shaft_clearances(trace, [tree], [1.0], [control.shaft_radius_mm])[:, 0]
    penetration = np.maximum(r - sd, 0.0)
    penetration_true = np.maximum(r - sd_true, 0.0)
    motion = motion_metrics(trace, controller, config)
    metrics = {
        "scenario": scenario.name,
        "ticks": n,
        "rate_hz": control.rate_hz,
        "solver": control.solver,
        **({} if robot is None else {"robot": robot.name, "joints": robot.n_joints}),
        "tool_radius_mm": r,
        "faces": tree.topology.n_faces,
        "tick_us": tick_metrics(trace),
        **(
            {}
            if T_true_from_registered is None
            else {
                "penetration_true_mm": {"max": float(penetration_true.max()), "mean": float(penetration_true.mean())},
                "registration_error_mm_at_tip": float(
                    np.linalg.norm((E[:3, :3] - np.eye(3)) @ trace.tip_mm.mean(axis=0) + E[:3, 3])
                ),
            }
        ),
        "penetration_mm": {
            "max": float(penetration.max()),
            "mean": float(penetration.mean()),
            "ticks_penetrating": int((penetration > 0).sum()),
        },
        "min_signed_distance_mm": float(sd.min()),
        **({} if shaft is None else {"shaft": shaft_metrics(shaft, sd - r, control)}),
        **motion,
    }
    if axis is not None:
        metrics["lateral_deviation_mm"] = float(trace.lateral.max())
    return SimResult(
        trace.t,
        trace.q,
        trace.tip_mm,
        sd,
        trace.mode.astype(np.int8),
        trace.rows.astype(np.int32),
        trace.tick_us,
        trace.fail.astype(bool),
        trace.lateral,
        metrics,
        [asdict(s) for s in controller.switches],
        shaft_end_mm=None if shaft is None else trace.shaft_end_mm,
        shaft_clearance_mm=shaft,
    )


__all__ = ["SimConfig", "SimResult", "simulate"]


def write_outputs(result: SimResult, mesh, outdir, manifest=None) -> None:
    """Write ``trajectory.npz``, ``metrics.json`` and the plots into ``outdir`` atomically.

    Parameters
    ----------
    result : SimResult
    mesh : Mesh or sequence of Mesh
        Drawn under the tip's path: the mesh, or a fixture set's meshes
        (:attr:`ctfix.runtime.virtual_fixtures.set.FixtureSet.meshes`).
    outdir : path
    manifest : ctfix.manifest.Manifest, optional
        Written as ``manifest.json`` with the rest.
    """
    import json
    from pathlib import Path

    from ctfix.atomic import atomic_file, staged_dir
    from ctfix.manifest import jsonable
    from ctfix.sim.plots import write_plots

    with staged_dir(outdir) as tmp:
        tmp = Path(tmp)
        with atomic_file(tmp / "trajectory.npz") as f:
            with open(f, "wb") as fh:
                np.savez_compressed(fh, **result.arrays())
        with atomic_file(tmp / "metrics.json") as f:
            logs = {"switches": result.switches}
            if result.fixture_switches is not None:
                logs["fixture_switches"] = result.fixture_switches
            f.write_text(json.dumps(jsonable({**result.metrics, **logs}), indent=2) + "\n")
        write_plots(result, mesh, tmp, deadline_us=1e6 / result.metrics["rate_hz"])
        if manifest is not None:
            manifest.write(tmp / "manifest.json")
