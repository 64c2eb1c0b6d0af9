"""``ctfix serve``: the fixture controller for a real robot (ZeroMQ) with a live view in 3D Slicer."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

from ctfix_cli.report import out_console, user_errors

if TYPE_CHECKING:  # imported when the command runs (ctfix.options.deferred_command)
    from ctfix.service.config import ServeConfig


def serve(
    source: Path = typer.Argument(
        ...,
        metavar="SOURCE",
        help="Fixture set (.toml), or a mesh file or tree .npz (one keep-out fixture at margin 0).",
    ),
    print_config: bool = typer.Option(
        False, "--print-config", help="Print the resolved configuration as a TOML table and exit."
    ),
    config: ServeConfig = None,
):
    """Serve safe joint increments to a robot's control loop; stream the tool to 3D Slicer."""
    if print_config:
        from ctfix.config import to_toml

        print(to_toml(config, "serve"))
        return
    import logging
    import signal
    import sys
    import threading

    import numpy as np
    import zmq

    from ctfix.runtime.robot.table import given_robot_keys
    from ctfix.service.igtl import SlicerLink
    from ctfix.service.server import RobotEndpoint, TickService, is_loopback_address, is_loopback_host
    from ctfix.service.source import controller_from_source, load_registration

    c = config
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s ctfix serve: %(levelname)s %(message)s"))
    log = logging.getLogger("ctfix.service")
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    log.propagate = False

    with user_errors():
        T_mesh_from_robot = np.eye(4) if c.registration is None else load_registration(c.registration)
        robot_keys = given_robot_keys(c)
        controller, _, trees = controller_from_source(
            source, T_mesh_from_robot, c.tool_radius_mm, c.rate_hz, robot_keys=robot_keys,
            registration_file=c.registration,
        )  # fmt: skip

        def rebuild(T):
            # A registration from Slicer carries no covariance: the set's fallback_tre_mm stands in.
            return controller_from_source(
                source, T, c.tool_radius_mm, c.rate_hz, trees=trees, robot_keys=robot_keys, without_covariance=True
            )[0]

        service = TickService(controller, T_mesh_from_robot, rebuild)
        service.warm_up()
        try:
            endpoint = RobotEndpoint(service, c.robot_address)
        except zmq.ZMQError as exc:
            raise ValueError(f"{c.robot_address}: cannot bind ({exc})") from None
        try:
            link = SlicerLink(service, {n: t.mesh for n, t in trees.items()}, c.igtl_host, c.igtl_port, c.igtl_rate_hz)
        except OSError as exc:
            endpoint.close()
            raise ValueError(f"{c.igtl_host}:{c.igtl_port}: cannot listen ({exc.strerror or exc})") from None

    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    faces = ", ".join(f"{n} ({t.topology.n_faces:,} faces)" for n, t in trees.items())

    def say(text: str) -> None:
        out_console.print(text, markup=False, highlight=False, soft_wrap=True)

    say(f"guarding {faces} with a {controller.config.tool_radius_mm:g} mm burr at {c.rate_hz:g} Hz")
    versions = "2, and 1 (5 joints)" if service.n_joints == 5 else "2"
    say(f"robot model: {service.robot.name}, {service.n_joints} joints (protocol version {versions})")
    if c.registration is None:
        say("registration: identity (no --registration: the mesh frame is the robot base frame)")
    else:
        say(f"registration: {c.registration} (T_mesh_from_robot)")
    host, port = link.address
    say(f"robot: {endpoint.address} (ZeroMQ REP, {_reach(is_loopback_address(endpoint.address))})")
    say(f"slicer: OpenIGTLink {host}:{port} at {c.igtl_rate_hz:g} Hz ({_reach(is_loopback_host(host))})")
    say("ready (Ctrl-C or SIGTERM stops)")
    sys.stdout.flush()
    link.start()
    try:
        endpoint.run(stop, c.max_ticks, c.duration_s)
    finally:
        link.stop()
        endpoint.close()
        for s, h in previous.items():
            signal.signal(s, h)
    n = service.counts
    say(
        f"stopped: {n.ticks:,} ticks served, {n.bad_requests:,} bad requests, {n.gaps:,} pauses over "
        f"{1e3 * service.gap_s:.0f} ms, {n.dt_changes:,} dt changes, {n.deadline_misses:,} ticks over their dt, "
        f"{n.fail_safe_stops:,} fail-safe stops; registrations {n.registrations_taken} taken, "
        f"{n.registrations_refused} refused; {link.connections} viewer connection(s)"
    )


def _reach(loopback: bool) -> str:
    return "loopback only" if loopback else "REACHABLE FROM THE NETWORK, as asked"
