"""Runtime: kinematics against finite differences, fixtures against penetration."""

import numpy as np
import pytest
import trimesh
from conftest import examples
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ctfix.covtree import CovarianceTree
from ctfix.mesh import Mesh
from ctfix.runtime.control import FREE, ControlConfig, FixtureController
from ctfix.runtime.robot import MarkI
from ctfix.runtime.solver import quadratic_cost
from ctfix.runtime.virtual_fixtures import InsertionAxis, MeshFixture, MultiPlane, Plane
from ctfix.sim.run import SimConfig, simulate
from ctfix.sim.scenarios import Scenario, Segment

MAX_PENETRATION_MM = 0.05


def _manifold_mesh(solid) -> Mesh:
    m = solid.to_mesh()
    return Mesh(np.asarray(m.vert_properties[:, :3], float), np.asarray(m.tri_verts))


def cube():
    box = trimesh.creation.box(extents=(40.0, 40.0, 40.0))
    return Mesh(box.vertices, box.faces)


def notch():
    import manifold3d as m3

    body = m3.Manifold.cube([40.0, 40.0, 20.0], center=True) - m3.Manifold.cube([20.0, 20.0, 20.0]).translate(
        [0.0, 0.0, -10.0]
    )
    return _manifold_mesh(body)


def bore():
    """A block with a vertical cylindrical bore: the tip works inside the cylinder."""
    import manifold3d as m3

    block = m3.Manifold.cube([60.0, 60.0, 40.0], center=True)
    # 48 segments around, passed by position: manifold3d 4 renamed the keyword (circular_segments -> quality).
    hole = m3.Manifold.cylinder(50.0, 12.0, 12.0, 48, center=True).translate([0.0, 0.0, 15.0])
    return _manifold_mesh(block - hole)


_TREES = {}


def tree_of(name):
    if name not in _TREES:
        _TREES[name] = CovarianceTree.build({"cube": cube, "notch": notch, "bore": bore}[name]())
    return _TREES[name]


# -- kinematics -----------------------------------------------------------------------
joint_offsets = st.tuples(*[st.floats(-30, 30)] * 3, st.floats(-2.5, 2.5), st.floats(-0.9, 0.9)).map(np.array)


@settings(max_examples=examples(50), deadline=None)
@given(offset=joint_offsets)
def test_jacobian_matches_finite_differences(offset):
    robot = MarkI()
    q = robot.home() + offset
    J = robot.jacobian(q)
    h = 1e-6
    for k in range(5):
        dq = np.zeros(5)
        dq[k] = h
        lin = (robot.tip(q + dq) - robot.tip(q - dq)) / (2 * h)
        R_plus, R_minus = robot.orientation(q + dq), robot.orientation(q - dq)
        W = (R_plus - R_minus) / (2 * h) @ robot.orientation(q).T
        ang = np.array([W[2, 1], W[0, 2], W[1, 0]])
        np.testing.assert_allclose(J[:3, k], lin, atol=1e-6)
        np.testing.assert_allclose(J[3:, k], ang, atol=1e-6)


@settings(max_examples=examples(50), deadline=None)
@given(offset=joint_offsets)
def test_delta_forward_inverse_round_trip(offset):
    robot = MarkI()
    q = robot.home() + offset
    np.testing.assert_allclose(robot.delta_ik(robot.platform(q[:3])), q[:3], atol=1e-9)
    np.testing.assert_allclose(robot.tip(robot.ik_tip(robot.tip(q), q[3], q[4])), robot.tip(q), atol=1e-9)


def test_delta_jacobian_depends_on_configuration():
    robot = MarkI()
    q0 = robot.home()
    J0 = robot.jacobian(q0)[:3, :3]
    J1 = robot.jacobian(q0 + np.array([40.0, -20.0, 0.0, 0, 0]))[:3, :3]
    assert np.abs(J0 - J1).max() > 0.05


# -- penetration ----------------------------------------------------------------------
def _push(tree, start, target, speed, duration=0.4, radius=0.0, solver="daqp"):
    scenario = Scenario("push", start, np.zeros(3), [Segment(duration, target, speed)])
    control = ControlConfig(tool_radius_mm=radius, solver=solver)
    return simulate(tree, SimConfig(duration_s=duration), control=control, scenario=scenario)


surface_targets = st.tuples(
    st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(5.0, 50.0), st.sampled_from([0.0, 0.5, 1.5])
)


@pytest.mark.parametrize("name", ["cube", "notch"])
@settings(max_examples=examples(25), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(target=surface_targets)
def test_random_pushes_never_penetrate_convex_and_concave(name, target):
    tree = tree_of(name)
    tx, ty, tz, speed, radius = target
    lo, hi = tree.mesh.vertices.min(axis=0), tree.mesh.vertices.max(axis=0)
    goal = lo + (np.array([tx, ty, tz]) + 1) / 2 * (hi - lo)  # anywhere in the box, edges and corners too
    start = np.array([0.5 * (lo[0] + hi[0]) + 3.0, 0.5 * (lo[1] + hi[1]) - 2.0, hi[2] + 6.0])
    res = _push(tree, start, goal, speed, radius=radius)
    assert res.metrics["penetration_mm"]["max"] <= MAX_PENETRATION_MM, res.metrics["penetration_mm"]
    assert res.metrics["fail_safe_stops"] == 0


@settings(max_examples=examples(20), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(angle=st.floats(0, 2 * np.pi), depth=st.floats(-10.0, 8.0), speed=st.floats(5.0, 50.0))
def test_pushes_inside_a_cylinder_never_penetrate(angle, depth, speed):
    tree = tree_of("bore")
    start = np.array([0.0, 0.0, 15.0])  # inside the bore, 5 mm below its rim
    goal = np.array([20.0 * np.cos(angle), 20.0 * np.sin(angle), depth])  # through the wall
    res = _push(tree, start, goal, speed)
    assert res.metrics["penetration_mm"]["max"] <= MAX_PENETRATION_MM, res.metrics["penetration_mm"]


def test_phantom_skull_random_scenario(segmented_phantom):
    from ctfix.mesh import load_mesh

    out, _ = segmented_phantom
    tree = CovarianceTree.build(load_mesh(out / "bone.ply"))
    res = simulate(tree, SimConfig(scenario="random", duration_s=3.0, seed=4))
    m = res.metrics
    assert m["penetration_mm"]["max"] <= MAX_PENETRATION_MM, m["penetration_mm"]
    assert m["fixture_fraction"] > 0.01 and m["min_signed_distance_mm"] < 0.5 and m["path_length_mm"] > 20
    assert m["fail_safe_stops"] == 0


# -- behaviour --------------------------------------------------------------------------
def test_free_motion_equals_admittance_far_from_fixtures():
    robot = MarkI()
    far = np.eye(4)
    far[:3, 3] = [0.0, 0.0, 500.0]  # the mesh is 500 mm away
    ctl = FixtureController(robot, [MeshFixture(tree_of("cube"), far)])
    q = robot.home()
    dx = ctl.desired_from_wrench(np.array([1.0, -2.0, 0.5, 3.0, -1.0, 2.0]))
    res = ctl.tick(q, dx)
    assert res.mode == FREE and not res.fail_safe
    J = robot.jacobian(q)
    H, f = quadratic_cost(J, dx, ctl.W, ctl.E)
    np.testing.assert_allclose(res.dq, np.linalg.solve(H, -f), atol=1e-9)


def test_insertion_keeps_lateral_deviation_below_a_nanometre():
    robot = MarkI()
    q = robot.home() + np.array([5.0, -3.0, 2.0, 0.2, 0.15])
    axis = InsertionAxis(robot.tip(q), robot.tool_axis(q))
    ctl = FixtureController(robot, [axis])
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(1500):
        wrench = np.concatenate([rng.normal(0, 3, 3), rng.normal(0, 50, 3)])  # lateral and twisting pushes too
        res = ctl.tick(q, ctl.desired_from_wrench(wrench))
        q = q + res.dq
        worst = max(worst, np.linalg.norm(axis.lateral_error(robot.tip(q))))
    assert worst < 1e-6
    assert abs(axis.direction @ (robot.tip(q) - axis.point)) > 1.0  # it did move along the axis


def test_recovery_from_one_mm_inside_exits_no_faster_than_vmax():
    tree = tree_of("cube")
    top = 20.0
    start = np.array([2.0, 3.0, top - 1.0])  # 1 mm inside the cube's top face
    res = _push(tree, start, start, speed=0.0, duration=0.1)
    tip = res.tip_mm
    step = np.linalg.norm(np.diff(tip, axis=0), axis=1)
    v_max = ControlConfig().v_max_mm_s
    assert step.max() <= v_max * ControlConfig().dt * (1 + 1e-6)
    assert res.signed_distance_mm[-1] >= -1e-9  # out
    assert res.signed_distance_mm[0] < 0  # was inside
    exit_tick = int(np.argmax(res.signed_distance_mm >= -1e-9))
    assert exit_tick >= int(1.0 / (v_max * ControlConfig().dt)) - 1  # not faster than v_max


def test_teleoperation_follows_a_commanded_pose_and_respects_the_plane():
    robot = MarkI()
    q = robot.home()
    start = robot.tip(q)
    plane = Plane(start - [0, 0, 3.0], [0, 0, 1.0])
    ctl = FixtureController(robot, [plane])
    target = robot.pose(q)
    target[:3, 3] = start + [4.0, -2.0, -10.0]  # 7 mm through the plane
    steps = []
    for _ in range(2500):
        before = robot.tip(q)
        res = ctl.tick(q, ctl.desired_from_pose(q, target))
        assert not res.fail_safe
        q = q + res.dq
        steps.append(np.linalg.norm(robot.tip(q) - before))
    tip = robot.tip(q)
    np.testing.assert_allclose(tip[:2], target[:3, 3][:2], atol=1e-3)  # reached in the plane
    assert plane.distance(tip) == pytest.approx(0.0, abs=1e-3)  # and stopped on it
    assert max(steps) <= ControlConfig().v_max_mm_s * ControlConfig().dt * (1 + 1e-3)  # at most v_max


def test_infeasible_fixtures_stop_the_robot():
    robot = MarkI()
    q = robot.home()
    p = robot.tip(q)
    # Two planes that leave no room: above z+1 and below z-1.
    ctl = FixtureController(robot, [Plane(p + [0, 0, 1.0], [0, 0, 1.0]), Plane(p - [0, 0, 1.0], [0, 0, -1.0])])
    res = ctl.tick(q, ctl.desired_from_wrench(np.array([1.0, 0, 0, 0, 0, 0])))
    assert res.fail_safe and np.all(res.dq == 0) and "infeasible" in res.status


def test_non_finite_command_stops_the_robot():
    robot = MarkI()
    ctl = FixtureController(robot, [])
    res = ctl.tick(robot.home(), np.array([np.nan, 0, 0, 0, 0, 0]))
    assert res.fail_safe and np.all(res.dq == 0) and "non-finite" in res.status


def test_six_dof_plane_has_no_rotational_jerk():
    robot = MarkI()
    q = robot.home()
    p = robot.tip(q)
    ctl = FixtureController(robot, [Plane(p - [0, 0, 0.5], [0.3, 0.0, 1.0])])
    rot_steps = []
    for _ in range(600):
        wrench = np.array([2.0, 1.0, -4.0, 0.0, 0.0, 0.0])
        res = ctl.tick(q, ctl.desired_from_wrench(wrench))
        assert not res.fail_safe
        rot_steps.append(np.abs(res.dq[3:]).max())
        q = q + res.dq
    plane = ctl.fixtures[0]
    assert plane.distance(robot.tip(q)) >= -1e-6
    # No jerk: the wrist barely turns when only a force is applied at the plane.
    assert max(rot_steps) < 1e-4


def test_multiplane_rejects_planes_outside_the_travel_box():
    robot = MarkI()
    q = robot.home()
    p = robot.tip(q)
    normals = np.tile([0.0, 0.0, 1.0], (100, 1))
    points = p - np.outer(np.arange(100) * 1.0 + 0.5, [0.0, 0.0, 1.0])
    fixture = MultiPlane(points, normals, travel_box_mm=2.0)
    ctl = FixtureController(robot, [fixture])
    res = ctl.tick(q, ctl.desired_from_wrench(np.array([0.0, 0.0, -5.0, 0, 0, 0])))
    assert res.rows == 5 + 3 + 2  # joint limits, the tool speed limit and the two planes within 2 mm


def test_switching_is_logged():
    res = simulate(tree_of("cube"), SimConfig(scenario="approach", duration_s=1.0))
    kinds = [(s["from_mode"], s["to_mode"]) for s in res.switches]
    assert ("free", "fixture") in kinds
    assert res.mode[0] == 0 and res.mode[-1] == 1


def test_osqp_and_active_set_agree():
    a = _push(tree_of("notch"), np.array([3.0, 3.0, 16.0]), np.array([-8.0, -8.0, -5.0]), 30.0, 0.2, solver="daqp")
    b = _push(tree_of("notch"), np.array([3.0, 3.0, 16.0]), np.array([-8.0, -8.0, -5.0]), 30.0, 0.2, solver="osqp")
    np.testing.assert_allclose(a.tip_mm, b.tip_mm, atol=1e-3)
    assert b.metrics["penetration_mm"]["max"] <= MAX_PENETRATION_MM
