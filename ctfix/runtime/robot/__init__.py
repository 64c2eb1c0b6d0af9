"""Robots the fixture controller drives: the ``Robot`` protocol, the simulated Galen Mark I,
serial arms from URDF through Pinocchio, and the named examples (``make_robot``)."""

from ctfix.runtime.robot.base import Robot
from ctfix.runtime.robot.examples import ROBOT_NAMES, make_robot, robot_from_name
from ctfix.runtime.robot.markI import MarkI, MarkIGeometry
from ctfix.runtime.robot.urdf import UrdfRobot

__all__ = ["ROBOT_NAMES", "MarkI", "MarkIGeometry", "Robot", "UrdfRobot", "make_robot", "robot_from_name"]
