"""The robot endpoint's wire format: one fixed little-endian binary layout per message.

A request (108 bytes) carries one control tick's inputs, a reply (76 bytes) its command.
Both are packed with :mod:`struct` in the layout below; nothing in a message is ever
executed or unpickled, and a message of any other size is refused before it is read.

Request (``REQUEST``, 108 bytes)::

    offset  type        field
    0       char[4]     magic  b"CTFX"
    4       uint16      version (1)
    6       uint16      kind (1 = tick)
    8       uint32      sequence number (echoed in the reply)
    12      float64     dt, s
    20      float64[5]  q: joint positions (mm for q1..q3, rad for roll and tilt)
    60      float64[6]  wrench: force (N) then torque (N mm), robot base frame

Reply (``REPLY``, 76 bytes)::

    0       char[4]     magic  b"CTFX"
    4       uint16      version (1)
    6       uint16      status (:class:`Status`)
    8       uint32      the request's sequence number (0 when it could not be read)
    12      float64[5]  dq: joint increment to command (zeros unless status < 3)
    52      float64     clearance_mm: smallest clearance over the fixtures (+inf: none near)
    60      int32       nearest_fixture: index in the fixture set (-1: none near)
    64      int32       active_rows: constraint rows solved
    68      float64     solve_us: the controller's compute time for this tick, us

docs/service.md gives the same layout as C structs.
"""

from __future__ import annotations

import math
import struct
from enum import IntEnum
from typing import NamedTuple

import numpy as np

DEFAULT_ROBOT_ADDRESS = "tcp://127.0.0.1:5555"  # loopback: other hosts only when told
DEFAULT_IGTL_PORT = 18944  # OpenIGTLink's customary port, Slicer's OpenIGTLinkIF default
MAGIC = b"CTFX"
VERSION = 1
KIND_TICK = 1
N_JOINTS = 5

REQUEST = struct.Struct("<4sHHId5d6d")
REPLY = struct.Struct("<4sHHI5ddiid")
REQUEST_SIZE = REQUEST.size
REPLY_SIZE = REPLY.size
assert REQUEST_SIZE == 108 and REPLY_SIZE == 76  # the documented sizes; a C struct must match

# The pieces the server packs and unpacks in place: both headers (enough of a request's
# to echo its sequence number once the layout is known to be ours), a request's numbers
# (dt, q, wrench, from offset 12) and a reply's fields after dq (from offset 52).
HEADER = struct.Struct("<4sHHI")
REQUEST_VALUES = struct.Struct("<12d")
VALUES_OFFSET = HEADER.size
REPLY_TAIL = struct.Struct("<diid")
TAIL_OFFSET = VALUES_OFFSET + 8 * N_JOINTS
assert HEADER.size + REQUEST_VALUES.size == REQUEST_SIZE and TAIL_OFFSET + REPLY_TAIL.size == REPLY_SIZE


class Status(IntEnum):
    """Reply status: what the controller did with the request."""

    FREE = 0
    ENGAGED = 1
    RECOVERING = 2
    FAIL_SAFE = 3
    BAD_REQUEST = 4


class Request(NamedTuple):
    """A decoded tick request (robot base frame; mm, rad, s, N, N mm)."""

    seq: int
    dt_s: float
    q: np.ndarray
    wrench: np.ndarray


class Reply(NamedTuple):
    """A decoded reply; ``dq`` is (5,) mm and rad, ``clearance_mm`` is ``inf`` when no
    fixture is near and ``nan`` on a bad request."""

    status: Status
    seq: int
    dq: np.ndarray
    clearance_mm: float
    nearest_fixture: int
    active_rows: int
    solve_us: float
    version: int = VERSION


class BadRequest(ValueError):
    """A request that cannot be served; ``seq`` is its sequence number, or 0 when the
    message is not known to be a version-1 ctfix request."""

    def __init__(self, reason: str, seq: int = 0):
        super().__init__(reason)
        self.reason = reason
        self.seq = seq


def encode_request(seq: int, dt_s: float, q, wrench, version: int = VERSION, kind: int = KIND_TICK) -> bytes:
    """Pack a tick request.

    Parameters
    ----------
    seq : int
        Sequence number (uint32), echoed in the reply.
    dt_s : float
        Tick period, s.
    q : array_like
        (5,) joint positions, mm and rad.
    wrench : array_like
        (6,) handle force N then torque N mm, robot base frame.
    version, kind : int
        Header fields; other values than the defaults only make sense in tests.
    """
    q = np.asarray(q, float).reshape(N_JOINTS)
    w = np.asarray(wrench, float).reshape(6)
    return REQUEST.pack(MAGIC, version, kind, seq, dt_s, *q, *w)


def decode_request(data: bytes) -> Request:
    """Unpack a tick request, checking its size, header and that every number is finite.

    Raises
    ------
    BadRequest
        With ``seq`` 0 when size, magic or version are wrong (the layout is then
        unknown), with the request's ``seq`` otherwise.
    """
    if len(data) != REQUEST_SIZE:
        raise BadRequest(f"request is {len(data)} bytes, not {REQUEST_SIZE}")
    magic, version, kind, seq = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise BadRequest(f"magic {magic!r} is not {MAGIC!r}")
    if version != VERSION:
        raise BadRequest(f"version {version} is not {VERSION}")
    if kind != KIND_TICK:
        raise BadRequest(f"kind {kind} is not {KIND_TICK} (tick)", seq)
    values = REQUEST.unpack(data)[4:]
    if not all(map(math.isfinite, values)):
        raise BadRequest("dt, q or wrench is not finite", seq)
    return Request(seq, values[0], np.array(values[1 : 1 + N_JOINTS]), np.array(values[1 + N_JOINTS :]))


def encode_reply(
    status: int,
    seq: int,
    dq,
    clearance_mm: float = math.inf,
    nearest_fixture: int = -1,
    active_rows: int = 0,
    solve_us: float = 0.0,
) -> bytes:
    """Pack a reply (see the module notes for the fields)."""
    dq = np.asarray(dq, float).reshape(N_JOINTS)
    return REPLY.pack(MAGIC, VERSION, int(status), seq, *dq, clearance_mm, nearest_fixture, active_rows, solve_us)


def bad_request_reply(seq: int = 0) -> bytes:
    """The reply to a refused request: status 4, ``dq = 0``, clearance ``nan``."""
    return encode_reply(Status.BAD_REQUEST, seq, np.zeros(N_JOINTS), math.nan)


def message_buffer(size: int) -> np.ndarray:
    """A zeroed ``size``-byte message buffer (uint8) whose float64 fields are aligned.

    Both messages put their float64 fields at offsets 12 + 8k; this buffer starts 4 bytes
    past an 8-byte boundary, so ``buffer[12:12 + 8 * n].view(numpy.float64)`` is an
    aligned, contiguous float64 array: the type a compiled kernel is specialised for, and
    the same for every buffer. ZeroMQ receives into it and sends from it
    (:meth:`zmq.Socket.recv_into`, :meth:`zmq.Socket.send`).
    """
    block = np.zeros(size + 8, np.uint8)
    start = -(block.ctypes.data + VALUES_OFFSET) % 8
    return block[start : start + size]


def decode_reply(data: bytes) -> Reply:
    """Unpack a reply.

    Raises
    ------
    ValueError
        Wrong size, magic, version or an unknown status.
    """
    if len(data) != REPLY_SIZE:
        raise ValueError(f"reply is {len(data)} bytes, not {REPLY_SIZE}")
    magic, version, status, seq, *rest = REPLY.unpack(data)
    if magic != MAGIC or version != VERSION:
        raise ValueError(f"reply header {magic!r} version {version} is not {MAGIC!r} version {VERSION}")
    dq = np.array(rest[:N_JOINTS])
    clearance, nearest, rows, solve_us = rest[N_JOINTS:]
    return Reply(Status(status), seq, dq, clearance, nearest, rows, solve_us, version)
