"""The host session with a device: handshake, acked commands, heartbeat and link watch, time sync,
telemetry into numpy blocks, loss counters, stop and e-stop.

One `DeviceSession` per link. Received messages are dispatched on the link's reader thread into
small, lock-protected stores; the caller's thread only ever waits on conditions with timeouts.
"""

from __future__ import annotations

import math
import random
import threading
import time
import warnings
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

import firmware_protocol as fp
from hal.errors import (
    AckTimeout,
    CommandRefused,
    DeviceFault,
    HalError,
    LinkError,
    LinkLost,
    ProtocolMismatch,
)
from hal.firmware.clock import ClockEstimate
from hal.firmware.links import Link
from hal.pacing import realtime_priority

__all__ = [
    "ClockEstimate",
    "DeviceSession",
    "HeartbeatStats",
    "LossCounters",
    "SessionConfig",
    "TelemetryFrames",
]

FloatArray = NDArray[np.float64]
US = 1e-6
SEQ_BEHIND = 16  # telemetry frames arrive at most this many samples out of order


SCALED_CLOCK = 1.5  # a device clock this many times faster than ours is a virtual device's
VIRTUAL_FLOOR_S = 0.5  # its watchdog's floor, in our seconds


@dataclass(frozen=True, slots=True)
class SessionConfig:
    """How the host runs the link (wall-clock seconds unless a name says otherwise)."""

    telemetry_rate_hz: int = 500
    status_rate_hz: int = 20
    heartbeat_period_s: float = 0.02
    watchdog_ms: int = 250  # on the device clock
    # The watchdog is kept at least this many times the largest heartbeat gap measured (a host too
    # busy to keep its heartbeat's period gets a longer one, up to `watchdog_max_ms`, and says so).
    watchdog_margin: float = 3.0
    watchdog_max_ms: int = 1000
    link_timeout_s: float = 1.0  # no Status for this long: the link is lost
    ack_timeout_s: float = 0.3
    ack_retries: int = 4
    time_sync_period_s: float = 0.5


@dataclass(slots=True)
class LossCounters:
    """What went missing: telemetry samples per servo, Status messages, bad frames on the link."""

    telemetry_lost: list[int] = field(default_factory=lambda: [0, 0])
    telemetry_received: list[int] = field(default_factory=lambda: [0, 0])
    status_lost: int = 0
    bad_frames: int = 0
    ack_retries: int = 0

    def as_dict(self) -> dict[str, object]:
        return {
            "telemetry_lost": list(self.telemetry_lost),
            "telemetry_received": list(self.telemetry_received),
            "status_lost": self.status_lost,
            "bad_frames": self.bad_frames,
            "ack_retries": self.ack_retries,
        }


@dataclass(slots=True)
class HeartbeatStats:
    """How well the host kept its heartbeat's period: the gaps between consecutive Heartbeats sent
    (wall seconds), the largest, how many were late (over twice the period), and whether the
    heartbeat thread runs at a real-time priority."""

    period_s: float
    sent: int = 0
    late: int = 0
    max_gap_s: float = 0.0
    realtime: bool = False
    recent: deque[float] = field(default_factory=lambda: deque(maxlen=3000))  # a minute at 50 Hz

    def record(self, gap_s: float) -> None:
        self.sent += 1
        self.recent.append(gap_s)
        if gap_s > 2 * self.period_s:
            self.late += 1
        if gap_s > self.max_gap_s:
            self.max_gap_s = gap_s

    def as_dict(self) -> dict[str, object]:
        gaps = np.array(self.recent) if self.recent else np.zeros(1)
        return {
            "heartbeats": self.sent,
            "heartbeat_late": self.late,
            "heartbeat_max_gap_ms": round(self.max_gap_s * 1e3, 1),
            "heartbeat_p99_gap_ms": round(float(np.percentile(gaps, 99)) * 1e3, 1),
            "heartbeat_realtime": self.realtime,
        }


@dataclass(frozen=True, slots=True)
class TelemetryFrames:
    """Telemetry samples, one row per sample index; NaN where a servo's frame was lost."""

    sample_index: NDArray[np.int64]  # (N,)
    time_s: FloatArray  # (N,) device clock
    position_m: FloatArray  # (N, S)
    command_m: FloatArray  # (N, S)
    current_a: FloatArray  # (N, S)
    flags: NDArray[np.int64]  # (N, S), -1 where lost
    host_time_s: FloatArray  # (N,) host clock at receipt of the sample's first frame


class _Unwrapper:
    """Unwraps a counter of `bits` bits into an ever-increasing integer. A value is taken to be at
    most `behind` steps before the latest (late or reordered), else ahead of it."""

    def __init__(self, bits: int, behind: int | None = None) -> None:
        self.modulus = 1 << bits
        self.behind = self.modulus // 2 if behind is None else behind
        self.last: int | None = None

    def __call__(self, value: int, hint: int | None = None) -> int:
        if self.last is None:
            self.last = value if hint is None else hint - ((hint - value) % self.modulus)
            return self.last
        base = self.last if hint is None else hint
        delta = (value - base) % self.modulus
        if delta >= self.modulus - self.behind:
            delta -= self.modulus
        full = base + delta
        self.last = max(self.last, full)
        return full


class DeviceSession:
    """Talks to one device over a `Link`.

    `open()` performs the handshake (DeviceInfo, version and schema check, faults cleared, limits,
    watchdog and telemetry configured, clocks synchronised) and starts the heartbeat. `failure`
    holds the first error that must end a run (lost link, device fault); `check()` raises it.
    """

    def __init__(self, link: Link, config: SessionConfig | None = None, *, n_servos: int = 2) -> None:
        self.link = link
        self.config = config or SessionConfig()
        self.n_servos = n_servos
        self.info: fp.DeviceInfo | None = None
        self.state = fp.DeviceState.BOOT
        self.faults = fp.FaultFlags(0)
        self.bus_voltage_v = math.nan
        self.fault_reports: list[fp.Fault] = []
        self.device_limits: dict[int, fp.DeviceLimits] = {}  # servo → the firmware's own maxima
        self.timing: fp.DeviceTiming | None = None  # the device's control period (DeviceTiming)
        self.faults_at_connect = fp.FaultFlags(0)
        self.state_at_connect: fp.DeviceState | None = None
        self.failure: HalError | None = None
        self.loss = LossCounters(telemetry_lost=[0] * n_servos, telemetry_received=[0] * n_servos)
        self.clock = ClockEstimate()
        self._cond = threading.Condition()
        self._acks: dict[tuple[int, int], fp.Ack | fp.Nack] = {}
        self._seq = random.randrange(256)  # a new session's commands never look like an old one's retries
        self._hb_seq = 0
        self._last_status_host = time.monotonic()
        self._status_unwrap = _Unwrapper(8, behind=SEQ_BEHIND)  # a repeated or late Status is not a loss
        self.status_count = 0  # Status messages received (a fresh one is proof of the state)
        self._sync_sent: dict[int, float] = {}
        # telemetry
        self._rate_hz = 0
        self._rows: dict[int, list[float]] = {}
        self._row_host: dict[int, float] = {}
        self._next_k = [0] * n_servos  # per servo: the sample index expected next
        self._from_k: list[int | None] = [None] * n_servos  # losses are counted from this index on
        self._k_unwrap = _Unwrapper(8, behind=SEQ_BEHIND)
        self._clock_ref: tuple[int, float] | None = None  # (sample index, device time s)
        self._telemetry_cfg_seq: int | None = None  # the ConfigureTelemetry whose Ack restarted the count
        # Telemetry is this session's from the Ack of its first ConfigureTelemetry on: before it, a
        # device may still stream what the previous host configured (its indices, its SampleClocks)
        self._counting = False
        self._telemetry_cfg_sent_s = math.inf  # host time the latest ConfigureTelemetry went out
        self._opening_clock: tuple[int, float] | None = None  # a SampleClock(0) that beat its Ack
        self._dev_unwrap = _Unwrapper(32)
        self._newest_k = -1
        self._taken_k = -1
        self.odometry: deque[tuple[float, float, int]] = deque(maxlen=20_000)  # device s, m, event
        self.watchdog_ms = self.config.watchdog_ms
        self.heartbeat = HeartbeatStats(self.config.heartbeat_period_s)
        self._hb_sent_at = 0.0
        self._watchdog_lock = threading.Lock()  # one reconfiguration at a time
        self._armed = False  # faults end the run only once the handshake is over
        self.on_message: Callable[[float, fp.Message], None] | None = None
        self._stop_threads = threading.Event()
        self._heartbeat = threading.Thread(target=self._heartbeat_loop, name="session-heartbeat", daemon=True)
        self._drain = threading.Thread(target=self._drain_loop, name="session-dispatch", daemon=True)

    # ------------------------------------------------------------------ lifecycle
    def open(self, *, clear_faults: bool = True) -> fp.DeviceInfo:
        """Handshake and start the heartbeat; the device's info.

        What the device had latched when we connected is kept in `faults_at_connect` (and
        `state_at_connect`) before anything is cleared. The first Heartbeat goes out before
        ClearFault, so a device whose watchdog is armed never sees a ClearFault without one.
        """
        self.link.discard_input()  # what a device sent while nobody listened is stale
        self._drain.start()
        info = self._request_info()
        if info.protocol_version != fp.PROTOCOL_VERSION or info.schema_hash != fp.SCHEMA_HASH:
            raise ProtocolMismatch(
                f"{self.link.name}: device speaks protocol v{info.protocol_version} schema "
                f"0x{info.schema_hash:04X}; this host speaks v{fp.PROTOCOL_VERSION} schema "
                f"0x{fp.SCHEMA_HASH:04X}. Update the firmware or the host so they match."
            )
        self.info = info
        self.n_servos = info.servo_count
        self._last_status_host = time.monotonic()
        with self._cond:  # the device's own word on its state, before we change anything
            self._cond.wait_for(lambda: self.status_count > 0, timeout=0.5)
            self.state_at_connect = self.state if self.status_count else None
            self.faults_at_connect = self.faults
            # A device in BOOT (at most 1 s, the spec says) refuses acked commands: wait it out.
            self._cond.wait_for(lambda: self.state is not fp.DeviceState.BOOT, timeout=1.5)
        self._hb_seq = (self._hb_seq + 1) % 256
        self.send(fp.Heartbeat(seq=self._hb_seq))
        self._hb_sent_at = time.monotonic()
        self._heartbeat.start()
        self.send(fp.Stop(servo_mask=fp.ALL_SERVOS))  # whatever it was doing, it stops
        if clear_faults:
            self.command(fp.ClearFault)
        for _ in range(7):  # spread over > 100 ms, so the drift of a scaled-time device is known
            self.sync_clock()
            time.sleep(0.02)
        # The watchdog runs on the device clock: it must cover several heartbeats however fast
        # that clock runs against ours (a virtual device in scaled time), and the largest gap this
        # host has left between two heartbeats so far (a busy host: `keep_watchdog_ahead`).
        self.watchdog_ms = min(max(self._watchdog_floor_ms(), self._watchdog_for_gaps_ms()), 10000)
        self.configure()
        self._armed = True
        return info

    def _watchdog_floor_ms(self) -> int:
        """At least `watchdog_ms` and ten heartbeats, on the device's clock. A device whose clock runs
        several times faster than ours is a virtual one in scaled time: ten heartbeats of its clock
        are then 200 ms of ours whatever the speed, less than a host sharing two busy cores was seen
        to leave between two heartbeats (116-163 ms, and a trip at 10× and 20×); it gets at least
        VIRTUAL_FLOOR_S of our time. A real device (drift ≈ 1) keeps the 250 ms."""
        cfg = self.config
        floor = max(cfg.watchdog_ms, math.ceil(10 * cfg.heartbeat_period_s * self.clock.drift * 1000))
        if self.clock.drift > SCALED_CLOCK:
            floor = max(floor, math.ceil(VIRTUAL_FLOOR_S * self.clock.drift * 1000))
        return min(floor, 10_000)  # the protocol's largest timeout

    def _watchdog_for_gaps_ms(self) -> int:
        """The watchdog the measured heartbeat gaps call for (device ms), within the cap (wall
        `watchdog_max_ms` on the device clock: a dead host is still caught within it)."""
        cfg = self.config
        drift = self.clock.drift
        wanted = math.ceil(cfg.watchdog_margin * self.heartbeat.max_gap_s * drift * 1000)
        return min(wanted, self._watchdog_cap_ms())

    def _watchdog_cap_ms(self) -> int:
        cap = math.ceil(self.config.watchdog_max_ms * max(self.clock.drift, 1.0))
        return min(max(cap, self._watchdog_floor_ms()), 10_000)  # the protocol's largest timeout

    def keep_watchdog_ahead(self) -> int | None:
        """Raise the device's watchdog if this host's heartbeat has left a gap that comes near it
        (a loaded laptop), within `watchdog_max_ms`; the new timeout, or None if it was enough.
        Called from the caller's thread between stretches of a run (never the heartbeat's)."""
        if self._watchdog_for_gaps_ms() <= self.watchdog_ms:
            return None
        with self._watchdog_lock:
            wanted = self._watchdog_for_gaps_ms()
            if wanted <= self.watchdog_ms:
                return None
            old = self.watchdog_ms
            # in steps of at least half again, so that a slowly growing gap does not reconfigure it
            # every stretch; never past the cap
            wanted = max(wanted, min(math.ceil(1.5 * old), self._watchdog_cap_ms()))
            self.command(fp.ConfigureWatchdog, timeout_ms=wanted)
            self.watchdog_ms = wanted
        warnings.warn(
            f"{self.link.name}: this host left {self.heartbeat.max_gap_s * 1e3:.0f} ms between two "
            f"heartbeats (period {self.config.heartbeat_period_s * 1e3:.0f} ms; the computer is busy); "
            f"the device's watchdog is raised from {old} to {wanted} ms",
            RuntimeWarning,
            stacklevel=2,
        )
        return wanted

    def configure(self) -> None:
        """The watchdog and telemetry configuration (again, after a device restarted)."""
        self.command(fp.ConfigureWatchdog, timeout_ms=self.watchdog_ms)
        self.configure_telemetry(self.telemetry_rate_hz)

    @property
    def telemetry_rate_hz(self) -> int:
        """The rate this session streams at: the configured one, or the highest below it that the
        device's control period allows (a sample every whole number of periods)."""
        if self.timing is None:
            return self.config.telemetry_rate_hz
        return fp.telemetry_rate_for(self.timing.control_period_us, self.config.telemetry_rate_hz)

    def _request_info(self) -> fp.DeviceInfo:
        for _ in range(5):
            self.send(fp.GetInfo())
            with self._cond:
                if self._cond.wait_for(lambda: self.info is not None, timeout=0.4):
                    info, self.info = self.info, None
                    assert info is not None
                    # Its DeviceTiming and DeviceLimits follow at once, one per servo.
                    count = info.servo_count
                    self._cond.wait_for(
                        lambda: len(self.device_limits) >= count and self.timing is not None,  # noqa: B023
                        timeout=0.2,
                    )
                    if self.timing is None and info.protocol_version == fp.PROTOCOL_VERSION:
                        warnings.warn(
                            f"{self.link.name}: no DeviceTiming after DeviceInfo (protocol v3 asks for it): "
                            f"telemetry at {self.config.telemetry_rate_hz} Hz, which its control period "
                            "may refuse",
                            RuntimeWarning,
                            stacklevel=3,
                        )
                    return info
        raise LinkError(
            f"{self.link.name}: no DeviceInfo from the device (is it powered, is this the right port, "
            "baud rate or CAN bitrate and node?)"
        )

    def close(self) -> None:
        """Stop the heartbeat and close the link (the device's watchdog then stops it if it runs)."""
        self._stop_threads.set()
        for t in (self._heartbeat, self._drain):
            if t.is_alive():
                t.join(2.0)
        self.link.close()

    # ------------------------------------------------------------------ sending
    def send(self, msg: fp.Message) -> None:
        """Send an unacked message (LinkError if the link has failed)."""
        try:
            self.link.send(msg)
        except LinkError as exc:
            self._fail(exc)
            raise

    def command(self, kind: type[fp.Message], **fields: Any) -> fp.Ack:
        """Send the acked command `kind(seq=…, **fields)`; its Ack, or CommandRefused / AckTimeout."""
        with self._cond:
            self._seq = (self._seq + 1) % 256
            seq = self._seq
        msg = kind(seq=seq, **fields)  # type: ignore[call-arg]  # every acked message has a seq
        key = (msg.ID, seq)
        for attempt in range(self.config.ack_retries + 1):
            if attempt:
                self.loss.ack_retries += 1
            self.send(msg)
            with self._cond:
                if self._cond.wait_for(lambda: key in self._acks, timeout=self.config.ack_timeout_s):
                    reply = self._acks.pop(key)
                    if isinstance(reply, fp.Nack):
                        raise CommandRefused(
                            f"device refused {type(msg).__name__}: {fp.NackCode(reply.error).name} "
                            f"({_nack_detail(type(msg), fp.NackCode(reply.error), reply.detail)})"
                        )
                    return reply
        raise AckTimeout(f"{self.link.name}: no answer to {type(msg).__name__} after {attempt + 1} tries")

    def configure_telemetry(self, rate_hz: int) -> None:
        cfg = self.config
        with self._cond:
            self._telemetry_cfg_sent_s = time.monotonic()
        self.command(
            fp.ConfigureTelemetry,
            rate_hz=rate_hz,
            servo_mask=fp.ALL_SERVOS,
            status_rate_hz=cfg.status_rate_hz,
        )
        with self._cond:
            self._rate_hz = rate_hz

    def configure_limits(self, servo: int, travel_mm: float, current_a: float, speed_mm_s: float) -> None:
        self.command(
            fp.ConfigureLimits, servo=servo, travel_mm=travel_mm, current_a=current_a, speed_mm_s=speed_mm_s
        )

    def sync_clock(self) -> None:
        """Send one time-sync request (the answer updates `clock`)."""
        host_us = int(time.monotonic() * 1e6) % (1 << 32)
        with self._cond:
            self._sync_sent[host_us] = time.monotonic()
        self.send(fp.TimeSyncRequest(host_time_us=host_us))

    def clear_faults(self, timeout_s: float = 2.0) -> bool:
        """Clear a latched device fault and forget it; True once the device is IDLE again."""
        with self._cond:
            self._armed = False  # a Status still saying FAULT may be on its way
            self.failure = None
        try:
            self.command(fp.ClearFault)
            idle = self.wait_for_state({fp.DeviceState.IDLE}, timeout_s)
        finally:
            with self._cond:
                if not isinstance(self.failure, LinkError):  # a link lost meanwhile stays lost
                    self.failure = None
                self._armed = True
        return idle and self.state is fp.DeviceState.IDLE

    def estop(self) -> None:
        """E-stop now (best effort: also when the link is failing)."""
        try:
            self.link.send(fp.EStop())
        except LinkError:
            pass

    # ------------------------------------------------------------------ state
    def check(self) -> None:
        """Raise the failure that ended the run, if any."""
        if self.failure is not None:
            raise self.failure
        if self.link.failure is not None:
            self._fail(self.link.failure)
            raise self.link.failure

    def _fail(self, exc: HalError) -> None:
        with self._cond:
            if self.failure is None:
                self.failure = exc
            self._cond.notify_all()

    def wait_for_state(self, states: set[fp.DeviceState], timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: self.state in states or self.failure is not None, timeout_s)

    def device_now_s(self, *, fresh: bool = False) -> float:
        """The device clock now, estimated; with `fresh`, after a time-sync exchange made now."""
        if fresh:
            before = self.clock.samples
            self.sync_clock()
            with self._cond:
                self._cond.wait_for(lambda: self.clock.samples > before or self.failure is not None, 0.5)
        return self.clock.device_time(time.monotonic())

    # ------------------------------------------------------------------ threads
    def _heartbeat_loop(self) -> None:
        """Every period: a Heartbeat first, then the time sync that is due, then the link watch.
        At a real-time priority where the host allows it: the heartbeat is the host's one promise
        to the device's watchdog, and must not wait behind other processes."""
        cfg = self.config
        self.heartbeat.realtime = realtime_priority()
        next_sync = time.monotonic() + cfg.time_sync_period_s
        while not self._stop_threads.wait(cfg.heartbeat_period_s):
            self._hb_seq = (self._hb_seq + 1) % 256
            try:
                self.link.send(fp.Heartbeat(seq=self._hb_seq))
                now = time.monotonic()
                self.heartbeat.record(now - self._hb_sent_at)
                self._hb_sent_at = now
                if now >= next_sync:
                    next_sync += cfg.time_sync_period_s
                    self.sync_clock()
            except LinkError as exc:
                self._fail(exc)
                return
            quiet = time.monotonic() - self._last_status_host
            if quiet > cfg.link_timeout_s:
                # Under the lock: the Fault ESTOP the device answers with must not be taken for the cause.
                lost = LinkLost(f"{self.link.name}: no Status from the device for {quiet:.1f} s; e-stop sent")
                with self._cond:
                    self.estop()  # first: the robot stops before anyone hears why
                    self._fail(lost)
                return

    def _drain_loop(self) -> None:
        link = self.link
        while not self._stop_threads.is_set():
            item = link.recv(timeout=0.05)
            if item is None:
                if link.failure is not None:
                    self._fail(link.failure)
                    return
                continue
            host_s, msg = item
            self.loss.bad_frames = link.frames_bad
            self._dispatch(host_s, msg)
            if self.on_message is not None:
                self.on_message(host_s, msg)
        self.loss.bad_frames = link.frames_bad

    def _dispatch(self, host_s: float, msg: fp.Message) -> None:
        handler = _HANDLERS.get(type(msg))
        if handler is not None:
            handler(self, host_s, msg)

    def _on_telemetry(self, host_s: float, msg: fp.Telemetry) -> None:
        s = msg.servo
        if s >= self.n_servos:
            return
        with self._cond:
            if not self._counting:
                return  # the stream a previous host configured: not this session's samples
            # The 8-bit seq tells gaps of up to 256 − SEQ_BEHIND samples; the SampleClock the device
            # sends at least every 128 samples re-anchors the count after anything longer. (The
            # host clock cannot: frames read after a stall of the host arrive bunched together.)
            k = self._k_unwrap(msg.seq)
            row = self._rows.get(k)
            if row is None:
                if k <= self._taken_k:
                    return  # too late: that sample was already delivered
                row = self._rows[k] = [math.nan] * (4 * self.n_servos)
                self._row_host[k] = host_s
            base = 4 * s
            if not math.isnan(row[base + 3]):
                return  # the same frame twice: received once
            first = self._from_k[s]
            if first is None:
                self._from_k[s] = self._next_k[s] = first = k
            if first <= k < self._next_k[s]:
                self.loss.telemetry_lost[s] -= 1  # late, not lost: it was counted when a later one came
            row[base : base + 4] = (
                msg.position_mm * 1e-3,
                msg.command_mm * 1e-3,
                msg.current_a,
                int(msg.flags),
            )
            if k >= self._next_k[s]:
                self.loss.telemetry_lost[s] += k - self._next_k[s]
                self._next_k[s] = k + 1
            self.loss.telemetry_received[s] += 1
            self._newest_k = max(self._newest_k, k)
            self._cond.notify_all()

    def _on_sample_clock(self, host_s: float, msg: fp.SampleClock) -> None:
        with self._cond:
            dev_s = self._dev_unwrap(msg.device_time_us) * US
            if not self._counting:
                # a previous host's stream, or (sent after our ConfigureTelemetry) our own opening
                # SampleClock(0) ahead of its Ack: kept for the Ack
                if msg.sample_index == 0 and host_s >= self._telemetry_cfg_sent_s:
                    self._opening_clock = (0, dev_s)
                return
            ref = self._clock_ref
            restarted = ref is not None and msg.sample_index < ref[0]
            last = self._k_unwrap.last
            if (ref is None and last is None) or restarted:
                # telemetry (re)started: indices count from here
                self._restart_telemetry(msg.sample_index)
            elif last is not None:
                # re-anchor after a gap in telemetry longer than the seq can tell
                self._k_unwrap.last = max(last, msg.sample_index)
            self._clock_ref = (msg.sample_index, dev_s)

    def _on_status(self, host_s: float, msg: fp.Status) -> None:
        with self._cond:
            self._last_status_host = host_s
            newest = self._status_unwrap.last
            index = self._status_unwrap(msg.seq)
            if newest is not None and index > newest:
                self.loss.status_lost += index - newest - 1
            self.status_count += 1
            self.state = fp.DeviceState(msg.state)
            self.faults = fp.FaultFlags(msg.faults)
            self.bus_voltage_v = msg.bus_voltage_v
            self._cond.notify_all()
        if self._armed and self.state in (fp.DeviceState.FAULT, fp.DeviceState.ESTOP):
            # The Fault message itself may have been lost; Status says it all the same.
            self._fail(DeviceFault(f"device is in {self.state.name} (faults: {_flag_names(self.faults)})"))
        if msg.schema_hash != fp.SCHEMA_HASH:
            self._fail(ProtocolMismatch(f"device Status carries schema 0x{msg.schema_hash:04X}"))

    def _on_fault(self, host_s: float, msg: fp.Fault) -> None:
        self.fault_reports.append(msg)
        if not self._armed:
            return  # reported before this session took charge (a boot, an earlier run)
        code = fp.FaultCode(msg.code)
        if code is not fp.FaultCode.RESET:
            what = fp.describe_fault(code, msg.servo, msg.value)
            self._fail(DeviceFault(f"device fault {code.name}: {what}"))
        else:
            self._fail(DeviceFault("the device reset during the run (state lost)"))

    def _on_ack(self, host_s: float, msg: fp.Ack | fp.Nack) -> None:
        with self._cond:
            self._acks[(msg.command_id, msg.seq)] = msg
            accepted_telemetry = isinstance(msg, fp.Ack) and msg.command_id == fp.ConfigureTelemetry.ID
            if accepted_telemetry and msg.seq != self._telemetry_cfg_seq:  # not a retry's second Ack
                self._telemetry_cfg_seq = msg.seq
                self._restart_telemetry(0)
                self._clock_ref = None  # its SampleClock(0) is on its way (or lost)
                if not self._counting:  # the session's own stream begins: count from here
                    self._counting = True
                    self.loss.telemetry_lost = [0] * self.n_servos
                    self.loss.telemetry_received = [0] * self.n_servos
                    self._clock_ref, self._opening_clock = self._opening_clock, None
            self._cond.notify_all()

    def _restart_telemetry(self, first_k: int) -> None:
        """Telemetry (re)starts at sample `first_k`: forget what came before and count from there.
        The device restarts at 0 on an accepted ConfigureTelemetry, so the count starts at its Ack
        and the samples are indexed even if the SampleClock that opens the stream is lost."""
        self._k_unwrap = _Unwrapper(8, behind=SEQ_BEHIND)
        self._k_unwrap.last = first_k - 1  # the next sample is first_k
        self._rows.clear()
        self._row_host.clear()
        self._taken_k = first_k - 1
        self._newest_k = -1  # none received yet
        self._next_k = [first_k] * self.n_servos
        self._from_k = [first_k] * self.n_servos

    def _on_info(self, host_s: float, msg: fp.DeviceInfo) -> None:
        with self._cond:
            self.info = msg
            self._cond.notify_all()

    def _on_limits(self, host_s: float, msg: fp.DeviceLimits) -> None:
        with self._cond:
            self.device_limits[msg.servo] = msg
            self._cond.notify_all()

    def _on_timing(self, host_s: float, msg: fp.DeviceTiming) -> None:
        with self._cond:
            self.timing = msg
            self._cond.notify_all()

    def _on_time_sync(self, host_s: float, msg: fp.TimeSyncResponse) -> None:
        with self._cond:
            sent = self._sync_sent.pop(msg.host_time_us, None)
            if len(self._sync_sent) > 64:
                self._sync_sent.clear()
        if sent is not None:
            self.clock.add(sent, host_s, self._dev_unwrap(msg.device_time_us) * US)
            with self._cond:
                self._cond.notify_all()

    def _on_odometry(self, host_s: float, msg: fp.Odometry) -> None:
        self.odometry.append(
            (self._dev_unwrap(msg.device_time_us) * US, msg.distance_mm * 1e-3, int(msg.event))
        )

    # ------------------------------------------------------------------ telemetry out
    def take_telemetry(self, *, until_complete: bool = True) -> TelemetryFrames:
        """Every sample received since the last call, oldest first, as arrays on the device clock.

        With `until_complete`, the newest sample is held back until a later one arrives (its other
        servo's frame may still be on the wire).
        """
        with self._cond:
            ref = self._clock_ref
            rate = self._rate_hz
            last = self._newest_k - (1 if until_complete else 0)
            ks = sorted(k for k in self._rows if self._taken_k < k <= last)
            rows = [self._rows.pop(k) for k in ks]
            hosts = [self._row_host.pop(k) for k in ks]
            if ks:
                self._taken_k = ks[-1]
        s = self.n_servos
        data = np.array(rows, dtype=float).reshape(len(rows), s, 4)
        k_arr = np.array(ks, dtype=np.int64)
        if ref is not None and rate:
            t = ref[1] + (k_arr - ref[0]) / rate
        else:
            t = np.full(len(ks), math.nan)
        flags = np.where(np.isnan(data[:, :, 3]), -1, np.nan_to_num(data[:, :, 3])).astype(np.int64)
        return TelemetryFrames(
            sample_index=k_arr,
            time_s=t,
            position_m=data[:, :, 0],
            command_m=data[:, :, 1],
            current_a=data[:, :, 2],
            flags=flags,
            host_time_s=np.array(hosts, dtype=float),
        )

    def newest_sample_s(self) -> float | None:
        """Device time of the newest telemetry sample received (None before any)."""
        with self._cond:
            ref, rate = self._clock_ref, self._rate_hz
            if ref is None or not rate or self._newest_k < 0:
                return None
            return ref[1] + (self._newest_k - ref[0]) / rate

    def wait_for_sample(self, device_time_s: float, timeout_s: float) -> bool:
        """Wait until a sample at or after `device_time_s` (device clock) has arrived."""

        def arrived() -> bool:
            if self.failure is not None:
                return True
            ref, rate = self._clock_ref, self._rate_hz
            if ref is None or not rate or self._newest_k < 0:
                return False
            return ref[1] + (self._newest_k - ref[0]) / rate >= device_time_s

        with self._cond:
            return self._cond.wait_for(arrived, timeout_s)


def _nack_detail(kind: type[fp.Message], code: fp.NackCode, detail: int) -> str:
    """A Nack's detail in words, as the spec gives it per code."""
    try:
        if code is fp.NackCode.FAULT_LATCHED:
            if not detail:
                return "a fault is latched: clear it first"
            return f"{fp.FaultCode(detail).name} is latched or persists"
        if code is fp.NackCode.TIME_PAST:
            return "its start time is more than 1 s in the past"
        if code is fp.NackCode.UNKNOWN_COMMAND:
            return "the device does not know this command"
        if code is fp.NackCode.BAD_STATE:
            return f"the device is in {fp.DeviceState(detail).name}"
        if code in (fp.NackCode.LIMIT, fp.NackCode.BAD_SERVO):
            return f"servo {detail}"
        if code is fp.NackCode.BAD_VALUE:
            if detail == 0xFF:
                return "wrong payload length"
            if kind is fp.Start:
                return f"servo {detail} has nothing staged"
            return f"field {kind.FIELDS[detail].name}" if detail < len(kind.FIELDS) else f"detail {detail}"
        if code is fp.NackCode.UNSUPPORTED and fp.Capability(1 << detail).name:
            return f"no capability {fp.Capability(1 << detail).name}"
    except (ValueError, IndexError):
        pass
    return f"detail {detail}"


def _flag_names(flags: fp.FaultFlags) -> str:
    return ", ".join(f.name or "?" for f in fp.FaultFlags if f & flags) or "none"


_HANDLERS: dict[type[fp.Message], Callable[[DeviceSession, float, fp.Message], None]] = {
    fp.Telemetry: DeviceSession._on_telemetry,  # type: ignore[dict-item]
    fp.SampleClock: DeviceSession._on_sample_clock,  # type: ignore[dict-item]
    fp.Status: DeviceSession._on_status,  # type: ignore[dict-item]
    fp.Fault: DeviceSession._on_fault,  # type: ignore[dict-item]
    fp.Ack: DeviceSession._on_ack,  # type: ignore[dict-item]
    fp.Nack: DeviceSession._on_ack,  # type: ignore[dict-item]
    fp.DeviceInfo: DeviceSession._on_info,  # type: ignore[dict-item]
    fp.DeviceLimits: DeviceSession._on_limits,  # type: ignore[dict-item]
    fp.DeviceTiming: DeviceSession._on_timing,  # type: ignore[dict-item]
    fp.TimeSyncResponse: DeviceSession._on_time_sync,  # type: ignore[dict-item]
    fp.Odometry: DeviceSession._on_odometry,  # type: ignore[dict-item]
}
