"""The robot endpoint's wire format: one fixed little-endian binary layout per message.

A request carries one control tick's inputs, a reply its command. Both are packed with
:mod:`struct` in the layouts below; nothing in a message is ever executed or unpickled,
and a message of any other size than its layout's is refused before it is read.

Version 2 carries any robot's N joints (the header says how many follow); version 1 is
the original layout for 5 joints (the Mark I's), still served to a 5-joint robot.

Version 2 request (:func:`request_size`: 76 + 8 N bytes)::

    offset  type        field
    0       char[4]     magic  b"CTFX"
    4       uint16      version (2)
    6       uint16      kind (1 = tick)
    8       uint32      sequence number (echoed in the reply)
    12      uint32      n_joints: N, the joint count of the served robot
    16      uint32      reserved, 0
    20      float64     dt, s
    28      float64[N]  q: joint positions (mm for prismatic joints, rad for revolute ones)
    28+8N   float64[6]  wrench: force (N) then torque (N mm), robot base frame

Version 2 reply (:func:`reply_size`: 44 + 8 N bytes)::

    0       char[4]     magic  b"CTFX"
    4       uint16      version (2)
    6       uint16      status (:class:`Status`)
    8       uint32      the request's sequence number (0 when it could not be read)
    12      uint32      n_joints: N of the served robot
    16      uint32      reserved, 0
    20      float64[N]  dq: joint increment to command (zeros unless status < 3)
    20+8N   float64     clearance_mm, then int32 nearest_fixture, int32 active_rows,
                        float64 solve_us, as in version 1

Version 1 request (``REQUEST``, 108 bytes)::

    offset  type        field
    0       char[4]     magic  b"CTFX"
    4       uint16      version (1)
    6       uint16      kind (1 = tick)
    8       uint32      sequence number (echoed in the reply)
    12      float64     dt, s
    20      float64[5]  q: joint positions (mm for q1..q3, rad for roll and tilt)
    60      float64[6]  wrench: force (N) then torque (N mm), robot base frame

Version 1 reply (``REPLY``, 76 bytes)::

    0       char[4]     magic  b"CTFX"
    4       uint16      version (1)
    6       uint16      status (:class:`Status`)
    8       uint32      the request's sequence number (0 when it could not be read)
    12      float64[5]  dq: joint increment to command (zeros unless status < 3)
    52      float64     clearance_mm: smallest clearance over the fixtures (+inf: none near)
    60      int32       nearest_fixture: index in the fixture set (-1: none near)
    64      int32       active_rows: constraint rows solved
    68      float64     solve_us: the controller's compute time for this tick, us

docs/service.md gives the same layouts as C structs.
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
VERSION = 2  # the current layout: any joint count
VERSION_1 = 1  # the original layout: 5 joints
VERSIONS = (VERSION_1, VERSION)
KIND_TICK = 1
N_JOINTS = 5  # version 1's joint count
MAX_JOINTS = 64  # beyond this a header's joint count is garbage, not a robot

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
# Version 2's header: version 1's, then the joint count and a reserved word, so that its
# float64 fields start at 20 = 12 + 8: aligned in the same buffer as version 1's.
HEADER_2 = struct.Struct("<4sHHIII")
VALUES_OFFSET_2 = HEADER_2.size
assert (VALUES_OFFSET_2 - VALUES_OFFSET) % 8 == 0


def request_size(n_joints: int, version: int = VERSION) -> int:
    """Bytes of a tick request for ``n_joints`` in ``version``'s layout."""
    return REQUEST_SIZE if version == VERSION_1 else VALUES_OFFSET_2 + 8 * (1 + n_joints + 6)


def reply_size(n_joints: int, version: int = VERSION) -> int:
    """Bytes of a reply for ``n_joints`` in ``version``'s layout."""
    return REPLY_SIZE if version == VERSION_1 else VALUES_OFFSET_2 + 8 * n_joints + REPLY_TAIL.size


def reply_tail_offset(n_joints: int, version: int = VERSION) -> int:
    """Where a reply's fields after ``dq`` start."""
    return TAIL_OFFSET if version == VERSION_1 else VALUES_OFFSET_2 + 8 * n_joints


def values_offset(version: int) -> int:
    """Where a message's float64 fields (a request's dt, a reply's dq) start."""
    return VALUES_OFFSET if version == VERSION_1 else VALUES_OFFSET_2


def default_version(n_joints: int) -> int:
    """The layout a message for ``n_joints`` is written in when none is asked for: version
    1 for 5 joints (what every version-1 peer reads), version 2 otherwise."""
    return VERSION_1 if n_joints == N_JOINTS else VERSION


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
    """A decoded reply; ``dq`` is (N,) mm and rad, ``clearance_mm`` is ``inf`` when no
    fixture is near and ``nan`` on a bad request."""

    status: Status
    seq: int
    dq: np.ndarray
    clearance_mm: float
    nearest_fixture: int
    active_rows: int
    solve_us: float
    version: int = VERSION_1


class BadRequest(ValueError):
    """A request that cannot be served; ``seq`` is its sequence number, or 0 when the
    message is not known to be a ctfix request of a known version."""

    def __init__(self, reason: str, seq: int = 0):
        super().__init__(reason)
        self.reason = reason
        self.seq = seq


def encode_request(
    seq: int, dt_s: float, q, wrench, version: int | None = None, kind: int = KIND_TICK, n_joints: int | None = None
) -> bytes:
    """Pack a tick request.

    Parameters
    ----------
    seq : int
        Sequence number (uint32), echoed in the reply.
    dt_s : float
        Tick period, s.
    q : array_like
        (N,) joint positions, mm and rad (5 in version 1).
    wrench : array_like
        (6,) handle force N then torque N mm, robot base frame.
    version : int, optional
        1 or 2 (default: :func:`default_version` of N). Any other value is packed in
        version 1's layout (for tests).
    kind, n_joints : int
        Header fields; other values than the defaults (1, N) only make sense in tests.
    """
    q = np.asarray(q, float).ravel()
    w = np.asarray(wrench, float).reshape(6)
    version = default_version(len(q)) if version is None else version
    if version != VERSION:
        return REQUEST.pack(MAGIC, version, kind, seq, dt_s, *q.reshape(N_JOINTS), *w)
    n = len(q) if n_joints is None else n_joints
    return HEADER_2.pack(MAGIC, version, kind, seq, n, 0) + struct.pack(f"<{1 + len(q) + 6}d", dt_s, *q, *w)


def decode_request(data: bytes) -> Request:
    """Unpack a tick request, checking its size, header and that every number is finite.

    Raises
    ------
    BadRequest
        With ``seq`` 0 when size, magic, version or joint count are wrong (the layout is
        then unknown), with the request's ``seq`` otherwise.
    """
    if len(data) < HEADER.size:
        raise BadRequest(f"request is {len(data)} bytes, shorter than a header ({HEADER.size})")
    magic, version, kind, seq = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise BadRequest(f"magic {magic!r} is not {MAGIC!r}")
    if version not in VERSIONS:
        raise BadRequest(f"version {version} is not {' or '.join(map(str, VERSIONS))}")
    n = N_JOINTS
    if version == VERSION:
        if len(data) < HEADER_2.size:
            raise BadRequest(f"version-2 request is {len(data)} bytes, shorter than its header ({HEADER_2.size})")
        n, reserved = HEADER_2.unpack_from(data)[4:]
        if not 1 <= n <= MAX_JOINTS or reserved:
            raise BadRequest(f"header says {n} joints (reserved {reserved}): not 1..{MAX_JOINTS} and 0")
    size = request_size(n, version)
    if len(data) != size:
        raise BadRequest(f"version-{version} request for {n} joints is {len(data)} bytes, not {size}")
    if kind != KIND_TICK:
        raise BadRequest(f"kind {kind} is not {KIND_TICK} (tick)", seq)
    values = struct.unpack_from(f"<{1 + n + 6}d", data, values_offset(version))
    if not all(map(math.isfinite, values)):
        raise BadRequest("dt, q or wrench is not finite", seq)
    return Request(seq, values[0], np.array(values[1 : 1 + n]), np.array(values[1 + n :]))


def encode_reply(
    status: int,
    seq: int,
    dq,
    clearance_mm: float = math.inf,
    nearest_fixture: int = -1,
    active_rows: int = 0,
    solve_us: float = 0.0,
    version: int | None = None,
) -> bytes:
    """Pack a reply (see the module notes for the fields); ``version`` as :func:`encode_request`'s."""
    dq = np.asarray(dq, float).ravel()
    version = default_version(len(dq)) if version is None else version
    tail = REPLY_TAIL.pack(clearance_mm, nearest_fixture, active_rows, solve_us)
    if version == VERSION_1:
        return HEADER.pack(MAGIC, version, int(status), seq) + struct.pack("<5d", *dq.reshape(N_JOINTS)) + tail
    return HEADER_2.pack(MAGIC, version, int(status), seq, len(dq), 0) + struct.pack(f"<{len(dq)}d", *dq) + tail


def message_buffer(size: int) -> np.ndarray:
    """A zeroed ``size``-byte message buffer (uint8) whose float64 fields are aligned.

    Every message puts its float64 fields at offsets 12 + 8k (version 2: from 20); this buffer starts 4 bytes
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
    if len(data) < HEADER_2.size:
        raise ValueError(f"reply is {len(data)} bytes, shorter than a header")
    magic, version, status, seq = HEADER.unpack_from(data)
    if magic != MAGIC or version not in VERSIONS:
        raise ValueError(f"reply header {magic!r} version {version} is not {MAGIC!r} version 1 or 2")
    n = N_JOINTS if version == VERSION_1 else HEADER_2.unpack_from(data)[4]
    if len(data) != reply_size(n, version):
        raise ValueError(f"version-{version} reply is {len(data)} bytes, not {reply_size(n, version)}")
    dq = np.array(struct.unpack_from(f"<{n}d", data, values_offset(version)))
    clearance, nearest, rows, solve_us = REPLY_TAIL.unpack_from(data, reply_tail_offset(n, version))
    return Reply(Status(status), seq, dq, clearance, nearest, rows, solve_us, version)
