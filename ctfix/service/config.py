"""``ctfix serve``'s typed configuration (its options; :func:`ctfix.config.from_table` reads
the same keys from a ``[serve]`` table)."""

from __future__ import annotations

from dataclasses import dataclass
from urllib.parse import urlsplit

from ctfix.config import Config, option
from ctfix.runtime.robot.examples import ROBOT_NAMES
from ctfix.runtime.robot.table import checked_offset, robot_option
from ctfix.runtime.tool import tool_option
from ctfix.service.protocol import DEFAULT_IGTL_PORT, DEFAULT_ROBOT_ADDRESS

# A service runs for a procedure, hours; beyond these a value is a slip (milliseconds
# typed as seconds, a number with its exponent wrong), not a plan.
MAX_DURATION_S = 1e6  # 11.6 days
MAX_TICKS = 10**10  # 115 days at 1 kHz
ZMQ_TRANSPORTS = ("tcp", "ipc", "inproc")


@dataclass(frozen=True)
class ServeConfig(Config):
    """``ctfix serve`` options.

    Raises
    ------
    ValueError
        A value of the wrong type or out of range (:class:`~ctfix.config.Config`), a robot
        address that is not ``tcp://host:port`` (port ``*``: any free one), ``ipc://path``
        or ``inproc://name``, a ZeroMQ address given as the robot, or an empty OpenIGTLink
        host; the message names the option.
    """

    registration: str | None = option(
        None, "T_mesh_from_robot JSON (default: identity, the mesh frame is the robot base).", path=True
    )
    robot_address: str = option(
        DEFAULT_ROBOT_ADDRESS, "ZeroMQ address the robot's REQ socket connects to ('*' port: any)."
    )
    robot: str | None = robot_option(
        "robot",
        doc="The robot: " + ", ".join(ROBOT_NAMES) + ", or a URDF file (default: a fixture set's [robot], else markI).",
    )
    tool_frame: str | None = robot_option("tool_frame")
    base_frame: str | None = robot_option("base_frame")
    tool_offset_mm: tuple[float, float, float] | None = robot_option("tool_offset_mm")
    igtl_port: int = option(DEFAULT_IGTL_PORT, "OpenIGTLink port (0: any free).", ge=0, le=65535)
    igtl_host: str = option("127.0.0.1", "Interface 3D Slicer connects to.")
    igtl_rate_hz: float = option(30.0, "Slicer stream rate, Hz.", ge=1.0, le=1000.0)
    tool_radius_mm: float = tool_option(
        "burr_radius_mm", "Burr radius, mm (for a fixture set: instead of its tool's).", aliases=("--tool-radius",)
    )
    rate_hz: float = option(
        1000.0,
        "Control rate, Hz (each request's dt is honoured; see docs/service.md).",
        ge=10.0,
        le=100_000.0,
        aliases=("--rate",),
    )
    max_ticks: int | None = option(None, "Stop after answering N requests.", ge=1, le=MAX_TICKS)
    duration_s: float | None = option(None, "Stop after S seconds.", ge=0.0, le=MAX_DURATION_S, aliases=("--duration",))

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "tool_offset_mm", checked_offset(self.tool_offset_mm))
        if self.robot is not None and "://" in self.robot:
            raise ValueError(
                f"robot = {self.robot!r} is a ZeroMQ address: give it as robot_address (--robot-address); "
                "robot names the robot (" + ", ".join(ROBOT_NAMES) + " or a URDF file)"
            )
        problem = robot_address_problem(self.robot_address)
        if problem:
            raise ValueError(f"robot_address = {self.robot_address!r}: {problem}")
        if not self.igtl_host.strip() or any(c.isspace() for c in self.igtl_host):
            raise ValueError(f"igtl_host = {self.igtl_host!r} is not a host name or address")


def robot_address_problem(address: str) -> str | None:
    """Why ``address`` is not a ZeroMQ address ``ctfix serve`` can bind, or None."""
    parts = urlsplit(address)
    if parts.scheme not in ZMQ_TRANSPORTS or not address.startswith(f"{parts.scheme}://"):
        return f"not a ZeroMQ address ({', '.join(t + '://' for t in ZMQ_TRANSPORTS)})"
    if parts.scheme != "tcp":
        return None if len(address) > len(parts.scheme) + 3 else "no path or name after ://"
    host, _, port = parts.netloc.rpartition(":")
    if not host or any(c.isspace() for c in host):
        return "no host (tcp://host:port)"
    if port != "*" and not (port.isdigit() and 1 <= int(port) <= 65535):
        return f"port {port!r} is not 1..65535 or * (any free port)"
    return None
