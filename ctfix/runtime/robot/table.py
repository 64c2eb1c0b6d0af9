"""The ``[robot]`` table: which robot a fixture set, a pipeline or a command drives.

The same four keys everywhere (a fixture set's ``[robot]``, a pipeline's ``[robot]``, the
``[evaluate]`` and ``[serve]`` tables, and ``--robot``, ``--tool-frame``, ``--base-frame``,
``--tool-offset-mm`` on the command line)::

    [robot]
    robot = "panda"                # markI (default), panda, ur5, or a URDF file (relative to this file)
    tool_frame = "panda_link8"     # URDF robots: the link carrying the tool (its +z is the tool axis)
    base_frame = "panda_link0"     # URDF robots: the base link (default: the URDF's root)
    tool_offset_mm = [0, 0, 100]   # URDF robots: the tip in the tool frame, mm

A command's options override a file's table key by key (:meth:`RobotTable.overridden`);
naming another robot drops the table's frames and offset, which name links of its robot.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ctfix.config import Config, from_table, option
from ctfix.runtime.robot.base import Robot
from ctfix.runtime.robot.examples import ROBOT_NAMES, make_robot

ROBOT_KEYS = ("robot", "tool_frame", "base_frame", "tool_offset_mm")
DEFAULT_ROBOT = "markI"
_DOCS = {
    "robot": "The robot: " + ", ".join(ROBOT_NAMES) + ", or a URDF file.",
    "tool_frame": "URDF robots: the link carrying the tool (its +z is the tool axis).",
    "base_frame": "URDF robots: the base link (default: the URDF's root).",
    "tool_offset_mm": "URDF robots: the tip in the tool frame, X Y Z mm.",
}


def robot_option(key: str, default=None, doc: str | None = None):
    """The config field for ``key`` of :data:`ROBOT_KEYS`, with its help (a command's
    configs default to None: "not given", so a file's ``[robot]`` applies)."""
    return option(default, doc or _DOCS[key])


def checked_offset(offset) -> tuple[float, float, float] | None:
    """``tool_offset_mm`` as three floats (None stays None).

    Raises
    ------
    ValueError
        Not three finite numbers.
    """
    if offset is None:
        return None
    if not (
        isinstance(offset, (list, tuple))
        and len(offset) == 3
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in offset)
    ):
        raise ValueError(f"tool_offset_mm must be three finite numbers (mm), not {offset!r}")
    return tuple(float(v) for v in offset)


@dataclass(frozen=True)
class RobotTable(Config):
    """A resolved ``[robot]`` table (see the module notes)."""

    robot: str = robot_option("robot", DEFAULT_ROBOT)
    tool_frame: str | None = robot_option("tool_frame")
    base_frame: str | None = robot_option("base_frame")
    tool_offset_mm: tuple[float, float, float] = robot_option("tool_offset_mm", (0.0, 0.0, 0.0))

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "tool_offset_mm", checked_offset(self.tool_offset_mm))

    def overridden(self, robot=None, tool_frame=None, base_frame=None, tool_offset_mm=None) -> "RobotTable":
        """This table with every key given (not None) replaced; another ``robot`` starts
        from that robot's defaults instead of this table's frames and offset."""
        base = self if robot is None or robot == self.robot else RobotTable(robot)
        given = {"tool_frame": tool_frame, "base_frame": base_frame, "tool_offset_mm": tool_offset_mm}
        return replace(base, **{k: v for k, v in given.items() if v is not None})

    def make(self) -> Robot:
        """The robot (:func:`~ctfix.runtime.robot.examples.make_robot`).

        Raises
        ------
        InputError
            As :func:`~ctfix.runtime.robot.examples.make_robot`.
        """
        return make_robot(self.robot, self.tool_frame, self.base_frame, self.tool_offset_mm)


def given_robot_keys(config) -> dict:
    """The robot keys a command's config (``[evaluate]``, ``[serve]``) sets, by name."""
    return {k: getattr(config, k) for k in ROBOT_KEYS if getattr(config, k, None) is not None}


def resolve_robot(config, table: RobotTable | None = None) -> RobotTable:
    """The robot a command drives: ``table`` (a file's ``[robot]``; default the Mark I)
    overridden by the robot keys ``config`` sets."""
    return (table or RobotTable()).overridden(**given_robot_keys(config))


def read_robot_table(table, source: str | os.PathLike | None = None) -> RobotTable:
    """A ``[robot]`` table read from a file: a URDF path is relative to the file's folder.

    Raises
    ------
    InputError
        Naming ``robot.<key>`` and ``source``: not a table, unknown keys, wrong types or
        an offset that is not three numbers.
    """
    robot = table.get("robot") if isinstance(table, dict) else None
    if isinstance(robot, str) and robot not in ROBOT_NAMES and source is not None:
        table = {**table, "robot": str(Path(source).parent / robot)}
    return from_table(RobotTable, table, source, "robot")


__all__ = [
    "DEFAULT_ROBOT",
    "ROBOT_KEYS",
    "RobotTable",
    "checked_offset",
    "given_robot_keys",
    "read_robot_table",
    "resolve_robot",
    "robot_option",
]
