"""Opening a python-can bus for a host, one way for every family that speaks CAN (our firmware's
`can:` link, the ODrive family): a bad interface is a DeviceUriError, a bus that cannot be opened a
LinkError naming it.

socketcand first: python-can's client retries a refused connection in a busy loop for 10 s, logging
a warning on each try (56,000 lines in 10 s). The server is asked once here, within a timeout,
and a refusal is one error at once. And its `tcp_tune` (TCP_NODELAY and TCP_QUICKACK) is on unless
the URI says otherwise: without it Nagle's algorithm holds every frame written while an earlier one
is unacknowledged, so of the frames a host sends in one period only the first leaves at once (the
ODrive family's second axis took its goals 1-6 ms after the first, and the phase measured between
two sliders driven 180° apart read 172.6-179.5° through the emulator).

`FrameLog` is the raw traffic written to a python-can log file (`.blf`, `.asc`, `.log`, …) from
any number of threads.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import warnings
from pathlib import Path
from typing import Any

import can

from hal.errors import DeviceUriError, LinkError

__all__ = ["SOCKETCAND_CONNECT_TIMEOUT_S", "FrameLog", "open_can_bus"]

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
        if os.name != "nt":  # (python-can refuses it there)
            options = {"tcp_tune": True, **options}  # see the module's docstring
    try:
        return can.Bus(**options)
    except can.exceptions.CanInterfaceNotImplementedError as exc:  # a CanError: check it first
        raise DeviceUriError(f"{name}: {exc}") from exc
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
        raise LinkError(f"{name}: cannot open the CAN bus: {exc}") from exc


class FrameLog:
    """Frames written to a python-can log file, safely from several threads (a link's reader and its
    senders): python-can's writers are not thread-safe, and two threads appending to a BLF writer's
    buffer at once interleave the objects' headers and lose frames at a flush, leaving a file its
    reader stops in ("Could not find next object"). Frames offered after `stop` are dropped (a reader
    thread still finishing a receive as its link closes). A log that cannot be written (a full disk,
    a frame the format cannot hold) is closed with a warning and the link goes on: the log is a
    record of the run, and the run's own safety must not hang on it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._writer = can.Logger(str(path))
        self._lock = threading.Lock()
        self._stopped = False

    def __call__(self, msg: can.Message) -> None:
        with self._lock:
            if self._stopped:
                return
            try:
                self._writer(msg)
            except Exception as exc:  # python-can's writers raise struct's, OSError, their own
                self._stopped = True
                warnings.warn(
                    f"{self.path}: the CAN log stopped here ({type(exc).__name__}: {exc}); "
                    "the frames before it are kept",
                    RuntimeWarning,
                    stacklevel=2,
                )
                self._close_quietly()

    def _close_quietly(self) -> None:
        try:
            self._writer.stop()
        except Exception:
            pass  # the warning has said the log is cut short

    def stop(self) -> None:
        """Write out what is buffered and close the file (idempotent)."""
        with self._lock:
            if not self._stopped:
                self._stopped = True
                self._writer.stop()
