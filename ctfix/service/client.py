"""The Python side of the robot endpoint: send a tick, get the safe ``dq`` back."""

from __future__ import annotations

import zmq

from ctfix.service.protocol import DEFAULT_ROBOT_ADDRESS, Reply, decode_reply, encode_request


class Client:
    """A ZeroMQ REQ client of ``ctfix serve``.

    Parameters
    ----------
    address : str
        The server's address, e.g. ``tcp://127.0.0.1:5555``.
    timeout_s : float
        How long :meth:`tick` waits for a reply. A REQ socket whose request went
        unanswered cannot send again, so after a timeout the socket is recreated
        (the late reply, if any, is dropped with the old socket).
    context : zmq.Context, optional
        Defaults to the process's shared context.

    Examples
    --------
    >>> with Client("tcp://127.0.0.1:5555") as client:  # doctest: +SKIP
    ...     reply = client.tick(1, 0.001, q, wrench)
    ...     q = q + reply.dq
    """

    def __init__(
        self, address: str = DEFAULT_ROBOT_ADDRESS, timeout_s: float = 0.1, context: zmq.Context | None = None
    ):
        self.address = address
        self.timeout_s = timeout_s
        self._context = context or zmq.Context.instance()
        self._socket: zmq.Socket | None = None
        self.timeouts = 0
        self.connect()

    def connect(self) -> None:
        """(Re)create the REQ socket and connect it (ZeroMQ connects in the background)."""
        if self._socket is not None:
            self._socket.close(linger=0)
        self._socket = self._context.socket(zmq.REQ)
        self._socket.linger = 0
        self._socket.connect(self.address)

    def tick(self, seq: int, dt_s: float, q, wrench) -> Reply:
        """One control tick.

        Parameters
        ----------
        seq : int
            Sequence number (uint32), echoed in the reply.
        dt_s : float
            Tick period, s.
        q : array_like
            (5,) measured joint positions, mm and rad.
        wrench : array_like
            (6,) handle force N then torque N mm, robot base frame.

        Returns
        -------
        Reply
            ``dq`` to command (zeros unless ``status`` < 3).

        Raises
        ------
        TimeoutError
            No reply within ``timeout_s`` (the socket is recreated).
        ValueError
            The reply is malformed or answers another sequence number.
        """
        reply = self.request(encode_request(seq, dt_s, q, wrench))
        if reply.seq != seq:
            raise ValueError(f"reply is for seq {reply.seq}, not {seq}")
        return reply

    def request(self, message: bytes) -> Reply:
        """Send any message (e.g. a malformed one, in tests) and decode the reply."""
        self._socket.send(message)
        if not self._socket.poll(int(round(self.timeout_s * 1000))):
            self.timeouts += 1
            self.connect()
            raise TimeoutError(f"no reply from {self.address} within {self.timeout_s:g} s")
        return decode_reply(self._socket.recv())

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close(linger=0)
            self._socket = None

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
