"""The evaluate stage: drive the simulated robot (the Mark I, or an arm from URDF) against
the mesh fixture and report penetration, tick times and mode switches (what ``ctfix
simulate`` runs)."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ctfix.atomic import check_output_folder
from ctfix.config import Config, option
from ctfix.covtree import CovarianceTree
from ctfix.errors import InputError
from ctfix.manifest import Manifest
from ctfix.mesh import load_mesh
from ctfix.register.transform import load_json
from ctfix.runtime.control import MAX_JOINTS, ControlConfig
from ctfix.runtime.robot.examples import ROBOT_NAMES
from ctfix.runtime.robot.markI import MarkI
from ctfix.runtime.robot.table import checked_offset, resolve_robot, robot_option
from ctfix.runtime.solver import SOLVERS
from ctfix.runtime.tool import ToolModel, tool_of, tool_option
from ctfix.runtime.virtual_fixtures.mesh import fixture_refusal, scale_refusal
from ctfix.runtime.virtual_fixtures.set import load_fixture_set
from ctfix.sim.registration_error import true_poses
from ctfix.sim.run import SimConfig, simulate, write_outputs
from ctfix.sim.scenarios import SCENARIOS
from ctfix.sim.set_run import simulate_set
from ctfix.stage import Stage

# Beyond this a run is a mistake (hours of simulated time), not a test.
MAX_TICKS = 10_000_000


@dataclass(frozen=True)
class EvaluateConfig(Config):
    """``ctfix simulate`` options and the ``[evaluate]`` table."""

    scenario: str = option("random", "Hand motion: " + ", ".join(SCENARIOS) + ".", choices=SCENARIOS)
    duration_s: float = option(5.0, "Simulated time, s.", ge=0.001, le=3600.0, aliases=("--duration",))
    rate_hz: float = option(1000.0, "Control rate, Hz.", ge=1.0, le=100_000.0, aliases=("--rate",))
    seed: int = option(0, "Random seed of the scenario.")
    tool_radius_mm: float = tool_option("burr_radius_mm", "Burr radius, mm.", aliases=("--tool-radius",))
    shaft_length_mm: float = tool_option(
        "shaft_length_mm",
        "Guarded shaft length behind the burr, mm (0: the tip alone; a fixture set's [tool] length wins).",
        aliases=("--shaft-length",),
    )
    shaft_radius_mm: float = tool_option("shaft_radius_mm", "Shaft radius, mm.", aliases=("--shaft-radius",))
    solver: str = option(
        "numba",
        "QP solver: numba (exact active set; the compiled tick), daqp or osqp (the Python reference tick).",
        choices=SOLVERS,
    )
    calibration_error_mm: float = option(
        0.0, "Length errors of the simulated robot against its model, mm.", ge=0.0, le=10.0
    )
    fixtures: str | None = option(
        None, "Fixture set (TOML): drive against every structure of it instead of the mesh.", path=True
    )
    start_fixture: str | None = option(
        None, "The forbidden scenario: the fixture whose forbidden side the tool starts on (default: the first)."
    )
    start_depth_mm: float = option(
        1.0, "The forbidden scenario: how far past the margin the tool starts, mm.", gt=0.0, le=100.0
    )
    max_recovery_mm: float = option(
        2.0,
        "Deepest past a margin the tool is pushed back from; deeper, the robot is stopped (fail-safe).",
        gt=0.0,
        le=100.0,
    )
    registration_error: str | None = option(
        None,
        "With --fixtures: the structures' true pose differs from the registered one by this transform JSON "
        "(T_registered_from_true), or by the errors of fresh simulated scans registered by ctfix (sample).",
    )
    trials: int = option(1, "With --registration-error sample: registration errors measured.", ge=1, le=10_000)
    robot: str | None = robot_option(
        "robot",
        doc="The simulated robot: " + ", ".join(ROBOT_NAMES) + ", or a URDF file "
        "(default: a fixture set's or the pipeline's [robot], else markI).",
    )
    tool_frame: str | None = robot_option("tool_frame")
    base_frame: str | None = robot_option("base_frame")
    tool_offset_mm: tuple[float, float, float] | None = robot_option("tool_offset_mm")

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "tool_offset_mm", checked_offset(self.tool_offset_mm))
        ticks = self.duration_s * self.rate_hz
        if ticks > MAX_TICKS:
            raise ValueError(f"duration_s x rate_hz = {ticks:,.0f} ticks, more than {MAX_TICKS:,}")

    @property
    def tool(self) -> ToolModel:
        """The burr and shaft these options give (a fixture set's ``[tool]`` may replace them)."""
        return tool_of(self)


def load_fixture_tree(path: str | os.PathLike) -> CovarianceTree:
    """A tree ``.npz`` (it embeds its mesh), or a mesh file whose tree is built here.

    Raises
    ------
    InputError
        Unreadable file, a mesh not in millimetres, or one no fixture can guard (open or
        inside out).
    """
    path = Path(path)
    if path.suffix.lower() == ".npz":
        tree = CovarianceTree.load(path)
    else:
        mesh = load_mesh(path)
        # Before the build: far out, float32 files merge vertices and the mesh only looks open.
        scale = scale_refusal(mesh.vertices)
        if scale:
            raise InputError(path, scale)
        tree = CovarianceTree.build(mesh, source=path)
    refusal = fixture_refusal(tree)
    if refusal:
        raise InputError(path, refusal)
    return tree


def registration_error(truth_path, estimate_path) -> np.ndarray | None:
    """``T_true_from_registered``, when the registration is of a simulated scan whose
    true pose is known; None otherwise."""
    if truth_path is None or estimate_path is None:
        return None
    return load_json(truth_path) @ np.linalg.inv(load_json(estimate_path))


def run_stage(config: EvaluateConfig, inputs: dict, folder, progress=None) -> Manifest:
    """The registered stage: ``trajectory.npz``, ``metrics.json``, plots and
    ``manifest.json`` in ``folder``.

    With ``config.fixtures`` the tool is driven against that fixture set (its structures
    from the ``structures`` input when a pipeline made them, else from the set's own
    folder; its burr radius replaced by ``tool_radius_mm`` when that is set); otherwise
    against the ``tree`` input's mesh.

    In a pipeline with a register stage (the ``registration`` input), a set's
    ``[registration]`` is that stage's result (its file, and the ``mesh`` input as the
    mesh it is of); and with the simulated scan's truth (``scan_truth``) and no
    ``registration_error``, the structures' true pose is the one that scan's registration
    missed (one trial), as the single-mesh form's ``penetration_true_mm`` is measured.
    """
    check_output_folder(folder, [inputs.get("tree"), config.fixtures])
    fixture_set = None
    if config.fixtures is not None:
        structures, registration = inputs.get("structures"), inputs.get("registration")
        fixture_set = load_fixture_set(
            config.fixtures,
            structures_dir=None if structures is None else Path(structures).parent,
            burr_radius_mm=config.tool_radius_mm or None,
            registration_file=registration,
            registration_mesh=None if registration is None else inputs.get("mesh"),
        )
    robot = resolve_robot(config, None if fixture_set is None else fixture_set.robot).make()
    arm = None if isinstance(robot, MarkI) else robot
    if arm is not None:
        if config.calibration_error_mm:
            raise InputError(None, f"--calibration-error-mm perturbs the Mark I's geometry, not {robot.name}'s")
        if robot.n_joints > MAX_JOINTS:
            raise InputError(robot.urdf, f"{robot.n_joints} joints; the controller drives at most {MAX_JOINTS}")
    sim = SimConfig(
        scenario=config.scenario,
        duration_s=config.duration_s,
        seed=config.seed,
        calibration_error_mm=config.calibration_error_mm,
        start_fixture=config.start_fixture,
        start_depth_mm=config.start_depth_mm,
    )
    control = ControlConfig(
        rate_hz=config.rate_hz, solver=config.solver, max_recovery_mm=config.max_recovery_mm
    ).with_tool(config.tool)
    manifest = Manifest(stage="evaluate", parameters=asdict(config))
    if fixture_set is not None:
        control = fixture_set.control_config(replace(control, tool_radius_mm=0.0))
        poses, error = None, None
        truth = registration_error(inputs.get("scan_truth"), inputs.get("registration"))
        if config.registration_error is not None:
            poses, error = true_poses(config.registration_error, fixture_set, config.trials, config.seed)
        elif truth is not None:
            poses, error = [np.linalg.inv(truth)], {"source": str(inputs["scan_truth"])}
        result = simulate_set(fixture_set, sim, control, true_poses=poses, robot=arm)
        meshes = fixture_set.meshes
        if error is not None:
            result.metrics["registration_error"] = {**error, "trials": len(poses)}
        manifest.add_input("fixtures", config.fixtures)
    else:
        if config.registration_error is not None:
            raise InputError(config.registration_error, "--registration-error goes with --fixtures SET.toml")
        tree = load_fixture_tree(inputs["tree"])
        truth = registration_error(inputs.get("scan_truth"), inputs.get("registration"))
        result, meshes = simulate(tree, sim, control, T_true_from_registered=truth, robot=arm), tree.mesh
        manifest.add_input("tree", inputs["tree"])
    manifest.metrics = result.metrics
    manifest.outputs = {
        "metrics": "metrics.json",
        "trajectory": "trajectory.npz",
        "plots": ["distance.png", "ticks.png", "path.png"],
    }
    write_outputs(result, meshes, folder, manifest)
    return manifest


STAGE = Stage(
    name="evaluate",
    command="simulate",
    title="Fixture simulation",
    config=EvaluateConfig,
    run=run_stage,
    inputs=("tree",),
    optional=("registration", "scan_truth", "structures", "mesh"),
    outputs={"metrics": "metrics.json", "trajectory": "trajectory.npz"},
    figures=("distance.png", "ticks.png", "path.png"),
    summary={"penetration_max_mm": "penetration_mm.max", "tick_p99_us": "tick_us.p99"},
)
