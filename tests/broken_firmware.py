"""Virtual firmwares each wrong in one way, for the conformance suite's tests.

    python -m tests.broken_firmware KIND      prints the device URI (a pty) first, serves until killed

Each is the real virtual firmware with one behaviour changed, run in its own process on a real pty
as `crawler emulate` runs, so the suite meets it exactly as it meets a board.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import firmware_protocol as fp
from crawler.wiring import sim_params, stiffness_plant_factory
from hal.firmware.device_ports import PtyPort
from hal.firmware.virtual_firmware import VirtualFirmware


class SilentStageShape(VirtualFirmware):
    """Acts on StageShape but never acknowledges it (a refusal of a malformed one still goes out)."""

    def _send(self, msg: fp.Message) -> None:
        if isinstance(msg, fp.Ack) and msg.command_id == fp.StageShape.ID:
            return
        super()._send(msg)


class RetryActsTwice(VirtualFirmware):
    """Has no retry detection: the very same command received again is carried out again."""

    def _handle(self, msg: fp.Message) -> None:
        self.last_command = None
        super()._handle(msg)


@contextmanager
def _seen_as(cfg: Any, **change: Callable[[Any], Any]) -> Iterator[None]:
    """`cfg`'s named fields as each `change` makes them of what was configured, for the length of
    the block: a firmware that misreads one setting, where it acts on it."""
    configured = {name: getattr(cfg, name) for name in change}
    for name, misread in change.items():
        setattr(cfg, name, misread(configured[name]))
    try:
        yield
    finally:
        for name, value in configured.items():
            setattr(cfg, name, value)


def _unlimited(limits: list[float]) -> list[float]:
    return [math.inf] * len(limits)


class _WatchdogTimeout(VirtualFirmware):
    """A firmware whose watchdog times out at `timeout_factor()` times the configured timeout."""

    def timeout_factor(self) -> float:
        return 1.0

    def _housekeeping(self, blk: Any) -> None:
        with _seen_as(self.cfg, watchdog_s=lambda timeout_s: timeout_s * self.timeout_factor()):
            super()._housekeeping(blk)


class LateWatchdog(_WatchdogTimeout):
    """Trips its watchdog at four times the configured timeout."""

    def timeout_factor(self) -> float:
        return 4.0


class DeafWatchdog(_WatchdogTimeout):
    """While RUNNING its watchdog does not hear Heartbeats (only entering RUNNING restarts it) and
    trips at half the configured timeout: it faults while the host's heartbeat is going."""

    def _handle(self, msg: fp.Message) -> None:
        if not (isinstance(msg, fp.Heartbeat) and self.state == fp.DeviceState.RUNNING):
            super()._handle(msg)

    def timeout_factor(self) -> float:
        return 0.5 if self.state == fp.DeviceState.RUNNING else 1.0


class StopKeepsStart(VirtualFirmware):
    """A Stop does not cancel a deferred Start that has not yet committed."""

    def _handle(self, msg: fp.Message) -> None:
        pending = self.pending_start if isinstance(msg, fp.Stop) else None
        super()._handle(msg)
        if pending is not None:
            self.pending_start = pending


class NoDirectWatchdog(_WatchdogTimeout):
    """Arms its watchdog in RUNNING and STOPPING but not in DIRECT (streamed Setpoints)."""

    def timeout_factor(self) -> float:
        return 1e9 if self.state == fp.DeviceState.DIRECT else 1.0  # (never, in practice)


class IgnoresEStop(VirtualFirmware):
    """Does nothing on EStop."""

    def _handle(self, msg: fp.Message) -> None:
        if not isinstance(msg, fp.EStop):
            super()._handle(msg)


class NoSpeedClip(VirtualFirmware):
    """Clips its commands to the travel but not to the speed limit: a Setpoint step is taken in one
    tick."""

    def _limit(self, command: Any) -> tuple[Any, Any]:
        with _seen_as(self.cfg, speed_mm_s=_unlimited):
            return super()._limit(command)


class NoOvercurrent(VirtualFirmware):
    """Flags a current above its limit in Telemetry but never faults on it."""

    def _housekeeping(self, blk: Any) -> None:
        with _seen_as(self.cfg, current_a=_unlimited):
            super()._housekeeping(blk)


class IgnoresDuty(VirtualFirmware):
    """Runs every wave as a pure sinusoid (D = 0.5), whatever duty factor was staged."""

    def _handle(self, msg: fp.Message) -> None:
        super()._handle(dataclasses.replace(msg, duty=0.5) if isinstance(msg, fp.StageShape) else msg)


class StopClearsLatch(VirtualFirmware):
    """A Stop in FAULT or ESTOP returns it to IDLE, as if it were ClearFault."""

    def _handle(self, msg: fp.Message) -> None:
        if isinstance(msg, fp.Stop) and self.state in (fp.DeviceState.FAULT, fp.DeviceState.ESTOP):
            self.state = fp.DeviceState.IDLE
            return
        super()._handle(msg)


class ResetAnyState(VirtualFirmware):
    """Accepts ResetPlant in any state: the robot is placed anew while it runs."""

    def _handle(self, msg: fp.Message) -> None:
        if isinstance(msg, fp.ResetPlant) and self.state != fp.DeviceState.IDLE:
            state, self.state = self.state, fp.DeviceState.IDLE
            try:
                super()._handle(msg)
            finally:
                self.state = state
            return
        super()._handle(msg)


class SlowStatus(VirtualFirmware):
    """Sends Status at half the configured rate."""

    def _housekeeping(self, blk: Any) -> None:
        with _seen_as(self.cfg, status_hz=lambda hz: hz / 2):
            super()._housekeeping(blk)


class NoCommBit(VirtualFirmware):
    """Drops bad frames as it should but never sets the fault bit COMM."""

    def service(self, wait_s: float) -> None:
        super().service(wait_s)
        self.faults &= ~fp.FaultFlags.COMM


class AnyTelemetryRate(VirtualFirmware):
    """Acks a telemetry rate that does not divide its control rate (and keeps the rate it had)."""

    def _handle(self, msg: fp.Message) -> None:
        if (
            isinstance(msg, fp.ConfigureTelemetry)
            and msg.rate_hz
            and round(1 / (msg.rate_hz * self.dt)) * (msg.rate_hz * self.dt) != 1.0
        ):
            self._send(fp.Ack(command_id=fp.ConfigureTelemetry.ID, seq=msg.seq))
            return
        super()._handle(msg)


class LateStartWaits(VirtualFirmware):
    """Compares start times unsigned: a Start a little in the past waits for the clock to wrap
    (about 71 minutes), where the spec commits it at once."""

    def _handle(self, msg: fp.Message) -> None:
        super()._handle(msg)
        if isinstance(msg, fp.Start) and msg.start_time_us and self.pending_start is not None:
            at, mask = self.pending_start
            late_s = (round(self.now_s * 1e6) - msg.start_time_us) % (1 << 32) * 1e-6
            if 0 < late_s <= 1.0:
                self.pending_start = (at + (1 << 32) * 1e-6 - late_s, mask)


class RestartOnRetarget(VirtualFirmware):
    """Takes a Start while RUNNING as one from rest: the oscillators begin again at a = 0, φ = p."""

    def _commit_start(self) -> None:
        if self.state in (fp.DeviceState.RUNNING, fp.DeviceState.STOPPING):
            self.state = fp.DeviceState.IDLE
        super()._commit_start()


class CorruptingPort(PtyPort):
    """Flips one bit in every 400th Telemetry frame it sends (the CRC then fails at the host)."""

    EVERY = 400

    def __init__(self) -> None:
        super().__init__()
        self._telemetry_sent = 0

    def _encode(self, msg: fp.Message) -> bytes:
        raw = super()._encode(msg)
        if isinstance(msg, fp.Telemetry):
            self._telemetry_sent += 1
            if self._telemetry_sent % self.EVERY == 0:
                b = bytearray(raw)
                b[3] ^= 0x10
                return bytes(b)
        return raw


class MutingPort(PtyPort):
    """Sends no Telemetry or SampleClock once the stream has run MUTE_AFTER_S (wall) from its first
    sample; Status, Acks and all else go on (a stream that stops while the device lives)."""

    MUTE_AFTER_S = 1.5

    def __init__(self) -> None:
        super().__init__()
        self._first: float | None = None

    def _encode(self, msg: fp.Message) -> bytes:
        if isinstance(msg, fp.Telemetry | fp.SampleClock):
            now = time.monotonic()
            self._first = now if self._first is None else self._first
            if now - self._first > self.MUTE_AFTER_S:
                return b""
        return super()._encode(msg)


class EarlyClockPort(PtyPort):
    """Stamps every SampleClock 50 ms early against its own TimeSync clock: the samples' times, read
    through it, put an EStop's effect before the EStop was sent (the issue's −43.9 ms)."""

    def _encode(self, msg: fp.Message) -> bytes:
        if isinstance(msg, fp.SampleClock):
            msg = dataclasses.replace(msg, device_time_us=(msg.device_time_us - 50_000) % 2**32)
        return super()._encode(msg)


KINDS: dict[str, type[VirtualFirmware]] = {
    "silent-stage-shape": SilentStageShape,
    "retry-acts-twice": RetryActsTwice,
    "late-watchdog": LateWatchdog,
    "deaf-watchdog": DeafWatchdog,
    "stop-keeps-start": StopKeepsStart,
    "ignores-estop": IgnoresEStop,
    "no-direct-watchdog": NoDirectWatchdog,
    "no-speed-clip": NoSpeedClip,
    "no-overcurrent": NoOvercurrent,
    "ignores-duty": IgnoresDuty,
    "stop-clears-latch": StopClearsLatch,
    "slow-status": SlowStatus,
    "no-comm-bit": NoCommBit,
    "any-telemetry-rate": AnyTelemetryRate,
    "late-start-waits": LateStartWaits,
    "restart-on-retarget": RestartOnRetarget,
    "reset-any-state": ResetAnyState,
    "corrupts-telemetry": VirtualFirmware,
    "mutes-telemetry": VirtualFirmware,
    "early-sample-clock": VirtualFirmware,
}
PORTS: dict[str, type[PtyPort]] = {
    "corrupts-telemetry": CorruptingPort,
    "mutes-telemetry": MutingPort,
    "early-sample-clock": EarlyClockPort,
}


def main(argv: list[str]) -> int:
    if len(argv) != 1 or argv[0] not in KINDS:
        print(f"usage: python -m tests.broken_firmware {'|'.join(KINDS)}", file=sys.stderr)
        return 2
    kind = argv[0]
    port = PORTS.get(kind, PtyPort)()
    firmware = KINDS[kind](port, stiffness_plant_factory(sim_params()), speed=1.0)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(port.describe(), flush=True)
    try:
        firmware.run(stop)
    finally:
        port.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
