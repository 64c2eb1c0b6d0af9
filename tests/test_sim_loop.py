"""The compiled simulation loop (ctfix.sim.loop) against the Python loop of ctfix.sim.run.drive.

Both drive a compiled controller over the same scenario, one in a single numba call and
one with a ``controller.tick`` per tick: the same joints, tips, modes, rows, stops and
switch logs on single meshes and a fixture set, with the burr, the shaft, a calibration
error, a start on the forbidden side and fixture buffers that must grow mid-run.
"""

from __future__ import annotations

import time
from dataclasses import asdict, replace

import numpy as np
import pytest
import trimesh
from test_fixture_set import build_scene

from ctfix.covtree import CovarianceTree
from ctfix.mesh import Mesh
from ctfix.runtime.control import ControlConfig
from ctfix.runtime.robot.markI import MarkIGeometry
from ctfix.runtime.tick import CompiledController
from ctfix.runtime.virtual_fixtures.mesh import MeshFixture
from ctfix.sim import loop
from ctfix.sim.run import Placement, SimConfig, drive, simulate
from ctfix.sim.scenarios import make_scenario
from ctfix.sim.set_run import simulate_set

AGREE = 1e-9


@pytest.fixture(scope="module")
def ball_tree():
    m = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    return CovarianceTree.build(Mesh(np.asarray(m.vertices, float), np.asarray(m.faces)))


@pytest.fixture(scope="module")
def scene_set(tmp_path_factory):
    return build_scene(tmp_path_factory.mktemp("loop_scene"))[0]


def assert_same_run(a, b):
    """Two SimResults of the same scenario: the same trajectory and logs."""
    assert np.abs(a.q - b.q).max() <= AGREE
    assert np.abs(a.tip_mm - b.tip_mm).max() <= AGREE
    for name in ("mode", "active_rows", "fail_safe"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.switches == b.switches and a.fixture_switches == b.fixture_switches
    assert np.allclose(a.signed_distance_mm, b.signed_distance_mm, rtol=0.0, atol=AGREE)
    if a.shaft_end_mm is not None:
        assert np.abs(a.shaft_end_mm - b.shaft_end_mm).max() <= AGREE
    assert (a.tick_us > 0).all() and (b.tick_us > 0).all()


@pytest.mark.parametrize(
    "scenario, control, config",
    [
        ("random", {}, {}),
        ("slide", {"tool_radius_mm": 1.0}, {}),
        ("lever", {"tool_radius_mm": 0.5, "shaft_radius_mm": 0.6, "shaft_length_mm": 40.0}, {}),
        ("forbidden", {"tool_radius_mm": 0.5}, {"start_depth_mm": 0.3}),
        ("random", {"tool_radius_mm": 0.5}, {"calibration_error_mm": 0.5}),
        ("random", {"tool_radius_mm": 0.5}, {"calibration_error_mm": 0.5, "tracked": False}),
    ],
)
def test_a_single_mesh_runs_the_same_compiled_and_in_python(ball_tree, scenario, control, config):
    control = ControlConfig(**control)
    runs = [
        simulate(ball_tree, SimConfig(scenario=scenario, duration_s=0.8, seed=3, python_loop=py, **config), control)
        for py in (True, False)
    ]
    assert_same_run(*runs)
    if scenario == "forbidden":
        assert runs[1].metrics["fixture_fraction"] > 0  # the recovery ran in the compiled loop


@pytest.mark.parametrize("scenario", ["random", "lever", "forbidden"])
def test_a_fixture_set_runs_the_same_compiled_and_in_python(scene_set, scenario):
    control = ControlConfig(shaft_length_mm=40.0, shaft_radius_mm=0.6) if scenario != "forbidden" else ControlConfig()
    runs = [
        simulate_set(scene_set, SimConfig(scenario=scenario, duration_s=1.0, seed=2, python_loop=py), control)
        for py in (True, False)
    ]
    assert_same_run(*runs)
    np.testing.assert_allclose(runs[0].clearance_mm, runs[1].clearance_mm, rtol=0.0, atol=AGREE)
    assert runs[1].metrics["fixtures"] == runs[0].metrics["fixtures"]
    assert runs[1].metrics["mode_switches"] == runs[0].metrics["mode_switches"] > 0


def _controller(tree, place, config, control, capacity=None):
    controller = CompiledController(place.model, [MeshFixture(tree, place.T_mesh_from_robot, 1.0)], control)
    if capacity is not None:
        controller.grow_buffers(capacity)  # room for 2 x capacity rows: the run must grow them
    return controller


def test_buffers_grown_mid_run_resume_the_same_tick(ball_tree):
    control = ControlConfig(tool_radius_mm=0.5, shaft_radius_mm=0.6, shaft_length_mm=40.0)
    config = SimConfig(scenario="lever", duration_s=0.6, seed=1)
    scenario = make_scenario("lever", ball_tree, config.duration_s, np.random.default_rng(1), 50.0, control.tool)
    place = Placement.at_start(scenario, config, MarkIGeometry())
    small = _controller(ball_tree, place, config, control, capacity=1)
    assert small.fixtures[0].buffers.A_out.shape[0] == 2
    grown = drive(small, place, scenario, config)
    assert small.fixtures[0].buffers.A_out.shape[0] > 2
    python = drive(_controller(ball_tree, place, config, control), place, scenario, replace(config, python_loop=True))
    assert np.abs(grown.q - python.q).max() <= AGREE
    np.testing.assert_array_equal(grown.rows, python.rows)
    assert grown.rows.max() > 2 + 5 + 6  # more fixture rows than the first buffers held


def test_a_real_robot_outside_its_workspace_is_the_same_error(ball_tree):
    control = ControlConfig()
    config = SimConfig(duration_s=0.1)
    scenario = make_scenario("random", ball_tree, 0.1, np.random.default_rng(0), 50.0, control.tool)
    place = Placement.at_start(scenario, config, MarkIGeometry())
    place = replace(place, q0=place.q0 + np.array([400.0, -400.0, 0.0, 0.0, 0.0]))
    errors = []
    for python_loop in (True, False):
        controller = _controller(ball_tree, place, config, control)
        assert loop.applies(controller, place)
        with pytest.raises(ValueError) as info:
            drive(controller, place, scenario, replace(config, python_loop=python_loop))
        errors.append(str(info.value))
    assert errors[0] == errors[1] == "delta stage configuration outside the workspace"


def test_tick_times_are_the_ticks_own(ball_tree):
    t0 = time.perf_counter()
    run = simulate(ball_tree, SimConfig(duration_s=0.5, seed=0), ControlConfig(tool_radius_mm=0.5))
    wall = time.perf_counter() - t0
    assert (run.tick_us > 0).all() and run.tick_us.sum() * 1e-6 < wall
    assert asdict(SimConfig())["python_loop"] is False
