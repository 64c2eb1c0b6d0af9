"""The compiled tick against the Python reference controller: the same dq to 1e-9.

Both controllers solve with :mod:`ctfix.runtime.qp` (the reference through ``solver="numba"``),
each over its own fixture objects, in lockstep along the same trajectory: every
scenario, fixture kind (keep-out, keep-in, slow zones, margins), tool (tip, burr, shaft),
rate and the side, start and jump rules the suite covers. The QP itself is checked
against DAQP and the KKT conditions in tests/test_qp.py.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from test_fixture_set import build_scene

from ctfix.covtree import CovarianceTree
from ctfix.mesh import Mesh
from ctfix.runtime.control import ControlConfig, FixtureController
from ctfix.runtime.robot import MarkI
from ctfix.runtime.robot.markI import MarkIGeometry
from ctfix.runtime.tick import CompiledController, make_controller
from ctfix.runtime.virtual_fixtures.mesh import MeshFixture, MeshFixtures
from ctfix.sim.run import Placement, SimConfig
from ctfix.sim.scenarios import make_scenario, make_set_scenario

AGREE = 1e-9


@pytest.fixture(scope="module")
def scene_set(tmp_path_factory):
    return build_scene(tmp_path_factory.mktemp("compiled_scene"))[0]


@pytest.fixture(scope="module")
def ball_tree():
    m = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    return CovarianceTree.build(Mesh(np.asarray(m.vertices, float), np.asarray(m.faces)))


def hand_force(scenario, place, control, q, i):
    """The simulated hand's wrench at tick ``i`` (as ctfix.sim.run.drive pulls)."""
    t = i * control.dt
    seg, start = 0, 0.0
    while seg < len(scenario.segments) - 1 and t >= scenario.segments[seg].t_end:
        start = scenario.segments[seg].t_end
        seg += 1
    s = scenario.segments[seg]
    pull = s.target_at(t, start) - place.to_mesh(place.real.tip(q))
    dist = np.linalg.norm(pull)
    R = place.T_robot_from_mesh[:3, :3]
    force = np.zeros(6)
    force[:3] = (R @ pull) / max(dist, 1e-9) * s.speed * min(1.0, dist / 2.0) / control.admittance_mm_s_per_n
    if s.force_n is not None:
        force[:3] += R @ s.force_n
    if s.torque_nmm is not None:
        force[3:] = R @ s.torque_nmm
    return force


def lockstep(make_fixtures, scenario, control, ticks, jumps=(), calibration_error_mm=0.0, robot=None):
    """Drive the reference and the compiled controller side by side; the largest dq difference."""
    config = SimConfig(calibration_error_mm=calibration_error_mm)
    place = Placement.at_start(scenario, config, MarkIGeometry(), robot)
    ref = FixtureController(place.model, [make_fixtures(place.T_mesh_from_robot)], replace(control, solver="numba"))
    fast = CompiledController(place.model, [make_fixtures(place.T_mesh_from_robot)], control)
    q, worst, seen = place.q0.copy(), 0.0, set()
    for i in range(ticks):
        if i in jumps:
            q = q + np.array([3.0, -2.0, 1.0, 0.0, 0.0])[: len(q)]
        dx = ref.desired_from_wrench(hand_force(scenario, place, control, q, i))
        tip = place.real.tip(q) if calibration_error_mm else None
        a, b = ref.tick(q, dx, tip), fast.tick(q, dx, tip)
        assert (a.fail_safe, a.mode, a.recovering) == (b.fail_safe, b.mode, b.recovering), (i, a.status, b.status)
        assert a.status == b.status or not a.fail_safe, (i, a.status, b.status)
        assert np.abs(a.dq - b.dq).max() <= AGREE, (i, np.abs(a.dq - b.dq).max(), a.rows, b.rows)
        np.testing.assert_allclose(a.clearances_mm, b.clearances_mm, rtol=0, atol=1e-12)
        assert a.speed_cap_mm_s == b.speed_cap_mm_s and a.nearest_fixture == b.nearest_fixture
        if not a.fail_safe:
            assert b.manipulability == pytest.approx(a.manipulability, rel=1e-12)
        worst = max(worst, float(np.abs(a.dq - b.dq).max()))
        seen.add("stop" if a.fail_safe else "recovering" if a.recovering else a.mode)
        q = np.clip(q + a.dq, place.real.q_min, place.real.q_max)
    assert [(s.tick, s.to_mode) for s in ref.switches] == [(s.tick, s.to_mode) for s in fast.switches]
    assert [(s.tick, s.name, s.to_mode) for s in ref.fixture_switches] == [
        (s.tick, s.name, s.to_mode) for s in fast.fixture_switches
    ]
    return worst, seen


@pytest.mark.parametrize(
    "scenario, shaft, rate_hz",
    [("random", False, 1000.0), ("random", True, 1000.0), ("forbidden", False, 1000.0), ("random", True, 50.0)],
)
def test_a_fixture_set_ticks_the_same(scene_set, scenario, shaft, rate_hz):
    fs = scene_set
    control = fs.control_config(ControlConfig(rate_hz=rate_hz))
    if not shaft:
        control = replace(control, shaft_length_mm=0.0, shaft_radius_mm=0.0)
    rng = np.random.default_rng(4)
    forbidden = (1, 0.8) if scenario == "forbidden" else None
    sc = make_set_scenario(fs, 2.0, rng, tool=control.tool, forbidden=forbidden)
    ticks = int(round(1.5 * rate_hz))
    worst, seen = lockstep(lambda T: fs.mesh_fixtures(T), sc, control, ticks)
    assert "fixture" in seen and worst <= AGREE
    if scenario == "forbidden":
        assert "recovering" in seen


@pytest.mark.parametrize("name", ["approach", "slide", "corner", "random", "lever", "forbidden"])
def test_a_single_mesh_ticks_the_same(ball_tree, name):
    shaft = name in ("lever", "random")
    control = ControlConfig(tool_radius_mm=1.0, shaft_length_mm=40.0 if shaft else 0.0, shaft_radius_mm=1.5)
    sc = make_scenario(name, ball_tree, 1.0, np.random.default_rng(2), tool=control.tool, start_depth_mm=3.0)
    worst, seen = lockstep(lambda T: MeshFixture(ball_tree, T), sc, control, 800)
    assert worst <= AGREE
    if name == "forbidden":
        assert seen == {"stop"}  # 3 mm past the margin: deeper than a recovery push may cover


def test_jumps_and_a_tracked_tip_tick_the_same(scene_set):
    fs = scene_set
    control = fs.control_config(ControlConfig())
    sc = make_set_scenario(fs, 2.0, np.random.default_rng(9), tool=control.tool)
    _, seen = lockstep(lambda T: fs.mesh_fixtures(T), sc, control, 600, jumps=(100, 350), calibration_error_mm=0.5)
    assert "stop" in seen


@settings(max_examples=40, deadline=None)
@given(
    offset=st.tuples(*[st.floats(-14.0, 14.0)] * 3),
    q_off=st.tuples(*[st.floats(-20.0, 20.0)] * 3, st.floats(-0.4, 0.4), st.floats(-0.4, 0.4)),
    wrench=st.tuples(*[st.floats(-30.0, 30.0)] * 3, *[st.floats(-300.0, 300.0)] * 3),
    roles=st.sampled_from(["keep_out", "keep_in"]),
    margin=st.floats(0.0, 2.0),
    shaft=st.booleans(),
)
def test_random_states_tick_the_same(ball_tree, offset, q_off, wrench, roles, margin, shaft):
    """One tick from a random pose, push, placement, role and margin: the same command."""
    robot = MarkI()
    q = robot.home() + np.array(q_off)
    T = np.eye(4)
    T[:3, 3] = np.array(offset) - robot.tip(robot.home())
    control = ControlConfig(tool_radius_mm=0.5, shaft_length_mm=30.0 if shaft else 0.0, shaft_radius_mm=0.8)
    make = lambda: MeshFixtures([ball_tree], T, [roles], [margin], [1.0], [5.0], ["ball"])  # noqa: E731
    ref = FixtureController(robot, [make()], replace(control, solver="numba"))
    fast = make_controller(robot, [make()], control)
    assert isinstance(fast, CompiledController)
    dx = ref.desired_from_wrench(np.array(wrench))
    a, b = ref.tick(q, dx), fast.tick(q, dx)
    assert (a.fail_safe, a.mode, a.recovering, a.rows) == (b.fail_safe, b.mode, b.recovering, b.rows)
    assert np.abs(a.dq - b.dq).max() <= AGREE


def test_other_fixture_kinds_use_the_reference(ball_tree):
    from ctfix.runtime.virtual_fixtures.plane import Plane

    robot = MarkI()
    plane = Plane(robot.tip(robot.home()) - [0.0, 0.0, 5.0], [0.0, 0.0, 1.0])
    assert type(make_controller(robot, [plane], ControlConfig())) is FixtureController
    assert type(make_controller(robot, [MeshFixture(ball_tree, np.eye(4))], ControlConfig(solver="daqp"))) is (
        FixtureController
    )


@pytest.mark.parametrize("name, scenario", [("panda", "random"), ("panda", "lever"), ("ur5", "random")])
def test_an_arm_ticks_the_same(ball_tree, name, scenario):
    """URDF arms (Pinocchio kinematics passed in per tick): the compiled tick's dq is the
    reference's, posture term and joint-limit slow zone included."""
    from ctfix.runtime.robot.examples import make_robot

    robot = make_robot(name)
    control = ControlConfig(tool_radius_mm=1.0, shaft_length_mm=40.0, shaft_radius_mm=1.5)
    sc = make_scenario(scenario, ball_tree, 2.0, np.random.default_rng(2), tool=control.tool)
    assert isinstance(make_controller(robot, [MeshFixture(ball_tree, np.eye(4))], control), CompiledController)
    worst, seen = lockstep(lambda T: MeshFixture(ball_tree, T), sc, control, 2000, robot=robot)
    assert worst <= AGREE and "fixture" in seen


@pytest.mark.parametrize("compiled", [True, False])
def test_tick_into_writes_what_tick_returns_into_the_same_arrays(scene_set, compiled):
    """serve's request path (tick_into): every field of tick()'s result, stops included,
    written into one result buffer whose arrays are never replaced."""
    fs = scene_set
    control = fs.control_config(ControlConfig())
    sc = make_set_scenario(fs, 2.0, np.random.default_rng(5), tool=control.tool)
    place = Placement.at_start(sc, SimConfig(), MarkIGeometry())
    kind = CompiledController if compiled else FixtureController
    cfg = control if compiled else replace(control, solver="numba")
    a, b = (kind(place.model, [fs.mesh_fixtures(place.T_mesh_from_robot)], cfg) for _ in range(2))
    out = b.result_buffer()
    arrays = [id(x) for x in (out.dq, out.clearances_mm, out.engaged, out.shaft_clearances_mm)]
    q, seen = place.q0.copy(), set()
    for i in range(700):
        if i in (150, 420):
            q = q + np.array([3.0, -2.0, 1.0, 0.0, 0.0])  # a jump: a stop
        dx = a.desired_from_wrench(hand_force(sc, place, control, q, i))
        ra, rb = a.tick(q, dx), b.tick_into(q, dx, out)
        assert rb is out
        for name in ("mode", "rows", "status", "fail_safe", "recovering", "clearance_mm", "nearest_fixture"):
            assert getattr(ra, name) == getattr(rb, name), (i, name)
        assert ra.speed_cap_mm_s == rb.speed_cap_mm_s
        np.testing.assert_array_equal(ra.dq, rb.dq)
        np.testing.assert_array_equal(ra.clearances_mm, rb.clearances_mm)
        np.testing.assert_array_equal(ra.engaged, rb.engaged)
        if ra.shaft_clearances_mm is None:
            assert np.isinf(rb.shaft_clearances_mm).all()
        else:
            np.testing.assert_array_equal(ra.shaft_clearances_mm, rb.shaft_clearances_mm)
        assert ra.manipulability == rb.manipulability or (np.isnan(ra.manipulability) and np.isnan(rb.manipulability))
        seen.add("stop" if ra.fail_safe else ra.mode)
        q = np.clip(q + ra.dq, place.real.q_min, place.real.q_max)
    assert seen >= {"stop", "fixture"}
    assert arrays == [id(x) for x in (out.dq, out.clearances_mm, out.engaged, out.shaft_clearances_mm)]
    assert a.switches == b.switches and a.fixture_switches == b.fixture_switches


def test_a_bounded_switch_log_keeps_the_newest_switches(scene_set):
    """serve's controllers (switch_log): the newest entries of both logs, as the unbounded log ends."""
    fs = scene_set
    control = fs.control_config(ControlConfig())
    sc = make_set_scenario(fs, 2.0, np.random.default_rng(9), tool=control.tool)
    place = Placement.at_start(sc, SimConfig(), MarkIGeometry())
    full, bounded = (
        make_controller(place.model, [fs.mesh_fixtures(place.T_mesh_from_robot)], control, log) for log in (None, 2)
    )
    q = place.q0.copy()
    for i in range(1500):
        dx = full.desired_from_wrench(hand_force(sc, place, control, q, i))
        res = full.tick(q, dx)
        bounded.tick(q, dx)
        q = np.clip(q + res.dq, place.real.q_min, place.real.q_max)
    assert len(full.switches) > 2 and len(full.fixture_switches) > 2
    assert list(bounded.switches) == full.switches[-2:]
    assert list(bounded.fixture_switches) == full.fixture_switches[-2:]
