"""Simulate a fixture set: the controller keeps every structure of the set at once."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np

from ctfix.mesh import apply_transform
from ctfix.runtime.control import ControlConfig
from ctfix.runtime.robot.base import Robot
from ctfix.runtime.robot.markI import MarkIGeometry
from ctfix.runtime.tick import make_controller
from ctfix.sim.run import (
    Placement,
    SimConfig,
    SimResult,
    drive,
    motion_metrics,
    shaft_clearances,
    shaft_metrics,
    tick_metrics,
)
from ctfix.sim.scenarios import Scenario, make_set_scenario

NEAR_MARGIN_MM = 1.0


def simulate_set(
    fixture_set,
    config: SimConfig = SimConfig(),
    control: ControlConfig = ControlConfig(),
    geometry: MarkIGeometry = MarkIGeometry(),
    scenario: Scenario | None = None,
    true_poses=None,
    robot: Robot | None = None,
) -> SimResult:
    """Simulate the ``random`` scenario (or the given ``scenario``) against a fixture set.

    The tip starts where every fixture is satisfied (:func:`~ctfix.sim.scenarios.set_start`)
    and the simulated hand pushes at up to ``config.max_speed_mm_s`` toward each
    keep-out margin and out through each keep-in wall in turn. The structures are placed
    in the robot's workspace as :func:`~ctfix.sim.run.simulate` places a mesh (the robot's
    home tip at the start); ``tip_mm`` and every distance are in the structures' frame.

    Parameters
    ----------
    fixture_set : ctfix.runtime.virtual_fixtures.set.FixtureSet
    config : SimConfig
        ``scenario`` must be ``"random"`` unless ``scenario`` is given.
    control : ControlConfig
        Its ``tool_radius_mm`` must be 0 (the default) or the set's burr radius: the
        set's ``[tool]`` table sets it.
    geometry : MarkIGeometry
    scenario : Scenario, optional
        In the structures' frame.
    true_poses : sequence of numpy.ndarray, optional
        One 4x4 ``T_registered_from_true`` per trial: where the structures really are
        (a point ``x`` of a structure mesh sits at ``T x`` in the registered frame the
        fixtures guard). The controller never sees it; the tip's path is measured
        against each.
    robot : Robot, optional
        The robot instead of the Mark I of ``geometry`` (model and real robot alike).

    Returns
    -------
    SimResult
        With ``clearance_mm`` (ticks x fixtures), ``fixture_names`` and
        ``fixture_switches``; ``metrics["fixtures"]`` holds, per fixture, its minimum
        clearance, ticks engaged, ticks within 1 mm of its margin and, with a slow zone,
        the largest tip speed inside it and that speed over the zone's cap. With
        ``true_poses``: ``clearance_true_mm`` (beyond the plain margin, against the true
        pose: ticks x fixtures for one trial, trials x ticks x fixtures for more), per
        fixture ``min_clearance_true_mm`` (over every trial) and, for several trials,
        ``trials_below_zero`` and ``min_clearance_true_mm_per_trial``. With a
        ``[registration]``, ``metrics["registration"]`` (its k, method, whether the
        fallback was used, and per structure the least, largest and mean inflation).

    Raises
    ------
    ValueError
        Another scenario name, a conflicting tool radius, or no start clears every fixture.
    InputError
        A given scenario's start has no way out (:meth:`FixtureSet.check_start`).
    """
    burr = fixture_set.tool.burr_radius_mm
    if control.tool_radius_mm not in (0.0, burr):
        raise ValueError(
            f"tool radius {control.tool_radius_mm} mm differs from the fixture set's burr radius {burr} mm; "
            "the set's [tool] table sets it"
        )
    control = fixture_set.control_config(control)
    rng = np.random.default_rng(config.seed)
    if scenario is None:
        if config.scenario not in ("random", "forbidden", "lever"):
            raise ValueError(f"a fixture set runs the random, lever or forbidden scenario, not {config.scenario!r}")
        forbidden = None
        if config.scenario == "forbidden":
            name = config.start_fixture or fixture_set.names[0]
            if name not in fixture_set.names:
                raise ValueError(f"start fixture {name!r} is not in the set ({', '.join(fixture_set.names)})")
            forbidden = (fixture_set.names.index(name), config.start_depth_mm)
        scenario = make_set_scenario(
            fixture_set,
            config.duration_s,
            rng,
            config.max_speed_mm_s,
            tool=control.tool,
            forbidden=forbidden,
            lever=config.scenario == "lever",
        )
    fixture_set.check_start(scenario.start)
    place = Placement.at_start(scenario, config, geometry, robot)
    controller = make_controller(
        place.model, [fixture_set.mesh_fixtures(place.T_mesh_from_robot, config.travel_box_mm)], control
    )
    n = int(round(config.duration_s / control.dt))
    trace = drive(controller, place, scenario, config)
    clearance, engaged = fixture_set.clearances_mm(trace.tip_mm).reshape(n, len(fixture_set)), trace.engaged
    start_tip = place.to_mesh(place.real.tip(place.q0))
    speed = np.linalg.norm(np.diff(np.vstack([start_tip, trace.tip_mm]), axis=0), axis=1) / control.dt
    # The controller caps a tick's speed by the clearance it sees at the tick's start.
    before = np.vstack([fixture_set.clearances_mm(start_tip), clearance[:-1]])
    nearest = clearance.min(axis=1)
    penetration = np.maximum(-nearest, 0.0)
    true = None
    if true_poses is not None:
        true = np.stack(
            [fixture_set.clearances_mm(apply_transform(np.linalg.inv(E), trace.tip_mm), False) for E in true_poses]
        )
    shaft = None
    if control.shaft_length_mm > 0.0:
        margins = np.array([f.margin_mm for f in fixture_set.fixtures])
        shaft = shaft_clearances(trace, fixture_set.trees, fixture_set.signs, margins + control.shaft_radius_mm)
    metrics = {
        "scenario": scenario.name,
        "ticks": n,
        "rate_hz": control.rate_hz,
        "solver": control.solver,
        **({} if robot is None else {"robot": robot.name, "joints": robot.n_joints}),
        "tool_radius_mm": control.tool_radius_mm,
        "fixture_set": str(fixture_set.path),
        "faces": int(sum(t.topology.n_faces for t in fixture_set.trees)),
        "tick_us": tick_metrics(trace),
        "min_clearance_mm": float(nearest.min()),
        "ticks_near_a_margin": int((nearest <= NEAR_MARGIN_MM).sum()),
        "start_tip_mm": start_tip.tolist(),
        # Ticks that began on a fixture's forbidden side and were answered as free motion
        # (0 by the side rule: docs/method.md).
        "free_on_forbidden_side_ticks": int(
            ((before.min(axis=1) < -1e-6) & (trace.mode == 0) & ~trace.fail.astype(bool)).sum()
        ),
        "penetration_mm": {
            "max": float(penetration.max()),
            "mean": float(penetration.mean()),
            "ticks_penetrating": int((penetration > 0).sum()),
        },
        "fixtures": [
            {
                **_fixture_metrics(spec, tree, clearance[:, k], before[:, k], engaged[:, k], speed, control),
                **({} if true is None else _true_metrics(true[:, :, k])),
            }
            for k, (spec, tree) in enumerate(zip(fixture_set.fixtures, fixture_set.trees))
        ],
        **({} if fixture_set.registration is None else {"registration": fixture_set.registration_summary()}),
        **({} if shaft is None else {"shaft": shaft_metrics(shaft, nearest, control)}),
        **motion_metrics(trace, controller, config),
    }
    return SimResult(
        trace.t,
        trace.q,
        trace.tip_mm,
        nearest + control.tool_radius_mm,
        trace.mode.astype(np.int8),
        trace.rows.astype(np.int32),
        trace.tick_us,
        trace.fail.astype(bool),
        trace.lateral,
        metrics,
        [asdict(s) for s in controller.switches],
        clearance,
        fixture_set.names,
        [asdict(s) for s in controller.fixture_switches],
        None if shaft is None else trace.shaft_end_mm,
        shaft,
        None if true is None else (true[0] if len(true) == 1 else true),
    )


def _true_metrics(true: np.ndarray) -> dict:
    """One fixture's clearance against the true pose, (trials, ticks)."""
    worst = true.min(axis=1)
    out = {"min_clearance_true_mm": float(worst.min())}
    if len(true) > 1:
        out.update(trials_below_zero=int((worst < 0.0).sum()), min_clearance_true_mm_per_trial=worst.tolist())
    return out


def _fixture_metrics(spec, tree, clearance, before, engaged, speed, control: ControlConfig) -> dict:
    out = {
        "name": spec.name,
        "role": spec.role,
        "margin_mm": spec.margin_mm,
        "faces": tree.topology.n_faces,
        "min_clearance_mm": float(clearance.min()),
        "ticks_engaged": int(engaged.sum()),
        "ticks_near_margin": int((clearance <= NEAR_MARGIN_MM).sum()),
    }
    if spec.slow_zone_mm > 0:
        inside = before < spec.slow_zone_mm
        ramp = np.clip(before, 0.0, None) / spec.slow_zone_mm
        cap = spec.slow_speed_mm_s + (control.v_max_mm_s - spec.slow_speed_mm_s) * ramp
        out.update(
            slow_zone_mm=spec.slow_zone_mm,
            slow_speed_mm_s=spec.slow_speed_mm_s,
            slow_zone_ticks=int(inside.sum()),
            slow_zone_max_speed_mm_s=float(speed[inside].max()) if inside.any() else None,
            slow_zone_max_speed_over_cap=float((speed / cap)[inside].max()) if inside.any() else None,
        )
    return out


__all__ = ["simulate_set", "NEAR_MARGIN_MM"]
