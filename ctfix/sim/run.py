"""Run a scenario: the controller drives a simulated Mark I against the fixtures."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ctfix.control import FIXTURE, ControlConfig, FixtureController
from ctfix.covtree import CovarianceTree
from ctfix.fixtures import InsertionAxis, MeshFixture, Plane
from ctfix.robot.markI import MarkI, MarkIGeometry
from ctfix.sim.scenarios import Scenario, make_scenario


@dataclass(frozen=True)
class SimConfig:
    """Simulation settings.

    Attributes
    ----------
    scenario : str
        One of ``approach, slide, corner, insertion, plane, random``.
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
    """

    scenario: str = "random"
    duration_s: float = 5.0
    seed: int = 0
    max_speed_mm_s: float = 50.0
    calibration_error_mm: float = 0.0
    tracked: bool = True
    travel_box_mm: float = 1.0


@dataclass
class SimResult:
    """Trajectory arrays (see :meth:`arrays`), metrics and the switch log."""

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

    def arrays(self) -> dict[str, np.ndarray]:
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
        }


def simulate(
    tree: CovarianceTree,
    config: SimConfig = SimConfig(),
    control: ControlConfig = ControlConfig(),
    geometry: MarkIGeometry = MarkIGeometry(),
    scenario: Scenario | None = None,
    T_true_from_registered: np.ndarray | None = None,
) -> SimResult:
    """Simulate ``config.scenario`` (or the given ``scenario``) against the mesh of ``tree``.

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
        scenario = make_scenario(config.scenario, tree, config.duration_s, rng, config.max_speed_mm_s)
    model = MarkI(geometry)
    real = MarkI(
        geometry.perturbed(config.calibration_error_mm, config.seed) if config.calibration_error_mm else geometry
    )
    q = model.home()
    home_tip = real.tip(q)
    T_robot_from_mesh = np.eye(4)
    T_robot_from_mesh[:3, 3] = home_tip - scenario.start
    T_mesh_from_robot = np.linalg.inv(T_robot_from_mesh)
    fixtures: list = [MeshFixture(tree, T_mesh_from_robot, config.travel_box_mm)]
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
    controller = FixtureController(model, fixtures, control)
    dt = control.dt
    n = int(round(config.duration_s / dt))
    out = {k: np.zeros(n) for k in ("t", "sd", "sd_true", "mode", "rows", "tick_us", "fail", "lateral")}
    E = np.eye(4) if T_true_from_registered is None else np.asarray(T_true_from_registered, float)
    q_log, tip_log = np.zeros((n, 5)), np.zeros((n, 3))
    seg, seg_start = 0, 0.0
    r = control.tool_radius_mm
    for i in range(n):
        t = i * dt
        while seg < len(scenario.segments) - 1 and t >= scenario.segments[seg].t_end:
            seg_start = scenario.segments[seg].t_end
            seg += 1
        segment = scenario.segments[seg]
        tip_true = real.tip(q)
        tip_mesh = T_mesh_from_robot[:3, :3] @ tip_true + T_mesh_from_robot[:3, 3]
        pull = segment.target_at(t, seg_start) - tip_mesh
        dist = np.linalg.norm(pull)
        speed = segment.speed * min(1.0, dist / 2.0)  # the hand eases off near its goal
        force = np.zeros(6)
        force[:3] = (T_robot_from_mesh[:3, :3] @ pull) / max(dist, 1e-9) * speed / control.admittance_mm_s_per_n
        res = controller.tick(
            q, controller.desired_from_wrench(force), tip_measured=tip_true if config.tracked else None
        )
        q = np.clip(q + res.dq, real.q_min, real.q_max)
        tip_true = real.tip(q)
        tip_mesh = T_mesh_from_robot[:3, :3] @ tip_true + T_mesh_from_robot[:3, 3]
        out["t"][i] = t + dt
        out["sd"][i] = tree.closest_point(tip_mesh).signed_distance
        if T_true_from_registered is not None:
            out["sd_true"][i] = tree.closest_point(E[:3, :3] @ tip_mesh + E[:3, 3]).signed_distance
        out["mode"][i] = 1 if res.mode == FIXTURE else 0
        out["rows"][i] = res.rows
        out["tick_us"][i] = res.elapsed_s * 1e6
        out["fail"][i] = res.fail_safe
        if axis is not None:
            out["lateral"][i] = np.linalg.norm(axis.lateral_error(tip_true))
        q_log[i], tip_log[i] = q, tip_mesh
    penetration = np.maximum(r - out["sd"], 0.0)
    penetration_true = np.maximum(r - out["sd_true"], 0.0)
    metrics = {
        "scenario": scenario.name,
        "ticks": n,
        "rate_hz": control.rate_hz,
        "solver": control.solver,
        "tool_radius_mm": r,
        "faces": tree.topology.n_faces,
        "tick_us": {
            "median": float(np.median(out["tick_us"])),
            "p99": float(np.percentile(out["tick_us"], 99)),
            "max": float(out["tick_us"].max()),
        },
        **(
            {}
            if T_true_from_registered is None
            else {
                "penetration_true_mm": {"max": float(penetration_true.max()), "mean": float(penetration_true.mean())},
                "registration_error_mm_at_tip": float(
                    np.linalg.norm((E[:3, :3] - np.eye(3)) @ tip_log.mean(axis=0) + E[:3, 3])
                ),
            }
        ),
        "penetration_mm": {
            "max": float(penetration.max()),
            "mean": float(penetration.mean()),
            "ticks_penetrating": int((penetration > 0).sum()),
        },
        "min_signed_distance_mm": float(out["sd"].min()),
        "deadline_misses": int((out["tick_us"] > dt * 1e6).sum()),
        "fail_safe_stops": int(out["fail"].sum()),
        "mode_switches": len(controller.switches),
        "fixture_fraction": float(out["mode"].mean()),
        "max_active_rows": int(out["rows"].max()),
        "path_length_mm": float(np.linalg.norm(np.diff(tip_log, axis=0), axis=1).sum()),
        "config": asdict(config),
        "control": asdict(control),
    }
    if axis is not None:
        metrics["lateral_deviation_mm"] = float(out["lateral"].max())
    return SimResult(
        out["t"],
        q_log,
        tip_log,
        out["sd"],
        out["mode"].astype(np.int8),
        out["rows"].astype(np.int32),
        out["tick_us"],
        out["fail"].astype(bool),
        out["lateral"],
        metrics,
        [asdict(s) for s in controller.switches],
    )


__all__ = ["SimConfig", "SimResult", "simulate"]


def write_outputs(result: SimResult, mesh, outdir) -> None:
    """Write ``trajectory.npz``, ``metrics.json`` and the plots into ``outdir`` atomically."""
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
            f.write_text(json.dumps(jsonable({**result.metrics, "switches": result.switches}), indent=2) + "\n")
        write_plots(result, mesh, tmp, deadline_us=1e6 / result.metrics["rate_hz"])
