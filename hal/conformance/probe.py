"""The conformance suite's end of the link: every frame the device sends, kept with its host time,
acked commands timed one by one, heartbeats that a check can pause, and raw bytes for the checks
that send what a host never would.

Unlike `DeviceSession`, the probe interprets nothing and retries nothing on its own: a device must
answer every command the first time, and each check reads the record and judges for itself.
"""

from __future__ import annotations

import bisect
import math
import random
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can

import firmware_protocol as fp
from hal.errors import LinkError
from hal.firmware.clock import ClockEstimate
from hal.firmware.links import CanLink, Link, SerialLink

__all__ = ["Answer", "Probe", "Rx"]

US = 1e-6
WRAP_US = 1 << 32


@dataclass(frozen=True, slots=True)
class Rx:
    """One received message: host time of receipt, the message, and the device time it carries
    (unwrapped, seconds; NaN for messages without one)."""

    host_s: float
    msg: fp.Message
    device_s: float


@dataclass(frozen=True, slots=True)
class Answer:
    """What an acked command got: its reply (None when none came in time) and the latency."""

    command: fp.Message
    reply: fp.Ack | fp.Nack | None
    latency_s: float | None
    sent_s: float

    @property
    def acked(self) -> bool:
        return isinstance(self.reply, fp.Ack)

    def nack(self, error: fp.NackCode, detail: int | None = None) -> bool:
        """True if the reply is a Nack with this error (and detail, when given)."""
        r = self.reply
        return isinstance(r, fp.Nack) and r.error == error and (detail is None or r.detail == detail)

    def describe(self) -> str:
        name = type(self.command).__name__
        r = self.reply
        if r is None:
            return f"{name}: no answer"
        if isinstance(r, fp.Ack):
            return f"{name}: Ack"
        return f"{name}: Nack {fp.NackCode(r.error).name} detail {r.detail}"


class _Unwrap32:
    """A wrapping 32-bit µs device clock, unwrapped near the newest value seen."""

    def __init__(self) -> None:
        self.last: int | None = None

    def __call__(self, value_us: int) -> float:
        if self.last is None:
            self.last = value_us
            return value_us * US
        delta = (value_us - self.last) % WRAP_US
        if delta >= WRAP_US // 2:
            delta -= WRAP_US
        full = self.last + delta
        self.last = max(self.last, full)
        return full * US


def _device_time_us(msg: fp.Message) -> int | None:
    if isinstance(msg, fp.SampleClock | fp.TimeSyncResponse | fp.Odometry):
        return msg.device_time_us
    return None


class Probe:
    """Talks to one device over a `Link` at the frame level (start with `start()`, end with `close()`)."""

    def __init__(self, link: Link, *, heartbeat_period_s: float = 0.02, sync_period_s: float = 0.5) -> None:
        self.link = link
        self.heartbeat_period_s = heartbeat_period_s
        self.sync_period_s = sync_period_s
        self.log: list[Rx] = []
        self.answers: list[Answer] = []  # every acked command sent, in order
        self.clock = ClockEstimate()
        self.sync_echo_errors = 0
        self.sync_spans: list[tuple[float, float]] = []  # each answered TimeSyncRequest: (sent, answered)
        self.heartbeats_sent: list[float] = []  # host times
        self.pauses: list[list[float]] = []  # [from, to] each heartbeat pause (to: inf while paused)
        self.status: fp.Status | None = None
        self._cond = threading.Condition()
        self._replies: dict[tuple[int, int], list[tuple[float, fp.Ack | fp.Nack]]] = {}
        self._syncs: dict[int, float] = {}
        self._exchanges: deque[tuple[float, float, float]] = deque(maxlen=64)  # host mid, device, rtt
        self._unwrap = _Unwrap32()
        self._seq = random.randrange(256)
        self._hb_seq = random.randrange(256)
        self._heartbeating = threading.Event()
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, name="conformance-reader", daemon=True)
        self._beater = threading.Thread(target=self._beat_loop, name="conformance-heartbeat", daemon=True)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self.link.discard_input()  # what the device sent while nobody listened is stale
        self._reader.start()
        self._beater.start()

    def close(self) -> None:
        self._stop.set()
        for t in (self._beater, self._reader):
            if t.is_alive():
                t.join(2.0)
        self.link.close()

    # ------------------------------------------------------------------ receiving
    def _read_loop(self) -> None:
        while not self._stop.is_set():
            item = self.link.recv(timeout=0.05)
            if item is None:
                if self.link.failure is not None:
                    with self._cond:
                        self._cond.notify_all()
                    return
                continue
            host_s, msg = item
            dev_us = _device_time_us(msg)
            with self._cond:
                dev_s = self._unwrap(dev_us) if dev_us is not None else float("nan")
                self.log.append(Rx(host_s, msg, dev_s))
                if isinstance(msg, fp.Ack | fp.Nack):
                    self._replies.setdefault((msg.command_id, msg.seq), []).append((host_s, msg))
                elif isinstance(msg, fp.Status):
                    self.status = msg
                elif isinstance(msg, fp.TimeSyncResponse):
                    sent = self._syncs.pop(msg.host_time_us, None)
                    if sent is None:
                        self.sync_echo_errors += 1
                    else:
                        self.sync_spans.append((sent, host_s))
                        self.clock.add(sent, host_s, dev_s)
                        self._exchanges.append(((sent + host_s) / 2, dev_s, host_s - sent))
                self._cond.notify_all()

    def mark(self) -> int:
        """A position in the record: `since(mark)` is everything received after it."""
        with self._cond:
            return len(self.log)

    def mark_at(self, host_s: float) -> int:
        """The position of the first message received at or after host time `host_s`."""
        with self._cond:
            return bisect.bisect_left(self.log, host_s, key=lambda rx: rx.host_s)

    def since(self, mark: int, until: int | None = None) -> list[Rx]:
        with self._cond:
            return self.log[mark:until]

    def last_index(self, kind: type[fp.Message], before: int) -> int | None:
        """Index in the record of the last `kind` message before position `before`."""
        with self._cond:
            for i in range(min(before, len(self.log)) - 1, -1, -1):
                if isinstance(self.log[i].msg, kind):
                    return i
        return None

    def wait_for(self, pred: Callable[[fp.Message], bool], timeout_s: float, since: int) -> Rx | None:
        """The first message after `since` that satisfies `pred`, waiting up to `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        index = since
        with self._cond:
            while True:
                while index < len(self.log):
                    rx = self.log[index]
                    index += 1
                    if pred(rx.msg):
                        return rx
                left = deadline - time.monotonic()
                if left <= 0 or self.link.failure is not None:
                    return None
                self._cond.wait(min(left, 0.05))

    def wait_state(self, states: set[fp.DeviceState], timeout_s: float, since: int | None = None) -> bool:
        """True once a Status received after `since` (default: now) shows one of `states`."""
        start = self.mark() if since is None else since
        return (
            self.wait_for(lambda m: isinstance(m, fp.Status) and m.state in states, timeout_s, start)
            is not None
        )

    def fresh_status(self, timeout_s: float = 0.5) -> fp.Status | None:
        """The next Status the device sends."""
        rx = self.wait_for(lambda m: isinstance(m, fp.Status), timeout_s, self.mark())
        return rx.msg if rx is not None and isinstance(rx.msg, fp.Status) else None

    # ------------------------------------------------------------------ sending
    def send(self, msg: fp.Message) -> float:
        """Send one message; the host time it went out."""
        t = time.monotonic()
        self.link.send(msg)
        return t

    def send_raw(self, message_id: int, payload: bytes, *, serial_bytes: bytes | None = None) -> float:
        """Send a frame a host would never build: `message_id ‖ payload` with a good CRC (a CAN frame
        with that id on CAN), or on serial exactly `serial_bytes` when given."""
        t = time.monotonic()
        if isinstance(self.link, SerialLink):
            if serial_bytes is None:
                serial_bytes = fp.encode_raw_frame(message_id, payload)
            _write_serial(self.link, serial_bytes)
        elif isinstance(self.link, CanLink):
            if serial_bytes is not None:
                raise ValueError("raw serial bytes cannot be sent on a CAN link")
            frame = can.Message(
                arbitration_id=fp.can_id(message_id & 0x7F, self.link.node),
                data=payload,
                is_extended_id=False,
            )
            try:
                self.link.bus.send(frame, timeout=0.5)
            except (can.CanError, OSError) as exc:
                raise LinkError(f"{self.link.name}: send failed: {exc}") from exc
        else:
            raise TypeError(f"cannot send raw frames on {type(self.link).__name__}")
        return t

    def next_seq(self) -> int:
        with self._cond:
            self._seq = (self._seq + 1) % 256
            return self._seq

    def command(self, kind: type[fp.Message], wait_s: float = 0.25, **fields: Any) -> Answer:
        """Send the acked command `kind(seq=…, **fields)` once and wait for its Ack or Nack."""
        msg = kind(seq=self.next_seq(), **fields)  # type: ignore[call-arg]  # every acked message has a seq
        return self.resend(msg, wait_s)

    def resend(self, msg: fp.Message, wait_s: float = 0.25) -> Answer:
        """Send `msg` (an acked command, perhaps sent before) and wait for a new answer to it."""
        key = (msg.ID, msg.seq)  # type: ignore[attr-defined]
        with self._cond:
            before = len(self._replies.get(key, []))
        sent = self.send(msg)
        deadline = sent + wait_s
        with self._cond:
            while len(self._replies.get(key, [])) <= before:
                left = deadline - time.monotonic()
                if left <= 0 or self.link.failure is not None:
                    answer = Answer(msg, None, None, sent)
                    self.answers.append(answer)
                    return answer
                self._cond.wait(left)
            host_s, reply = self._replies[key][before]
        answer = Answer(msg, reply, host_s - sent, sent)
        self.answers.append(answer)
        return answer

    def replies_to(self, msg: fp.Message) -> int:
        """How many answers the device sent to this command (id and seq) so far."""
        with self._cond:
            return len(self._replies.get((msg.ID, msg.seq), []))  # type: ignore[attr-defined]

    # ------------------------------------------------------------------ heartbeat and clock
    def heartbeat(self, on: bool) -> float:
        """Start or pause the heartbeat; when pausing, the host time of the last Heartbeat sent."""
        if on:
            self._heartbeating.set()
            with self._cond:
                if self.pauses and self.pauses[-1][1] == math.inf:
                    self.pauses[-1][1] = time.monotonic()
            self._send_heartbeat()
            return time.monotonic()
        self._heartbeating.clear()
        with self._cond:  # a Heartbeat leaving right now has gone once we hold the lock
            self.pauses.append([time.monotonic(), math.inf])
            return self.heartbeats_sent[-1] if self.heartbeats_sent else float("nan")

    def paused_between(self, t0: float, t1: float) -> bool:
        """Whether the suite paused the heartbeat at any time between host times `t0` and `t1`."""
        with self._cond:
            return any(a <= t1 and b >= t0 for a, b in self.pauses)

    def _send_heartbeat(self) -> None:
        with self._cond:
            if not self._heartbeating.is_set():
                return  # paused between the loop's wake-up and now
            self._hb_seq = (self._hb_seq + 1) % 256
            seq = self._hb_seq
            self.link.send(fp.Heartbeat(seq=seq))
            # stamped once written, not before: a host held off between the two (or a write the
            # device's full input held back) sent it late, and the gap between stamps shows it
            self.heartbeats_sent.append(time.monotonic())

    def _beat_loop(self) -> None:
        next_sync = time.monotonic()
        while not self._stop.wait(self.heartbeat_period_s):
            try:
                self._send_heartbeat()
                if time.monotonic() >= next_sync:
                    next_sync = time.monotonic() + self.sync_period_s
                    self.sync()
            except LinkError:
                return

    def sync(self) -> float:
        """Send one TimeSyncRequest (its answer updates `clock`); the host time it went out."""
        with self._cond:
            t = time.monotonic()
            host_us = int(t * 1e6) % WRAP_US
            self._syncs[host_us] = t
            if len(self._syncs) > 256:
                self._syncs.clear()
        self.link.send(fp.TimeSyncRequest(host_time_us=host_us))
        return t

    def sync_now(self, count: int = 3, spacing_s: float = 0.01) -> bool:
        """A few exchanges now, so `device_now_s` is fresh; False if none was answered."""
        before = self.clock.samples
        for _ in range(count):
            self.sync()
            time.sleep(spacing_s)
        deadline = time.monotonic() + 0.3
        with self._cond:
            while self.clock.samples == before and time.monotonic() < deadline:
                self._cond.wait(0.02)
        return self.clock.samples > before

    def device_time(self, host_s: float) -> float:
        """The device clock (unwrapped seconds) at host time `host_s`: anchored at the newest
        exchange, at the fitted rate held within ±1 %. (A virtual device's clock lags and catches up
        with its host's load: the newest exchange knows it best, and a rate fitted over seconds says
        little about the next few hundred ms.)"""
        with self._cond:
            if not self._exchanges:
                return self.clock.device_time(host_s)
            mid, dev, _ = self._exchanges[-1]
            rate = min(1.01, max(0.99, self.clock.drift))
            return dev + rate * (host_s - mid)

    def device_now_s(self) -> float:
        return self.device_time(time.monotonic())

    @property
    def frames_bad(self) -> int:
        return self.link.frames_bad


def _write_serial(link: SerialLink, data: bytes) -> None:
    try:
        with link._send_lock:  # never inside a Heartbeat another thread is writing
            link.port.write(data)
    except Exception as exc:  # pyserial raises SerialException/OSError: the link failed
        raise LinkError(f"serial:{link.port.port}: write failed: {exc}") from exc
