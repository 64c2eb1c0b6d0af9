"""``ctfix serve`` as a real subprocess on loopback: the robot endpoint and the Slicer link.

The robot side is spoken here with raw ZeroMQ and :mod:`struct`, not with ctfix's own
client, so the wire layout is checked against its documentation rather than against
itself. Penetration is measured with Open3D, the replies against an in-process controller
built independently from the same mesh, registration and tool.
"""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import crcmod
import numpy as np
import open3d as o3d
import pyigtl
import pytest
import trimesh
import zmq
from conftest import run_cli

from ctfix.covtree import CovarianceTree
from ctfix.mesh import load_mesh
from ctfix.register.transform import rotation_about
from ctfix.runtime.control import FIXTURE, ControlConfig, FixtureController
from ctfix.runtime.robot.markI import MarkI
from ctfix.runtime.tick import make_controller
from ctfix.runtime.virtual_fixtures.mesh import MeshFixture

# The documented layout (docs/service.md), written out again rather than imported.
REQUEST = struct.Struct("<4sHHId5d6d")
REPLY = struct.Struct("<4sHHI5ddiid")
DT_S = 0.001
TOOL_RADIUS_MM = 1.0
SPHERE_RADIUS_MM = 20.0
START_CLEARANCE_MM = 4.0
TOLERANCE_MM = 0.05
RAS_FROM_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])
CRC64 = crcmod.mkCrcFun(0x142F0E1EBA9EA3693, rev=False, initCrc=0, xorOut=0)

ROBOT = MarkI()


def request(seq, q, wrench, dt=DT_S, magic=b"CTFX", version=1, kind=1) -> bytes:
    return REQUEST.pack(magic, version, kind, seq, dt, *q, *wrench)


def exchange(sock: zmq.Socket, payload: bytes, timeout_ms: int = 5000) -> tuple:
    sock.send(payload)
    assert sock.poll(timeout_ms), "no reply from ctfix serve"
    data = sock.recv()
    assert len(data) == REPLY.size == 76
    return REPLY.unpack(data)


def dq_of(reply) -> np.ndarray:
    return np.array(reply[4:9])


def registration_for_sphere(offset_mm=(0.0, 0.0, 0.0)) -> np.ndarray:
    """T_mesh_from_robot putting the sphere (centred on the mesh origin) below the home tip,
    START_CLEARANCE_MM beyond the tool, turned so every axis of the frames differs."""
    centre = ROBOT.tip(ROBOT.home()) - [0.0, 0.0, SPHERE_RADIUS_MM + TOOL_RADIUS_MM + START_CLEARANCE_MM]
    T_robot_from_mesh = np.eye(4)
    T_robot_from_mesh[:3, :3] = rotation_about([1.0, 2.0, 3.0], 0.7)
    T_robot_from_mesh[:3, 3] = centre + np.asarray(offset_mm)
    return np.linalg.inv(T_robot_from_mesh)


def save_registration(T: np.ndarray, path: Path, name: str = "T_mesh_from_robot") -> Path:
    path.write_text(json.dumps({"name": name, "matrix": T.tolist(), "units": "mm", "frame": "LPS"}))
    return path


class Server:
    """``ctfix serve`` on free loopback ports; :meth:`wait_ready` reads it until it says it is ready."""

    def __init__(self, *args):
        exe = Path(sys.executable).with_name("ctfix")
        command = [str(exe), "serve", *map(str, args), "--robot-address", "tcp://127.0.0.1:*", "--igtl-port", "0"]
        env = {**os.environ, "COLUMNS": "200", "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        lines: queue.Queue = queue.Queue()
        self._readers = [
            threading.Thread(target=self._drain, args=(self.proc.stdout, self.stdout, lines), daemon=True),
            threading.Thread(target=self._drain, args=(self.proc.stderr, self.stderr, None), daemon=True),
        ]
        for r in self._readers:
            r.start()
        self._lines = lines

    def wait_ready(self, timeout_s: float = 120.0) -> "Server":
        deadline = time.monotonic() + timeout_s
        while not any(s.startswith("ready") for s in self.stdout):
            try:
                self._lines.get(timeout=0.1)
            except queue.Empty:
                if self.proc.poll() is not None:
                    raise AssertionError(f"ctfix serve exited {self.proc.returncode}: {''.join(self.stderr)}") from None
                if time.monotonic() > deadline:
                    self.kill()
                    raise AssertionError(f"ctfix serve not ready in {timeout_s} s: {self.stdout}") from None
        text = "".join(self.stdout)
        self.robot_address = re.search(r"^robot: (tcp://\S+)", text, re.M).group(1)
        self.igtl_port = int(re.search(r"^slicer: OpenIGTLink 127\.0\.0\.1:(\d+)", text, re.M).group(1))
        return self

    @staticmethod
    def _drain(stream, sink, lines):
        for line in stream:
            sink.append(line)
            if lines is not None:
                lines.put(line)

    def socket(self, context: zmq.Context) -> zmq.Socket:
        sock = context.socket(zmq.REQ)
        sock.linger = 0
        sock.connect(self.robot_address)
        return sock

    def stop(self, signum=signal.SIGTERM, timeout_s: float = 10.0) -> int:
        self.proc.send_signal(signum)
        rc = self.proc.wait(timeout=timeout_s)
        for r in self._readers:
            r.join(timeout=5.0)
        return rc

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


class Recorder(dict):
    """pyigtl's per-device inbox, keeping every message it is handed with its arrival time."""

    def __init__(self):
        super().__init__()
        self.log: list[tuple[float, str, object]] = []

    def __setitem__(self, name, message):
        self.log.append((time.monotonic(), name, message))
        super().__setitem__(name, message)


def igtl_client(port: int) -> pyigtl.OpenIGTLinkClient:
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", port, start_now=False)
    client.incoming_messages = Recorder()
    client.start()
    return client


def wait_message(client, name, since=0.0, until=lambda m: True, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for t, n, m in list(client.incoming_messages.log):
            if n == name and t >= since and until(m):
                return m
        time.sleep(0.005)
    raise AssertionError(f"no {name} message within {timeout_s} s")


def status_after(client, seq, since=0.0) -> dict:
    """The first FixtureStatus that reports tick ``seq``."""
    message = wait_message(client, "FixtureStatus", since, lambda m: json.loads(m.string)["seq"] == seq)
    return json.loads(message.string)


def paced_ticks(sock, q, wrench_at, n, first_seq):
    """``n`` ticks at 1 kHz; the tip integrated from the replies (q += dq, clipped)."""
    log = []
    start = time.perf_counter()
    for i in range(n):
        wrench = wrench_at(i, q)
        reply = exchange(sock, request(first_seq + i, q, wrench))
        assert reply[3] == first_seq + i
        log.append((q.copy(), np.asarray(wrench, float), reply))
        q = np.clip(q + dq_of(reply), ROBOT.q_min, ROBOT.q_max)
        delay = start + (i + 1) * DT_S - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    return q, log


def toward_sphere(T_mesh_from_robot, force_n):
    """A hand pushing the tip toward the sphere's centre with ``force_n``."""
    centre = np.linalg.inv(T_mesh_from_robot)[:3, 3]

    def wrench(i, q):
        d = centre - ROBOT.tip(q)
        return np.concatenate([force_n * d / np.linalg.norm(d), np.zeros(3)])

    return wrench


@pytest.fixture(scope="module")
def sphere_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("service") / "sphere.stl"
    trimesh.creation.icosphere(subdivisions=4, radius=SPHERE_RADIUS_MM).export(str(path))
    return path


@pytest.fixture(scope="module")
def registration() -> np.ndarray:
    return registration_for_sphere()


@pytest.fixture(scope="module")
def servers(sphere_path, registration):
    """Two servers of the same set-up, started together (start-up is mostly imports): one
    for the robot-side tests, one whose registration the Slicer test changes."""
    reg = save_registration(registration, sphere_path.with_name("T_mesh_from_robot.json"))
    started = [Server(sphere_path, "--registration", reg, "--tool-radius", TOOL_RADIUS_MM) for _ in range(2)]
    try:
        yield [srv.wait_ready() for srv in started]
    finally:
        for srv in started:
            srv.kill()


@pytest.fixture(scope="module")
def server(servers):
    return servers[0]


@pytest.fixture(scope="module")
def registration_server(servers):
    return servers[1]


@pytest.fixture(scope="module")
def context():
    ctx = zmq.Context()
    yield ctx
    ctx.term()


def in_process_controller(sphere_path, T_mesh_from_robot) -> FixtureController:
    tree = CovarianceTree.build(load_mesh(sphere_path))
    return make_controller(
        MarkI(),
        [MeshFixture(tree, T_mesh_from_robot)],
        ControlConfig(rate_hz=1.0 / DT_S, tool_radius_mm=TOOL_RADIUS_MM),
    )


def test_push_never_crosses_the_surface_and_matches_the_in_process_controller(
    server, context, sphere_path, registration
):
    push = toward_sphere(registration, 5.0)  # 50 mm/s at the default admittance

    def wrench(i, q):
        w = push(i, q)
        if 1000 <= i < 2000:  # slide sideways while pushing in
            w[:3] += [3.0, 1.0, 0.0]
        elif i >= 2000:  # and tilt the tool while pushing (0.6 rad/s)
            w[3:] = [0.0, 300.0, 100.0]
        return w

    with server.socket(context) as sock:
        _, log = paced_ticks(sock, ROBOT.home(), wrench, 3000, first_seq=1)

    # The tip after each reply, in the mesh frame, against Open3D's signed distance.
    tips = np.array([ROBOT.tip(np.clip(q + dq_of(r), ROBOT.q_min, ROBOT.q_max)) for q, _, r in log])
    tips_mesh = tips @ registration[:3, :3].T + registration[:3, 3]
    mesh = load_mesh(sphere_path)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32))
    )
    sd = scene.compute_signed_distance(o3d.core.Tensor(tips_mesh.astype(np.float32)), nsamples=5).numpy()
    statuses = np.array([r[2] for _, _, r in log])
    assert np.isin(statuses, (1, 2)).sum() > 2000, np.bincount(statuses)
    assert sd.min() < TOOL_RADIUS_MM + 0.05, "the push never reached the surface"
    assert sd.min() >= TOOL_RADIUS_MM - TOLERANCE_MM, f"tip crossed by {TOOL_RADIUS_MM - sd.min():.4f} mm"

    controller = in_process_controller(sphere_path, registration)
    for q, w, reply in log:
        res = controller.tick(q, controller.desired_from_wrench(w))
        expected = 3 if res.fail_safe else 2 if res.recovering else 1 if res.mode == FIXTURE else 0
        assert np.abs(dq_of(reply) - res.dq).max() <= 1e-12
        assert reply[2] == expected
        assert reply[9] == res.clearance_mm and reply[10] == res.nearest_fixture and reply[11] == res.rows
        assert reply[12] > 0.0


def test_bad_requests_get_status_4_and_the_next_good_one_is_served(server, context):
    q, w = ROBOT.home(), np.zeros(6)
    good = request(77, q, w)
    nan_q = q.copy()
    nan_q[3] = np.nan
    far_q = q.copy()
    far_q[0] = ROBOT.q_max[0] + 10.0
    garbage = bytes(np.random.default_rng(3).integers(0, 256, 108, dtype=np.uint8))
    cases = {  # payload, the seq the reply must carry
        "garbage": (b"XXXX" + garbage[4:], 0),
        "truncated": (good[:60], 0),
        "empty": (b"", 0),
        "too long": (good + b"\0" * 8, 0),
        "wrong version": (request(5, q, w, version=3), 0),
        "wrong kind": (request(6, q, w, kind=9), 6),
        "NaN q": (request(7, nan_q, w), 7),
        "infinite wrench": (request(8, q, [np.inf, 0, 0, 0, 0, 0]), 8),
        "dt zero": (request(9, q, w, dt=0.0), 9),
        "dt negative": (request(10, q, w, dt=-0.001), 10),
        "dt too long": (request(11, q, w, dt=0.5), 11),
        "q outside the joint limits": (request(12, far_q, w), 12),
        "absurd wrench": (request(13, q, [1e7, 0, 0, 0, 0, 0]), 13),
    }
    with server.socket(context) as sock:
        # The first request from home after the tests before it is a jump from where they
        # left the tool (status 3 for that tick, the jump rule): answered, then followed.
        assert exchange(sock, good)[3] == 77
        for name, (payload, seq) in cases.items():
            reply = exchange(sock, payload)
            assert reply[:4] == (b"CTFX", 1, 4, seq), name
            assert (dq_of(reply) == 0).all(), name
            ok = exchange(sock, good)
            assert ok[2] in (0, 1, 2) and ok[3] == 77, f"after {name}: {ok}"
        sock.send_multipart([good, good])
        assert sock.poll(5000)
        assert REPLY.unpack(sock.recv())[2] == 4
        assert exchange(sock, good)[3] == 77


def test_a_client_that_disappears_and_reconnects_is_served(server, context):
    q, w = ROBOT.home(), np.zeros(6)
    gone = server.socket(context)
    gone.send(request(1, q, w))
    gone.close(linger=0)  # before its reply: the server's answer goes nowhere
    with server.socket(context) as other:
        assert exchange(other, request(2, q, w))[3] == 2
    with server.socket(context) as again:
        assert exchange(again, request(3, q, w))[3] == 3


def test_ctfix_client_times_out_recreates_its_socket_and_ticks(server):
    from ctfix.service import Client, Status

    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        dead = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    with Client(dead, timeout_s=0.05) as client:
        for _ in range(2):  # a REQ socket that timed out could not send again
            with pytest.raises(TimeoutError):
                client.tick(1, DT_S, ROBOT.home(), np.zeros(6))
        assert client.timeouts == 2
    with Client(server.robot_address, timeout_s=5.0) as client:
        reply = client.tick(41, DT_S, ROBOT.home(), np.zeros(6))
    assert reply.seq == 41 and reply.status == Status.FREE and reply.clearance_mm == np.inf


def test_a_100_ms_pause_starts_the_next_tick_from_a_clean_controller(sphere_path, registration):
    # The service's clock is the test's: three requests 70 ms apart are no pause, one
    # 150 ms after the last is, however loaded the machine. The Slicer link, in this
    # process on a free port, reports the counts on the wire.
    from ctfix.service.igtl import SlicerLink
    from ctfix.service.server import TickService
    from ctfix.service.source import controller_from_source

    now = [0.0]
    controller, _, _ = controller_from_source(sphere_path, registration, TOOL_RADIUS_MM, 1000.0)
    service = TickService(controller, registration, clock=lambda: now[0])
    link = SlicerLink(service, port=0)
    link.start()
    viewer = igtl_client(link.address[1])
    q, w = ROBOT.home(), np.zeros(6)
    status = {}
    try:
        for seq in range(100, 120):
            now[0] += DT_S
            service.handle(request(seq, q, w))
        for seq, pause_s in ((120, 0.07), (121, 0.07), (122, 0.07), (123, 0.15)):
            now[0] += pause_s
            service.handle(request(seq, q, w))
            status[seq] = status_after(viewer, seq)
    finally:
        viewer.stop()
        link.stop()
    assert status[120]["gaps"] == status[122]["gaps"] == 0
    assert status[122]["ticks_since_reset"] == status[120]["ticks_since_reset"] + 2 == 23
    assert status[123]["gaps"] == 1 and status[123]["ticks_since_reset"] == 1


def test_slicer_receives_the_tool_and_the_registration_and_meshes_on_connect(
    server, context, sphere_path, registration
):
    raw = socket.create_connection(("127.0.0.1", server.igtl_port), timeout=5.0)
    viewer = igtl_client(server.igtl_port)
    try:
        on_connect = read_igtl(raw, {"MeshToRobot", "sphere"})
        mesh_to_robot = wait_message(viewer, "MeshToRobot")
        with server.socket(context) as sock:
            t0 = time.monotonic()
            _, log = paced_ticks(sock, ROBOT.home(), toward_sphere(registration, 2.0), 2000, first_seq=1000)
            t1 = time.monotonic()
        q = log[-1][0]  # the pose the server last saw
        time.sleep(0.15)
        tips = [m for t, n, m in viewer.incoming_messages.log if n == "ToolTipToMesh" and t0 <= t <= t1]
        latest = wait_message(viewer, "ToolTipToMesh", since=time.monotonic())
        status = json.loads(wait_message(viewer, "FixtureStatus", since=time.monotonic()).string)
    finally:
        viewer.stop()
        raw.close()
    # Streamed at the link's own pace (30 Hz; frames at least half a period apart), not one
    # per tick. The rate a viewer gets is a figure of the machine's load, measured by
    # benchmarks/bench_serve.py, not asserted here.
    assert 1 <= len(tips) <= 2 * 30.0 * (t1 - t0) + 5, f"{len(tips)} ToolTipToMesh in {t1 - t0:.2f} s"
    expected = RAS_FROM_LPS @ registration @ ROBOT.pose(q)
    np.testing.assert_allclose(latest.matrix, expected, atol=1e-3)
    np.testing.assert_allclose(mesh_to_robot.matrix, np.linalg.inv(registration) @ RAS_FROM_LPS, atol=1e-3)
    np.testing.assert_allclose(parse_transform(on_connect["MeshToRobot"]), mesh_to_robot.matrix, atol=0)
    assert status["mode"] == "fixture" and status["nearest"] == "sphere" and status["engaged"] == ["sphere"]
    assert abs(status["clearance_mm"]) < 0.05
    points, triangles = parse_polydata(on_connect["sphere"])
    mesh = load_mesh(sphere_path)
    np.testing.assert_array_equal(triangles, mesh.faces)
    np.testing.assert_allclose(points, mesh.vertices * [-1.0, -1.0, 1.0], atol=1e-5)


def test_slicer_registration_is_refused_while_engaged_and_taken_while_free(registration_server, registration, context):
    srv = registration_server
    viewer = igtl_client(srv.igtl_port)
    try:
        wait_message(viewer, "MeshToRobot")
        moved = registration_for_sphere(offset_mm=(0.0, 0.0, -10.0))  # the sphere 10 mm lower

        def ask(T_mesh_from_robot) -> str:
            sent = time.monotonic()
            message = pyigtl.TransformMessage(
                np.linalg.inv(T_mesh_from_robot) @ RAS_FROM_LPS, device_name="MeshToRobot"
            )
            viewer.send_message(message, wait=True)
            return wait_message(viewer, "RegistrationStatus", since=sent).string

        with srv.socket(context) as sock:
            q, log = paced_ticks(sock, ROBOT.home(), toward_sphere(registration, 3.0), 400, first_seq=1)
            assert log[-1][2][2] == 1, "the tool should rest on the sphere"
            unchanged = ask(registration)
            refused_engaged = ask(moved)
            up = lambda i, q: [0.0, 0.0, 3.0, 0.0, 0.0, 0.0]  # noqa: E731
            q, log = paced_ticks(sock, q, up, 300, first_seq=401)
            assert log[-1][2][2] == 0, "the tool should be free"
            onto_tool = registration_for_sphere(offset_mm=(0.0, 0.0, 40.0))  # would swallow the tip
            refused_onto = ask(onto_tool)
            taken = ask(moved)
            z_moved = np.linalg.inv(moved)[2, 3]
            broadcast = wait_message(
                viewer,
                "MeshToRobot",
                since=time.monotonic() - 0.5,
                until=lambda m: abs(m.matrix[2, 3] - z_moved) < 1e-3,
            )
            reply = exchange(sock, request(701, q, np.zeros(6)))
    finally:
        viewer.stop()
        rc = srv.stop(signal.SIGINT)
        srv.kill()
    assert unchanged == "registration unchanged", unchanged
    assert refused_engaged.startswith("registration refused: sphere engaged"), refused_engaged
    assert refused_onto.startswith("registration refused: at the tool's current pose: tool 1"), refused_onto
    assert "mm past the margin of sphere" in refused_onto
    assert taken == "registration taken", taken
    np.testing.assert_allclose(broadcast.matrix, np.linalg.inv(moved) @ RAS_FROM_LPS, atol=1e-3)
    # The tick after the swap guards the moved sphere (to float32, as OpenIGTLink carries it).
    tip_mesh = moved[:3, :3] @ ROBOT.tip(q) + moved[:3, 3]
    assert reply[2] == 0 and reply[3] == 701
    clearance = np.linalg.norm(tip_mesh) - SPHERE_RADIUS_MM - TOOL_RADIUS_MM
    assert clearance > 1.0 and (reply[9] == np.inf or abs(reply[9] - clearance) < 0.5)
    assert rc == 0
    assert "registrations 1 taken, 2 refused" in "".join(srv.stdout)


def test_a_stalled_viewer_costs_the_robot_nothing(tmp_path, context, registration):
    # A viewer that connects and never reads: the structures' POLYDATA (1.8 MB, more than
    # loopback buffers hold) never drains, so every stream frame for it finds the last
    # one unsent. A healthy viewer beside it reports the server's counts.
    sphere = tmp_path / "dense_sphere.stl"
    trimesh.creation.icosphere(subdivisions=6, radius=SPHERE_RADIUS_MM).export(str(sphere))
    reg = save_registration(registration, tmp_path / "T_mesh_from_robot.json")
    srv = Server(sphere, "--registration", reg, "--tool-radius", TOOL_RADIUS_MM).wait_ready()
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled.connect(("127.0.0.1", srv.igtl_port))
    viewer = igtl_client(srv.igtl_port)
    try:
        wait_message(viewer, "FixtureStatus", until=lambda m: json.loads(m.string)["viewers"] == 2, timeout_s=30.0)
        push, asked = toward_sphere(registration, 5.0), []

        def wrench(i, q):
            asked.append(time.monotonic())
            return push(i, q)

        with srv.socket(context) as sock:
            t0 = time.monotonic()
            _, log = paced_ticks(sock, ROBOT.home(), wrench, 2000, first_seq=1)
            t1 = time.monotonic()
        status = status_after(viewer, 2000)
        streamed = [t for t, n, _ in viewer.incoming_messages.log if n == "ToolTipToMesh" and t0 <= t <= t1]
    finally:
        viewer.stop()
        stalled.close()
        srv.kill()
    # Every reply came, in order (paced_ticks checked each one's sequence number) and
    # without waiting on the viewer: a request path that did would have stalled for
    # good, not for the milliseconds a loaded machine takes (a liveness bound, not a
    # speed figure; benchmarks/bench_serve.py measures the round trip with a viewer on).
    # The stalled viewer's frames were dropped, not queued, and it stayed connected
    # while the healthy one was streamed to throughout.
    assert status["ticks"] == 2000 and status["bad_requests"] == 0 and status["fail_safe_stops"] == 0
    assert np.diff(asked).max() < 0.25
    assert status["viewers"] == 2 and status["frames_skipped"] > 0, status
    assert streamed and streamed[-1] - streamed[0] > 0.5 * (t1 - t0), "the healthy viewer was not streamed to"
    controller = in_process_controller(sphere, registration)
    for q, w, reply in log:
        res = controller.tick(q, controller.desired_from_wrench(w))
        assert (dq_of(reply) == res.dq).all() and reply[11] == res.rows


def test_sigterm_stops_cleanly_and_reports_what_it_served(server, context):
    with server.socket(context) as sock:  # one tick of its own, so the counts are never all zero
        exchange(sock, request(1, ROBOT.home(), np.zeros(6)))
    assert server.stop(signal.SIGTERM) == 0
    out = "".join(server.stdout)
    summary = re.search(r"^stopped: ([\d,]+) ticks served, ([\d,]+) bad requests", out, re.M)
    assert summary and int(summary.group(1).replace(",", "")) >= 1, out
    assert "Traceback" not in "".join(server.stderr)


def test_startup_problems_are_one_line_errors(tmp_path, sphere_path, registration):
    open_mesh = tmp_path / "open.stl"
    box = trimesh.creation.box(extents=(20.0, 20.0, 20.0))  # millimetres, so the open face is the problem
    trimesh.Trimesh(box.vertices, box.faces[:-1]).export(str(open_mesh))
    cases = [
        ((tmp_path / "missing.stl",), "missing.stl: no such file"),
        ((open_mesh,), "open.stl: mesh is not watertight"),
        (
            (sphere_path, "--registration", save_registration(registration, tmp_path / "a.json", "T_robot_from_mesh")),
            "a.json: transform is T_robot_from_mesh",
        ),
    ]
    with socket.socket() as busy:  # a port someone else holds
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        address = f"tcp://127.0.0.1:{busy.getsockname()[1]}"
        cases.append(((sphere_path, "--robot-address", address, "--igtl-port", "0"), f"{address}: cannot bind"))
        cases += [  # refused by ServeConfig before anything is loaded
            ((sphere_path, "--duration", "1e300"), "--duration-s = 1e+300 is outside 0.0..1000000.0"),
            ((sphere_path, "--tool-radius", "25"), "--tool-radius-mm = 25.0 is outside 0.0..20.0"),
            ((sphere_path, "--robot-address", "udp://127.0.0.1:5555"), "not a ZeroMQ address"),
            ((sphere_path, "--robot-address", "tcp://127.0.0.1:70000"), "port '70000' is not 1..65535"),
            ((sphere_path, "--robot", "tcp://127.0.0.1:5555"), "is a ZeroMQ address: give it as robot_address"),
            ((sphere_path, "--robot", "nosuch"), "nosuch: not a robot name (markI, panda, ur5) nor a .urdf file"),
            ((sphere_path, "--igtl-port", "70000"), "--igtl-port = 70000 is outside"),
            ((sphere_path, "--max-ticks", "0"), "--max-ticks = 0 is outside"),
        ]
        procs = [run_cli("serve", *a) for a, _ in cases]
    for proc, (_, expected) in zip(procs, cases):
        err = proc.stderr
        assert proc.returncode != 0
        assert len(err.strip().splitlines()) == 1 and err.startswith("ctfix: error: ") and expected in err, err


def test_print_config_gives_the_serve_table_its_options_and_a_file_read_the_same(tmp_path, sphere_path):
    import tomllib

    from ctfix.config import from_table
    from ctfix.errors import InputError
    from ctfix.service.config import ServeConfig

    proc = run_cli("serve", sphere_path, "--tool-radius", "1.5", "--rate", "500", "--duration", "60", "--print-config")
    assert proc.returncode == 0, proc.stderr
    table = tomllib.loads(proc.stdout)["serve"]
    config = from_table(ServeConfig, table)
    assert config == ServeConfig(tool_radius_mm=1.5, rate_hz=500.0, duration_s=60.0)
    assert config.robot_address == "tcp://127.0.0.1:5555" and config.igtl_port == 18944 and config.robot is None
    with pytest.raises(InputError, match="serve.duration_s = 1e\\+300 is outside"):
        from_table(ServeConfig, {"duration_s": 1e300}, tmp_path / "serve.toml", "serve")
    with pytest.raises(InputError, match="unknown key serve.tool_radius"):
        from_table(ServeConfig, {"tool_radius": 1.0}, tmp_path / "serve.toml", "serve")


def test_the_protocol_module_packs_the_documented_offsets():
    from ctfix.service.protocol import decode_request, encode_reply, encode_request

    q, w = np.arange(1.0, 6.0), np.arange(10.0, 16.0)
    message = encode_request(0xDEADBEEF, 0.002, q, w)
    assert message == request(0xDEADBEEF, q, w, dt=0.002) and len(message) == 108
    assert struct.unpack_from("<4sHHI", message) == (b"CTFX", 1, 1, 0xDEADBEEF)
    assert struct.unpack_from("<d", message, 12) == (0.002,)
    assert struct.unpack_from("<5d", message, 20) == tuple(q) and struct.unpack_from("<6d", message, 60) == tuple(w)
    decoded = decode_request(message)
    assert decoded.seq == 0xDEADBEEF and decoded.dt_s == 0.002
    assert (decoded.q == q).all() and (decoded.wrench == w).all() and decoded.q.flags.writeable
    reply = encode_reply(2, 9, q / 10, 0.25, 3, 17, 42.5)
    assert len(reply) == 76 and REPLY.unpack(reply) == (b"CTFX", 1, 2, 9, *(q / 10), 0.25, 3, 17, 42.5)
    assert struct.unpack_from("<d", reply, 52) == (0.25,) and struct.unpack_from("<iid", reply, 60) == (3, 17, 42.5)


def test_the_service_follows_dt_and_resets_after_a_pause(sphere_path, registration):
    from ctfix.service.protocol import decode_reply, encode_request
    from ctfix.service.server import TickService
    from ctfix.service.source import controller_from_source

    now = [0.0]
    controller, names, trees = controller_from_source(sphere_path, registration, TOOL_RADIUS_MM, 1000.0)
    assert names == ["sphere"]
    service = TickService(controller, registration, clock=lambda: now[0])
    q, push = ROBOT.home(), toward_sphere(registration, 5.0)
    for dt in (0.001, 0.002, 0.0005):  # each served as if the controller ran at 1/dt
        reference = make_controller(
            MarkI(),
            [MeshFixture(trees["sphere"], registration)],
            ControlConfig(rate_hz=1.0 / dt, tool_radius_mm=TOOL_RADIUS_MM),
        )
        for i in range(100):
            now[0] += dt
            w = push(i, q)
            reply = decode_reply(service.handle(encode_request(i, dt, q, w)))
            res = reference.tick(q, reference.desired_from_wrench(w))
            assert (reply.dq == res.dq).all() and reply.status in (0, 1, 2)
            q = np.clip(q + reply.dq, ROBOT.q_min, ROBOT.q_max)
    assert service.counts.dt_changes == 2 and service.counts.gaps == 0
    kept = service.controller
    now[0] += 0.099
    service.handle(encode_request(1, 0.0005, q, np.zeros(6)))
    assert service.controller is kept and service.snapshot.ticks_since_reset == 101  # since the dt change
    now[0] += 0.101
    service.handle(encode_request(2, 0.0005, q, np.zeros(6)))
    assert service.controller is not kept and service.counts.gaps == 1
    assert service.snapshot.ticks_since_reset == 1 and service.snapshot.seq == 2


def test_registrations_must_be_rigid_and_point_the_right_way(tmp_path, registration):
    from ctfix.errors import InputError
    from ctfix.service.source import load_registration, registration_problem

    assert (load_registration(save_registration(registration, tmp_path / "ok.json")) == registration).all()
    scaled = registration.copy()
    scaled[:3, :3] *= 1.01
    assert "not a proper rotation" in registration_problem(scaled)
    mirrored = registration @ np.diag([1.0, 1.0, -1.0, 1.0])
    assert "not a proper rotation" in registration_problem(mirrored)
    with pytest.raises(InputError, match="b.json: rotation is not"):
        load_registration(save_registration(scaled, tmp_path / "b.json"))
    f32 = registration.astype(np.float32).astype(float)  # as OpenIGTLink carries it
    assert registration_problem(f32) is None


C_PROGRAM = r"""
#include <stddef.h>
#include <stdio.h>
#include <string.h>
#include "ctfix_service.h"

int main(int argc, char **argv) {
    ctfix_reply_t rp;
    FILE *f = fopen(argv[1], "rb");
    if (argc < 2 || !f || fread(&rp, sizeof rp, 1, f) != 1) return 1;
    fclose(f);
    printf("%zu %zu %zu %zu %zu %zu %zu\n", sizeof(ctfix_request_t), offsetof(ctfix_request_t, version),
           offsetof(ctfix_request_t, kind), offsetof(ctfix_request_t, seq), offsetof(ctfix_request_t, dt_s),
           offsetof(ctfix_request_t, q), offsetof(ctfix_request_t, wrench));
    printf("%zu %zu %zu %zu %zu %zu %zu %zu\n", sizeof(ctfix_reply_t), offsetof(ctfix_reply_t, status),
           offsetof(ctfix_reply_t, seq), offsetof(ctfix_reply_t, dq), offsetof(ctfix_reply_t, clearance_mm),
           offsetof(ctfix_reply_t, nearest_fixture), offsetof(ctfix_reply_t, active_rows),
           offsetof(ctfix_reply_t, solve_us));
    printf("%.4s %u %u %u %.17g %.17g %d %d %.17g\n", rp.magic, rp.version, rp.status, rp.seq, rp.dq[4],
           rp.clearance_mm, rp.nearest_fixture, rp.active_rows, rp.solve_us);
    ctfix_request_t rq;
    memcpy(rq.magic, "CTFX", 4);
    rq.version = 1; rq.kind = 1; rq.seq = 7; rq.dt_s = 0.001;
    for (int i = 0; i < 5; i++) rq.q[i] = i + 1;
    for (int i = 0; i < 6; i++) rq.wrench[i] = 10 + i;
    const unsigned char *b = (const unsigned char *)&rq;
    for (size_t i = 0; i < sizeof rq; i++) printf("%02x", b[i]);
    printf("\n");
    ctfix_request7_t r7;
    memcpy(r7.h.magic, "CTFX", 4);
    r7.h.version = 2; r7.h.kind = 1; r7.h.seq = 8; r7.h.n_joints = 7; r7.h.reserved = 0; r7.dt_s = 0.001;
    for (int i = 0; i < 7; i++) r7.q[i] = i + 1;
    for (int i = 0; i < 6; i++) r7.wrench[i] = 10 + i;
    b = (const unsigned char *)&r7;
    for (size_t i = 0; i < sizeof r7; i++) printf("%02x", b[i]);
    printf("\n%zu %zu %zu\n", offsetof(ctfix_request7_t, q), offsetof(ctfix_reply7_t, dq),
           offsetof(ctfix_reply7_t, tail));
    return 0;
}
"""


@pytest.mark.parametrize("compiler,std", [("gcc", "-std=c11"), ("g++", "-std=c++11")])
def test_the_documented_c_structs_match_the_protocol(tmp_path, compiler, std):
    import shutil

    from ctfix.service.protocol import encode_reply, encode_request

    if shutil.which(compiler) is None:
        pytest.skip(f"no {compiler}")
    doc = (Path(__file__).resolve().parents[1] / "docs" / "service.md").read_text()
    (tmp_path / "ctfix_service.h").write_text(re.search(r"```c\n(/\* ctfix_service\.h.*?)```", doc, re.S).group(1))
    source = tmp_path / ("check.cpp" if compiler == "g++" else "check.c")
    source.write_text(C_PROGRAM)
    exe = tmp_path / "check"
    build = subprocess.run([compiler, std, "-Wall", "-Werror", "-o", exe, source], capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    (tmp_path / "reply.bin").write_bytes(encode_reply(1, 99, [0, 0, 0, 0, -0.125], 0.5, 2, 31, 17.25))
    lines = subprocess.run([exe, tmp_path / "reply.bin"], capture_output=True, text=True, check=True).stdout.split()
    assert [int(v) for v in lines[0:7]] == [108, 4, 6, 8, 12, 20, 60]
    assert [int(v) for v in lines[7:15]] == [76, 6, 8, 12, 52, 60, 64, 68]
    assert lines[15:24] == ["CTFX", "1", "1", "99", "-0.125", "0.5", "2", "31", "17.25"]
    assert bytes.fromhex(lines[24]) == encode_request(7, 0.001, [1, 2, 3, 4, 5], [10, 11, 12, 13, 14, 15])
    # Version 2, the Panda's 7 joints: the documented structs are encode_request's bytes.
    assert bytes.fromhex(lines[25]) == encode_request(8, 0.001, np.arange(1.0, 8.0), [10, 11, 12, 13, 14, 15])
    assert [int(v) for v in lines[26:29]] == [28, 20, 76]


# -- an independent reading of OpenIGTLink (the spec's layout, not pyigtl's code) ----------
def read_igtl(sock: socket.socket, names: set, timeout_s: float = 10.0) -> dict:
    """Read messages until one of each device name has come; their bodies by name."""
    found, buffer = {}, b""
    deadline = time.monotonic() + timeout_s
    while set(found) < names:
        assert time.monotonic() < deadline, f"only {sorted(found)} of {sorted(names)}"
        buffer += sock.recv(1 << 16)
        while len(buffer) >= 58:
            _, kind, device, _, _, size, crc = struct.unpack_from(">H12s20sIIQQ", buffer)
            if len(buffer) < 58 + size:
                break
            body, buffer = buffer[58 : 58 + size], buffer[58 + size :]
            assert CRC64(body) == crc
            found.setdefault(device.rstrip(b"\0").decode(), (kind.rstrip(b"\0").decode(), body))
    return {name: body for name, (kind, body) in found.items()}


def parse_transform(body: bytes) -> np.ndarray:
    v = struct.unpack(">12f", body)
    T = np.eye(4)
    T[:3, :3] = np.array(v[:9]).reshape(3, 3).T  # column-major rotation
    T[:3, 3] = v[9:]
    return T


def parse_polydata(body: bytes) -> tuple[np.ndarray, np.ndarray]:
    n_points, _, size_vertices, _, size_lines, n_polygons, size_polygons, _, size_strips, n_attributes = (
        struct.unpack_from(">10I", body)
    )
    assert n_attributes == 0 and size_vertices == size_lines == size_strips == 0
    at = 40
    points = np.frombuffer(body, ">f4", 3 * n_points, at).reshape(-1, 3)
    at += 12 * n_points
    cells = np.frombuffer(body, ">u4", size_polygons // 4, at).reshape(n_polygons, 4)
    assert (cells[:, 0] == 3).all()
    return points.astype(float), cells[:, 1:].astype(np.int64)


def test_a_fixture_set_is_served_with_its_margins_and_fixture_indices(tmp_path, context):
    from ctfix.runtime.virtual_fixtures.set import load_fixture_set

    folder = tmp_path / "structures"
    folder.mkdir()
    centre = ROBOT.tip(ROBOT.home()) + np.array([0.0, 0.0, -(SPHERE_RADIUS_MM + 4.0)])
    far = trimesh.creation.icosphere(subdivisions=3, radius=10.0).apply_translation(centre + [60.0, 0.0, 0.0])
    near = trimesh.creation.icosphere(subdivisions=4, radius=SPHERE_RADIUS_MM).apply_translation(centre)
    for name, mesh in (("far", far), ("near", near)):
        mesh.export(folder / f"{name}.ply")
    (folder / "structures.json").write_text(json.dumps({"structures": [{"name": "far"}, {"name": "near"}]}))
    fixture_set = tmp_path / "set.toml"
    fixture_set.write_text(
        'structures = "structures"\n[tool]\nburr_radius_mm = 0.5\n'
        '[[fixture]]\nstructure = "far"\nrole = "keep_out"\nmargin_mm = 1.0\n'
        '[[fixture]]\nstructure = "near"\nrole = "keep_out"\nmargin_mm = 1.5\n'
    )
    srv = Server(fixture_set).wait_ready()
    try:
        assert "far" in "".join(srv.stdout) and "0.5 mm burr" in "".join(srv.stdout)

        def wrench(i, q):
            d = centre - ROBOT.tip(q)
            return np.concatenate([5.0 * d / np.linalg.norm(d), np.zeros(3)])

        with srv.socket(context) as sock:
            _, log = paced_ticks(sock, ROBOT.home(), wrench, 1500, first_seq=1)
    finally:
        srv.kill()
    loaded = load_fixture_set(fixture_set)
    controller = make_controller(MarkI(), [loaded.mesh_fixtures(np.eye(4))], loaded.control_config(ControlConfig()))
    tips = np.array([ROBOT.tip(np.clip(q + dq_of(r), ROBOT.q_min, ROBOT.q_max)) for q, _, r in log])
    clearance = np.linalg.norm(tips - centre, axis=1) - SPHERE_RADIUS_MM - 0.5 - 1.5
    assert clearance.min() >= -TOLERANCE_MM and clearance.min() < 0.05, clearance.min()
    assert log[-1][2][10] == 1 and abs(log[-1][2][9]) < 0.05  # the near sphere, at its margin
    for q, w, reply in log:
        res = controller.tick(q, controller.desired_from_wrench(w))
        assert np.abs(dq_of(reply) - res.dq).max() <= 1e-12 and reply[10] == res.nearest_fixture


# -- protocol version 2: any robot's N joints --------------------------------------------------
@pytest.fixture(scope="module")
def panda_setup(sphere_path):
    """The Panda with the sphere START_CLEARANCE_MM below its home tip: ``(robot,
    T_mesh_from_robot, make)``, ``make()`` a fresh controller for it."""
    from ctfix.runtime.robot.examples import make_robot

    panda = make_robot("panda")
    T_robot_from_mesh = np.eye(4)
    T_robot_from_mesh[:3, 3] = panda.tip(panda.home()) - [0.0, 0.0, SPHERE_RADIUS_MM + TOOL_RADIUS_MM + 4.0]
    T_mesh_from_robot = np.linalg.inv(T_robot_from_mesh)
    tree = CovarianceTree.build(load_mesh(sphere_path))
    config = ControlConfig(rate_hz=1.0 / DT_S, tool_radius_mm=TOOL_RADIUS_MM)
    return panda, T_mesh_from_robot, lambda: make_controller(panda, [MeshFixture(tree, T_mesh_from_robot)], config)


def test_version_2_serves_the_panda_bit_for_bit_as_the_in_process_controller(panda_setup, context):
    from ctfix.service.client import Client
    from ctfix.service.protocol import encode_request, request_size
    from ctfix.service.server import RobotEndpoint, TickService

    panda, T_mesh_from_robot, make = panda_setup
    service, reference = TickService(make(), T_mesh_from_robot), make()
    assert len(service.request_buffer) == request_size(7) == 132
    service.warm_up()  # as ctfix serve does: a cold kernel compiles before the first request
    centre = np.linalg.inv(T_mesh_from_robot)[:3, 3]
    endpoint = RobotEndpoint(service, "tcp://127.0.0.1:*")
    stop = threading.Event()
    thread = threading.Thread(target=endpoint.run, args=(stop,), daemon=True)
    thread.start()
    q, statuses, tips = panda.home(), [], []
    try:
        with Client(endpoint.address, timeout_s=5.0, context=context) as client:
            for seq in range(1, 601):
                d = centre - panda.tip(q)
                wrench = np.concatenate([8.0 * d / np.linalg.norm(d), np.zeros(3)])
                reply = client.tick(seq, DT_S, q, wrench)
                expected = reference.tick(q, reference.desired_from_wrench(wrench))
                assert reply.version == 2 and len(reply.dq) == 7
                assert (reply.dq == expected.dq).all(), seq  # bit for bit
                assert reply.active_rows == expected.rows and reply.clearance_mm == expected.clearance_mm
                statuses.append(int(reply.status))
                q = q + reply.dq
                tips.append(panda.tip(q))
            # The header says how many joints follow: another count, or version 1 for a
            # 7-joint robot, is refused (status 4, dq = 0) in the request's own layout.
            for payload, version in (
                (encode_request(900, DT_S, q[:5], wrench, version=2), 2),
                (request(901, q[:5], wrench), 1),
            ):
                bad = client.request(payload)
                assert bad.status == 4 and bad.version == version and (bad.dq == 0).all()
            assert client.tick(902, DT_S, q, np.zeros(6)).status in (0, 1, 2)  # and the server goes on
    finally:
        stop.set()
        thread.join(5.0)
        endpoint.close()
    assert 1 in statuses and 3 not in statuses  # the push reaches the sphere and is held there
    assert service.counts.bad_requests == 2 and service.counts.ticks == 601
    assert (q >= panda.q_min).all() and (q <= panda.q_max).all()
    sd = np.linalg.norm((np.array(tips) - centre), axis=1) - SPHERE_RADIUS_MM - TOOL_RADIUS_MM
    assert sd.min() >= -TOLERANCE_MM and sd.min() <= 0.5


def test_the_wrong_joint_count_is_refused_in_one_log_line_and_status_names_the_robot(panda_setup, caplog):
    from ctfix.service.igtl import SlicerLink
    from ctfix.service.protocol import decode_reply, encode_request
    from ctfix.service.server import TickService

    panda, T_mesh_from_robot, make = panda_setup
    service = TickService(make(), T_mesh_from_robot)
    with caplog.at_level("WARNING", logger="ctfix.service"):
        reply = decode_reply(service.handle(encode_request(5, DT_S, np.zeros(6), np.zeros(6))))
        v1 = decode_reply(service.handle(encode_request(6, DT_S, np.zeros(5), np.zeros(6))))
    assert (reply.status, reply.seq, reply.version, len(reply.dq)) == (4, 5, 2, 7)
    assert (v1.status, v1.seq, v1.version, len(v1.dq)) == (4, 6, 1, 5)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2 and "6 joints" in lines[0] and "panda has 7 (send version 2)" in lines[1], lines
    good = decode_reply(service.handle(encode_request(7, DT_S, panda.home(), np.zeros(6))))
    assert good.status == 0 and good.seq == 7 and len(good.dq) == 7
    link = SlicerLink(service, {}, "127.0.0.1", 0, 30.0)
    try:
        status = link._status(service.snapshot)
    finally:
        link.stop()
    assert (status["robot"], status["joints"], status["seq"]) == ("panda", 7, 7)
