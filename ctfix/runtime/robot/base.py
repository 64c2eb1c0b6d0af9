"""The ``Robot`` protocol: what the fixture controller needs of any robot.

Units and frames, for every robot:

- joints in joint units: mm for prismatic joints (and the Mark I's carriages), rad for
  revolute ones; ``q_min``, ``q_max`` (joint units) and ``qdot_max`` (joint units per s)
  are (n_joints,) arrays, infinite where a joint has no position limit (a continuous joint);
- every position in mm, in the robot's base frame;
- the tool frame's origin is the tool tip; the tool axis is the unit drill direction,
  from the wrist toward the tip; a point of the shaft ``offset_mm`` behind the tip is
  ``tip - offset_mm * axis``;
- Jacobians are (6, n_joints), rows 0-2 the tip's linear velocity (mm per joint unit),
  rows 3-5 the tool's angular velocity (rad per joint unit), both in the base frame.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Robot(Protocol):
    """Kinematics and limits of a robot holding a tool (the Mark I, an arm from URDF).

    Attributes
    ----------
    name : str
        What reports and the service call it (``"markI"``, ``"panda"``, ...).
    n_joints : int
        Number of joints N, the length of ``q``.
    q_min, q_max : numpy.ndarray
        (N,) joint position limits, joint units (infinite for a continuous joint).
    qdot_max : numpy.ndarray
        (N,) joint velocity limits, joint units per second.
    """

    name: str
    n_joints: int
    q_min: np.ndarray
    q_max: np.ndarray
    qdot_max: np.ndarray

    def home(self) -> np.ndarray:
        """(N,) start configuration, within the limits."""
        ...

    def pose(self, q: np.ndarray) -> np.ndarray:
        """(4, 4) base-from-tool transform, mm; its origin is the tip."""
        ...

    def tip(self, q: np.ndarray) -> np.ndarray:
        """(3,) tool tip, mm, base frame."""
        ...

    def tool_axis(self, q: np.ndarray) -> np.ndarray:
        """(3,) unit drill direction, wrist toward tip, base frame."""
        ...

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, N) tip Jacobian: linear rows in mm, angular rows in rad, per joint unit."""
        ...

    def point_jacobian(self, q: np.ndarray, offset_mm: float) -> np.ndarray:
        """(3, N) linear Jacobian of the tool point ``offset_mm`` behind the tip along the axis."""
        ...

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(tip, tool_axis, jacobian)`` at ``q`` together: what a control tick needs."""
        ...
