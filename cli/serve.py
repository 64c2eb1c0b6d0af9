"""``ctfix serve``: the fixture controller for a real robot (ZeroMQ) with a live view in 3D Slicer."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ctfix_cli.report import out_console, user_errors


def serve(
    source: Path = typer.Argument(
        ...,
        metavar="SOURCE",
        help="Fixture set (.toml), or a mesh file or tree .npz (one keep-out fixture at margin 0).",
    ),
    registration: Optional[Path] = typer.Option(
        None, "--registration", help="T_mesh_from_robot JSON (default: identity, the mesh frame is the robot base)."
    ),
    robot: str = typer.Option(
        "tcp://127.0.0.1:5555", "--robot", help="ZeroMQ address the robot's REQ socket connects to ('*' port: any)."
    ),
    igtl_port: int = typer.Option(18944, "--igtl-port", min=0, max=65535, help="OpenIGTLink port (0: any free)."),
    igtl_host: str = typer.Option("127.0.0.1", "--igtl-host", help="Interface 3D Slicer connects to."),
    igtl_rate_hz: float = typer.Option(30.0, "--igtl-rate-hz", min=1.0, max=1000.0, help="Slicer stream rate, Hz."),
    tool_radius: float = typer.Option(
        0.0,
        "--tool-radius",
        min=0.0,
        max=20.0,
        help="Burr radius, mm (for a fixture set: instead of its tool's).",
    ),
    rate: float = typer.Option(
        1000.0,
        "--rate",
        min=10.0,
        max=100_000.0,
        help="Control rate, Hz (each request's dt is honoured; see docs/service.md).",
    ),
    max_ticks: Optional[int] = typer.Option(None, "--max-ticks", min=1, help="Stop after answering N requests."),
    duration: Optional[float] = typer.Option(None, "--duration", min=0.0, help="Stop after S seconds."),
):
    """Serve safe joint increments to a robot's control loop; stream the tool to 3D Slicer."""
    import logging
    import signal
    import sys
    import threading

    import numpy as np
    import zmq

    from ctfix.service.igtl import SlicerLink
    from ctfix.service.server import RobotEndpoint, TickService, is_loopback_address, is_loopback_host
    from ctfix.service.source import controller_from_source, load_registration

    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s ctfix serve: %(levelname)s %(message)s"))
    log = logging.getLogger("ctfix.service")
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    log.propagate = False

    with user_errors():
        T_mesh_from_robot = np.eye(4) if registration is None else load_registration(registration)
        controller, _, trees = controller_from_source(source, T_mesh_from_robot, tool_radius, rate)

        def rebuild(T):
            return controller_from_source(source, T, tool_radius, rate, trees=trees)[0]

        service = TickService(controller, T_mesh_from_robot, rebuild)
        service.warm_up()
        try:
            endpoint = RobotEndpoint(service, robot)
        except zmq.ZMQError as exc:
            raise ValueError(f"{robot}: cannot bind ({exc})") from None
        try:
            link = SlicerLink(service, {n: t.mesh for n, t in trees.items()}, igtl_host, igtl_port, igtl_rate_hz)
        except OSError as exc:
            endpoint.close()
            raise ValueError(f"{igtl_host}:{igtl_port}: cannot listen ({exc.strerror or exc})") from None

    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    faces = ", ".join(f"{n} ({t.topology.n_faces:,} faces)" for n, t in trees.items())

    def say(text: str) -> None:
        out_console.print(text, markup=False, highlight=False, soft_wrap=True)

    say(f"guarding {faces} with a {controller.config.tool_radius_mm:g} mm burr at {rate:g} Hz")
    if registration is None:
        say("registration: identity (no --registration: the mesh frame is the robot base frame)")
    else:
        say(f"registration: {registration} (T_mesh_from_robot)")
    host, port = link.address
    say(f"robot: {endpoint.address} (ZeroMQ REP, {_reach(is_loopback_address(endpoint.address))})")
    say(f"slicer: OpenIGTLink {host}:{port} at {igtl_rate_hz:g} Hz ({_reach(is_loopback_host(host))})")
    say("ready (Ctrl-C or SIGTERM stops)")
    sys.stdout.flush()
    link.start()
    try:
        endpoint.run(stop, max_ticks, duration)
    finally:
        link.stop()
        endpoint.close()
        for s, h in previous.items():
            signal.signal(s, h)
    c = service.counts
    say(
        f"stopped: {c.ticks:,} ticks served, {c.bad_requests:,} bad requests, {c.gaps:,} pauses over "
        f"{1e3 * service.gap_s:.0f} ms, {c.dt_changes:,} dt changes, {c.deadline_misses:,} ticks over their dt, "
        f"{c.fail_safe_stops:,} fail-safe stops; registrations {c.registrations_taken} taken, "
        f"{c.registrations_refused} refused; {link.connections} viewer connection(s)"
    )


def _reach(loopback: bool) -> str:
    return "loopback only" if loopback else "REACHABLE FROM THE NETWORK, as asked"
