"""Links: protocol messages over a serial port or a CAN bus, with a reader thread that never blocks
the caller.

`Link` carries the shared work (the reader thread, the inbox, counters, closing); a backend fills in
`_read` (block briefly for incoming messages) and `_write` (send one message). Foreign exceptions are
translated into `LinkError` here, at the boundary.
"""

from __future__ import annotations

import os
import queue
import select
import socket
import threading
import time
import warnings
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

import can
import serial

from firmware_protocol import (
    Direction,
    Message,
    RemoteProtocolError,
    SerialDecoder,
    decode_can,
    encode_can,
    encode_frame,
)
from hal.can_bus import FrameLog, open_can_bus
from hal.errors import DeviceUriError, LinkError, LinkLost
from hal.firmware.can_frames import from_can_message, to_can_message
from hal.uri import DeviceUri

__all__ = ["CanLink", "Link", "SerialLink", "open_link", "usb_latency_timer_ms"]

USB_SERIAL_SYSFS = Path("/sys/bus/usb-serial/devices")
LATENCY_TIMER_OK_MS = 2  # above this, an adapter holds the device's answers noticeably long


def usb_latency_timer_ms(port: str, sysfs: Path | None = None) -> int | None:
    """The latency timer (ms) of the USB-serial adapter behind `port` (`/dev/ttyUSB0`, or a link to
    it such as `/dev/serial/by-id/…`), read from Linux's sysfs; None where there is none to read (not
    Linux, not a USB-serial adapter, a pty, a URL). FTDI-style adapters hold received bytes up to
    this long before sending them on: 16 ms by default."""
    if "://" in port:
        return None
    name = Path(os.path.realpath(port)).name
    try:
        return int(((sysfs or USB_SERIAL_SYSFS) / name / "latency_timer").read_text().strip())
    except (OSError, ValueError):
        return None


class Link(ABC):
    """A bidirectional message link; received messages wait in an inbox as (host time, message)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.inbox: queue.SimpleQueue[tuple[float, Message]] = queue.SimpleQueue()
        self.frames_sent = 0
        self.frames_received = 0
        self.frames_bad = 0
        self.latency_timer_ms: int | None = None  # a USB-serial adapter's, where one is read
        self.failure: LinkError | None = None
        self._closing = threading.Event()
        self._send_lock = threading.Lock()
        self._reader = threading.Thread(target=self._read_loop, name=f"link-reader {name}", daemon=True)

    def start(self) -> None:
        self._reader.start()

    def send(self, msg: Message) -> None:
        """Send one message; LinkError if the link has failed."""
        if self.failure is not None:
            raise self.failure
        with self._send_lock:
            try:
                self._write(msg)
            except LinkError as exc:
                self.failure = exc
                raise
        self.frames_sent += 1

    def recv(self, timeout: float | None = None) -> tuple[float, Message] | None:
        """The next received (host time, message), or None after `timeout` seconds."""
        try:
            return self.inbox.get(timeout=timeout)
        except queue.Empty:
            return None

    def discard_input(self) -> int:
        """Drop everything received so far: what a device sent while nobody listened is stale (an
        idle device's Status backlog). Only the inbox is drained: flushing the port under the reader
        thread (tcflush) makes pyserial take the emptied buffer for a disconnect."""
        dropped = 0
        while True:
            try:
                self.inbox.get_nowait()
            except queue.Empty:
                return dropped
            dropped += 1

    def _read_loop(self) -> None:
        while not self._closing.is_set():
            try:
                for msg in self._read():
                    self.frames_received += 1
                    self.inbox.put((time.monotonic(), msg))
            except LinkError as exc:
                if not self._closing.is_set():
                    self.failure = exc
                return

    @abstractmethod
    def _read(self) -> list[Message]:
        """Block for at most ~50 ms; the messages that arrived."""

    @abstractmethod
    def _write(self, msg: Message) -> None: ...

    @abstractmethod
    def _close_transport(self) -> None: ...

    def close(self) -> None:
        """Stop the reader and release the port or bus (idempotent)."""
        if self._closing.is_set():
            return
        self._closing.set()
        if self._reader.is_alive():
            self._reader.join(2.0)
        self._close_transport()

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SerialLink(Link):
    """Messages framed by the protocol's serial codec over anything pyserial opens by URL."""

    def __init__(self, port: serial.SerialBase, name: str | None = None) -> None:
        super().__init__(name or str(port.port))
        self.port = port
        self.decoder = SerialDecoder()
        # A lone delimiter: the device discards whatever partial frame it holds.
        self._write_bytes(b"\x00")

    @classmethod
    def open(cls, port: str, baudrate: int) -> SerialLink:
        try:
            # Non-blocking reads: the reader waits in select() and then takes whatever has arrived.
            ser = serial.serial_for_url(port, baudrate=baudrate, timeout=0, write_timeout=1.0)
        except (serial.SerialException, ValueError, OSError) as exc:
            raise LinkError(f"serial:{port}: {exc}") from exc
        sock = getattr(ser, "_socket", None)  # pyserial's socket:// handler keeps its socket here
        if sock is not None:
            # pyserial leaves Nagle's algorithm on: a small command then waits for the ACK of the
            # one before it (measured on the QEMU image, below in docs/firmware.md)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        link = cls(ser)
        link.latency_timer_ms = usb_latency_timer_ms(port)
        if link.latency_timer_ms is not None and link.latency_timer_ms > LATENCY_TIMER_OK_MS:
            name = Path(os.path.realpath(port)).name
            warnings.warn(
                f"serial:{port}: the USB-serial adapter holds what the device sends for up to "
                f"{link.latency_timer_ms} ms (its latency timer); acks and time syncs wait that long. "
                f"Lower it: echo 1 | sudo tee {USB_SERIAL_SYSFS / name / 'latency_timer'} "
                "(docs/hardware.md)",
                RuntimeWarning,
                stacklevel=2,
            )
        link.start()
        return link

    def _write_bytes(self, data: bytes) -> None:
        try:
            self.port.write(data)
        except (serial.SerialException, OSError) as exc:
            # the other end is gone (a pty's device closed it, an adapter unplugged): the link is lost
            raise LinkLost(f"serial:{self.port.port}: Link lost: a write failed ({exc})") from exc

    def _write(self, msg: Message) -> None:
        self._write_bytes(encode_frame(msg))

    def _wait_readable(self) -> None:
        try:
            fd = self.port.fileno()
        except (AttributeError, NotImplementedError, serial.SerialException, OSError):
            time.sleep(0.001)  # loop://, rfc2217://: no descriptor to wait on; poll
            return
        select.select([fd], [], [], 0.05)

    def _read(self) -> list[Message]:
        try:
            self._wait_readable()
            data = self.port.read(65536)
        except (serial.SerialException, OSError, TypeError, ValueError) as exc:
            # TypeError: pyserial's socket:// handler on a socket closed under it
            # said as a failed write is: the device end closed (a firmware that died, a cable out)
            raise LinkError(f"serial:{self.port.port}: Link lost: a read failed ({exc})") from exc
        if not data:
            return []
        self.decoder.feed(data)
        msgs = list(self.decoder.messages())
        self.frames_bad = self.decoder.frames_bad
        return msgs

    def _close_transport(self) -> None:
        try:
            self.port.close()
        except (serial.SerialException, OSError):
            pass


class CanLink(Link):
    """Messages as classic CAN frames to and from one device node on any python-can bus."""

    def __init__(self, bus: can.BusABC, node: int, *, log_path: Path | None = None, name: str = "") -> None:
        super().__init__(name or str(bus.channel_info))
        self.bus = bus
        self.node = node
        self._logger = FrameLog(log_path) if log_path else None

    @classmethod
    def open(cls, uri: DeviceUri, log_path: Path | None = None) -> CanLink:
        options: dict[str, Any] = dict(uri.options)
        if uri.interface:
            options.update(interface=uri.interface, channel=uri.channel)
        bus = open_can_bus(options, uri.text)
        link = cls(bus, uri.node, log_path=log_path, name=uri.text)
        link.start()
        return link

    def _write(self, msg: Message) -> None:
        raw = to_can_message(encode_can(msg, self.node), timestamp=time.time())
        try:
            self.bus.send(raw, timeout=0.5)
        except (can.CanError, OSError) as exc:
            raise LinkError(f"{self.name}: send failed: {exc}") from exc
        if self._logger is not None:
            self._logger(raw)

    def _read(self) -> list[Message]:
        try:
            raw = self.bus.recv(timeout=0.05)
        except (can.CanError, OSError, ValueError) as exc:
            raise LinkError(f"{self.name}: receive failed: {exc}") from exc
        if raw is None:
            return []
        if self._logger is not None:
            self._logger(raw)
        if raw.is_error_frame or raw.is_remote_frame:
            self.frames_bad += 1
            return []
        try:
            node, msg = decode_can(from_can_message(raw))
        except RemoteProtocolError:
            self.frames_bad += 1
            return []
        if node != self.node or msg.DIRECTION is not Direction.DEVICE_TO_HOST:
            return []  # another device on the bus, or a host's frame
        return [msg]

    def _close_transport(self) -> None:
        if self._logger is not None:
            self._logger.stop()
        self.bus.shutdown()


def open_link(uri: DeviceUri, *, can_log: Path | None = None) -> Link:
    """The link a serial: or can: URI names, opened and reading."""
    if uri.kind == "serial":
        return SerialLink.open(uri.port, uri.baudrate)
    if uri.kind == "can":
        return CanLink.open(uri, log_path=can_log)
    raise DeviceUriError(f"{uri.text}: not a link URI")
