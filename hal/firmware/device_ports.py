"""The device end of a link, for the virtual firmware: a pty, a TCP port, a python-can bus, or a
socketcand rawmode server on 127.0.0.1 — with fault injection on the frames that cross it.

`DevicePort` does the shared work (fault injection, delays, counters); a backend fills in how raw
frames are written and read.
"""

from __future__ import annotations

import errno
import math
import os
import random
import select
import time
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass
from typing import Any

import can

import firmware_protocol as fp
from firmware_protocol import BadFrame, CanFrame, Direction, Message, RemoteProtocolError, SerialDecoder
from hal.device_io import OneClientServer, Pty, SocketcandServer
from hal.errors import DeviceUriError
from hal.firmware.can_frames import from_can_message, to_can_message

__all__ = [
    "CanDevicePort",
    "DevicePort",
    "FaultPlan",
    "PtyPort",
    "SocketcandServerPort",
    "TcpSerialPort",
    "parse_faults",
]


@dataclass(frozen=True, slots=True)
class FaultPlan:
    """Faults to inject. Times are device seconds after the first Start (so a handshake is clean);
    rates apply to every frame in either direction."""

    drop: float = 0.0  # fraction of frames lost
    corrupt: float = (
        0.0  # fraction of serial frames with one bit flipped (on CAN: lost, the bus CRC drops them)
    )
    delay_s: float = 0.0  # extra latency of every frame the device sends (wall seconds)
    # A USB-serial adapter's latency timer (serial only; FTDI's default is 16 ms): bytes to the host
    # are held until a USB packet's 62 have gathered or the oldest has waited this long (wall s).
    latency_s: float = 0.0
    stall_at_s: float | None = None  # the link goes quiet (nothing in or out) at this time …
    stall_for_s: float = 0.0  # … for this long
    die_at_s: float | None = None  # the firmware stops dead
    reset_at_s: float | None = None  # the firmware restarts, losing its state
    overcurrent_at_s: float | None = None  # servo 0 reports an over-current
    # the robot's odometry scatters: each Odometry reading off by a normal error of this sd (mm)
    odometry_noise_mm: float = 0.0
    seed: int = 0

    @property
    def any(self) -> bool:
        return self != FaultPlan(seed=self.seed)


_FAULT_KEYS = {
    "drop": "drop",
    "corrupt": "corrupt",
    "delay": "delay_s",
    "latency": "latency_s",
    "die": "die_at_s",
    "reset": "reset_at_s",
    "overcurrent": "overcurrent_at_s",
    "odometry_noise": "odometry_noise_mm",
    "seed": "seed",
}


def parse_faults(text: str) -> FaultPlan:
    """`drop=0.05,corrupt=0.01,delay=0.01,latency=16,stall=2@3,die=5,reset=4,overcurrent=3,
    odometry_noise=2,seed=1` (latency in ms, as an adapter's latency timer is set; the other times
    in seconds; odometry_noise the sd of each Odometry reading's error, mm)."""
    values: dict[str, Any] = {}
    for item in filter(None, (p.strip() for p in text.split(","))):
        key, sep, value = item.partition("=")
        try:
            if key == "stall":
                dur, at_sep, at = value.partition("@")
                values["stall_for_s"], values["stall_at_s"] = float(dur), float(at) if at_sep else 0.0
                continue
            if not sep or key not in _FAULT_KEYS:
                raise KeyError(key)
            number = int(value) if key == "seed" else float(value)
            values[_FAULT_KEYS[key]] = number / 1000 if key == "latency" else number
        except KeyError:
            raise DeviceUriError(
                f"fault {item!r}: expected one of drop=P, corrupt=P, delay=S, latency=MS, stall=S@T, die=T, "
                "reset=T, overcurrent=T, odometry_noise=MM, seed=N"
            ) from None
        except ValueError:
            raise DeviceUriError(f"fault {item!r}: {value!r} is not a number") from None
    names = {v: k for k, v in _FAULT_KEYS.items()} | {"stall_for_s": "stall", "stall_at_s": "stall"}
    for key, name in names.items():
        if (
            key not in ("seed", "drop", "corrupt")
            and key in values
            and not (math.isfinite(values[key]) and values[key] >= 0)
        ):
            what = "a distance" if key == "odometry_noise_mm" else "a time"
            raise DeviceUriError(f"fault {name}: {values[key]:g} is not {what} (a finite number, 0 or more)")
    for key in ("drop", "corrupt"):
        if not 0.0 <= values.get(key, 0.0) <= 1.0:
            raise DeviceUriError(f"fault {key}={values[key]}: a fraction must be between 0 and 1")
    return FaultPlan(**values)


class DevicePort(ABC):
    """Frames to and from the host, as the device sees them."""

    def __init__(self, faults: FaultPlan | None = None) -> None:
        self.faults = faults or FaultPlan()
        self._rng = random.Random(self.faults.seed)
        self._delayed: deque[tuple[float, Any]] = deque()
        self.stalled = False
        self.sent = 0
        self.received = 0
        self.dropped = 0
        self.bad_frames = 0
        self.framing_errors = 0  # of those, frames not intact (bad CRC or COBS, over-long): the COMM bit
        self.refusals: list[fp.Nack] = []  # answers to intact frames the firmware cannot act on

    def _intact_but_invalid(self, message_id: int, payload: bytes) -> Message | None:
        """An intact frame the codec refused: an EStop whatever its length (the spec's one exception,
        returned to act on); otherwise the Nack it is owed, if any, is queued."""
        if message_id == fp.EStop.ID:
            return fp.EStop()
        nack = fp.refusal_for(message_id, payload)
        if nack is not None:
            self.refusals.append(nack)
        return None

    def take_refusals(self) -> list[fp.Nack]:
        """The Nacks owed for unknown ids and bad commands received since the last call."""
        out, self.refusals = self.refusals, []
        return out

    def write(self, msgs: list[Message]) -> None:
        """Send messages (faults applied)."""
        if self.stalled:
            self.dropped += len(msgs)
            return
        raws = []
        for msg in msgs:
            if self.faults.drop and self._rng.random() < self.faults.drop:
                self.dropped += 1
                continue
            raw = self._encode(msg)
            if self.faults.corrupt and self._rng.random() < self.faults.corrupt:
                raw = self._corrupt(raw)
                if raw is None:
                    self.dropped += 1
                    continue
            raws.append(raw)
        if not raws:
            return
        if self.faults.delay_s:
            due = time.monotonic() + self.faults.delay_s
            self._delayed.extend((due, r) for r in raws)
            return
        self._send(raws)
        self.sent += len(raws)

    def flush_delayed(self) -> None:
        """Send the delayed frames that are due."""
        now = time.monotonic()
        due = []
        while self._delayed and self._delayed[0][0] <= now:
            due.append(self._delayed.popleft()[1])
        if due and not self.stalled:
            self._send(due)
            self.sent += len(due)

    def read(self, timeout_s: float) -> list[Message]:
        """Messages from the host within `timeout_s` (faults applied)."""
        msgs = self._receive(timeout_s)
        if self.stalled:
            self.dropped += len(msgs)
            return []
        out = []
        for m in msgs:
            if self.faults.drop and self._rng.random() < self.faults.drop:
                self.dropped += 1
                continue
            out.append(m)
        self.received += len(out)
        return out

    def _corrupt(self, raw: Any) -> Any:
        if isinstance(raw, bytes | bytearray):
            b = bytearray(raw)
            i = self._rng.randrange(len(b) - 1)  # never the delimiter
            b[i] ^= 1 << self._rng.randrange(8)
            return bytes(b)
        return None  # a CAN frame with a bad CRC never reaches the host

    @abstractmethod
    def _encode(self, msg: Message) -> Any: ...

    @abstractmethod
    def _send(self, raws: list[Any]) -> None: ...

    @abstractmethod
    def _receive(self, timeout_s: float) -> list[Message]: ...

    @abstractmethod
    def close(self) -> None: ...

    def describe(self) -> str:
        """The device URI the host should use."""
        return "?"


# ------------------------------------------------------------------------------------- serial


class _SerialStreamPort(DevicePort):
    """Serial framing over a file descriptor (a pty master, a TCP socket). With the `latency` fault,
    the bytes to the host go as a USB-serial adapter sends them: in packets of 62, or, when fewer
    have gathered, once the oldest has waited the latency timer."""

    USB_PACKET = 62  # an FTDI chip's bulk packet: 64 bytes, two of them its status

    def __init__(self, faults: FaultPlan | None) -> None:
        super().__init__(faults)
        self.decoder = SerialDecoder(max_errors_kept=10)
        self._held = bytearray()
        self._held_since = 0.0

    @abstractmethod
    def _send_now(self, raws: list[bytes]) -> None:
        """Write to the transport."""

    def _send(self, raws: list[bytes]) -> None:
        if not self.faults.latency_s:
            self._send_now(raws)
            return
        if not self._held:
            self._held_since = time.monotonic()
        self._held += b"".join(raws)
        self._release_held()

    def _release_held(self) -> None:
        n = len(self._held) // self.USB_PACKET * self.USB_PACKET  # full packets go at once
        if self._held and time.monotonic() - self._held_since >= self.faults.latency_s:
            n = len(self._held)  # the timer ran out: whatever is there
        if n:
            chunk, self._held = bytes(self._held[:n]), self._held[n:]
            self._held_since = time.monotonic()  # the timer restarts with each packet sent
            self._send_now([chunk])

    def flush_delayed(self) -> None:
        super().flush_delayed()
        if self._held and not self.stalled:
            self._release_held()

    def _encode(self, msg: Message) -> bytes:
        return fp.encode_frame(msg)

    def _decode(self, data: bytes) -> list[Message]:
        self.decoder.feed(data)
        msgs = []
        for event in self.decoder.events():
            if isinstance(event, BadFrame):
                err = event.error
                if err.message_id is not None and err.payload is not None:
                    estop = self._intact_but_invalid(err.message_id, err.payload)
                    if estop is not None:
                        msgs.append(estop)
                else:
                    self.framing_errors += 1
            elif event.message.DIRECTION is Direction.HOST_TO_DEVICE:
                msgs.append(event.message)
            else:
                self._intact_but_invalid(event.message.ID, event.message.encode())
        self.bad_frames = self.decoder.frames_bad
        return msgs


IDLE_BACKLOG_BYTES = 4 * 1024
SESSION_BACKLOG_BYTES = 1 << 20


class PtyPort(_SerialStreamPort):
    """A pseudo-terminal: the host opens the slave (`serial:/dev/pts/N`), the device keeps the master."""

    def __init__(self, faults: FaultPlan | None = None, link: str | None = None) -> None:
        super().__init__(faults)
        self.pty = Pty(link)
        self.master, self.slave_name, self.link = self.pty.master, self.pty.slave_name, self.pty.link
        self._slave_keepalive = self.pty.slave_keepalive
        self._out = bytearray()
        self._heard_at = -math.inf  # when the host last sent anything

    def describe(self) -> str:
        return f"serial:{self.link or self.slave_name}"

    def _send_now(self, raws: list[bytes]) -> None:
        self._out += b"".join(raws)
        self._pump_out()

    def _pump_out(self) -> None:
        try:
            while self._out:
                n = os.write(self.master, self._out)
                del self._out[:n]
        except BlockingIOError:
            pass  # the pty's buffer is full: the host is not reading; keep the rest, within bounds
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            self._out.clear()
            return
        # Bounded, as a UART sends into the void when nobody listens: with no host (nothing heard
        # for a second, where a host heartbeats every 20 ms) an idle device must not pile up minutes
        # of Status and Odometry for the next host to wade through before its DeviceInfo. While a
        # host talks, a larger backlog rides out its hiccups (scaled time sends 20× as much).
        limit = IDLE_BACKLOG_BYTES if time.monotonic() - self._heard_at > 1.0 else SESSION_BACKLOG_BYTES
        if len(self._out) > limit:
            self._drop_oldest(len(self._out) - limit)

    def _drop_oldest(self, n_bytes: int) -> None:
        """Drop at least `n_bytes` of the oldest whole frames waiting to go out. The first frame is
        kept (the pty may have taken part of it), so the host never sees half a frame."""
        first_end = self._out.find(0)
        if first_end < 0:
            return
        cut = self._out.find(0, first_end + n_bytes)
        if cut < 0:  # less than that after the first frame: keep the first frame only
            cut = len(self._out) - 1
        del self._out[first_end + 1 : cut + 1]

    def _receive(self, timeout_s: float) -> list[Message]:
        self._pump_out()
        r, _, _ = select.select([self.master], [], [], max(0.0, timeout_s))
        if not r:
            return []
        try:
            data = os.read(self.master, 65536)
            self._heard_at = time.monotonic()
        except (BlockingIOError, InterruptedError):
            return []
        except OSError as exc:
            if exc.errno == errno.EIO:
                return []
            raise
        return self._decode(data)

    def close(self) -> None:
        self.pty.close()


class TcpSerialPort(_SerialStreamPort):
    """Serial framing over TCP on 127.0.0.1 (the host uses `serial:socket://127.0.0.1:PORT`)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, faults: FaultPlan | None = None) -> None:
        super().__init__(faults)
        self.tcp = OneClientServer(host, port)
        self.address = self.tcp.address

    def describe(self) -> str:
        return f"serial:socket://{self.address[0]}:{self.address[1]}"

    def _send_now(self, raws: list[bytes]) -> None:
        if not self.tcp.send(b"".join(raws)):
            self._fresh_decoder()

    def _fresh_decoder(self) -> None:
        self.decoder = SerialDecoder(max_errors_kept=10)  # a new host starts a new stream

    def _receive(self, timeout_s: float) -> list[Message]:
        what, data = self.tcp.poll(timeout_s)
        if what in ("accepted", "closed"):
            self._fresh_decoder()
        return self._decode(data) if what == "data" else []

    def close(self) -> None:
        self.tcp.close()


# ---------------------------------------------------------------------------------------- CAN


class _CanFramePort(DevicePort):
    def __init__(self, node: int, faults: FaultPlan | None) -> None:
        super().__init__(faults)
        self.node = node

    def _encode(self, msg: Message) -> CanFrame:
        return fp.encode_can(msg, self.node)

    def _accept(self, frame: CanFrame) -> list[Message]:
        try:
            node, msg = fp.decode_can(frame)
        except RemoteProtocolError as exc:
            self.bad_frames += 1
            ours = (frame.arbitration_id & 0xF) in (self.node, fp.BROADCAST_NODE)
            if ours and not frame.is_extended_id and exc.message_id is not None and exc.payload is not None:
                estop = self._intact_but_invalid(exc.message_id, exc.payload)
                return [] if estop is None else [estop]
            return []
        if node not in (self.node, fp.BROADCAST_NODE):
            return []
        if msg.DIRECTION is not Direction.HOST_TO_DEVICE:
            # Our own replies echo on some buses (a device sees every frame): only a D2H id sent to
            # us by the host is owed an answer, and a host never does that; so drop it here.
            return []
        return [msg]


class CanDevicePort(_CanFramePort):
    """A node on any python-can bus."""

    def __init__(
        self, bus: can.BusABC, node: int = 1, faults: FaultPlan | None = None, uri: str = ""
    ) -> None:
        super().__init__(node, faults)
        self.bus = bus
        self.uri = uri

    def describe(self) -> str:
        return self.uri

    def _send(self, raws: list[CanFrame]) -> None:
        for frame in raws:
            try:
                self.bus.send(to_can_message(frame, time.time()), timeout=0.1)
            except can.CanError:
                self.dropped += 1  # bus off or full: the frame is lost, as on a real bus

    def _receive(self, timeout_s: float) -> list[Message]:
        out: list[Message] = []
        raw = self.bus.recv(timeout=max(0.0, timeout_s))
        while raw is not None:
            if not (raw.is_error_frame or raw.is_remote_frame):
                out += self._accept(from_can_message(raw))
            raw = self.bus.recv(timeout=0.0)
        return out

    def close(self) -> None:
        self.bus.shutdown()


class SocketcandServerPort(_CanFramePort):
    """A socketcand rawmode server on 127.0.0.1 (`hal.device_io.SocketcandServer`) carrying our
    protocol: a CAN bus across processes, for python-can's `socketcand` client
    (`can:socketcand:CHANNEL?host=127.0.0.1&port=N`). One client at a time."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        channel: str = "vcan0",
        node: int = 1,
        faults: FaultPlan | None = None,
    ) -> None:
        super().__init__(node, faults)
        self.server = SocketcandServer(host, port, channel)
        self.address = self.server.address
        self.channel = channel

    def describe(self) -> str:
        host, port = self.address
        query = f"host={host}&port={port}" + (f"&node={self.node}" if self.node != 1 else "")
        return f"can:socketcand:{self.channel}?{query}"

    def _send(self, raws: list[CanFrame]) -> None:
        self.server.send(raws)

    def _receive(self, timeout_s: float) -> list[Message]:
        out: list[Message] = []
        for frame in self.server.receive(timeout_s):
            out += self._accept(frame)
        self.bad_frames += self.server.take_bad()
        return out

    def close(self) -> None:
        self.server.close()
