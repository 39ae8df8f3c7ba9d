"""Opening a python-can bus for a host, one way for every family that speaks CAN (our firmware's
`can:` link, the ODrive family): a bad interface is a DeviceUriError, a bus that cannot be opened a
LinkError naming it.

socketcand first: python-can's client retries a refused connection in a busy loop for 10 s, logging
a warning on each try (56,000 lines in 10 s). The server is asked once here, within a timeout,
and a refusal is one error at once.
"""

from __future__ import annotations

import logging
import socket
from typing import Any

import can

from hal.errors import DeviceUriError, LinkError

__all__ = ["SOCKETCAND_CONNECT_TIMEOUT_S", "open_can_bus"]

SOCKETCAND_CONNECT_TIMEOUT_S = 3.0


def _reach_socketcand(name: str, host: Any, port: Any) -> None:
    try:
        with socket.create_connection((str(host), int(port)), timeout=SOCKETCAND_CONNECT_TIMEOUT_S):
            pass  # the server takes one client at a time: this one goes at once, python-can's follows
    except (OSError, ValueError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc) or type(exc).__name__
        raise LinkError(
            f"{name}: cannot reach the socketcand server at {host}:{port} ({why}); is it running?"
        ) from exc


def open_can_bus(options: dict[str, Any], name: str) -> can.BusABC:
    """`can.Bus(**options)`, with its failures said in one line naming `name` (the device URI)."""
    if options.get("interface") == "socketcand":
        # python-can's client warns each time a TCP read ends inside a frame, which is normal
        logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)  # its module logger
        _reach_socketcand(name, options.get("host", "localhost"), options.get("port", 29536))
    try:
        return can.Bus(**options)
    except can.exceptions.CanInterfaceNotImplementedError as exc:  # a CanError: check it first
        raise DeviceUriError(f"{name}: {exc}") from exc
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
        raise LinkError(f"{name}: cannot open the CAN bus: {exc}") from exc
