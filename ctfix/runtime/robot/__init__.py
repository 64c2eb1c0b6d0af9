"""The simulated Galen Mark I: kinematics, Jacobian, limits, admittance."""

from ctfix.runtime.robot.markI import MarkI, MarkIGeometry

__all__ = ["MarkI", "MarkIGeometry"]
