"""Serial arms from URDF through Pinocchio: :class:`UrdfRobot`.

Pinocchio reads a URDF in metres; ctfix works in mm. The conversion happens once, at load:
every joint and frame placement of the model is scaled to mm, so Pinocchio itself returns
positions in mm, Jacobian columns in mm (linear) and rad (angular) per joint unit, and takes
prismatic joints in mm (their limits are scaled too); nothing is converted per call.

The tool frame is a link of the URDF (a flange such as the Panda's ``panda_link8`` or the
UR's ``tool0``): its +z axis is the tool axis (the drill direction, wrist toward tip), and
the tip is the frame's origin plus ``tool_offset_mm`` given in the tool frame. The kinematic
chain is the joints between the base frame (a link, or the URDF's root) and the tool frame;
every other joint (a gripper's fingers, the joints before the base) is locked at Pinocchio's
neutral configuration and removed (``pinocchio.buildReducedModel``), so ``q`` holds the
chain's joints only, in order from base to tool. The reduced model is re-rooted in the base
frame, so Pinocchio's world frame *is* the base frame and a tick pays no change of frame.

Joints of the chain: revolute and prismatic (limits from ``<limit lower upper velocity>``)
and continuous (one angle in rad, mapped to Pinocchio's ``(cos, sin)`` pair; no position
limit, ``q_min``/``q_max`` are -inf/+inf; a velocity limit is still required). Floating and
planar joints, and mimic joints, are refused. Only the kinematic model is loaded: no meshes.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import tempfile
import threading
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ctfix.errors import InputError
from ctfix.runtime.robot.markI import point_jacobian_kernel

MM_PER_M = 1000.0
CHAIN_JOINT_TYPES = ("revolute", "continuous", "prismatic")
#: The name of the frame UrdfRobot adds at the tip (tool frame plus tool offset).
TIP_FRAME = "ctfix_tool_tip"
#: Names listed in an error message before it says how many there are in all.
MAX_LISTED = 12


def listed(names) -> str:
    """``"a, b, c"``, shortened to :data:`MAX_LISTED` names and a count when longer."""
    names = list(names)
    if len(names) <= MAX_LISTED:
        return ", ".join(names)
    return f"{', '.join(names[:MAX_LISTED])}, ... ({len(names)} in all)"


@contextlib.contextmanager
def _stderr_captured():
    """Yield a file that receives what C++ code writes to file descriptor 2 in the block.

    urdfdom (inside Pinocchio) explains a refusal on stderr and raises a generic "not a
    valid URDF model": its reason belongs in the one-line error, not on the terminal. The
    redirection is process-wide for the duration of one parse (a robot is loaded at
    start-up, not while a control loop runs).
    """
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as captured:
        os.dup2(captured.fileno(), 2)
        try:
            yield captured
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def _urdfdom_reason(captured) -> str:
    captured.seek(0)
    lines = captured.read().decode("utf-8", "replace").splitlines()
    reasons = [line.split("Error:", 1)[1].strip() for line in lines if line.strip().startswith("Error:")]
    return reasons[0] if reasons else "no reason given"


def read_urdf(path: Path) -> tuple[str, ET.Element]:
    """The file's text and its parsed ``<robot>`` element.

    Raises
    ------
    InputError
        No such file, not XML, or not a ``<robot>`` document.
    """
    if not path.is_file():
        raise InputError(path, "no such URDF file")
    try:
        text = path.read_text(encoding="utf-8")
        root = ET.fromstring(text)
    except (OSError, UnicodeDecodeError, ET.ParseError) as exc:
        raise InputError(path, f"not a URDF file ({exc})") from None
    if root.tag != "robot":
        raise InputError(path, f"not a URDF file (its root element is <{root.tag}>, not <robot>)")
    return text, root


def _build_model(path: Path, text: str):
    import pinocchio as pin

    with _stderr_captured() as captured:
        try:
            return pin.buildModelFromXML(text)
        except (ValueError, RuntimeError):
            reason = _urdfdom_reason(captured)
    raise InputError(path, f"not a valid URDF model ({reason})")


def _limit_attribute(path: Path, joint: ET.Element, key: str) -> float | None:
    limit = joint.find("limit")
    if limit is None or limit.get(key) is None:
        return None
    try:
        return float(limit.get(key))
    except ValueError:
        raise InputError(path, f"joint {joint.get('name')!r}: limit {key}={limit.get(key)!r} is not a number") from None


def _check_chain_joint(path: Path, joint: ET.Element) -> str:
    """The joint's type, after refusing what the controller cannot drive.

    Raises
    ------
    InputError
        A mimic joint, a type other than revolute, continuous or prismatic, or missing,
        empty or non-finite position or velocity limits.
    """
    name, kind = joint.get("name"), joint.get("type")
    if joint.find("mimic") is not None:
        raise InputError(path, f"joint {name!r} mimics another joint; mimic joints are not supported in the chain")
    if kind not in CHAIN_JOINT_TYPES:
        raise InputError(path, f"joint {name!r} is {kind}; the chain takes {', '.join(CHAIN_JOINT_TYPES)} joints")
    velocity = _limit_attribute(path, joint, "velocity")
    if velocity is None or not (0.0 < velocity < math.inf):
        raise InputError(path, f"joint {name!r} ({kind}) has no positive finite velocity limit (<limit velocity=...>)")
    if kind != "continuous":
        lower, upper = _limit_attribute(path, joint, "lower"), _limit_attribute(path, joint, "upper")
        if lower is None or upper is None:
            raise InputError(path, f"joint {name!r} ({kind}) has no position limits (<limit lower=... upper=...>)")
        if not (math.isfinite(lower) and math.isfinite(upper) and lower < upper):
            raise InputError(path, f"joint {name!r} ({kind}): position limits [{lower:g}, {upper:g}] are not a range")
    return kind


def _model_in_mm(pin, model, prismatic_q: np.ndarray, prismatic_v: np.ndarray) -> None:
    """Scale a kinematic model's lengths from metres to mm, in place.

    With every joint and frame placement in mm, Pinocchio's positions and Jacobians come
    out in mm and a prismatic joint's coordinate is in mm: nothing to convert per call.
    Inertias stay in SI units: ctfix uses the kinematics only.
    """
    for j in range(model.njoints):
        M = model.jointPlacements[j]
        model.jointPlacements[j] = pin.SE3(M.rotation, M.translation * MM_PER_M)
    for i in range(len(model.frames)):
        frame = model.frames[i]
        frame.placement = pin.SE3(frame.placement.rotation, frame.placement.translation * MM_PER_M)
        model.frames[i] = frame
    lower, upper, velocity = (
        model.lowerPositionLimit.copy(),
        model.upperPositionLimit.copy(),
        model.velocityLimit.copy(),
    )
    lower[prismatic_q] *= MM_PER_M
    upper[prismatic_q] *= MM_PER_M
    velocity[prismatic_v] *= MM_PER_M
    model.lowerPositionLimit, model.upperPositionLimit, model.velocityLimit = lower, upper, velocity


class UrdfRobot:
    """A serial arm from a URDF file, through Pinocchio; satisfies :class:`~ctfix.runtime.robot.base.Robot`.

    Parameters
    ----------
    urdf : str or os.PathLike
        The URDF file (only its kinematics are read; meshes are not needed).
    tool_frame : str
        The link carrying the tool; its +z axis is the tool axis.
    base_frame : str, optional
        The link whose frame poses and Jacobians are expressed in (default: the URDF's root
        link). It must be fixed to the root or to a link the chain's joints move the tool
        from, so that only joints between it and the tool move the tool relative to it.
    tool_offset_mm : sequence of 3 float
        Tip position in the tool frame, mm (default: the tool frame's origin).
    name : str, optional
        The robot's name in reports (default: the URDF's ``<robot name>``).
    q_home : sequence of float, optional
        The start configuration (default: the middle of each joint's limits, 0 for a
        continuous joint).

    Attributes
    ----------
    joint_names : tuple of str
        The chain's joints, base to tool: the order of ``q``.
    joint_types : tuple of str
        ``"revolute"``, ``"continuous"`` or ``"prismatic"`` per joint.

    Raises
    ------
    InputError
        The file does not parse, a frame is not a link of it, no joint lies between base
        and tool, a joint of the chain lacks limits or is a mimic, floating or planar joint,
        or the tool offset is not three finite numbers.
    """

    def __init__(
        self,
        urdf: str | os.PathLike,
        tool_frame: str,
        base_frame: str | None = None,
        tool_offset_mm=(0.0, 0.0, 0.0),
        name: str | None = None,
        q_home=None,
    ):
        import pinocchio as pin

        path = Path(urdf)
        offset = np.asarray(tool_offset_mm, dtype=float)
        if offset.shape != (3,) or not np.all(np.isfinite(offset)):
            raise InputError(path, f"tool offset must be three finite numbers (mm), not {tool_offset_mm!r}")
        text, root = read_urdf(path)
        full = _build_model(path, text)
        links = [f.name for f in full.frames if f.type == pin.FrameType.BODY]
        for role, frame in (("tool", tool_frame), ("base", base_frame)):
            if frame is not None and frame not in links:
                raise InputError(path, f"no link {frame!r} for the {role} frame (links: {listed(links)})")

        tool_joint = full.frames[full.getFrameId(tool_frame, pin.FrameType.BODY)].parentJoint
        base_joint = (
            0 if base_frame is None else full.frames[full.getFrameId(base_frame, pin.FrameType.BODY)].parentJoint
        )
        supports = list(full.supports[tool_joint])  # universe (0) to the tool's joint
        base_label = repr(base_frame) if base_frame is not None else "(the root link)"
        if base_joint not in supports:
            raise InputError(
                path,
                f"base frame {base_label} moves with joint {full.names[base_joint]!r}, which does not move "
                f"the tool frame {tool_frame!r}",
            )
        chain = supports[supports.index(base_joint) + 1 :]
        if not chain:
            raise InputError(path, f"no joint between the base frame {base_label} and the tool frame {tool_frame!r}")
        xml_joints = {j.get("name"): j for j in root.findall("joint")}
        kinds = tuple(_check_chain_joint(path, xml_joints[full.names[j]]) for j in chain)

        locked = [j for j in range(1, full.njoints) if j not in chain]
        model = pin.buildReducedModel(full, locked, pin.neutral(full)) if locked else full
        n = len(chain)
        joints = [model.joints[j] for j in range(1, n + 1)]
        idx_q = np.array([joint.idx_q for joint in joints])
        idx_v = np.array([joint.idx_v for joint in joints])
        prismatic = [k == "prismatic" for k in kinds]
        _model_in_mm(pin, model, idx_q[prismatic], idx_v[prismatic])
        if base_frame is not None:
            # Every joint before the base is locked, so the base sits still in the world:
            # moving the first chain joint's placement into the base frame re-roots the chain.
            data = model.createData()
            pin.framesForwardKinematics(model, data, pin.neutral(model))
            T_world_from_base = data.oMf[model.getFrameId(base_frame, pin.FrameType.BODY)].copy()
            model.jointPlacements[1] = T_world_from_base.inverse() * model.jointPlacements[1]
        tool_id = model.getFrameId(tool_frame, pin.FrameType.BODY)
        tool = model.frames[tool_id]
        tip_in_tool = pin.SE3(np.eye(3), offset)
        self._tip_id = model.addFrame(
            pin.Frame(TIP_FRAME, tool.parentJoint, tool_id, tool.placement * tip_in_tool, pin.FrameType.OP_FRAME)
        )
        self._model, self._data = model, model.createData()
        # One Data for every call: a second thread (serve's Slicer link posing the tool)
        # must not run a forward pass between two calls of another's.
        self._lock = threading.Lock()

        continuous = np.array([k == "continuous" for k in kinds])
        # Pinocchio holds a continuous joint's angle as (cos, sin): q maps to it per call.
        self._continuous = continuous if continuous.any() else None
        self._plain, self._plain_q, self._continuous_q = ~continuous, idx_q[~continuous], idx_q[continuous]
        self._nq = model.nq
        self.q_min = np.where(continuous, -np.inf, model.lowerPositionLimit[idx_q])
        self.q_max = np.where(continuous, np.inf, model.upperPositionLimit[idx_q])
        self.qdot_max = model.velocityLimit[idx_v].copy()
        self.n_joints = n
        self.joint_names = tuple(model.names[1 : n + 1])
        self.joint_types = kinds
        self.name = name if name is not None else root.get("name") or path.stem
        self.urdf, self.tool_frame, self.base_frame = path, tool_frame, base_frame
        self.tool_offset_mm = offset
        self._q_home = self._middle() if q_home is None else self._checked_home(q_home)

        self._fk = pin.forwardKinematics
        self._frame_placement = pin.updateFramePlacement
        self._frame_jacobian = pin.computeFrameJacobian
        self._lwa = pin.LOCAL_WORLD_ALIGNED

    def _middle(self) -> np.ndarray:
        # A continuous joint (infinite limits) starts at 0; every other joint has finite limits.
        return 0.5 * (
            np.where(np.isfinite(self.q_min), self.q_min, 0.0) + np.where(np.isfinite(self.q_max), self.q_max, 0.0)
        )

    def _checked_home(self, q_home) -> np.ndarray:
        q = np.asarray(q_home, dtype=float)
        if q.shape != (self.n_joints,) or not np.all((q >= self.q_min) & (q <= self.q_max)):
            raise ValueError(f"home {q_home!r} is not {self.n_joints} joint positions within the limits")
        return q

    def _q_pinocchio(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n_joints,):
            raise ValueError(f"q must hold {self.n_joints} joint positions, not shape {q.shape}")
        if self._continuous is None:
            return q
        out = np.empty(self._nq)
        out[self._plain_q] = q[self._plain]
        angle = q[self._continuous]
        out[self._continuous_q] = np.cos(angle)
        out[self._continuous_q + 1] = np.sin(angle)
        return out

    def _tip_placement(self, q):
        q = self._q_pinocchio(q)
        with self._lock:
            self._fk(self._model, self._data, q)
            return self._frame_placement(self._model, self._data, self._tip_id)

    def home(self) -> np.ndarray:
        """(N,) start configuration, a copy."""
        return self._q_home.copy()

    def pose(self, q: np.ndarray) -> np.ndarray:
        """(4, 4) base-from-tool transform, mm: the tool frame's axes, origin at the tip."""
        return self._tip_placement(q).homogeneous

    def tip(self, q: np.ndarray) -> np.ndarray:
        """(3,) tool tip, mm, base frame."""
        return self._tip_placement(q).translation

    def tool_axis(self, q: np.ndarray) -> np.ndarray:
        """(3,) the tool frame's +z axis in the base frame: the drill direction."""
        return self._tip_placement(q).rotation[:, 2].copy()

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, N) tip Jacobian, base frame: rows 0-2 mm, rows 3-5 rad, per joint unit.

        Pinocchio's frame Jacobian of the tip in ``LOCAL_WORLD_ALIGNED`` (the tip's velocity
        in the base frame's axes; the model is in mm, see :func:`_model_in_mm`).
        """
        q = self._q_pinocchio(q)
        with self._lock:
            return self._frame_jacobian(self._model, self._data, q, self._tip_id, self._lwa)

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(tip, tool_axis, jacobian)`` from one forward pass (the frame Jacobian's).

        Returns
        -------
        tip : numpy.ndarray
            (3,) mm, base frame.
        axis : numpy.ndarray
            (3,) unit tool axis, base frame.
        J : numpy.ndarray
            (6, N) as :meth:`jacobian`.
        """
        q = self._q_pinocchio(q)
        with self._lock:
            J = self._frame_jacobian(self._model, self._data, q, self._tip_id, self._lwa)
            T = self._frame_placement(self._model, self._data, self._tip_id).homogeneous
        return T[:3, 3].copy(), T[:3, 2].copy(), J

    def point_jacobian(self, q: np.ndarray, offset_mm: float) -> np.ndarray:
        """Linear (3, N) Jacobian of the tool point ``offset_mm`` from the tip toward the wrist.

        The point is ``tip(q) - offset_mm * tool_axis(q)``, as for the Mark I
        (:func:`~ctfix.runtime.robot.markI.point_jacobian_kernel`).

        Raises
        ------
        ValueError
            A non-finite offset.
        """
        if not np.isfinite(offset_mm):
            raise ValueError(f"offset must be finite, not {offset_mm}")
        _, axis, J = self.kinematics(q)
        out = np.empty((3, self.n_joints))
        point_jacobian_kernel(J, axis, float(offset_mm), out)
        return out
