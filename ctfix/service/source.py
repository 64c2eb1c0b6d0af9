"""What ``ctfix serve`` guards: the fixture controller built from its SOURCE argument."""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import numpy as np

from ctfix.bounds import coordinate_refusal
from ctfix.covtree import CovarianceTree
from ctfix.errors import InputError
from ctfix.mesh import load_mesh
from ctfix.register.transform import load_json
from ctfix.runtime.control import ControlConfig, FixtureController
from ctfix.runtime.robot.base import Robot
from ctfix.runtime.robot.table import RobotTable
from ctfix.runtime.tick import make_controller
from ctfix.runtime.tool import ToolModel
from ctfix.runtime.virtual_fixtures.mesh import MeshFixture, fixture_refusal
from ctfix.runtime.virtual_fixtures.set import FixtureSet, load_fixture_set


def controller_from_source(
    source: str | os.PathLike,
    T_mesh_from_robot: np.ndarray,
    tool_radius_mm: float = 0.0,
    rate_hz: float = 1000.0,
    trees: dict[str, CovarianceTree] | None = None,
    robot_keys: dict | None = None,
    without_covariance: bool = False,
    registration_file: str | os.PathLike | None = None,
) -> tuple[FixtureController, list[str], dict[str, CovarianceTree]]:
    """Build the controller that guards ``source`` for a robot registered by ``T_mesh_from_robot``.

    A mesh file (.stl, .ply, .obj, .off) or a tree ``.npz`` from ``ctfix build`` is one
    keep-out fixture at margin 0, named after the file's stem, as ``ctfix simulate``
    uses it. A fixture set (``.toml``, :func:`ctfix.runtime.virtual_fixtures.set.load_fixture_set`) is
    every fixture of it, with its margins, roles, slow zones and tool; it is loaded once
    per process, so a new registration does not rebuild its trees.

    Parameters
    ----------
    source : path
        Mesh file, tree ``.npz`` or fixture set ``.toml``.
    T_mesh_from_robot : numpy.ndarray
        4x4 transform from the robot base frame to the mesh frame (the registration).
    tool_radius_mm : float
        Burr radius kept clear of every surface (for a fixture set, when not 0, instead
        of its ``[tool]`` burr radius).
    rate_hz : float
        The control rate the controller is configured for.
    trees : dict, optional
        Trees by fixture name from an earlier call for the same source: a new
        registration reuses them instead of loading and building them again.
    robot_keys : dict, optional
        ``[robot]`` keys (:mod:`ctfix.runtime.robot.table`) overriding a fixture set's
        ``[robot]`` (default: that table, else the Mark I).
    without_covariance : bool
        ``T_mesh_from_robot`` came without a covariance (from OpenIGTLink): a set whose
        margins carry a registration's uncertainty is inflated for its
        ``[registration] fallback_tre_mm`` instead
        (:meth:`~ctfix.runtime.virtual_fixtures.set.FixtureSet.with_fallback_registration`).
    registration_file : path, optional
        The transform JSON ``T_mesh_from_robot`` was read from (``serve --registration``):
        a set with ``[registration]`` takes its covariance instead of the table's file's
        (or, when it carries none, the table's ``fallback_tre_mm``), so the margins carry
        the uncertainty of the registration in use.

    Returns
    -------
    controller : FixtureController
    fixture_names : list of str
        One name per fixture, in the controller's order (its ``fixture_names``).
    trees : dict of str to CovarianceTree
        The trees by fixture name (their meshes are in the mesh frame).

    Raises
    ------
    InputError
        Unknown or unreadable source, a mesh a fixture cannot guard (not watertight,
        inside out), or a robot :func:`~ctfix.runtime.robot.examples.make_robot` refuses.
    """
    path = Path(source)
    if path.suffix.lower() == ".toml":
        registration = None if registration_file is None else str(Path(registration_file).resolve())
        fixture_set = _fixture_set(str(path.resolve()), tool_radius_mm or None, without_covariance, registration)
        robot = _robot((fixture_set.robot or RobotTable()).overridden(**(robot_keys or {})))
        fixtures = [fixture_set.mesh_fixtures(np.asarray(T_mesh_from_robot, float))]
        controller = make_controller(robot, fixtures, fixture_set.control_config(ControlConfig(rate_hz=rate_hz)))
        return controller, list(controller.fixture_names), dict(zip(fixture_set.names, fixture_set.trees))
    robot = _robot(RobotTable().overridden(**(robot_keys or {})))
    name = path.name.split(".")[0]
    if trees is None or name not in trees:
        trees = {name: _load_tree(path)}
    fixtures = [MeshFixture(trees[name], np.asarray(T_mesh_from_robot, float), name=name)]
    config = ControlConfig(rate_hz=rate_hz).with_tool(ToolModel(burr_radius_mm=tool_radius_mm))
    controller = make_controller(robot, fixtures, config)
    return controller, list(controller.fixture_names), trees


@functools.lru_cache(maxsize=4)
def _robot(table: RobotTable) -> Robot:
    """The robot of a ``[robot]`` table, made once per process (a registration from Slicer
    rebuilds the fixtures, not the robot's model)."""
    return table.make()


@functools.lru_cache(maxsize=4)
def _fixture_set(
    path: str, burr_radius_mm: float | None, without_covariance: bool = False, registration: str | None = None
) -> FixtureSet:
    if without_covariance:
        return _fixture_set(path, burr_radius_mm, False, registration).with_fallback_registration()
    return load_fixture_set(path, burr_radius_mm=burr_radius_mm, registration_file=registration)


def _load_tree(path: Path) -> CovarianceTree:
    suffix = path.suffix.lower()
    tree = CovarianceTree.load(path) if suffix == ".npz" else CovarianceTree.build(load_mesh(path), source=path)
    refusal = fixture_refusal(tree)
    if refusal:
        raise InputError(path, refusal)
    return tree


def registration_problem(T_mesh_from_robot: np.ndarray, tolerance: float = 1e-4) -> str | None:
    """Why ``T_mesh_from_robot`` cannot be a registration, or None: it must be a finite
    rigid transform (orthonormal rotation, determinant +1, last row 0 0 0 1, a translation
    within :data:`ctfix.bounds.MAX_COORDINATE_MM`); the
    tolerance admits float32 round-off, as OpenIGTLink carries transforms in float32."""
    T = np.asarray(T_mesh_from_robot, float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return "transform must be a finite 4x4 matrix"
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > tolerance:
        return f"last row is {T[3].tolist()}, not [0, 0, 0, 1]"
    R = T[:3, :3]
    error = float(np.abs(R.T @ R - np.eye(3)).max())
    if error > tolerance or np.linalg.det(R) < 0:
        return (
            f"rotation is not a proper rotation (|R'R - I| = {error:.2g}, det {np.linalg.det(R):.4g}); "
            "scaling, shear and reflection are refused"
        )
    return coordinate_refusal(T[:3, 3], "its translation's components")


def rigid(T_mesh_from_robot: np.ndarray) -> np.ndarray:
    """The nearest exact rigid transform (rotation by SVD), for a matrix that passed
    :func:`registration_problem` within its float32 tolerance. A matrix already rigid to
    rounding is returned as it is, so a registration file means the same bits everywhere."""
    T = np.array(T_mesh_from_robot, float)
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-12 or (T[3] != [0.0, 0.0, 0.0, 1.0]).any():
        U, _, Vt = np.linalg.svd(R)
        T[:3, :3] = U @ Vt
        T[3] = [0.0, 0.0, 0.0, 1.0]
    return T


def load_registration(path: str | os.PathLike) -> np.ndarray:
    """Read ``T_mesh_from_robot`` from a transform JSON (``ctfix register`` writes one).

    A JSON named ``T_<to>_from_<from>`` with ``<to>`` other than ``mesh`` maps the other
    way (e.g. ``T_robot_from_mesh``) and is refused rather than silently inverted.

    Raises
    ------
    InputError
        Unreadable, not a 4x4 transform, named for the other direction, or not rigid.
    """
    T = load_json(path)
    try:
        name = str(json.loads(Path(path).read_text()).get("name", ""))
    except (OSError, ValueError, AttributeError):
        name = ""
    if name.startswith("T_") and "_from_" in name and not name.startswith("T_mesh_from_"):
        raise InputError(path, f"transform is {name}; ctfix serve needs T_mesh_from_robot (robot base to mesh)")
    problem = registration_problem(T)
    if problem:
        raise InputError(path, problem)
    return rigid(T)
