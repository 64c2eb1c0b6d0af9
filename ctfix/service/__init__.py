"""``ctfix serve``: the fixture controller as a service for a real robot, with a live view in 3D Slicer.

- :mod:`~ctfix.service.protocol`: the fixed binary request and reply layout;
- :mod:`~ctfix.service.config`: :class:`ServeConfig`, the command's typed options;
- :mod:`~ctfix.service.source`: the controller built from what ``ctfix serve`` guards;
- :mod:`~ctfix.service.server`: the tick policy (:class:`TickService`) and the ZeroMQ
  REP endpoint (:class:`RobotEndpoint`);
- :mod:`~ctfix.service.client`: :class:`Client`, the Python side of the endpoint;
- :mod:`~ctfix.service.igtl`: :class:`SlicerLink`, the OpenIGTLink stream to 3D Slicer.

Names are imported on first use, so a robot-side ``from ctfix.service import Client``
loads neither the controller nor OpenIGTLink.
"""

from __future__ import annotations

import importlib

_HOMES = {
    "Client": "client",
    "Reply": "protocol",
    "Request": "protocol",
    "Status": "protocol",
    "BadRequest": "protocol",
    "encode_request": "protocol",
    "decode_request": "protocol",
    "encode_reply": "protocol",
    "decode_reply": "protocol",
    "controller_from_source": "source",
    "load_registration": "source",
    "TickService": "server",
    "LatestTick": "server",
    "ServeConfig": "config",
    "RobotEndpoint": "server",
    "SlicerLink": "igtl",
}

__all__ = sorted(_HOMES)


def __getattr__(name: str):
    if name not in _HOMES:
        raise AttributeError(f"module 'ctfix.service' has no attribute {name!r}")
    return getattr(importlib.import_module(f"ctfix.service.{_HOMES[name]}"), name)
