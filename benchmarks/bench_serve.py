"""Robot endpoint round trip at 1 kHz over loopback, beside the in-process tick and a bare
ZeroMQ echo, in the same run.

``ctfix serve`` runs as a subprocess (as a lab would run it), with a Slicer-like OpenIGTLink
viewer (pyigtl, in a process of its own, as Slicer is) connected unless ``--no-viewer``; a
paced 1 kHz client (ZeroMQ REQ) pushes the tool
onto a sphere and times each 108-byte request to its 76-byte reply. Anchors: the same
ticks replayed in-process at the same pace (the controller ``serve`` builds,
:func:`ctfix.service.source.controller_from_source`: the compiled tick, no transport), and
a Python REP socket that echoes a 76-byte reply to the same REQ client (the transport
alone). The server's own compute time per tick (the reply's ``solve_us``) is printed
beside them, and the rate at which the viewer received the tool (ToolTipToMesh) while the
robot ticked. Targets (DESIGN.md, issue 22): round trip median <= echo median + 1.2x the
in-process tick median; p99 <= 1 ms with the viewer on, on an idle machine.

    .venv/bin/python benchmarks/bench_serve.py [--requests 5000] [--subdivisions 5] [--no-viewer]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh
import zmq

from ctfix.runtime.robot.markI import MarkI
from ctfix.service.protocol import REPLY_SIZE, decode_reply, encode_request
from ctfix.service.source import controller_from_source

DT_S = 0.001
TARGET_REQUESTS = 5000
TOOL_RADIUS_MM = 1.0
RADIUS_MM = 20.0

# A REP socket answering every request with a reply-sized message; it stops after its
# request budget or two idle seconds.
ECHO = """
import sys, zmq
ctx = zmq.Context(); s = ctx.socket(zmq.REP); s.linger = 0
s.rcvtimeo = 2000
s.bind("tcp://127.0.0.1:*"); print(s.getsockopt_string(zmq.LAST_ENDPOINT), flush=True)
reply = bytes({size})
for _ in range({budget}):
    try:
        s.recv()
    except zmq.Again:
        break
    s.send(reply)
"""

# A Slicer-like viewer: pyigtl's client, which keeps the arrival time of every ToolTipToMesh
# until a line on stdin, then prints them. In its own process, as Slicer is: in the robot
# client's process its receiving thread would take the GIL from the timed loop.
VIEWER = """
import json, sys, time, pyigtl

class Frames(dict):
    def __init__(self):
        super().__init__()
        self.tool_times = []

    def __setitem__(self, name, message):
        if name == "ToolTipToMesh":
            self.tool_times.append(time.monotonic())
        super().__setitem__(name, message)

frames = Frames()
client = pyigtl.OpenIGTLinkClient("127.0.0.1", {port}, start_now=False)
client.incoming_messages = frames
client.start()
print("started", flush=True)
sys.stdin.readline()
client.stop()
print(json.dumps(frames.tool_times), flush=True)
"""


def paced(sock: zmq.Socket, n: int, payload_for) -> np.ndarray:
    """``n`` requests at 1 kHz, ``payload_for(i, last_reply)`` building each; the round
    trips in us."""
    rtt = np.zeros(n)
    reply = None
    start = time.perf_counter()
    for i in range(n):
        payload = payload_for(i, reply)
        t = time.perf_counter()
        sock.send(payload)
        if not sock.poll(2000):
            raise SystemExit(f"no reply within 2 s at request {i}")
        reply = sock.recv()
        rtt[i] = (time.perf_counter() - t) * 1e6
        delay = start + (i + 1) * DT_S - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    return rtt


def connected(address: str) -> tuple[zmq.Context, zmq.Socket]:
    ctx = zmq.Context()
    sock = ctx.socket(zmq.REQ)
    sock.linger = 0
    sock.connect(address)
    return ctx, sock


def serve_run(sphere: Path, reg: Path, T_mesh_from_robot, n: int, viewer: bool, robot: MarkI):
    exe = Path(sys.executable).with_name("ctfix")
    command = [str(exe), "serve", str(sphere), "--registration", str(reg), "--tool-radius", str(TOOL_RADIUS_MM)]
    command += ["--robot-address", "tcp://127.0.0.1:*", "--igtl-port", "0"]
    command += ["--max-ticks", str(n + 10), "--duration", "600"]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    lines = []
    deadline = time.monotonic() + 120
    while not (lines and lines[-1].startswith("ready")):
        line = proc.stdout.readline()
        if not line or time.monotonic() > deadline:
            proc.kill()
            raise SystemExit(f"ctfix serve did not start: {lines}")
        lines.append(line)
    text = "".join(lines)
    address = re.search(r"^robot: (\S+)", text, re.M).group(1)
    igtl_port = int(re.search(r"OpenIGTLink [\d.]+:(\d+)", text).group(1))
    viewer_proc = None
    if viewer:
        viewer_proc = subprocess.Popen(
            [sys.executable, "-c", VIEWER.format(port=igtl_port)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        viewer_proc.stdout.readline()
    ctx, sock = connected(address)
    centre = np.linalg.inv(T_mesh_from_robot)[:3, 3]
    log, solve_us = [], []
    state = {"q": robot.home()}

    def tick(i, reply):
        q = state["q"]
        if reply is not None:
            decoded = decode_reply(reply)
            solve_us.append(decoded.solve_us)
            q = state["q"] = np.clip(q + decoded.dq, robot.q_min, robot.q_max)
        d = centre - robot.tip(q)
        wrench = np.concatenate([5.0 * d / np.linalg.norm(d), np.zeros(3)])
        if i > n // 2:
            wrench[:3] += [3.0, 1.0, 0.0]  # slide while pushing
        log.append((q.copy(), wrench))
        return encode_request(i + 1, DT_S, q, wrench)

    stream_hz = float("nan")
    try:
        t0 = time.monotonic()
        rtt = paced(sock, n, tick)
        t1 = time.monotonic()
    finally:
        sock.close()
        ctx.term()
        if viewer_proc is not None:
            out, _ = viewer_proc.communicate("stop\n", timeout=10)
            tool_times = json.loads(out.strip().splitlines()[-1])
            # time.monotonic is the system's monotonic clock: the same in both processes.
            stream_hz = sum(t0 <= t <= t1 for t in tool_times) / (t1 - t0)
        proc.terminate()
        proc.wait(timeout=10)
    return rtt, log, np.array(solve_us), stream_hz


def echo_run(payloads: list[bytes]):
    code = ECHO.format(size=REPLY_SIZE, budget=len(payloads) + 10)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    address = proc.stdout.readline().strip()
    ctx, sock = connected(address)
    try:
        return paced(sock, len(payloads), lambda i, _: payloads[i])
    finally:
        sock.close()
        ctx.term()
        proc.wait(timeout=10)


def stats(us: np.ndarray) -> tuple[float, float, float]:
    return float(np.median(us)), float(np.percentile(us, 99)), float(us.max())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=TARGET_REQUESTS, help="round trips per condition, at 1 kHz")
    parser.add_argument("--subdivisions", type=int, default=5, help="icosphere subdivisions (5: 20,480 faces)")
    parser.add_argument("--no-viewer", action="store_true", help="no OpenIGTLink viewer connected")
    args = parser.parse_args()
    n = args.requests
    if n < 100:
        parser.error("--requests must be at least 100")
    robot = MarkI()
    with tempfile.TemporaryDirectory() as tmp:
        sphere = Path(tmp) / "sphere.stl"
        trimesh.creation.icosphere(subdivisions=args.subdivisions, radius=RADIUS_MM).export(str(sphere))
        T_robot_from_mesh = np.eye(4)
        T_robot_from_mesh[:3, 3] = robot.tip(robot.home()) - [0.0, 0.0, RADIUS_MM + TOOL_RADIUS_MM + 4.0]
        T_mesh_from_robot = np.linalg.inv(T_robot_from_mesh)
        reg = Path(tmp) / "T_mesh_from_robot.json"
        reg.write_text(json.dumps({"name": "T_mesh_from_robot", "matrix": T_mesh_from_robot.tolist()}))
        serve_us, log, served_tick_us, stream_hz = serve_run(
            sphere, reg, T_mesh_from_robot, n, not args.no_viewer, robot
        )
        echo_us = echo_run([encode_request(i + 1, DT_S, q, w) for i, (q, w) in enumerate(log)])
        controller, _, trees = controller_from_source(sphere, T_mesh_from_robot, TOOL_RADIUS_MM, 1 / DT_S)
        n_faces = trees["sphere"].topology.n_faces
    tick_us = np.zeros(n)
    start = time.perf_counter()
    for i, (q, w) in enumerate(log):  # paced like the others: a tick after a sleep runs on colder caches
        t = time.perf_counter()
        controller.tick(q, controller.desired_from_wrench(w))
        tick_us[i] = (time.perf_counter() - t) * 1e6
        delay = start + (i + 1) * DT_S - time.perf_counter()
        if delay > 0:
            time.sleep(delay)

    load = os.getloadavg()[0]
    print(
        f"{n} ticks at 1 kHz, {n_faces:,} faces, viewer {'off' if args.no_viewer else 'on'}, "
        f"load average {load:.2f} on {os.cpu_count()} cores"
    )
    print(f"{'what':<34}{'median us':>11}{'p99 us':>10}{'max us':>10}")
    rows = [
        ("in-process tick (anchor)", tick_us),
        ("bare ZeroMQ echo RTT (anchor)", echo_us),
        ("ctfix serve RTT", serve_us),
        ("  of which the tick in the server", served_tick_us),
    ]
    for name, us in rows:
        print(f"{name:<34}" + "".join(f"{v:>10.1f} " for v in stats(us)))
    (tm, tp, _), (em, ep, _), (sm, sp, _) = (stats(us) for _, us in rows[:3])
    print(f"serve / in-process tick: median {sm / tm:.2f}x, p99 {sp / tp:.2f}x")
    print(f"serve / bare echo:       median {sm / em:.2f}x, p99 {sp / ep:.2f}x")
    bound = em + 1.2 * tm
    over = int((serve_us > 1000).sum())
    print(
        f"target median <= echo median + 1.2x tick median = {em:.1f} + 1.2 x {tm:.1f} = {bound:.1f} us: "
        f"{'met' if sm <= bound else 'NOT met'} ({sm:.1f} us)"
    )
    print(f"target p99 <= 1000 us: {'met' if sp <= 1000 else 'NOT met'} ({over} of {n} round trips over 1 ms)")
    if args.no_viewer or n < TARGET_REQUESTS:
        print(f"(the targets are for >= {TARGET_REQUESTS:,} requests with the viewer on: this run is not that check)")
    if not args.no_viewer:
        print(f"Slicer stream during the ticks: {stream_hz:.1f} ToolTipToMesh per second (the link sends 30)")


if __name__ == "__main__":
    main()
