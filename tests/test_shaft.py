"""The whole tool: rows on the shaft, checked against finite differences and Open3D."""

import numpy as np
import pytest
import trimesh
from conftest import run_cli
from open3d_oracle import open3d_shaft_clearance, open3d_signed_distance
from test_fixture_set import capsule, write_set
from test_runtime import tree_of

from ctfix.runtime.control import ControlConfig
from ctfix.runtime.robot import MarkI
from ctfix.runtime.virtual_fixtures.base import TickState, VirtualFixture, lock_rotation_rows
from ctfix.runtime.virtual_fixtures.mesh import MeshFixtures
from ctfix.runtime.virtual_fixtures.set import load_fixture_set
from ctfix.sim.run import SimConfig, simulate
from ctfix.sim.scenarios import Scenario, Segment
from ctfix.sim.set_run import simulate_set

TOLERANCE_MM = 0.05
SHAFT = dict(tool_radius_mm=1.0, shaft_radius_mm=1.5, shaft_length_mm=60.0)


def check_shaft(clearance, label):
    assert clearance.min() >= -TOLERANCE_MM, (label, clearance.min())
    near = (clearance <= 1.0).mean()
    assert near >= 0.1, (label, near)  # the scenario does press the shaft against the structure


# -- rows ------------------------------------------------------------------------------
def test_shaft_rows_are_point_jacobian_rows_by_finite_differences():
    robot = MarkI()
    q = robot.home() + np.array([5.0, -3.0, 2.0, 0.4, 0.35])
    tip, axis = robot.tip(q), robot.tool_axis(q)
    tree = tree_of("cube")
    # The cube's top corner 2.5 mm beside the shaft's middle, the tip far from it.
    mid = tip - 30.0 * axis
    away = np.array([1.0, 1.0, 1.0]) - (np.array([1.0, 1.0, 1.0]) @ axis) * axis
    corner = mid - 2.5 * away / np.linalg.norm(away)
    T = np.eye(4)
    T[:3, 3] = np.array([20.0, 20.0, 20.0]) - corner  # robot to mesh: a translation
    fixture = MeshFixtures([tree], T, ["keep_out"], [0.5])
    state = TickState(q, tip, robot.jacobian(q), 1e-3, 50.0, tool_radius=1.0, qdot_max=robot.qdot_max)
    state.axis, state.shaft_length, state.shaft_radius = axis, 60.0, 1.5
    rows = fixture.rows(state)
    assert rows.clearances[0] == np.inf  # the tip saw nothing: every row is the shaft's
    assert len(rows) >= 1 and rows.lazy is None
    found = tree.features_near_segment(fixture.to_mesh(tip), fixture.to_mesh(tip - 60.0 * axis), 10.0)
    expected, h = [], 1e-6
    for k in range(len(found)):
        offset = found.t[k] * 60.0

        def point(qq, offset=offset):
            return robot.tip(qq) - offset * robot.tool_axis(qq)

        J_fd = np.stack([(point(q + h * e) - point(q - h * e)) / (2 * h) for e in np.eye(5)], axis=1)
        n = found.normal[k] * np.sign((found.segment_point[k] - found.point[k]) @ found.normal[k])
        expected.append((-n @ J_fd, 0.9 * (found.distance[k] - 2.0)))
    for A, upper in zip(rows.A, rows.upper):
        err = [max(np.abs(A - a).max(), abs(upper - u)) for a, u in expected]
        assert min(err) < 1e-5, min(err)
    assert rows.shaft_clearances[0] == pytest.approx(found.distance.min() - 2.0)


# -- against the meshes, measured by Open3D ----------------------------------------------
@pytest.mark.parametrize("scenario", ["lever", "random"])
def test_the_shaft_keeps_its_margin_on_a_cavity(scenario):
    tree = tree_of("bore")
    res = simulate(tree, SimConfig(scenario=scenario, duration_s=1.5, seed=2), ControlConfig(**SHAFT))
    m = res.metrics
    assert m["fail_safe_stops"] == 0 and m["penetration_mm"]["max"] <= TOLERANCE_MM
    clearance = open3d_shaft_clearance(tree.mesh.vertices, tree.mesh.faces, res.tip_mm, res.shaft_end_mm, 1.5)
    check_shaft(clearance, scenario)
    np.testing.assert_allclose(res.shaft_clearance_mm, np.minimum(clearance, 5.0), atol=0.02)  # far: capped at reach
    assert m["shaft"]["min_clearance_mm"] == pytest.approx(res.shaft_clearance_mm.min())
    if scenario == "lever":
        assert m["shaft"]["ticks_shaft_nearest"] > 0.5 * m["ticks"]  # the shaft, not the burr, meets the rim
        assert np.abs(res.q[:, 4]).max() > 0.1  # the wrist tilted


class LockedOrientation(VirtualFixture):
    """Roll and tilt held: the QP may keep the shaft clear by translation alone."""

    def rows(self, state):
        return lock_rotation_rows()


def test_with_the_orientation_locked_translation_keeps_the_shaft_clear():
    from ctfix.runtime.control import FixtureController
    from ctfix.runtime.virtual_fixtures import MeshFixture
    from ctfix.sim.run import Placement, drive
    from ctfix.sim.scenarios import make_scenario

    tree = tree_of("bore")
    control = ControlConfig(**SHAFT)
    config = SimConfig(duration_s=1.0)
    scenario = make_scenario("lever", tree, 1.0, np.random.default_rng(2), tool=control.tool)
    scenario.segments[0].torque_nmm = None  # a lateral push alone: the burr slides toward the wall
    scenario.segments[0].force_n = 4.0 * scenario.segments[0].force_n
    place = Placement.at_start(scenario, config, MarkI().geometry)
    fixtures = [MeshFixture(tree, place.T_mesh_from_robot, 1.0), LockedOrientation()]
    trace = drive(FixtureController(place.model, fixtures, control), place, scenario, config)
    np.testing.assert_allclose(trace.q[:, 3:], 0.0, atol=1e-9)
    clearance = open3d_shaft_clearance(tree.mesh.vertices, tree.mesh.faces, trace.tip_mm, trace.shaft_end_mm, 1.5)
    assert clearance.min() >= -TOLERANCE_MM


def test_a_fixture_set_keeps_the_shaft_off_a_keep_out_rim(tmp_path):
    # A keep-in cavity the shaft leaves through its top, and a keep-out bar across its
    # opening: levering the tool toward +y presses the shaft, not the burr, on the bar.
    meshes = {
        "cavity": trimesh.creation.box(extents=(36.0, 36.0, 28.0)),
        "bar": capsule([-15, 6, 10], [15, 6, 10], 1.5),
    }
    text = (
        'structures = "structures"\n[tool]\nburr_radius_mm = 1.0\nshaft_radius_mm = 1.0\nshaft_length_mm = 60.0\n'
        '[[fixture]]\nstructure = "cavity"\nrole = "keep_in"\nmargin_mm = 0.5\n'
        '[[fixture]]\nstructure = "bar"\nrole = "keep_out"\nmargin_mm = 0.5\n'
    )
    fs = load_fixture_set(write_set(tmp_path, text, meshes))
    push = Segment(1.5, np.array([0.0, 0.0, -20.0]), 5.0, force_n=np.array([0.0, 0.5, 0.0]))
    push.torque_nmm = np.array([-250.0, 0.0, 0.0])  # tilts the far end toward +y
    scenario = Scenario("lever", np.array([0.0, 0.0, -8.0]), np.array([0.0, 0.0, 1.0]), [push])
    res = simulate_set(fs, SimConfig(duration_s=1.5), scenario=scenario)
    assert res.metrics["fail_safe_stops"] == 0 and res.metrics["min_clearance_mm"] >= -TOLERANCE_MM
    assert res.shaft_clearance_mm.shape == (1500, 2) and np.isinf(res.shaft_clearance_mm[:, 0]).all()  # keep-in
    bar = meshes["bar"]
    clearance = open3d_shaft_clearance(bar.vertices, bar.faces, res.tip_mm, res.shaft_end_mm, 1.0 + 0.5)
    check_shaft(clearance, "set")
    assert res.metrics["shaft"]["ticks_shaft_nearest"] > 0


@pytest.mark.parametrize("shaft", [False, True])
def test_random_starts_clear_the_bone_under_a_roof(shaft):
    # A slab of bone with a flat 3 mm cavity: 5 mm along its floor's normal is inside the
    # roof, so a start taken there would begin deep in the margin (a fail-safe stop on
    # every tick).
    from ctfix.covtree import CovarianceTree
    from ctfix.mesh import Mesh
    from ctfix.runtime.tool import ToolModel
    from ctfix.sim.scenarios import make_scenario

    outer, inner = trimesh.creation.box(extents=(40, 40, 20)), trimesh.creation.box(extents=(30, 30, 3))
    for _ in range(3):
        outer, inner = outer.subdivide(), inner.subdivide()
    inner.invert()
    solid = trimesh.util.concatenate([outer, inner])
    tree = CovarianceTree.build(Mesh(solid.vertices, solid.faces))
    up = solid.face_normals[:, 2] > 0.7
    starts = solid.triangles_center[up] + 5.0 * solid.face_normals[up]
    assert (open3d_signed_distance(solid.vertices, solid.faces, starts) < 0).any()  # such starts exist
    tool = ToolModel(burr_radius_mm=1.0, shaft_radius_mm=0.8, shaft_length_mm=60.0 if shaft else 0.0)
    for seed in range(12):
        start = make_scenario("random", tree, 1.0, np.random.default_rng(seed), tool=tool).start
        axis = np.array([start, start + [0.0, 0.0, tool.shaft_length_mm]])
        burr = open3d_signed_distance(solid.vertices, solid.faces, start[None])[0] - tool.burr_radius_mm
        assert burr >= 1.0 - 1e-4, seed  # the clearance a start must have
        if shaft:
            clearance = open3d_shaft_clearance(solid.vertices, solid.faces, axis[:1], axis[1:], tool.shaft_radius_mm)
            assert clearance[0] >= 1.0 - 1e-4, seed


# -- the tip alone is today's -------------------------------------------------------------
def test_no_shaft_length_is_the_tip_alone():
    tree = tree_of("notch")
    base = simulate(tree, SimConfig(duration_s=0.5, seed=4), ControlConfig(tool_radius_mm=1.0))
    zero = simulate(tree, SimConfig(duration_s=0.5, seed=4), ControlConfig(tool_radius_mm=1.0, shaft_radius_mm=2.0))
    np.testing.assert_array_equal(base.q, zero.q)
    np.testing.assert_array_equal(base.active_rows, zero.active_rows)
    assert zero.shaft_end_mm is None and "shaft_end_mm" not in zero.arrays() and "shaft" not in zero.metrics


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--shaft-length", "-1"], "shaft"),
        (["--shaft-length", "nan"], "shaft"),
        (["--shaft-radius", "-0.5"], "shaft"),
        (["--shaft-radius", "inf"], "shaft"),
        (["--shaft-length-mm", "501"], "shaft"),
    ],
)
def test_bad_shaft_sizes_are_one_line_errors(tmp_path, args, needle):
    trimesh.creation.box(extents=(30.0, 30.0, 30.0)).export(tmp_path / "box.stl")
    proc = run_cli("simulate", tmp_path / "box.stl", "-o", tmp_path / "s", "--duration", "0.01", *args)
    assert proc.returncode != 0 and needle in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "s").exists()


def test_the_lever_scenario_lays_the_shaft_against_a_set_and_it_holds(tmp_path):
    """A fixture set's lever: the hand levers the handle toward each structure in turn; by
    Open3D the burr and every point of the shaft stay clear of every keep-out margin."""
    from test_fixture_set import build_scene, open3d_clearance

    fs, meshes = build_scene(tmp_path)
    res = simulate_set(fs, SimConfig(scenario="lever", duration_s=1.5, seed=2))
    assert res.metrics["scenario"] == "lever" and res.metrics["fail_safe_stops"] == 0
    assert open3d_clearance(fs, meshes, res.tip_mm).min() >= -TOLERANCE_MM
    shaft_r = fs.tool.shaft_radius_mm
    nearest = np.inf
    for spec, sign in zip(fs.fixtures, fs.signs):
        if sign < 0:
            continue  # keep-in regions do not hold the shaft
        mesh = meshes[{"stapes": "ball"}.get(spec.name, spec.name)]
        clearance = open3d_shaft_clearance(
            mesh.vertices, mesh.faces, res.tip_mm, res.shaft_end_mm, shaft_r + spec.margin_mm
        )
        assert clearance.min() >= -TOLERANCE_MM, (spec.name, clearance.min())
        nearest = min(nearest, clearance.min())
    assert nearest <= 1.0  # the lever does bring the shaft to a structure
