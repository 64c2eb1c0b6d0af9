"""Robots by name (``markI``, ``panda``, ``ur5``) or URDF path: what ``--robot`` and ``[robot]`` take.

The Panda and the UR5 are the URDF files of ``example-robot-data`` (installed from PyPI as
data: ``cmeel.prefix/share/example-robot-data/robots`` in site-packages; nothing is
downloaded at run time), loaded with :class:`~ctfix.runtime.robot.urdf.UrdfRobot`:

- ``panda``: Franka Emika Panda, 7 revolute joints, base ``panda_link0``, tool frame
  ``panda_link8``, the flange (a drill replaces the hand; ``panda_hand`` has the same origin
  and z axis, turned 45 degrees about it); home the Franka "ready" pose, flange pointing down.
- ``ur5``: Universal Robots UR5, 6 revolute joints, base ``base_link``, tool frame ``tool0``
  (the flange, z out of it); home with the elbow bent and the flange pointing down.
"""

from __future__ import annotations

import importlib.metadata
import math
from dataclasses import dataclass
from pathlib import Path

from ctfix.errors import InputError
from ctfix.runtime.robot.base import Robot
from ctfix.runtime.robot.markI import MarkI
from ctfix.runtime.robot.urdf import UrdfRobot, listed, read_urdf

ROBOTS_IN_PACKAGE = "cmeel.prefix/share/example-robot-data/robots"


@dataclass(frozen=True)
class ExampleRobot:
    """A named URDF robot of example-robot-data and how ctfix holds it."""

    urdf: str  # path under example-robot-data's robots folder
    tool_frame: str
    base_frame: str
    home: tuple


EXAMPLES = {
    "panda": ExampleRobot(
        "panda_description/urdf/panda.urdf",
        "panda_link8",
        "panda_link0",
        (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4),
    ),
    "ur5": ExampleRobot(
        "ur_description/urdf/ur5_robot.urdf",
        "tool0",
        "base_link",
        (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0),
    ),
}
#: Every name ``make_robot`` takes besides a URDF path.
ROBOT_NAMES = ("markI", *EXAMPLES)


def example_urdf(name: str) -> Path:
    """The installed URDF file of a named example robot.

    Raises
    ------
    InputError
        Not an example's name, or example-robot-data is not installed.
    """
    if name not in EXAMPLES:
        raise InputError(None, f"no example robot {name!r} (there are: {', '.join(EXAMPLES)})")
    try:
        distribution = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        raise InputError(None, "example-robot-data is not installed (pip install example-robot-data)") from None
    path = Path(distribution.locate_file(f"{ROBOTS_IN_PACKAGE}/{EXAMPLES[name].urdf}"))
    if not path.is_file():
        raise InputError(path, f"example-robot-data {distribution.version} has no URDF for {name}")
    return path


def robot_from_name(
    name: str, tool_frame: str | None = None, base_frame: str | None = None, tool_offset_mm=(0.0, 0.0, 0.0)
) -> UrdfRobot:
    """A named example robot (:data:`EXAMPLES`), its frames overridable.

    Raises
    ------
    InputError
        As :func:`example_urdf` and :class:`~ctfix.runtime.robot.urdf.UrdfRobot`.
    """
    example = EXAMPLES.get(name)
    path = example_urdf(name)
    default_frames = tool_frame is None and base_frame is None
    return UrdfRobot(
        path,
        example.tool_frame if tool_frame is None else tool_frame,
        example.base_frame if base_frame is None else base_frame,
        tool_offset_mm,
        name=name,
        # The named home belongs to the named chain; another chain starts at its middle.
        q_home=example.home if default_frames else None,
    )


def make_robot(
    spec: str, tool_frame: str | None = None, base_frame: str | None = None, tool_offset_mm=(0.0, 0.0, 0.0)
) -> Robot:
    """The robot ``--robot SPEC`` names: ``markI``, ``panda``, ``ur5`` or a ``.urdf`` path.

    Parameters
    ----------
    spec : str
        A name of :data:`ROBOT_NAMES` or a URDF file.
    tool_frame, base_frame : str, optional
        Links of the URDF (required tool frame for a URDF file; for a named arm, they
        replace its defaults). The Mark I takes neither.
    tool_offset_mm : sequence of 3 float
        Tip in the tool frame, mm (not for the Mark I, whose drill is part of its geometry).

    Raises
    ------
    InputError
        An unknown name, frames or an offset given to the Mark I, a URDF without a tool
        frame, or what :class:`~ctfix.runtime.robot.urdf.UrdfRobot` refuses.
    """
    if spec == "markI":
        if tool_frame is not None or base_frame is not None or any(v != 0 for v in tool_offset_mm):
            raise InputError(None, "the Mark I takes no tool frame, base frame or tool offset (its drill is built in)")
        return MarkI()
    if spec in EXAMPLES:
        return robot_from_name(spec, tool_frame, base_frame, tool_offset_mm)
    path = Path(spec)
    if path.suffix.lower() != ".urdf" and not path.is_file():
        raise InputError(spec, f"not a robot name ({', '.join(ROBOT_NAMES)}) nor a .urdf file")
    if tool_frame is None:
        links = [link.get("name") for link in read_urdf(path)[1].findall("link")]
        raise InputError(spec, f"a URDF robot needs a tool frame, the link carrying the tool (links: {listed(links)})")
    return UrdfRobot(path, tool_frame, base_frame, tool_offset_mm)
