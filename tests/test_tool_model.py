"""The whole tool's building blocks: the tool model and the Jacobian of a point of the tool."""

import dataclasses

import numpy as np
import pytest
from conftest import examples
from hypothesis import given, settings
from hypothesis import strategies as st

from ctfix.runtime.robot import MarkI, MarkIGeometry
from ctfix.runtime.tool import MAX_RADIUS_MM, MAX_SHAFT_LENGTH_MM, ToolModel


# -- ToolModel --------------------------------------------------------------------------
def test_defaults_are_the_tip_alone():
    tool = ToolModel()
    assert (tool.burr_radius_mm, tool.shaft_radius_mm, tool.shaft_length_mm) == (0.0, 0.0, 0.0)
    assert not tool.has_shaft
    a, b = tool.shaft_segment([1.0, 2.0, 3.0], [0.0, 0.0, -1.0])
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("field", ["burr_radius_mm", "shaft_radius_mm", "shaft_length_mm"])
@pytest.mark.parametrize("value", [-0.1, np.nan, np.inf, -np.inf, "2", None, True, 1e9])
def test_bad_sizes_are_refused_by_name(field, value):
    with pytest.raises(ValueError, match=field):
        ToolModel(**{field: value})


@pytest.mark.parametrize(
    "field, upper",
    [("burr_radius_mm", MAX_RADIUS_MM), ("shaft_radius_mm", MAX_RADIUS_MM), ("shaft_length_mm", MAX_SHAFT_LENGTH_MM)],
)
def test_bounds_are_inclusive(field, upper):
    assert getattr(ToolModel(**{field: upper}), field) == upper
    assert getattr(ToolModel(**{field: 0}), field) == 0.0
    with pytest.raises(ValueError, match=field):
        ToolModel(**{field: np.nextafter(upper, np.inf)})


def test_sizes_become_floats_and_the_model_is_frozen():
    tool = ToolModel(burr_radius_mm=np.int64(2), shaft_radius_mm=np.float32(1.5), shaft_length_mm=60)
    assert all(type(v) is float for v in (tool.burr_radius_mm, tool.shaft_radius_mm, tool.shaft_length_mm))
    with pytest.raises(dataclasses.FrozenInstanceError):
        tool.shaft_length_mm = 10.0
    with pytest.raises(ValueError, match="shaft_length_mm"):
        dataclasses.replace(tool, shaft_length_mm=-1.0)  # replace runs the same checks


def test_a_shaft_wider_than_the_burr_is_allowed_unless_refused():
    sheathed = ToolModel(burr_radius_mm=1.0, shaft_radius_mm=2.5, shaft_length_mm=60.0)
    assert sheathed.shaft_radius_mm > sheathed.burr_radius_mm
    with pytest.raises(ValueError, match="shaft_radius_mm"):
        ToolModel(burr_radius_mm=1.0, shaft_radius_mm=2.5, shaft_length_mm=60.0, allow_wide_shaft=False)
    ToolModel(burr_radius_mm=2.5, shaft_radius_mm=2.5, shaft_length_mm=60.0, allow_wide_shaft=False)
    ToolModel(burr_radius_mm=1.0, shaft_radius_mm=2.5, allow_wide_shaft=False)  # no shaft: nothing to compare
    with pytest.raises(ValueError, match="allow_wide_shaft"):
        ToolModel(allow_wide_shaft="no")


@settings(max_examples=examples(50), deadline=None)
@given(
    tip=st.tuples(*[st.floats(-500, 500)] * 3).map(np.array),
    axis=st.tuples(*[st.floats(-1, 1)] * 3).map(np.array).filter(lambda v: np.linalg.norm(v) > 1e-6),
    scale=st.floats(1e-3, 1e3),
    length=st.floats(0.0, MAX_SHAFT_LENGTH_MM),
)
def test_shaft_segment_runs_back_from_the_tip(tip, axis, scale, length):
    tool = ToolModel(burr_radius_mm=2.0, shaft_radius_mm=1.0, shaft_length_mm=length)
    a, b = tool.shaft_segment(tip, scale * axis)  # the axis need not be unit
    np.testing.assert_array_equal(a, tip)
    assert np.linalg.norm(b - a) == pytest.approx(length, abs=1e-9)
    unit = axis / np.linalg.norm(axis)
    np.testing.assert_allclose(b, tip - length * unit, atol=1e-9)
    t = np.array([0.0, 0.25, 1.0])
    np.testing.assert_allclose(tool.shaft_offset_mm(t), t * length)
    a[0] += 1.0  # the segment does not alias the caller's tip
    assert a[0] != tip[0]


@pytest.mark.parametrize("tip, axis", [([0, 0], [0, 0, 1]), ([0, 0, np.nan], [0, 0, 1]), ([0, 0, 0], [0, 0, 0])])
def test_bad_tip_or_axis_is_refused(tip, axis):
    with pytest.raises(ValueError, match="axis|3-vectors"):
        ToolModel(shaft_length_mm=10.0).shaft_segment(np.array(tip, float), np.array(axis, float))


# -- Jacobian of a point of the tool --------------------------------------------------------
workspace = st.tuples(
    *[st.floats(-40, 40)] * 3, st.floats(-np.deg2rad(170), np.deg2rad(170)), st.floats(-1.0, 1.0)
).map(np.array)


def tool_point(robot, q, offset_mm):
    return robot.tip(q) - offset_mm * robot.tool_axis(q)


@settings(max_examples=examples(60), deadline=None)
@given(joints=workspace, offset=st.floats(-20.0, 300.0), perturbed=st.booleans())
def test_point_jacobian_matches_finite_differences(joints, offset, perturbed):
    robot = MarkI(MarkIGeometry().perturbed(2.0, seed=3) if perturbed else MarkIGeometry())
    q = robot.home() + joints
    Js = robot.point_jacobian(q, offset)
    assert Js.shape == (3, 5)
    h = 1e-6  # central differences: truncation ~h^2, rounding ~1e-16 * 400 mm / h ~ 4e-8
    for k in range(5):
        dq = np.zeros(5)
        dq[k] = h
        fd = (tool_point(robot, q + dq, offset) - tool_point(robot, q - dq, offset)) / (2 * h)
        np.testing.assert_allclose(Js[:, k], fd, atol=1e-6, rtol=0)


def test_point_jacobian_at_the_tip_and_along_the_shaft():
    robot = MarkI()
    q = robot.home() + np.array([10.0, -5.0, 3.0, 0.7, 0.4])
    J = robot.jacobian(q)
    np.testing.assert_array_equal(robot.point_jacobian(q, 0.0), J[:3])
    # Affine in the offset; the roll and tilt columns change, the delta stage's do not
    # (it only translates the tool).
    J30, J60 = robot.point_jacobian(q, 30.0), robot.point_jacobian(q, 60.0)
    np.testing.assert_allclose(J60 - J[:3], 2 * (J30 - J[:3]), atol=1e-12)
    np.testing.assert_allclose(J60[:, :3], J[:3, :3], atol=1e-12)
    assert np.abs(J60[:, 3:] - J[:3, 3:]).max() > 1.0
    # The wrist centre, tool_mm behind the tip, does not move with roll or tilt.
    np.testing.assert_allclose(robot.point_jacobian(q, robot.geometry.tool_mm)[:, 3:], 0.0, atol=1e-9)
    with pytest.raises(ValueError, match="offset"):
        robot.point_jacobian(q, np.nan)
