"""The [robot] table in fixture sets and pipelines (CLI keys override it), and a fixture set
simulated with an arm: the Panda with burr and shaft in the phantom's mastoidectomy set,
clearance per structure checked by Open3D (nsamples=5), joints within limits."""

from dataclasses import replace

import numpy as np
import pytest
from conftest import MASTOIDECTOMY
from open3d_oracle import open3d_shaft_clearance, open3d_signed_distance
from test_fixture_set import scene_meshes, write_set
from test_urdf_control import check_joint_limits

from ctfix.errors import InputError
from ctfix.mesh import load_mesh
from ctfix.pipeline.schema import parse_pipeline
from ctfix.runtime.control import ControlConfig
from ctfix.runtime.robot.table import RobotTable, resolve_robot
from ctfix.runtime.tool import ToolModel
from ctfix.runtime.virtual_fixtures.set import load_fixture_set
from ctfix.sim.run import SimConfig
from ctfix.sim.set_run import simulate_set
from ctfix.sim.stage import EvaluateConfig, run_stage

TOLERANCE_MM = 0.05
SMALL_SET = """
structures = "structures"
[tool]
burr_radius_mm = 1.0
[[fixture]]
structure = "ball"
role = "keep_out"
margin_mm = 0.5
"""
PANDA_TABLE = '\n[robot]\nrobot = "panda"\ntool_frame = "panda_hand"\ntool_offset_mm = [0, 0, 100]\n'


@pytest.fixture(scope="module")
def small_set(tmp_path_factory):
    folder = tmp_path_factory.mktemp("robot_set")
    meshes = {"ball": scene_meshes()["ball"]}
    return write_set(folder, SMALL_SET + PANDA_TABLE, meshes)


def test_a_fixture_sets_robot_table_is_read(small_set, tmp_path):
    fixture_set = load_fixture_set(small_set)
    assert fixture_set.robot == RobotTable("panda", "panda_hand", None, (0.0, 0.0, 100.0))
    assert load_fixture_set(write_set(tmp_path, SMALL_SET, {"ball": scene_meshes()["ball"]})).robot is None


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ('robot = "panda"\ntool = "x"', "unknown key robot.tool"),
        ("robot = 5", "robot.robot must be str"),
        ("robot = 'panda'\ntool_offset_mm = [1, 2]", "tool_offset_mm must be three finite numbers"),
    ],
)
def test_a_bad_robot_table_is_refused_naming_the_key(tmp_path, table, message):
    path = write_set(tmp_path, SMALL_SET + "\n[robot]\n" + table, {"ball": scene_meshes()["ball"]})
    with pytest.raises(InputError, match=message):
        load_fixture_set(path)


def test_command_keys_override_the_table_key_by_key():
    table = RobotTable("panda", "panda_hand", None, (0.0, 0.0, 100.0))
    same = resolve_robot(EvaluateConfig(tool_offset_mm=(0, 0, 50)), table)
    assert same == RobotTable("panda", "panda_hand", None, (0.0, 0.0, 50.0))
    # Another robot drops the table's frames and offset: they name the Panda's links.
    assert resolve_robot(EvaluateConfig(robot="ur5"), table) == RobotTable("ur5")
    assert resolve_robot(EvaluateConfig(), table) == table
    assert resolve_robot(EvaluateConfig(), None) == RobotTable("markI")


def test_a_pipelines_robot_table_reaches_the_evaluate_stage(tmp_path):
    urdf = tmp_path / "arm.urdf"
    pipeline = parse_pipeline({"robot": {"robot": "arm.urdf", "tool_frame": "tool0"}}, tmp_path / "p.toml")
    assert (pipeline.evaluate.robot, pipeline.evaluate.tool_frame) == (str(urdf), "tool0")
    given = parse_pipeline({"robot": {"robot": "panda"}, "evaluate": {"robot": "ur5"}}, tmp_path / "p.toml")
    assert given.evaluate.robot == "ur5"
    assert parse_pipeline({}, tmp_path / "p.toml").evaluate.robot is None
    # Keys the pipeline does not name stay unset, so a fixture set's own apply later.
    only = parse_pipeline({"robot": {"robot": "panda"}}, tmp_path / "p.toml").evaluate
    assert only.robot == "panda" and only.tool_offset_mm is None and only.tool_frame is None
    with pytest.raises(InputError, match="unknown key robot.frame"):
        parse_pipeline({"robot": {"frame": "x"}}, tmp_path / "p.toml")


def test_simulate_takes_the_sets_robot_unless_the_option_names_another(small_set, tmp_path):
    config = EvaluateConfig(fixtures=str(small_set), duration_s=0.05)
    panda = run_stage(config, {}, tmp_path / "panda").metrics
    assert (panda["robot"], panda["joints"]) == ("panda", 7)
    ur5 = run_stage(replace(config, robot="ur5"), {}, tmp_path / "ur5").metrics
    assert (ur5["robot"], ur5["joints"]) == ("ur5", 6)
    mark_i = run_stage(replace(config, robot="markI"), {}, tmp_path / "markI").metrics
    assert "robot" not in mark_i  # the Mark I's outputs as before
    with pytest.raises(InputError, match="no link 'flange' for the tool frame"):
        run_stage(replace(config, tool_frame="flange"), {}, tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("scenario", ["random", "lever"])
def test_the_panda_keeps_burr_and_shaft_clear_in_the_mastoidectomy_set(mastoid_run, scenario):
    out, _ = mastoid_run
    path = MASTOIDECTOMY.parent / "fixture_sets" / "mastoidectomy.toml"
    fixture_set = load_fixture_set(path, structures_dir=out / "structures")
    robot = RobotTable("panda").make()
    tool = ToolModel(burr_radius_mm=fixture_set.tool.burr_radius_mm, shaft_radius_mm=0.5, shaft_length_mm=60.0)
    control = fixture_set.control_config(ControlConfig().with_tool(tool))
    duration = 1.5 if scenario == "random" else 1.0
    res = simulate_set(fixture_set, SimConfig(scenario=scenario, duration_s=duration, seed=0), control, robot=robot)
    assert res.metrics["robot"] == "panda" and res.metrics["fail_safe_stops"] == 0
    check_joint_limits(robot, res.q)
    nearest = np.inf
    for spec in fixture_set.fixtures:
        mesh = load_mesh(spec.source)
        sign = 1.0 if spec.role == "keep_out" else -1.0
        offset = spec.margin_mm + tool.burr_radius_mm
        tip = sign * open3d_signed_distance(mesh.vertices, mesh.faces, res.tip_mm) - offset
        assert tip.min() >= -TOLERANCE_MM, (spec.name, tip.min())
        nearest = min(nearest, tip.min())
        if spec.role == "keep_out":  # the shaft is guarded by the keep-out structures
            offset = spec.margin_mm + tool.shaft_radius_mm
            along = open3d_shaft_clearance(mesh.vertices, mesh.faces, res.tip_mm, res.shaft_end_mm, offset)
            assert along.min() >= -TOLERANCE_MM, (spec.name, along.min())
    assert nearest <= (1.0 if scenario == "random" else 5.0)  # the pushes do work the margins
