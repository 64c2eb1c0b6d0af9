"""The side rule: every tick knows on which side of every fixture the tool is, wherever it is.

A tool on a fixture's forbidden side is pushed back at the recovery speed when it is at
most ``max_recovery_mm`` past the margin, and the robot is stopped (fail-safe) when it is
deeper; it is never reported free. A pose that jumps farther than the last tick's reach
stops the robot for that tick. Every side is checked against Open3D's signed distance
(``nsamples=5``), not against ctfix's own tree.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
import zmq
from conftest import run_cli
from open3d_oracle import open3d_signed_distance
from test_fixture_set import build_scene, open3d_clearance
from test_service import Server, exchange, request, save_registration

from ctfix.covtree import CovarianceTree
from ctfix.mesh import Mesh
from ctfix.runtime.control import FIXTURE, ControlConfig, FixtureController
from ctfix.runtime.robot import MarkI
from ctfix.runtime.virtual_fixtures.mesh import MeshFixtures
from ctfix.service.protocol import Status, decode_reply, encode_request
from ctfix.service.server import TickService
from ctfix.sim.run import SimConfig
from ctfix.sim.set_run import simulate_set

ROBOT = MarkI()
BALL_RADIUS_MM, BURR_MM, MARGIN_MM = 8.0, 0.5, 0.5
OFFSET_MM = BURR_MM + MARGIN_MM
MAX_RECOVERY_MM = ControlConfig().max_recovery_mm
TOLERANCE_MM = 0.05


def open3d_sd(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    return open3d_signed_distance(mesh.vertices, mesh.faces, np.atleast_2d(points))


@pytest.fixture(scope="module")
def ball():
    m = trimesh.creation.icosphere(subdivisions=4, radius=BALL_RADIUS_MM)
    return m, CovarianceTree.build(Mesh(np.asarray(m.vertices, float), np.asarray(m.faces)))


def ball_controller(tree, role: str, depth_mm: float, rate_hz: float = 1000.0):
    """A controller guarding the ball with the home tip ``depth_mm`` past its margin on the
    forbidden side, along +x from the ball's centre; and that centre (robot frame)."""
    tip = ROBOT.tip(ROBOT.home())
    # Keep-out: the tip is inside, |tip - c| = R + (offset - depth); keep-in: outside, R + (depth - offset).
    centre_distance = BALL_RADIUS_MM + (OFFSET_MM - depth_mm if role == "keep_out" else depth_mm - OFFSET_MM)
    centre = tip - np.array([centre_distance, 0.0, 0.0])
    T_mesh_from_robot = np.eye(4)
    T_mesh_from_robot[:3, 3] = -centre
    fixtures = MeshFixtures([tree], T_mesh_from_robot, [role], [MARGIN_MM], names=["ball"])
    return FixtureController(ROBOT, [fixtures], ControlConfig(rate_hz=rate_hz, tool_radius_mm=BURR_MM)), centre


def drive_pushing(controller, centre, role: str, ticks: int, force_n: float = 5.0):
    """Push the handle further onto the forbidden side each tick; the tips at each tick's start and the results."""
    outward = np.array([1.0, 0.0, 0.0])
    push = outward if role == "keep_in" else -outward  # away from the ball's inside / into it
    q, tips, results = ROBOT.home(), [], []
    for _ in range(ticks):
        tips.append(ROBOT.tip(q) - centre)
        res = controller.tick(q, controller.desired_from_wrench(np.r_[force_n * push, 0.0, 0.0, 0.0]))
        results.append(res)
        q = q + res.dq
    return np.array(tips), results, q


@pytest.mark.parametrize(
    "role, depth_mm",
    [("keep_out", 0.3), ("keep_out", 1.5), ("keep_out", 2.5), ("keep_out", 6.0)]
    + [("keep_in", d) for d in (0.3, 1.5, 2.5, 5.0, 20.0)],
)
def test_a_tool_on_the_forbidden_side_is_never_free(ball, role, depth_mm):
    mesh, tree = ball
    controller, centre = ball_controller(tree, role, depth_mm)
    tips, results, q = drive_pushing(controller, centre, role, 400)
    sign = 1.0 if role == "keep_out" else -1.0
    clearance = sign * open3d_sd(mesh, tips) - OFFSET_MM
    assert clearance[0] == pytest.approx(-depth_mm, abs=0.02)
    forbidden = clearance < -1e-6
    free = np.array([r.mode != FIXTURE and not r.fail_safe for r in results])
    assert not (forbidden & free).any(), f"free on the forbidden side at ticks {np.flatnonzero(forbidden & free)}"
    # The first tick already knows (the start rule).
    assert results[0].fail_safe or results[0].recovering
    if depth_mm <= MAX_RECOVERY_MM:
        # Pushed back at no more than the recovery speed, then held at the margin.
        assert results[0].recovering and not results[0].fail_safe
        speed = np.linalg.norm(np.diff(tips, axis=0), axis=1) / controller.config.dt
        assert speed.max() <= controller.config.v_max_mm_s * 1.01
        final = sign * open3d_sd(mesh, ROBOT.tip(q) - centre)[0] - OFFSET_MM
        assert final >= -TOLERANCE_MM
    else:
        # Too deep to push back: stopped, with the reason, every tick.
        assert all(r.fail_safe and not r.dq.any() for r in results)
        assert "past the margin of ball" in results[0].status
        assert results[0].clearances_mm[0] == pytest.approx(-depth_mm, abs=0.02)


def test_far_outside_a_keep_in_is_known_without_features_in_reach(ball):
    # 40 mm outside the keep-in ball's box: the old rule saw no feature and called it free.
    _, tree = ball
    controller, _ = ball_controller(tree, "keep_in", 40.0)
    res = controller.tick(ROBOT.home(), np.zeros(6))
    assert res.fail_safe and res.clearance_mm == pytest.approx(-40.0, abs=0.05)


def test_the_side_kept_by_continuity_matches_the_exact_side(ball):
    """Random tool walks in and around the ball: the kernel's side (kept by continuity
    between exact queries) always matches the tree's exact signed distance."""
    mesh, tree = ball
    rng = np.random.default_rng(3)
    for role in ("keep_out", "keep_in"):
        fixtures = MeshFixtures([tree], np.eye(4), [role], [MARGIN_MM], names=["ball"])
        sign = 1.0 if role == "keep_out" else -1.0
        p = np.zeros(3)
        for _ in range(600):
            p = np.clip(p + rng.normal(scale=1.5, size=3), -20.0, 20.0)
            controller = FixtureController(ROBOT, [fixtures], ControlConfig(tool_radius_mm=BURR_MM))
            # Move the mesh so the home tip is at p (mesh frame): the fixture object, and
            # its side memory, is the same across ticks.
            fixtures.T_mesh_from_robot = np.eye(4)
            fixtures.T_mesh_from_robot[:3, 3] = p - ROBOT.tip(ROBOT.home())
            res = controller.tick(ROBOT.home(), np.zeros(6))
            truth = sign * open3d_sd(mesh, p)[0] - OFFSET_MM
            if truth < -1e-3:
                assert res.fail_safe or res.recovering, (role, p, truth)
            if truth < -MAX_RECOVERY_MM - 1e-3:
                assert res.fail_safe


def test_a_pose_that_jumps_stops_the_robot_for_that_tick(ball):
    _, tree = ball
    controller, _ = ball_controller(tree, "keep_out", -30.0)  # 30 mm clear of the ball
    q = ROBOT.home()
    assert not controller.tick(q, np.zeros(6)).fail_safe
    jumped = q + np.array([8.0, 0.0, 0.0, 0.0, 0.0])
    res = controller.tick(jumped, np.zeros(6))
    assert res.fail_safe and "jumped" in res.status and not res.dq.any()
    # From there on the motion is continuous again.
    assert not controller.tick(jumped, np.zeros(6)).fail_safe


def test_a_long_tick_keeps_its_binding_rows(ball):
    """At dt = 0.1 s thousands of features are in reach: the tick defers the loosest rows
    and adds back those the solution violates, so it answers the whole problem's optimum
    instead of stopping."""
    _, tree = ball
    wrench = np.r_[-30.0, 5.0, -3.0, 0.0, 0.0, 0.0]
    controller, _ = ball_controller(tree, "keep_out", -2.0, rate_hz=10.0)
    res = controller.tick(ROBOT.home(), controller.desired_from_wrench(wrench))
    assert not res.fail_safe, res.status
    assert res.mode == FIXTURE and res.rows <= controller.config.max_rows
    roomy, _ = ball_controller(tree, "keep_out", -2.0, rate_hz=10.0)
    roomy.config = ControlConfig(rate_hz=10.0, tool_radius_mm=BURR_MM, max_rows=100_000)
    full = roomy.tick(ROBOT.home(), roomy.desired_from_wrench(wrench))
    assert not full.fail_safe and full.rows > controller.config.max_rows
    np.testing.assert_allclose(res.dq, full.dq, atol=1e-9)


# -- simulate: the forbidden scenario on a fixture set ----------------------------------------
@pytest.fixture(scope="module")
def scene_set(tmp_path_factory):
    return build_scene(tmp_path_factory.mktemp("side_scene"))


@pytest.mark.parametrize("fixture, depth_mm", [("nerve", 0.3), ("nerve", 3.0), ("cavity", 0.3), ("cavity", 20.0)])
def test_simulate_starting_on_the_forbidden_side(scene_set, fixture, depth_mm):
    fs, meshes = scene_set
    config = SimConfig(scenario="forbidden", duration_s=0.6, seed=1, start_fixture=fixture, start_depth_mm=depth_mm)
    result = simulate_set(fs, config)
    k = fs.names.index(fixture)
    # Each tick's tip at its start: the scenario's start, then where the last tick left it.
    before = np.vstack([result.metrics["start_tip_mm"], result.tip_mm[:-1]])
    clearance = open3d_clearance(fs, meshes, before)
    assert clearance[0, k] == pytest.approx(-depth_mm, abs=0.05)
    forbidden = clearance.min(axis=1) < -1e-6
    free = (result.mode == 0) & ~result.fail_safe
    assert not (forbidden & free).any()
    assert result.metrics["free_on_forbidden_side_ticks"] == 0
    if depth_mm > MAX_RECOVERY_MM:
        assert result.fail_safe.all()
    else:
        assert not result.fail_safe.any() and clearance[-1].min() >= -TOLERANCE_MM


# -- serve: the first reply and every reply after it ------------------------------------------
def test_the_service_reports_the_forbidden_side_from_its_first_reply(ball):
    _, tree = ball
    controller, _ = ball_controller(tree, "keep_in", 20.0)
    service = TickService(
        controller, controller.fixtures[0].T_mesh_from_robot, clock=iter(np.arange(0, 10, 1e-3)).__next__
    )
    q = ROBOT.home()
    for seq in range(20):
        reply = decode_reply(service.handle(encode_request(seq, 0.001, q, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0])))
        assert reply.status == Status.FAIL_SAFE and not np.any(reply.dq)
        assert reply.clearance_mm == pytest.approx(-20.0, abs=0.05) and reply.nearest_fixture == 0


def test_ctfix_serve_never_answers_free_on_the_forbidden_side(tmp_path, ball):
    """The hostile sweep's cases through a real ``ctfix serve``: a keep-in structure with the
    tool 20 mm outside it, a keep-out one with the tool 2.5 mm inside, both pushed further."""
    mesh, _ = ball
    mesh.export(tmp_path / "ball.stl")
    tip = ROBOT.tip(ROBOT.home())
    for role, depth_mm, status in (("keep_in", 20.0, Status.FAIL_SAFE), ("keep_out", 1.5, Status.RECOVERING)):
        text = (
            f"[tool]\nburr_radius_mm = {BURR_MM}\n[[fixture]]\nmesh = 'ball.stl'\nrole = '{role}'\n"
            f"margin_mm = {MARGIN_MM}\n"
        )
        (tmp_path / f"{role}.toml").write_text(text)
        sign = 1.0 if role == "keep_out" else -1.0
        centre = tip - np.array([BALL_RADIUS_MM + sign * (OFFSET_MM - depth_mm), 0.0, 0.0])
        T = np.eye(4)
        T[:3, 3] = -centre
        reg = save_registration(T, tmp_path / f"{role}.json")
        server = Server(tmp_path / f"{role}.toml", "--registration", reg, "--max-ticks", 300).wait_ready()
        sock = server.socket(zmq.Context.instance())
        try:
            # Pushed further onto the forbidden side: into the keep-out ball, away from the keep-in one.
            push = np.r_[8.0 if role == "keep_in" else -8.0, 0.0, 0.0, 0.0, 0.0, 0.0]
            q, statuses = ROBOT.home(), []
            for seq in range(200):
                clearance = sign * open3d_sd(mesh, ROBOT.tip(q) - centre)[0] - OFFSET_MM
                reply = exchange(sock, request(seq, q, push))
                statuses.append(reply[2])
                if clearance < -1e-6:
                    assert reply[2] != Status.FREE, (seq, clearance)
                q = q + np.array(reply[4:9])
            assert statuses[0] == status
        finally:
            sock.close(linger=0)
            server.kill()


def test_the_service_serves_a_long_dt_beside_a_structure(ball):
    """dt = 0.1 s (the documented longest) with the tool pushed at the ball: every reply is
    a real answer, none a fail-safe for too many rows."""
    mesh, tree = ball
    controller, centre = ball_controller(tree, "keep_out", -1.0)
    clock = iter(np.arange(0.0, 100.0, 0.05)).__next__
    service = TickService(controller, controller.fixtures[0].T_mesh_from_robot, clock=clock)
    q = ROBOT.home()
    for seq in range(30):
        reply = decode_reply(service.handle(encode_request(seq, 0.1, q, [-20.0, 3.0, 0.0, 0.0, 0.0, 0.0])))
        assert reply.status in (Status.ENGAGED, Status.RECOVERING, Status.FREE), reply
        q = q + reply.dq
        assert open3d_sd(mesh, ROBOT.tip(q) - centre)[0] - OFFSET_MM >= -TOLERANCE_MM
    assert service.counts.fail_safe_stops == 0


def test_ctfix_simulate_forbidden_start(tmp_path, ball):
    """Through the CLI: 1 mm into the ball, pushed back out (the deep case is above)."""
    depth_mm, stopped = 1.0, False
    mesh, _ = ball
    mesh.export(tmp_path / "ball.stl")
    out = tmp_path / "sim"
    args = ("simulate", tmp_path / "ball.stl", "-o", out, "--scenario", "forbidden", "--start-depth-mm", depth_mm)
    run_cli(*args, "--duration", 0.3, "--tool-radius", BURR_MM, check=True)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["scenario"] == "forbidden"
    assert (metrics["fail_safe_stops"] == metrics["ticks"]) if stopped else (metrics["fail_safe_stops"] == 0)
    traj = np.load(out / "trajectory.npz")
    if not stopped:
        # Pushed back out at the recovery speed: out of the ball's margin within depth / v_max.
        sd = open3d_sd(mesh, traj["tip_mm"])
        back = int(np.ceil(depth_mm / ControlConfig().v_max_mm_s / ControlConfig().dt)) + 5
        assert (sd[back:] - BURR_MM >= -TOLERANCE_MM).all()
