"""The live view in 3D Slicer: an OpenIGTLink server that Slicer's OpenIGTLinkIF connects to.

Messages (pyigtl packs and unpacks them):

- on connect: TRANSFORM ``MeshToRobot`` (the registration) and one POLYDATA per
  structure, named after it (its mesh, in the mesh frame);
- at ``rate_hz``: TRANSFORM ``ToolTipToMesh`` (the tool frame at the tip, in the mesh
  frame) and STRING ``FixtureStatus`` (JSON: the robot and its joint count, mode, nearest
  structure, clearance, engaged structures, counters);
- from Slicer: TRANSFORM ``MeshToRobot`` replaces the registration while no fixture is
  engaged (:meth:`~ctfix.service.server.TickService.replace_registration`); the answer is
  a STRING ``RegistrationStatus`` (``registration taken``, ``registration unchanged`` or
  ``registration refused: why``) and, when taken, the new ``MeshToRobot`` to every
  connected viewer.

Frames: ctfix meshes are in LPS millimetres, Slicer's world is RAS, and OpenIGTLink
carries no frame. Everything in the mesh frame is sent in RAS (x and y negated), so a
model received here lines up with the CT loaded in Slicer; the robot base frame is sent
as it is.

The sockets are served by one thread of its own with :mod:`selectors`, rather than by
``pyigtl.OpenIGTLinkServer``: that server takes over SIGINT and SIGTERM, serves one client
at a time, binds only 127.0.0.1 or a named interface, queues messages while nobody is
connected (a viewer would receive a burst of stale poses) and spins on a closed
connection until its next send fails. Here a slow viewer skips stream frames instead of
queueing them, and nothing in this thread waits on the tick loop except the moment a new
registration is swapped in.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import selectors
import socket
import struct
import threading
import time

import numpy as np
import pyigtl
from pyigtl.messages import CRC64, MessageBase

from ctfix.service.protocol import DEFAULT_IGTL_PORT
from ctfix.service.server import TickService

logger = logging.getLogger("ctfix.service.igtl")

TOOL_TIP_TO_MESH = "ToolTipToMesh"
MESH_TO_ROBOT = "MeshToRobot"
FIXTURE_STATUS = "FixtureStatus"
REGISTRATION_STATUS = "RegistrationStatus"
# LPS <-> RAS: its own inverse.
RAS_FROM_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])
_HEADER = struct.Struct(">H12s20sIIQQ")
# Slicer sends small messages (transforms, strings, status); a larger body is not one we serve.
MAX_INCOMING_BODY = 1 << 20
# Beyond the structures' meshes, how much unsent data a viewer may hold before it is dropped.
MAX_BACKLOG = 4 << 20
# The kernel's send buffer per viewer, fixed (Linux would grow it to 4 MB): a viewer that
# falls behind gets the newest pose within a few seconds' worth of frames, not minutes of
# stale ones the kernel queued, and frames are skipped here instead.
SEND_BUFFER_BYTES = 64 << 10
_DEVICE_NAME_BYTES = 20


class _Peer:
    def __init__(self, sock: socket.socket, address):
        self.sock = sock
        self.address = address
        self.inbox = bytearray()
        # Unsent messages as views, not one growing buffer: the structures' meshes (tens
        # of MB for a real set) are sent from the bytes packed once, never copied while
        # this thread holds the GIL the tick loop needs.
        self.outbox: collections.deque[memoryview] = collections.deque()
        self.pending = 0
        self.backlog_limit = MAX_BACKLOG


class SlicerLink:
    """Stream the tool and fixture state to 3D Slicer; take registrations from it.

    Parameters
    ----------
    service : TickService
        Read for its latest tick (:attr:`TickService.snapshot`); asked to replace the
        registration.
    meshes : dict, optional
        Mesh (``ctfix.mesh.Mesh``, mesh frame, LPS mm) by structure name, sent as POLYDATA.
    host : str
        Interface to listen on (``127.0.0.1`` unless told otherwise).
    port : int
        TCP port (0: any free port; :attr:`address` is the one bound).
    rate_hz : float
        Stream rate of ``ToolTipToMesh`` and ``FixtureStatus``.

    Raises
    ------
    OSError
        The port cannot be bound.
    """

    def __init__(
        self,
        service: TickService,
        meshes: dict | None = None,
        host: str = "127.0.0.1",
        port: int = DEFAULT_IGTL_PORT,
        rate_hz: float = 30.0,
    ):
        if not rate_hz > 0:
            raise ValueError(f"rate must be positive, not {rate_hz}")
        self.service = service
        self.period_s = 1.0 / rate_hz
        self._listener = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listener.bind((host, port))
            self._listener.listen(4)
        except OSError:
            self._listener.close()
            raise
        self._listener.setblocking(False)
        self.address = self._listener.getsockname()[:2]
        # Packed once: a large mesh takes a while to pack, and every viewer gets the same bytes.
        self._meshes = b"".join(_polydata(name, mesh) for name, mesh in (meshes or {}).items())
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listener, selectors.EVENT_READ, None)
        self._peers: list[_Peer] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ctfix-igtl", daemon=True)
        self.frames_sent = 0
        self.frames_skipped = 0
        self.connections = 0

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread (within one stream period) and close every socket."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        for peer in list(self._peers):
            self._drop(peer, None)
        self._selector.close()
        self._listener.close()

    # -- the thread --------------------------------------------------------------------------
    def _run(self) -> None:
        next_s = time.monotonic()
        while not self._stop.is_set():
            try:
                events = self._selector.select(max(0.0, next_s - time.monotonic()))
            except OSError as exc:  # e.g. a socket closed under the selector at shutdown
                logger.debug("select: %s", exc)
                continue
            try:
                for key, mask in events:
                    if key.data is None:
                        self._accept()
                    else:
                        self._service(key.data, mask)
                now = time.monotonic()
                if now >= next_s:
                    self._stream()
                    # A late frame is not made up with a burst: the next one is a period away.
                    next_s = max(next_s + self.period_s, now + 0.5 * self.period_s)
            except Exception:  # a bug here must not end the live view; the tick loop never sees it
                logger.exception("OpenIGTLink link")
                next_s = time.monotonic() + self.period_s

    def _accept(self) -> None:
        try:
            sock, address = self._listener.accept()
        except (BlockingIOError, OSError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
        peer = _Peer(sock, address)
        peer.backlog_limit = MAX_BACKLOG + len(self._meshes)
        self._peers.append(peer)
        self._selector.register(sock, selectors.EVENT_READ, peer)
        self.connections += 1
        logger.info("viewer connected from %s:%s", *address[:2])
        self._send(peer, self._registration_message(), self._meshes)

    def _service(self, peer: _Peer, mask: int) -> None:
        if mask & selectors.EVENT_READ:
            try:
                data = peer.sock.recv(65536)
            except BlockingIOError:
                data = None
            except OSError as exc:
                self._drop(peer, str(exc))
                return
            if data == b"":
                self._drop(peer, "closed the connection")
                return
            if data:
                peer.inbox += data
                if not self._read_messages(peer):
                    return
        if mask & selectors.EVENT_WRITE and peer in self._peers:
            self._flush(peer)

    def _read_messages(self, peer: _Peer) -> bool:
        """Handle every complete message in the peer's inbox; False when it was dropped."""
        size = MessageBase.IGTL_HEADER_SIZE
        while len(peer.inbox) >= size:
            try:
                version, kind, device, _, _, body_size, crc = _HEADER.unpack_from(peer.inbox)
                kind = kind.rstrip(b"\0 ").decode("ascii")
                device = device.rstrip(b"\0 ").decode("utf-8")
            except (struct.error, UnicodeDecodeError):
                self._drop(peer, "sent a malformed OpenIGTLink header")
                return False
            if body_size > MAX_INCOMING_BODY:
                self._drop(peer, f"sent a {body_size}-byte {kind} message (more than {MAX_INCOMING_BODY})")
                return False
            if len(peer.inbox) < size + body_size:
                return True
            header = bytes(peer.inbox[:size])
            body = bytes(peer.inbox[size : size + body_size])
            del peer.inbox[: size + body_size]
            if CRC64(body) != crc:
                logger.warning("%s %s from %s: CRC mismatch, ignored", kind, device, peer.address[0])
                continue
            if kind == "TRANSFORM" and device == MESH_TO_ROBOT:
                self._take_registration(peer, header, body)
            else:
                logger.debug("%s %s from %s ignored", kind, device, peer.address[0])
        return True

    def _take_registration(self, peer: _Peer, header: bytes, body: bytes) -> None:
        message = pyigtl.TransformMessage()
        try:
            message.unpack(MessageBase.parse_header(header), body)
            T_robot_from_mesh_ras = np.asarray(message.matrix, float)
        except (struct.error, ValueError, UnicodeDecodeError) as exc:
            self._send(peer, _string(REGISTRATION_STATUS, f"registration refused: unreadable transform ({exc})"))
            return
        T_robot_from_mesh = T_robot_from_mesh_ras @ RAS_FROM_LPS
        try:
            T_mesh_from_robot = np.linalg.inv(T_robot_from_mesh)
        except np.linalg.LinAlgError:
            T_mesh_from_robot = np.full((4, 4), np.nan)
        try:
            taken, text = self.service.replace_registration(T_mesh_from_robot)
        except Exception as exc:  # a failed rebuild must not end the link; the old fixtures stay
            logger.exception("registration from %s failed", peer.address[0])
            taken, text = False, f"registration refused: rebuilding the fixtures failed ({type(exc).__name__}: {exc})"
        self._send(peer, _string(REGISTRATION_STATUS, text))
        if taken:
            registration = self._registration_message()
            for other in list(self._peers):
                self._send(other, registration)

    def _stream(self) -> None:
        if not self._peers:
            return
        snap = self.service.snapshot
        frames = []
        if snap.q is not None:
            try:
                T_mesh_from_tool = snap.T_mesh_from_robot @ self.service.robot.pose(snap.q)
                frames.append(_transform(TOOL_TIP_TO_MESH, RAS_FROM_LPS @ T_mesh_from_tool))
            except ValueError:  # a pose outside the model's workspace: no tip to show
                pass
        frames.append(_string(FIXTURE_STATUS, json.dumps(self._status(snap))))
        data = b"".join(frames)
        for peer in list(self._peers):
            if peer.pending:
                self.frames_skipped += 1  # still sending the last one: the newest state wins
                continue
            self._send(peer, data)
            self.frames_sent += 1

    def _status(self, snap) -> dict:
        names = self.service.fixture_names
        counts = self.service.counts
        return {
            "robot": self.service.robot.name,
            "joints": self.service.n_joints,
            "registration_uncertainty": self.service.registration_uncertainty,
            "seq": snap.seq,
            "status": snap.status.name.lower(),
            "mode": snap.mode,
            "nearest": names[snap.nearest] if snap.nearest >= 0 else None,
            "clearance_mm": snap.clearance_mm if math.isfinite(snap.clearance_mm) else None,
            "engaged": [names[i] for i in snap.engaged],
            "reason": snap.reason,
            "age_ms": round(1e3 * (self.service.clock() - snap.time_s), 1) if snap.q is not None else None,
            "ticks_since_reset": snap.ticks_since_reset,
            "ticks": counts.ticks,
            "bad_requests": counts.bad_requests,
            "gaps": counts.gaps,
            "dt_changes": counts.dt_changes,
            "deadline_misses": counts.deadline_misses,
            "fail_safe_stops": counts.fail_safe_stops,
            "registrations_taken": counts.registrations_taken,
            "registrations_refused": counts.registrations_refused,
            "viewers": len(self._peers),
            "frames_skipped": self.frames_skipped,
        }

    def _registration_message(self) -> bytes:
        T_robot_from_mesh = np.linalg.inv(self.service.snapshot.T_mesh_from_robot)
        return _transform(MESH_TO_ROBOT, T_robot_from_mesh @ RAS_FROM_LPS)

    # -- sending -----------------------------------------------------------------------------
    def _send(self, peer: _Peer, *messages: bytes) -> None:
        if peer not in self._peers:
            return
        for data in messages:
            if data:
                peer.outbox.append(memoryview(data))
                peer.pending += len(data)
        if peer.pending > peer.backlog_limit:
            self._drop(peer, f"is {peer.pending} bytes behind")
            return
        self._flush(peer)

    def _flush(self, peer: _Peer) -> None:
        while peer.outbox:
            head = peer.outbox[0]
            try:
                sent = peer.sock.send(head)
            except BlockingIOError:
                break
            except OSError as exc:
                self._drop(peer, str(exc))
                return
            peer.pending -= sent
            if sent < len(head):
                peer.outbox[0] = head[sent:]
                break
            peer.outbox.popleft()
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if peer.outbox else 0)
        self._selector.modify(peer.sock, events, peer)

    def _drop(self, peer: _Peer, why: str | None) -> None:
        if peer not in self._peers:
            return
        self._peers.remove(peer)
        if why:
            logger.info("viewer %s:%s %s; disconnected", peer.address[0], peer.address[1], why)
        try:
            self._selector.unregister(peer.sock)
        except (KeyError, ValueError):
            pass
        peer.sock.close()


def _device_name(name: str) -> str:
    # The header holds 20 bytes; pyigtl would cut a longer name silently.
    encoded = name.encode("utf-8")
    if len(encoded) > _DEVICE_NAME_BYTES:
        logger.warning("device name %r cut to %d bytes", name, _DEVICE_NAME_BYTES)
        name = encoded[:_DEVICE_NAME_BYTES].decode("utf-8", "ignore")
    return name


def _transform(name: str, T: np.ndarray) -> bytes:
    return pyigtl.TransformMessage(T, device_name=name).pack()


def _string(name: str, text: str) -> bytes:
    return pyigtl.StringMessage(text, device_name=name).pack()


def _polydata(name: str, mesh) -> bytes:
    """POLYDATA with the mesh's triangles, points in RAS (pyigtl packs numpy arrays;
    VTK is only needed to pack a vtkPolyData, which this does not use)."""
    points = (np.asarray(mesh.vertices, float) @ RAS_FROM_LPS[:3, :3]).astype(np.float32)
    faces = np.asarray(mesh.faces, np.uint32)
    cells = np.column_stack([np.full(len(faces), 3, np.uint32), faces]).ravel()
    return pyigtl.PolyDataMessage(points=points, polygons=cells, device_name=_device_name(name)).pack()
