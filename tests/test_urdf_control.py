"""Arms from URDF under the fixture controller: the Panda (7 joints) and the UR5 (6) with a
burr and a shaft against a mesh, clearance checked by Open3D, joint limits, null-space drift."""

import json

import numpy as np
import pytest
import trimesh
from conftest import run_cli
from open3d_oracle import open3d_shaft_clearance, open3d_signed_distance
from test_runtime import tree_of

from ctfix.runtime.control import ControlConfig, FixtureController
from ctfix.runtime.robot.examples import make_robot
from ctfix.runtime.virtual_fixtures import MeshFixture
from ctfix.runtime.virtual_fixtures.base import TickState
from ctfix.sim.run import SimConfig, simulate

TOLERANCE_MM = 0.05
TOOL = dict(tool_radius_mm=1.0, shaft_radius_mm=1.5, shaft_length_mm=60.0)
# Null-space drift bounds (rad, ||P(q) (q - q_home)|| with P the exact null-space projector).
# Measured with the posture term: 1.5 s random 0.0066, lever 0.0021; 10 s random max 0.059,
# end 0.013 (without it 0.148 and 0.126).
DRIFT_SHORT_RAD = 0.02
DRIFT_LONG_MAX_RAD, DRIFT_LONG_END_RAD = 0.1, 0.04


@pytest.fixture(scope="module")
def robots():
    return {name: make_robot(name) for name in ("panda", "ur5")}


def check_clearance(tree, res):
    """Open3D's clearance of the tip (beyond the burr) and of the shaft axis (beyond its radius), every tick."""
    mesh = tree.mesh
    tip = open3d_signed_distance(mesh.vertices, mesh.faces, res.tip_mm) - TOOL["tool_radius_mm"]
    shaft = open3d_shaft_clearance(mesh.vertices, mesh.faces, res.tip_mm, res.shaft_end_mm, TOOL["shaft_radius_mm"])
    assert tip.min() >= -TOLERANCE_MM, tip.min()
    assert shaft.min() >= -TOLERANCE_MM, shaft.min()
    assert min(tip.min(), shaft.min()) <= 1.0  # the scenario does press the tool on the mesh


def check_joint_limits(robot, q):
    assert (q >= robot.q_min).all() and (q <= robot.q_max).all()


def null_space_drift(robot, q):
    """(ticks,) ``||P(q) (q - q_home)||``, rad: the self-motion away from home."""
    home = robot.home()
    out = np.empty(len(q))
    for i, qi in enumerate(q):
        J = robot.jacobian(qi)
        P = np.eye(robot.n_joints) - np.linalg.pinv(J) @ J
        out[i] = np.linalg.norm(P @ (qi - home))
    return out


@pytest.mark.parametrize(("name", "scenario"), [("panda", "random"), ("panda", "lever"), ("ur5", "random")])
def test_an_arm_keeps_burr_and_shaft_clear_of_a_cavity(robots, name, scenario):
    robot, tree = robots[name], tree_of("bore")
    res = simulate(tree, SimConfig(scenario=scenario, duration_s=1.5, seed=2), ControlConfig(**TOOL), robot=robot)
    m = res.metrics
    assert m["robot"] == name and m["joints"] == robot.n_joints and res.q.shape == (1500, robot.n_joints)
    assert m["fail_safe_stops"] == 0 and m["penetration_mm"]["max"] <= TOLERANCE_MM
    check_clearance(tree, res)
    check_joint_limits(robot, res.q)
    if robot.n_joints > 6:
        assert null_space_drift(robot, res.q).max() <= DRIFT_SHORT_RAD


def test_the_panda_does_not_drift_in_its_null_space_over_10_s(robots):
    robot = robots["panda"]
    res = simulate(tree_of("bore"), SimConfig(duration_s=10.0, seed=2), ControlConfig(**TOOL), robot=robot)
    assert res.metrics["fail_safe_stops"] == 0
    drift = null_space_drift(robot, res.q[::10])
    assert drift.max() <= DRIFT_LONG_MAX_RAD and drift[-1] <= DRIFT_LONG_END_RAD, (drift.max(), drift[-1])
    check_joint_limits(robot, res.q)


def test_a_joint_slows_before_its_limit(robots):
    # The Panda's fourth joint 0.02 rad from its upper limit, pushed toward it by the QP's
    # task: the slow zone lets it close a fraction of the gap per tick, never the limit.
    robot = robots["panda"]
    config = ControlConfig()
    controller = FixtureController(robot, [], config)
    q = robot.home()
    q[3] = robot.q_max[3] - 0.02
    step = robot.qdot_max[3] * config.dt
    bounds = controller.limits.rows(TickState(q, robot.tip(q), robot.jacobian(q), config.dt, config.v_max_mm_s))
    assert bounds.upper[3] == pytest.approx(step * 0.02 / config.joint_slow_zone)
    assert bounds.upper[0] == pytest.approx(robot.qdot_max[0] * config.dt)  # far from its limits: full speed


def test_the_tick_reports_the_manipulability_it_saw(robots):
    robot = robots["panda"]
    fixture = MeshFixture(tree_of("bore"), np.eye(4))
    controller = FixtureController(robot, [fixture], ControlConfig())
    q = robot.home()
    res = controller.tick(q, np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0]))
    Jp = robot.jacobian(q)[:3]
    assert not res.fail_safe and res.dq.shape == (7,)
    assert res.manipulability == pytest.approx(np.sqrt(np.linalg.det(Jp @ Jp.T)), rel=1e-9)
    np.testing.assert_allclose(robot.jacobian(q)[:3] @ res.dq, [0.01, 0.0, 0.0], atol=1e-4)


def test_simulate_drives_the_panda_and_refuses_an_unknown_robot(tmp_path):
    mesh = tmp_path / "sphere.stl"
    trimesh.creation.icosphere(subdivisions=3, radius=10.0).export(mesh)
    out = tmp_path / "panda"
    run_cli("simulate", mesh, "--robot", "panda", "--duration", "0.2", "-o", out, "-q", check=True)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["robot"] == "panda" and metrics["ticks"] == 200
    assert (out / "trajectory.npz").is_file() and (out / "manifest.json").is_file()
    bad = run_cli("simulate", mesh, "--robot", "nosuch", "--duration", "0.2", "-o", tmp_path / "bad")
    assert bad.returncode != 0 and not (tmp_path / "bad").exists()
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ctfix: error:") and "nosuch" in lines[0], bad.stderr
