"""Robots through the ``Robot`` protocol: the Mark I, the Panda, the UR5 and a small test arm
with prismatic, continuous and fixed joints, a side branch and a base frame.

Oracles independent of Pinocchio: central finite differences of each robot's own forward
kinematics (Jacobians at the tip and along the shaft), forward kinematics composed with
numpy from the URDF's ``<origin>``/``<axis>`` elements read with xml.etree, and limits read
from the same XML.
"""

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from conftest import examples
from hypothesis import given, settings
from hypothesis import strategies as st

from ctfix.errors import InputError
from ctfix.runtime.robot import MarkI, Robot, UrdfRobot, make_robot
from ctfix.runtime.robot.examples import EXAMPLES, example_urdf

H = 1e-5  # finite-difference step, joint units (rad or mm)
SHAFT_OFFSETS_MM = (0.0, 25.0, 150.0, -10.0)

# A 3-joint arm: revolute about z, prismatic along (0, 1, 1), continuous about x, then a fixed
# flange; a finger (mimic, off the chain) and a rotated mount link fixed to the root.
TEST_ARM = """<robot name="testarm">
  <link name="root"/><link name="mount"/><link name="l1"/><link name="l2"/><link name="l3"/>
  <link name="flange"/><link name="finger"/>
  <joint name="mount_joint" type="fixed"><parent link="root"/><child link="mount"/>
    <origin xyz="0.1 -0.2 0.05" rpy="0.3 -0.2 0.5"/></joint>
  <joint name="j1" type="revolute"><parent link="mount"/><child link="l1"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.0" velocity="1.5" effort="10"/></joint>
  <joint name="j2" type="prismatic"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.2 0 0" rpy="0 0.4 0"/><axis xyz="0 1 1"/>
    <limit lower="-0.05" upper="0.1" velocity="0.25" effort="10"/></joint>
  <joint name="j3" type="continuous"><parent link="l2"/><child link="l3"/>
    <origin xyz="0 0.1 0.05" rpy="0.2 0 0"/><axis xyz="1 0 0"/>
    <limit velocity="2.0" effort="10"/></joint>
  <joint name="flange_joint" type="fixed"><parent link="l3"/><child link="flange"/>
    <origin xyz="0.05 0 0.12" rpy="0 0.3 -0.6"/></joint>
  <joint name="finger_joint" type="prismatic"><parent link="l1"/><child link="finger"/>
    <origin xyz="0 0 0.1"/><axis xyz="1 0 0"/><limit lower="0" upper="0.02" velocity="0.1" effort="1"/>
    <mimic joint="j2"/></joint>
</robot>
"""
TEST_ARM_OFFSET_MM = (5.0, -3.0, 40.0)


@pytest.fixture(scope="module")
def test_arm_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("urdf") / "testarm.urdf"
    path.write_text(TEST_ARM)
    return path


@pytest.fixture(scope="module")
def robots(test_arm_path):
    return {
        "markI": MarkI(),
        "panda": make_robot("panda"),
        "ur5": make_robot("ur5"),
        "testarm": UrdfRobot(test_arm_path, "flange", "mount", TEST_ARM_OFFSET_MM),
    }


ROBOT_NAMES = ("markI", "panda", "ur5", "testarm")


def random_q(robot, u):
    """A configuration within the limits from unit numbers ``u`` (inside by 2 % of each
    range, so finite differences stay inside; continuous joints over a full turn)."""
    u = 0.02 + 0.96 * np.asarray(u[: robot.n_joints])
    finite = np.isfinite(robot.q_min) & np.isfinite(robot.q_max)
    lo, hi = np.where(finite, robot.q_min, -math.pi), np.where(finite, robot.q_max, math.pi)
    return lo + u * (hi - lo)


def markI_q(robot, u):
    """A Mark I configuration in its workspace: the tip moved around home, roll and tilt drawn."""
    tip = robot.tip(robot.home()) + 60.0 * (np.asarray(u[:3]) - 0.5)
    return robot.ik_tip(tip, roll=2.0 * (u[3] - 0.5), tilt=0.8 * (u[4] - 0.5))


def draw_q(robot, u):
    return markI_q(robot, u) if isinstance(robot, MarkI) else random_q(robot, u)


def fd_jacobian(robot, q, offset_mm=0.0):
    """Central differences of the point ``tip - offset * axis`` (rows 0-2) and of the
    tool orientation (rows 3-5: the axial vector of dR R^T)."""
    J = np.zeros((6, robot.n_joints))
    for j in range(robot.n_joints):
        dq = np.zeros(robot.n_joints)
        dq[j] = H
        T_plus, T_minus = robot.pose(q + dq), robot.pose(q - dq)
        s_plus = T_plus[:3, 3] - offset_mm * robot.tool_axis(q + dq)
        s_minus = T_minus[:3, 3] - offset_mm * robot.tool_axis(q - dq)
        J[:3, j] = (s_plus - s_minus) / (2 * H)
        W = (T_plus[:3, :3] - T_minus[:3, :3]) / (2 * H) @ T_plus[:3, :3].T
        J[3:, j] = 0.5 * np.array([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])
    return J


unit_vectors = st.lists(st.floats(0.0, 1.0), min_size=7, max_size=7)


@pytest.mark.parametrize("name", ROBOT_NAMES)
@settings(max_examples=examples(8), deadline=None)
@given(u=unit_vectors)
def test_jacobians_match_finite_differences(robots, name, u):
    robot = robots[name]
    q = draw_q(robot, u)
    J = robot.jacobian(q)
    assert J.shape == (6, robot.n_joints)
    np.testing.assert_allclose(J, fd_jacobian(robot, q), rtol=0, atol=1e-5)
    for offset in SHAFT_OFFSETS_MM:
        Js = robot.point_jacobian(q, offset)
        np.testing.assert_allclose(Js, fd_jacobian(robot, q, offset)[:3], rtol=0, atol=1e-5)


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_protocol_and_consistency(robots, name):
    robot = robots[name]
    assert isinstance(robot, Robot)
    assert robot.name == name
    for limits in (robot.q_min, robot.q_max, robot.qdot_max):
        assert limits.shape == (robot.n_joints,)
    assert np.all(robot.qdot_max > 0) and np.all(np.isfinite(robot.qdot_max))
    q = robot.home()
    assert q.shape == (robot.n_joints,)
    assert np.all((q > robot.q_min) & (q < robot.q_max)), "home strictly within the limits"
    rng = np.random.default_rng(3)
    for q in [robot.home(), *(draw_q(robot, rng.uniform(size=7)) for _ in range(5))]:
        T = robot.pose(q)
        tip, axis, J = robot.kinematics(q)
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(T[3], [0, 0, 0, 1])
        np.testing.assert_allclose(tip, robot.tip(q), atol=1e-9)
        np.testing.assert_allclose(tip, T[:3, 3], atol=1e-9)
        np.testing.assert_allclose(axis, robot.tool_axis(q), atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(axis), 1.0, atol=1e-12)
        np.testing.assert_allclose(J, robot.jacobian(q), atol=1e-9)
        np.testing.assert_allclose(robot.point_jacobian(q, 0.0), J[:3], atol=1e-9)
    with pytest.raises(ValueError, match="finite"):
        robot.point_jacobian(robot.home(), math.nan)


def test_named_arms():
    panda, ur5 = make_robot("panda"), make_robot("ur5")
    assert (panda.n_joints, ur5.n_joints) == (7, 6)
    assert panda.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))
    assert (panda.tool_frame, ur5.tool_frame) == ("panda_link8", "tool0")
    for arm in (panda, ur5):
        # Both homes hold the flange pointing down, above the base's plane.
        np.testing.assert_allclose(arm.tool_axis(arm.home()), [0, 0, -1], atol=1e-9)
        assert arm.tip(arm.home())[2] > 100.0


# -- forward kinematics and limits against the URDF's XML -------------------------------------


def rpy_matrix(rpy):
    r, p, y = rpy
    Rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    Ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    Rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def axis_angle(axis, angle):
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def numbers(text, default):
    return np.array([float(v) for v in text.split()]) if text else np.array(default, float)


def xml_joints(path):
    return {j.get("name"): j for j in ET.parse(path).getroot().findall("joint")}


def xml_fk_mm(path, base, tool, q_by_name, tool_offset_mm=(0, 0, 0)):
    """base-from-tip 4x4 in mm, composed from the XML: origin, then the joint's motion."""
    joints = xml_joints(path)
    by_child = {j.find("child").get("link"): j for j in joints.values()}
    path_joints, link = [], tool
    while link != base:
        joint = by_child[link]
        path_joints.append(joint)
        link = joint.find("parent").get("link")
    T = np.eye(4)
    for joint in reversed(path_joints):
        origin = joint.find("origin")
        step = np.eye(4)
        if origin is not None:
            step[:3, :3] = rpy_matrix(numbers(origin.get("rpy"), (0, 0, 0)))
            step[:3, 3] = 1000.0 * numbers(origin.get("xyz"), (0, 0, 0))
        motion = np.eye(4)
        axis = numbers(joint.find("axis").get("xyz"), (1, 0, 0)) if joint.find("axis") is not None else None
        if joint.get("type") in ("revolute", "continuous"):
            motion[:3, :3] = axis_angle(axis, q_by_name[joint.get("name")])
        elif joint.get("type") == "prismatic":
            motion[:3, 3] = q_by_name[joint.get("name")] * axis / np.linalg.norm(axis)
        T = T @ step @ motion
    tip = np.eye(4)
    tip[:3, 3] = tool_offset_mm
    return T @ tip


@pytest.mark.parametrize("name", ("panda", "ur5", "testarm"))
def test_forward_kinematics_match_the_urdf(robots, test_arm_path, name):
    robot = robots[name]
    path = test_arm_path if name == "testarm" else example_urdf(name)
    base = "mount" if name == "testarm" else EXAMPLES[name].base_frame
    rng = np.random.default_rng(11)
    for _ in range(5):
        q = random_q(robot, rng.uniform(size=7))
        expected = xml_fk_mm(path, base, robot.tool_frame, dict(zip(robot.joint_names, q)), robot.tool_offset_mm)
        np.testing.assert_allclose(robot.pose(q), expected, atol=1e-9)


@pytest.mark.parametrize("name", ("panda", "ur5", "testarm"))
def test_limits_read_from_the_urdf(robots, test_arm_path, name):
    robot = robots[name]
    joints = xml_joints(test_arm_path if name == "testarm" else example_urdf(name))
    for j, joint_name in enumerate(robot.joint_names):
        joint = joints[joint_name]
        limit = joint.find("limit")
        unit = 1000.0 if joint.get("type") == "prismatic" else 1.0  # m -> mm
        assert robot.qdot_max[j] == pytest.approx(unit * float(limit.get("velocity")), rel=1e-15)
        if joint.get("type") == "continuous":
            assert (robot.q_min[j], robot.q_max[j]) == (-math.inf, math.inf)
        else:
            assert robot.q_min[j] == pytest.approx(unit * float(limit.get("lower")), rel=1e-15)
            assert robot.q_max[j] == pytest.approx(unit * float(limit.get("upper")), rel=1e-15)


def test_base_frame_on_a_moving_link():
    """Panda from panda_link2: joints 3-7, poses relative to link 2 (joints 1-2 at zero)."""
    path = example_urdf("panda")
    whole, sub = UrdfRobot(path, "panda_link8"), UrdfRobot(path, "panda_link8", "panda_link2")
    link2 = UrdfRobot(path, "panda_link2")
    assert sub.joint_names == tuple(f"panda_joint{i}" for i in range(3, 8))
    rng = np.random.default_rng(5)
    for _ in range(3):
        q = random_q(whole, rng.uniform(size=7))
        q[:2] = 0.0
        expected = np.linalg.inv(link2.pose(q[:2])) @ whole.pose(q)
        np.testing.assert_allclose(sub.pose(q[2:]), expected, atol=1e-9)


def test_continuous_joint_is_an_angle(tmp_path, robots):
    """The test arm with j3 made revolute over more than a turn poses as the continuous one."""
    path = tmp_path / "revolute.urdf"
    path.write_text(
        TEST_ARM.replace('type="continuous"', 'type="revolute"').replace(
            '<limit velocity="2.0"', '<limit lower="-4" upper="4" velocity="2.0"'
        )
    )
    revolute, continuous = UrdfRobot(path, "flange", "mount", TEST_ARM_OFFSET_MM), robots["testarm"]
    assert continuous.joint_types == ("revolute", "prismatic", "continuous")
    for q3 in (-3.5, -1.0, 0.0, 2.0, 3.9):
        q = np.array([0.3, 20.0, q3])
        np.testing.assert_allclose(continuous.pose(q), revolute.pose(q), atol=1e-12)
        np.testing.assert_allclose(continuous.jacobian(q), revolute.jacobian(q), atol=1e-12)


# -- refusals ----------------------------------------------------------------------------------


def write(tmp_path, text, name="arm.urdf"):
    path = tmp_path / name
    path.write_text(text)
    return path


def refused(capfd, path, tool="flange", base=None, offset=(0, 0, 0)):
    with pytest.raises(InputError) as caught:
        UrdfRobot(path, tool, base, offset)
    message = str(caught.value)
    assert message.startswith(f"{path}: ") and "\n" not in message
    assert capfd.readouterr().err == "", "nothing printed (urdfdom's reason is in the message)"
    return message


JOINT = '<joint name="j2" type="{kind}"><parent link="l2"/><child link="l3"/><axis xyz="0 1 0"/>{extra}</joint>'
SMALL = """<robot name="small"><link name="root"/><link name="l1"/><link name="l2"/><link name="l3"/>
<link name="flange"/>
<joint name="j1" type="revolute"><parent link="root"/><child link="l1"/><axis xyz="0 0 1"/>
  <limit lower="-1" upper="1" velocity="1" effort="1"/></joint>
<joint name="fixed_1" type="fixed"><parent link="l1"/><child link="l2"/><origin xyz="0 0 0.1"/></joint>
{j2}
<joint name="fixed_2" type="fixed"><parent link="l3"/><child link="flange"/><origin xyz="0 0 0.1"/></joint>
</robot>"""
LIMIT = '<limit lower="-1" upper="1" velocity="1" effort="1"/>'


def small(kind="revolute", extra=LIMIT):
    return SMALL.format(j2=JOINT.format(kind=kind, extra=extra))


def test_small_arm_loads(tmp_path):
    robot = UrdfRobot(write(tmp_path, small()), "flange")
    assert robot.joint_names == ("j1", "j2") and robot.name == "small"


@pytest.mark.parametrize(
    "text, expected",
    [
        ("<robot><link name=", "not a URDF file (unclosed token: line 1"),
        ("<mesh/>", "not a URDF file (its root element is <mesh>, not <robot>)"),
        (
            small(extra='<limit lower="-1" upper="1" velocity="1"/>'),
            "not a valid URDF model (joint [j2]: limit has no effort)",
        ),
        (small(extra=""), "not a valid URDF model (Joint [j2] is of type REVOLUTE but it does not specify limits)"),
        (
            small(extra='<limit lower="-1" upper="1" effort="1"/>'),
            "not a valid URDF model (joint [j2]: limit has no velocity)",
        ),
        (small(extra='<limit velocity="1" effort="1"/>'), "joint 'j2' (revolute) has no position limits"),
        (small(extra='<limit lower="1" upper="1" velocity="1" effort="1"/>'), "position limits [1, 1] are not a range"),
        (
            small("prismatic", '<limit lower="0" velocity="1" effort="1"/>'),
            "joint 'j2' (prismatic) has no position limits",
        ),
        (small("continuous", ""), "joint 'j2' (continuous) has no positive finite velocity limit"),
        (small("floating", ""), "joint 'j2' is floating; the chain takes revolute, continuous, prismatic joints"),
        (small(extra=LIMIT + '<mimic joint="j1"/>'), "joint 'j2' mimics another joint; mimic joints are not supported"),
    ],
)
def test_bad_urdf_refused(tmp_path, capfd, text, expected):
    assert expected in refused(capfd, write(tmp_path, text))


def test_missing_file_refused(tmp_path, capfd):
    assert refused(capfd, tmp_path / "none.urdf").endswith("no such URDF file")


def test_frames_refused(tmp_path, capfd):
    path = write(tmp_path, small())
    message = refused(capfd, path, tool="tip")
    assert message.endswith("no link 'tip' for the tool frame (links: root, l1, l2, l3, flange)")
    assert refused(capfd, path, base="plate").endswith(
        "no link 'plate' for the base frame (links: root, l1, l2, l3, flange)"
    )
    assert "no joint between the base frame 'l3' and the tool frame 'flange'" in refused(capfd, path, base="l3")
    assert "no joint between the base frame (the root link) and the tool frame 'root'" in refused(
        capfd, path, tool="root"
    )
    # l2 is fixed to l1: from it, only j2 moves the flange.
    assert UrdfRobot(path, "flange", "l2").joint_names == ("j2",)
    for offset in ((0, math.nan, 0), (math.inf, 0, 0), (1, 2)):
        assert "tool offset must be three finite numbers (mm)" in refused(capfd, path, offset=offset)


def test_base_on_another_branch_refused(tmp_path, capfd):
    text = small().replace(
        "</robot>",
        '<link name="camera"/><joint name="jc" type="revolute"><parent link="l1"/><child link="camera"/>'
        f'<axis xyz="1 0 0"/>{LIMIT}</joint></robot>',
    )
    message = refused(capfd, write(tmp_path, text), base="camera")
    assert "base frame 'camera' moves with joint 'jc', which does not move the tool frame 'flange'" in message


def test_long_frame_list_shortened(tmp_path, capfd):
    extra = "".join(
        f'<link name="extra{i}"/><joint name="e{i}" type="fixed"><parent link="root"/><child link="extra{i}"/></joint>'
        for i in range(30)
    )
    message = refused(capfd, write(tmp_path, small().replace("</robot>", extra + "</robot>")), tool="nope")
    assert message.endswith("(35 in all))") and "extra29" not in message


def test_make_robot_specs(tmp_path, test_arm_path):
    assert isinstance(make_robot("markI"), MarkI)
    with pytest.raises(InputError, match="the Mark I takes no tool frame"):
        make_robot("markI", tool_frame="flange")
    with pytest.raises(InputError, match=r"^kuka: not a robot name \(markI, panda, ur5\) nor a \.urdf file$"):
        make_robot("kuka")
    with pytest.raises(InputError, match=r"needs a tool frame, the link carrying the tool \(links: root, mount, l1"):
        make_robot(str(test_arm_path))
    arm = make_robot(str(test_arm_path), tool_frame="flange", base_frame="mount", tool_offset_mm=TEST_ARM_OFFSET_MM)
    assert arm.n_joints == 3 and arm.name == "testarm"
    hand = make_robot("panda", tool_frame="panda_hand", tool_offset_mm=(0, 0, 100))
    # The hand shares the flange's origin and z axis: 100 mm along it.
    q = hand.home()
    panda = make_robot("panda")
    np.testing.assert_allclose(hand.tip(q), panda.tip(q) + 100 * panda.tool_axis(q), atol=1e-9)
