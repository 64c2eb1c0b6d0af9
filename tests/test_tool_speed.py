"""The tool speed limit: no point of the tool moves farther per axis in a tick than it allows.

Checked on the controller's command with the robot's own point Jacobians
(``MarkI.point_jacobian``, itself checked against finite differences in test_tool_model.py),
at random configurations, pushes and shaft points, for the reference and the compiled tick.
"""

import numpy as np
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from ctfix.covtree import CovarianceTree
from ctfix.mesh import Mesh
from ctfix.runtime.control import ControlConfig, FixtureController
from ctfix.runtime.robot import MarkI
from ctfix.runtime.tick import CompiledController
from ctfix.runtime.virtual_fixtures.mesh import MeshFixture

ROBOT = MarkI()
_ball = trimesh.creation.icosphere(subdivisions=3, radius=8.0)
TREE = CovarianceTree.build(Mesh(np.asarray(_ball.vertices, float), np.asarray(_ball.faces)))


@settings(max_examples=25, deadline=None)
@given(
    side=st.lists(st.floats(-20.0, 20.0), min_size=2, max_size=2),
    height=st.floats(8.3, 30.0),
    roll=st.floats(-0.5, 0.5),
    tilt=st.floats(-0.4, 0.4),
    push=st.lists(st.floats(-400.0, 400.0), min_size=6, max_size=6),
    speed=st.sampled_from([50.0, 100.0]),
    compiled=st.booleans(),
)
def test_no_tool_point_outruns_the_limit(side, height, roll, tilt, push, speed, compiled):
    control = ControlConfig(shaft_length_mm=50.0, shaft_radius_mm=1.0, max_tool_speed_mm_s=speed)
    q = ROBOT.ik_tip(np.array([0.0, 0.0, -150.0]), roll, tilt)
    T_mesh_from_robot = np.eye(4)
    # The tip above the ball (radius 8) or beside it, the shaft rising away from it.
    T_mesh_from_robot[:3, 3] = np.array([side[0], side[1], height]) - ROBOT.tip(q)
    fixture = MeshFixture(TREE, T_mesh_from_robot)
    kind = CompiledController if compiled else FixtureController
    ctl = kind(ROBOT, [fixture], control)
    wrench = np.asarray(push) * np.array([1, 1, 1, 100, 100, 100])
    res = ctl.tick(q, ctl.desired_from_wrench(wrench))
    assert not res.fail_safe, res.status
    step = speed * control.dt
    for t in np.linspace(0.0, 1.0, 7):
        moved = ROBOT.point_jacobian(q, t * control.shaft_length_mm) @ res.dq
        assert np.abs(moved).max() <= step * (1 + 1e-9) + 1e-12, (t, moved, step)


def test_the_limit_binds_under_a_hard_push():
    # Free space: a 40 N push asks for 0.4 mm per tick; the limit holds it to 0.1 mm per axis.
    control = ControlConfig()
    ctl = FixtureController(ROBOT, [], control)
    q = ROBOT.home()
    res = ctl.tick(q, ctl.desired_from_wrench(np.array([40.0, 0.0, 0.0, 0.0, 0.0, 0.0])))
    moved = ROBOT.jacobian(q)[:3] @ res.dq
    np.testing.assert_allclose(moved[0], control.max_tool_speed_mm_s * control.dt, rtol=1e-6)


def test_a_nonpositive_limit_is_refused():
    import pytest

    for bad in (0.0, -1.0, 49.0, float("inf"), float("nan")):  # v_max is 50 mm/s
        with pytest.raises(ValueError, match="max_tool_speed_mm_s"):
            ControlConfig(max_tool_speed_mm_s=bad)
