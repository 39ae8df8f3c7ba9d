"""Known answers for the virtual firmware, on its own clock: the watchdog at its edges, the retry
rule, Start's time rules and limits, the streams' rates and contents — what docs/protocol.md asks of
every firmware, pinned by exact tick counts and values worked out by hand in each test.

The firmware runs on a real pty (nothing reads the host end here) and is stepped from the test:
`_handle` takes a decoded command as the main loop would, `_advance(n)` runs n control periods of
1 ms. What it sends is read where it leaves the firmware (the port's `write`). The plant is an exact
one written for these tests: each slider is where it was commanded, its current is proportional
to its position, and the robot travels 1 mm per tick, so every number sent is known in advance.
"""

from __future__ import annotations

import io
import json
import math
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest

import firmware_protocol as fp
from hal.firmware.device_ports import FaultPlan, PtyPort
from hal.firmware.virtual_firmware import (
    DEFAULT_MAXIMA,
    FIRMWARE_VERSION,
    VirtualFirmware,
    _clip_i16,
    _unwrap_near,
)
from tests.emulator import emulator
from tests.plant_records import Block, State

S = fp.DeviceState
M = TypeVar("M", bound=fp.Message)
DT_S = 0.001
AMPS_PER_M = 200.0  # the exact plant's current: 10 mm → 2 A
METRES_PER_TICK = 0.001  # the exact plant's travel: 1 mm per tick, 1 m/s


class ExactPlant:
    """Sliders exactly where commanded, current = 200 A/m × position, travel 1 mm per tick."""

    n_servos = 2
    dt_s = DT_S

    def __init__(self, stiffness_n_per_mm: float | None = None) -> None:
        self.stiffness_n_per_mm = stiffness_n_per_mm
        self.steps = 0
        self.seed: int | None = None
        self.position_m = np.zeros(2)

    def reset(self, seed: int | None = None) -> None:
        self.seed, self.steps, self.position_m = seed, 0, np.zeros(2)

    def set_setpoints(self, position_m: np.ndarray) -> None:
        self.position_m = np.array(position_m, dtype=float)

    def step(self, n: int = 1) -> None:
        self.steps += n

    def step_block(self, setpoint_m: np.ndarray) -> Block:
        n = len(setpoint_m)
        ticks = self.steps + 1 + np.arange(n)
        self.steps += n
        self.position_m = np.array(setpoint_m[-1], dtype=float)
        zeros = np.zeros((n, 2))
        return Block(
            time_s=ticks * DT_S,
            setpoint_m=np.array(setpoint_m),
            position_m=np.array(setpoint_m),
            current_a=AMPS_PER_M * np.array(setpoint_m),
            force_n=zeros,
            body_x_m=zeros,
            distance_m=ticks * METRES_PER_TICK,
            spring_deflection_m=np.zeros(n),
            foot_slip_m=zeros,
        )

    def state(self) -> State:
        return State(
            self.steps * DT_S,
            self.position_m.copy(),
            AMPS_PER_M * self.position_m,
            self.steps * METRES_PER_TICK,
        )


class RecordingPort(PtyPort):
    """A real pty; every message the firmware sends is also kept, in order, in `out`."""

    def __init__(self, faults: FaultPlan | None = None) -> None:
        super().__init__(faults)
        self.out: list[fp.Message] = []

    def write(self, msgs: list[fp.Message]) -> None:
        self.out += msgs
        super().write(msgs)


class Device:
    """The virtual firmware driven tick by tick."""

    def __init__(self, faults: FaultPlan | None = None, speed: float = 1.0, **kwargs: Any) -> None:
        self.port = RecordingPort(faults)
        self.plants: list[ExactPlant] = []

        def make(stiffness: float | None) -> ExactPlant:
            self.plants.append(ExactPlant(stiffness))
            return self.plants[-1]

        self.fw = VirtualFirmware(self.port, make, speed=speed, **kwargs)
        self.fw._flush()
        self.seq = 100
        self.mark = 0

    def send(self, msg: fp.Message) -> list[fp.Message]:
        """Hand the firmware one message; what it answered."""
        self.mark = len(self.port.out)
        self.fw._handle(msg)
        self.fw._flush()
        return self.port.out[self.mark :]

    def cmd(self, kind: type[fp.Message], **fields: Any) -> fp.Message:
        """An acked command with the next seq; its one answer (Ack or Nack)."""
        self.seq += 1
        answers = [m for m in self.send(kind(seq=self.seq, **fields)) if isinstance(m, fp.Ack | fp.Nack)]
        assert len(answers) == 1, answers
        assert answers[0].seq == self.seq and answers[0].command_id == kind.ID
        return answers[0]

    def ack(self, kind: type[fp.Message], **fields: Any) -> None:
        reply = self.cmd(kind, **fields)
        assert isinstance(reply, fp.Ack), reply

    def nack(self, kind: type[fp.Message], **fields: Any) -> tuple[fp.NackCode, int]:
        reply = self.cmd(kind, **fields)
        assert isinstance(reply, fp.Nack), reply
        return fp.NackCode(reply.error), reply.detail

    def run(self, ticks: int, block: int = 1) -> list[fp.Message]:
        """Advance `ticks` control periods in blocks of `block`; what was sent meanwhile."""
        self.mark = len(self.port.out)
        while ticks > 0:
            self.fw._advance(min(block, ticks))
            self.fw._flush()
            ticks -= block
        return self.port.out[self.mark :]

    def sent(self, kind: type[M], since: int = 0) -> list[M]:
        return [m for m in self.port.out[since:] if isinstance(m, kind)]

    def stage(
        self,
        amplitude_mm: float = 5.0,
        frequency_hz: float = 1.0,
        duty: float = 0.5,
        offset_mm: float = 0.0,
        alpha_per_s: float = 1.0,
        servos: tuple[int, ...] = (0, 1),
    ) -> None:
        for servo in servos:
            self.ack(
                fp.StageWaveform,
                servo=servo,
                amplitude_mm=amplitude_mm,
                frequency_hz=frequency_hz,
                phase_deg=180.0 * servo,
            )
            self.ack(
                fp.StageShape,
                servo=servo,
                offset_mm=offset_mm,
                duty=duty,
                coupling_per_s=0.0,
                alpha_per_s=alpha_per_s,
            )

    def start_running(self) -> None:
        """Stage both servos and Start now; RUNNING after the next tick."""
        self.stage()
        self.ack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=0)
        self.run(1)
        assert self.fw.state is S.RUNNING

    def close(self) -> None:
        self.port.close()


@pytest.fixture
def dev() -> Iterator[Device]:
    d = Device()
    yield d
    d.close()


def _watchdog_faults(dev: Device, since: int = 0) -> list[fp.Fault]:
    return [f for f in dev.sent(fp.Fault, since) if f.code == fp.FaultCode.WATCHDOG]


# ---------------------------------------------------------------------------------- watchdog


@pytest.mark.parametrize("block", [1, 2, 700])
def test_watchdog_trips_one_tick_after_its_500_ms_timeout_never_before(dev: Device, block: int) -> None:
    """At power-on the timeout is 500 ms. 'More than the timeout' since the window restarted: at
    exactly 500 ticks of 1 ms the device still runs, at 501 it trips (Fault WATCHDOG, value 501 ms,
    the WATCHDOG bit, FAULT) — and a block of 700 ticks is split at the deadline, not checked late."""
    dev.start_running()
    dev.send(fp.Heartbeat(seq=7))
    restart = dev.fw.tick
    if block == 700:
        dev.run(700, block=700)
        (trip,) = _watchdog_faults(dev)
        assert trip.value == 501 and trip.servo == 0xFF
        # the servos were stopped at the trip: the last Telemetry-free block holds where tick 501 left them
        assert dev.fw.state is S.FAULT
        return
    dev.run(500, block=block)
    assert dev.fw.tick - restart == 500
    assert dev.fw.state is S.RUNNING and not _watchdog_faults(dev)
    dev.run(1)
    (trip,) = _watchdog_faults(dev)
    assert trip.value == 501  # ms since the last restart (the FaultCode's unit)
    assert dev.fw.state is S.FAULT
    assert dev.fw.faults & fp.FaultFlags.WATCHDOG


def test_watchdog_at_the_configured_timeout_250_ms(dev: Device) -> None:
    """ConfigureWatchdog 250 ms (what the crawler host sets): runs at 250 ms, trips at 251 ms; a
    watchdog 50 % late (375 ms) or early fails here."""
    dev.ack(fp.ConfigureWatchdog, timeout_ms=250)
    dev.start_running()  # entering RUNNING restarted the window one tick ago, at the Start
    dev.run(249)
    assert dev.fw.state is S.RUNNING
    dev.run(1)
    (trip,) = _watchdog_faults(dev)
    assert trip.value == 251 and dev.fw.state is S.FAULT


def test_watchdog_is_disarmed_in_idle_estop_and_fault(dev: Device) -> None:
    """Armed only in RUNNING, STOPPING and DIRECT: 3 s alone in IDLE, then in ESTOP, then in FAULT
    (after one trip) never trip it again."""
    dev.run(3000, block=100)
    assert dev.fw.state is S.IDLE and not _watchdog_faults(dev)
    dev.send(fp.EStop())
    dev.run(3000, block=100)
    assert dev.fw.state is S.ESTOP and not _watchdog_faults(dev)
    dev.ack(fp.ClearFault)
    dev.start_running()
    dev.run(3000, block=100)
    assert dev.fw.state is S.FAULT and len(_watchdog_faults(dev)) == 1


def test_watchdog_is_armed_while_stopping(dev: Device) -> None:
    """STOPPING (amplitudes decaying at α = 1/s: seconds) is armed: 501 ms after the last
    Heartbeat it trips though the robot is only coming to rest."""
    dev.start_running()
    dev.send(fp.Heartbeat(seq=1))
    dev.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
    dev.run(500)
    assert dev.fw.state is S.STOPPING
    dev.run(1)
    assert [f.value for f in _watchdog_faults(dev)] == [501]


def test_watchdog_is_armed_in_direct_from_the_first_setpoint(dev: Device) -> None:
    """The first Setpoint enters DIRECT and restarts the window; later Setpoints do not."""
    dev.run(300)  # IDLE: whatever time passes here does not count
    dev.send(fp.Setpoint(servo=0, seq=0, position_mm=1.0))
    assert dev.fw.state is S.DIRECT
    dev.run(400)
    dev.send(fp.Setpoint(servo=0, seq=1, position_mm=2.0))
    dev.run(100)
    assert dev.fw.state is S.DIRECT
    dev.run(1)
    assert [f.value for f in _watchdog_faults(dev)] == [501]


RESTARTS = {
    "Heartbeat": lambda d: d.send(fp.Heartbeat(seq=3)),
    "ClearFault": lambda d: d.ack(fp.ClearFault),
    "ConfigureWatchdog": lambda d: d.ack(fp.ConfigureWatchdog, timeout_ms=500),
}
DOES_NOT_RESTART = {
    "TimeSyncRequest": lambda d: d.send(fp.TimeSyncRequest(host_time_us=5)),
    "GetInfo": lambda d: d.send(fp.GetInfo()),
    "StageWaveform": lambda d: d.ack(
        fp.StageWaveform, servo=0, amplitude_mm=4.0, frequency_hz=1.0, phase_deg=0.0
    ),
    "Start while running": lambda d: d.ack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=0),
    "Stop": lambda d: d.send(fp.Stop(servo_mask=fp.ALL_SERVOS)),
    "a refused ConfigureLimits": lambda d: d.nack(
        fp.ConfigureLimits, servo=0, travel_mm=99.0, current_a=1.0, speed_mm_s=1.0
    ),
}


@pytest.mark.parametrize("event", list(RESTARTS))
def test_these_restart_the_watchdog_window(dev: Device, event: str) -> None:
    """Restarted 400 ms into the window, the watchdog trips 501 ms after that restart."""
    dev.start_running()
    dev.send(fp.Heartbeat(seq=1))
    dev.run(400)
    RESTARTS[event](dev)
    dev.run(500)
    assert dev.fw.state is S.RUNNING, event
    dev.run(1)
    assert [f.value for f in _watchdog_faults(dev)] == [501]


@pytest.mark.parametrize("event", list(DOES_NOT_RESTART))
def test_these_do_not_restart_the_watchdog_window(dev: Device, event: str) -> None:
    """Anything else 400 ms into the window leaves the deadline where it was: 501 ms after the
    Heartbeat."""
    dev.start_running()
    dev.send(fp.Heartbeat(seq=1))
    dev.run(400)
    DOES_NOT_RESTART[event](dev)
    dev.run(100)
    assert not _watchdog_faults(dev), event
    dev.run(1)
    assert [f.value for f in _watchdog_faults(dev)] == [501]


def test_a_retried_configure_watchdog_does_not_restart_the_window(dev: Device) -> None:
    """The very same ConfigureWatchdog again is answered, not acted on: no second restart."""
    dev.start_running()
    dev.send(fp.Heartbeat(seq=1))
    dev.run(100)
    (ack,) = dev.send(fp.ConfigureWatchdog(seq=50, timeout_ms=300))  # acted: restarts the window
    assert ack == fp.Ack(command_id=fp.ConfigureWatchdog.ID, seq=50)
    dev.run(200)
    (again,) = dev.send(fp.ConfigureWatchdog(seq=50, timeout_ms=300))  # its retry: answered only
    assert again == ack
    dev.run(100)
    assert dev.fw.state is S.RUNNING
    dev.run(1)
    assert [f.value for f in _watchdog_faults(dev)] == [301]  # 301 ms after the first one


# ---------------------------------------------------------------------------------- retries


def test_a_retry_is_answered_again_and_not_acted_on(dev: Device) -> None:
    """ConfigureTelemetry restarts telemetry at sample 0 with a SampleClock. Its retry (same id, seq,
    payload) gets the identical Ack and the stream runs on: no second SampleClock(0)."""
    dev.seq = 41
    (ack,) = dev.send(fp.ConfigureTelemetry(seq=42, rate_hz=500, servo_mask=0xFF, status_rate_hz=10))
    assert ack == fp.Ack(command_id=fp.ConfigureTelemetry.ID, seq=42)
    dev.run(100)  # 500 Hz at 1 ms ticks: a sample every 2 ticks, 50 samples
    (retry,) = dev.send(fp.ConfigureTelemetry(seq=42, rate_hz=500, servo_mask=0xFF, status_rate_hz=10))
    assert retry == ack
    dev.run(10)
    clocks = dev.sent(fp.SampleClock)
    assert [c.sample_index for c in clocks] == [0]
    assert [t.seq for t in dev.sent(fp.Telemetry) if t.servo == 0] == list(range(55))


def test_the_same_seq_with_another_payload_is_a_new_command(dev: Device) -> None:
    """Same id and seq but another rate: not a retry, so it acts (telemetry restarts at 250 Hz)."""
    dev.send(fp.ConfigureTelemetry(seq=42, rate_hz=500, servo_mask=0xFF, status_rate_hz=10))
    dev.run(100)
    mark = len(dev.port.out)
    (ack,) = dev.send(fp.ConfigureTelemetry(seq=42, rate_hz=250, servo_mask=0xFF, status_rate_hz=10))
    assert ack == fp.Ack(command_id=fp.ConfigureTelemetry.ID, seq=42)
    dev.run(40)  # 250 Hz: every 4 ticks, 10 samples from 0
    assert [c.sample_index for c in dev.sent(fp.SampleClock, mark)] == [0]
    assert [t.seq for t in dev.sent(fp.Telemetry, mark) if t.servo == 1] == list(range(10))


def test_the_same_seq_and_payload_of_another_command_is_a_new_command(dev: Device) -> None:
    """The last command answered was ConfigureWatchdog seq 9; a ClearFault with seq 9 is another
    command (another id), so it acts: the EStop between is cleared."""
    dev.send(fp.ConfigureWatchdog(seq=9, timeout_ms=500))
    dev.send(fp.EStop())
    assert dev.send(fp.ClearFault(seq=9)) == [fp.Ack(command_id=fp.ClearFault.ID, seq=9)]
    assert dev.fw.state is S.IDLE


def test_a_retried_clear_fault_does_not_clear_a_later_estop(dev: Device) -> None:
    """Acting twice would clear what the host never cleared: the repeat is answered with the first
    Ack, and the ESTOP that came between stays latched."""
    dev.send(fp.EStop())
    (ack,) = dev.send(fp.ClearFault(seq=5))
    assert isinstance(ack, fp.Ack) and dev.fw.state is S.IDLE
    dev.send(fp.EStop())
    (again,) = [m for m in dev.send(fp.ClearFault(seq=5)) if isinstance(m, fp.Ack | fp.Nack)]
    assert again == ack
    assert dev.fw.state is S.ESTOP and dev.fw.faults & fp.FaultFlags.ESTOP


def test_a_retried_refusal_is_refused_the_same_way(dev: Device) -> None:
    dev.seq = 0
    code, detail = dev.nack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=0)
    assert (code, detail) == (fp.NackCode.BAD_VALUE, 0)  # servo 0 has nothing staged
    first = dev.port.out[-1]
    dev.stage()
    dev.seq = 0
    (again,) = dev.send(fp.Start(seq=1, servo_mask=fp.ALL_SERVOS, start_time_us=0))
    assert isinstance(again, fp.Ack)  # the staging came between: it is not the last command any more
    assert first != again


# ---------------------------------------------------------------------------------- Start


def test_a_start_in_the_future_commits_at_its_exact_tick(dev: Device) -> None:
    """Start at device time now + 100 ms: IDLE until that tick, RUNNING from it; the Ack comes at
    once (staged, not yet in effect)."""
    dev.run(1000)
    dev.stage()
    at_us = dev.fw.tick * 1000 + 100_000
    dev.ack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=at_us)
    dev.run(100)
    assert dev.fw.state is S.IDLE and dev.fw.tick * 1000 == at_us
    dev.run(1)
    assert dev.fw.state is S.RUNNING
    assert dev.fw.first_start_s == pytest.approx(at_us * 1e-6)


def test_a_start_up_to_one_second_late_commits_at_once_later_is_time_past(dev: Device) -> None:
    """d = start − now on the wrapping clock: −1 000 000 µs ≤ d < 0 commits at once; d < −1 s is
    refused TIME_PAST; the device clock is at 2.000 s here."""
    dev.run(2000, block=500)
    dev.stage()
    assert dev.nack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=999_999) == (fp.NackCode.TIME_PAST, 0)
    assert dev.fw.pending_start is None
    dev.ack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=1_000_000)
    dev.run(1)
    assert dev.fw.state is S.RUNNING


def test_a_start_across_the_32_bit_wrap_of_the_device_clock(dev: Device) -> None:
    """At device time 2^32 µs − 50 ms (just before the wrap), a Start for 2^32 + 50 ms arrives as
    50 000 µs (wrapped): it is 100 ms ahead, not 71 minutes in the past."""
    wrap_ticks = (1 << 32) // 1000
    dev.fw.tick = wrap_ticks - 50  # the clock about to wrap (time is injectable: the tick counter)
    dev.stage()
    dev.ack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=(wrap_ticks + 50) * 1000 % (1 << 32))
    dev.run(100)
    assert dev.fw.state is S.IDLE
    dev.run(1)
    assert dev.fw.state is S.RUNNING


def test_start_refusals_name_the_servo_and_the_reason(dev: Device) -> None:
    # nothing staged on servo 1 (servo 0 staged): BAD_VALUE, detail 1
    dev.stage(servos=(0,))
    assert dev.nack(fp.Start, servo_mask=0b11, start_time_us=0) == (fp.NackCode.BAD_VALUE, 1)
    dev.ack(fp.Start, servo_mask=0b01, start_time_us=0)  # only servo 0 selected: fine
    dev.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
    dev.run(1)
    # from DIRECT: BAD_STATE with the state (4)
    dev.fw.state = S.IDLE
    dev.send(fp.Setpoint(servo=0, seq=0, position_mm=0.0))
    assert dev.nack(fp.Start, servo_mask=0b01, start_time_us=0) == (fp.NackCode.BAD_STATE, 4)


@pytest.mark.parametrize(
    ("amplitude_mm", "offset_mm", "refused"),
    [(10.0, 5.0, False), (10.0, 5.01, True), (10.0, -5.01, True), (15.0, 0.0, False), (15.01, 0.0, True)],
)
def test_start_travel_check_at_its_boundary(
    dev: Device, amplitude_mm: float, offset_mm: float, refused: bool
) -> None:
    """|O| + A ≤ travel (15 mm, the maxima) is accepted; 0.01 mm more is refused LIMIT, servo 0."""
    dev.stage(amplitude_mm=amplitude_mm, offset_mm=offset_mm, frequency_hz=0.5)
    reply = dev.cmd(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=0)
    if refused:
        assert isinstance(reply, fp.Nack) and (reply.error, reply.detail) == (fp.NackCode.LIMIT, 0)
    else:
        assert isinstance(reply, fp.Ack)


@pytest.mark.parametrize(
    ("duty", "refused"),
    # peak speed 2π·f·A / (2·min(D, 1 − D)) with f 2 Hz, A 10 mm: D 0.5 → 125.66 mm/s;
    # D 0.3 → 209.4; D 0.7 → min(0.7, 0.3) = 0.3 → 209.4 too (the faster half of the stroke)
    [(0.5, False), (0.3, True), (0.7, True), (0.36, False)],  # D 0.36 → 174.5
)
def test_start_speed_check_uses_the_duty_factor(dev: Device, duty: float, refused: bool) -> None:
    for servo in (0, 1):
        dev.ack(fp.ConfigureLimits, servo=servo, travel_mm=15.0, current_a=10.0, speed_mm_s=200.0)
    dev.stage(amplitude_mm=10.0, frequency_hz=2.0, duty=duty)
    reply = dev.cmd(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=0)
    assert isinstance(reply, fp.Nack) is refused
    if refused:
        assert (reply.error, reply.detail) == (fp.NackCode.LIMIT, 0)  # type: ignore[union-attr]


def test_start_speed_check_boundary_is_inclusive(dev: Device) -> None:
    """2π·2·10 / (2·0.5) = 125.66 mm/s: a limit of 125.7 accepts it, 125.6 refuses it (servo 1's)."""
    dev.ack(fp.ConfigureLimits, servo=1, travel_mm=15.0, current_a=10.0, speed_mm_s=125.6)
    dev.stage(amplitude_mm=10.0, frequency_hz=2.0)
    assert dev.nack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=0) == (fp.NackCode.LIMIT, 1)
    dev.ack(fp.ConfigureLimits, servo=1, travel_mm=15.0, current_a=10.0, speed_mm_s=125.7)
    dev.ack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=0)


def test_stop_cancels_a_start_not_yet_committed(dev: Device) -> None:
    dev.stage()
    dev.ack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=50_000)
    dev.send(fp.Stop(servo_mask=0))  # whatever its mask
    dev.run(200)
    assert dev.fw.state is S.IDLE and dev.fw.first_start_s is None


def test_running_waveform_and_soft_stop(dev: Device) -> None:
    """From IDLE a servo starts at a = 0 and its measured position; a Start while running retargets
    (the amplitude moves towards the new target at α); Stop decays to < 1 µm, then IDLE, holding."""
    dev.ack(fp.ConfigureWatchdog, timeout_ms=10000)  # no heartbeats here
    dev.stage(amplitude_mm=10.0, frequency_hz=1.0, alpha_per_s=10.0)
    dev.ack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=0)
    dev.run(1)
    assert dev.fw.state is S.RUNNING
    # a(t) = A (1 − e^(−α t)): after 1 s, 10 mm × (1 − e^−10) = 9.99955 mm
    dev.run(999)
    assert dev.fw.osc.amplitude_m[0] == pytest.approx(10e-3 * (1 - np.exp(-10.0)), rel=1e-9)
    dev.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
    assert dev.fw.state is S.STOPPING
    # 10 mm → 1 µm at α = 10/s: ln(10⁴)/10 = 0.92 s
    dev.run(900, block=2)
    assert dev.fw.state is S.STOPPING
    dev.run(40, block=2)
    assert dev.fw.state is S.IDLE
    held = dev.fw.hold.copy()
    dev.run(100)
    assert np.array_equal(dev.plants[-1].position_m, held)


# ---------------------------------------------------------------------------------- e-stop, faults


def test_estop_latches_sends_one_fault_and_refuses_commands(dev: Device) -> None:
    dev.start_running()
    assert fp.Fault(code=fp.FaultCode.ESTOP, servo=0xFF, value=0) in dev.send(fp.EStop())
    assert not dev.send(fp.EStop())  # already e-stopped: no second Fault
    assert [f for f in dev.sent(fp.Fault) if f.code == fp.FaultCode.ESTOP] == [
        fp.Fault(code=fp.FaultCode.ESTOP, servo=0xFF, value=0)
    ]
    assert dev.fw.state is S.ESTOP and dev.fw.faults == fp.FaultFlags.RESET | fp.FaultFlags.ESTOP
    # only ESTOP latched (RESET is informational): the detail is FaultCode ESTOP = 8
    assert dev.nack(fp.StageWaveform, servo=0, amplitude_mm=1.0, frequency_hz=1.0, phase_deg=0.0) == (
        fp.NackCode.FAULT_LATCHED,
        int(fp.FaultCode.ESTOP),
    )
    dev.send(fp.Setpoint(servo=0, seq=0, position_mm=3.0))  # ignored
    dev.send(fp.Stop(servo_mask=fp.ALL_SERVOS))  # changes nothing
    assert dev.fw.state is S.ESTOP
    dev.fw.faults |= fp.FaultFlags.OVERCURRENT  # two stopping faults: detail 0
    assert dev.nack(fp.ConfigureWatchdog, timeout_ms=100) == (fp.NackCode.FAULT_LATCHED, 0)
    dev.ack(fp.ClearFault)
    assert dev.fw.state is S.IDLE and dev.fw.faults == fp.FaultFlags(0)


def test_telemetry_flags_in_each_state(dev: Device) -> None:
    dev.ack(fp.ConfigureTelemetry, rate_hz=1000, servo_mask=fp.ALL_SERVOS, status_rate_hz=10)
    flags = []
    for step in ("idle", "running", "estop", "direct"):
        if step == "running":
            dev.start_running()
        elif step == "estop":
            dev.send(fp.EStop())
        elif step == "direct":
            dev.ack(fp.ClearFault)
            dev.send(fp.Setpoint(servo=0, seq=0, position_mm=20.0))  # beyond the 15 mm travel
        out = dev.run(2)
        flags.append(
            fp.ServoFlags([t for t in out if isinstance(t, fp.Telemetry) and t.servo == 0][-1].flags)
        )
    F = fp.ServoFlags
    assert flags == [F.ENABLED, F.ENABLED | F.OSCILLATING, F(0), F.ENABLED | F.DIRECT | F.LIMITED]


def test_overcurrent_faults_with_the_current_in_ma(dev: Device) -> None:
    """Current limit 1 A; the exact plant draws 200 A/m: 5 mm is 1.0 A, at the limit (only above it
    is over). The command climbs at the 100 mm/s speed limit, 0.1 mm a tick: the first tick past
    5 mm is 5.1 mm, 1.02 A → Fault OVERCURRENT, servo 0, value 1020 mA; FAULT; the FAULT flag in
    later Telemetry."""
    dev.ack(fp.ConfigureLimits, servo=0, travel_mm=15.0, current_a=1.0, speed_mm_s=100.0)
    dev.ack(fp.ConfigureTelemetry, rate_hz=1000, servo_mask=0b01, status_rate_hz=10)
    dev.send(fp.Setpoint(servo=0, seq=0, position_mm=5.0))  # 200 A/m × 5 mm = 1.0 A: at the limit, fine
    dev.run(60)
    assert dev.fw.state is S.DIRECT
    assert dev.sent(fp.Telemetry)[-1].current_a == pytest.approx(1.0)
    assert fp.ServoFlags(dev.sent(fp.Telemetry)[-1].flags) == fp.ServoFlags.ENABLED | fp.ServoFlags.DIRECT
    dev.send(fp.Setpoint(servo=0, seq=1, position_mm=6.0))
    dev.run(1)
    assert dev.sent(fp.Fault)[-1] == fp.Fault(code=fp.FaultCode.OVERCURRENT, servo=0, value=1020)
    assert dev.fw.state is S.FAULT
    assert dev.fw.faults == fp.FaultFlags.RESET | fp.FaultFlags.OVERCURRENT
    dev.run(1)
    flags = fp.ServoFlags(dev.sent(fp.Telemetry)[-1].flags)
    assert flags == fp.ServoFlags.ENABLED | fp.ServoFlags.OVERCURRENT | fp.ServoFlags.FAULT
    assert all(t.servo == 0 for t in dev.sent(fp.Telemetry))  # mask 0b01: servo 0 only


def test_commands_are_clipped_to_the_speed_limit_and_the_travel_flagged_limited(dev: Device) -> None:
    """Travel 3 mm, speed 50 mm/s: a Setpoint 2 mm away is reached at 0.05 mm a tick, in 40 ticks,
    each flagged LIMITED, then held unflagged; a Setpoint at 5 mm climbs the same way and stops at
    the 3 mm travel, flagged LIMITED for as long as it is asked for."""
    dev.ack(fp.ConfigureLimits, servo=0, travel_mm=3.0, current_a=1.0, speed_mm_s=50.0)
    dev.ack(fp.ConfigureTelemetry, rate_hz=1000, servo_mask=0b01, status_rate_hz=10)
    dev.run(5)
    dev.send(fp.Setpoint(servo=0, seq=0, position_mm=2.0))
    ramp = [t for t in dev.run(45) if isinstance(t, fp.Telemetry)]
    commands = [t.command_mm for t in ramp]
    limited = [bool(t.flags & fp.ServoFlags.LIMITED) for t in ramp]
    assert commands[:3] == pytest.approx([0.05, 0.10, 0.15]) and commands[39:] == pytest.approx([2.0] * 6)
    assert limited[:39] == [True] * 39 and limited[40:] == [False] * 5
    dev.send(fp.Setpoint(servo=0, seq=1, position_mm=5.0))
    beyond = [t for t in dev.run(40) if isinstance(t, fp.Telemetry)]
    assert beyond[0].command_mm == pytest.approx(2.05) and beyond[19].command_mm == pytest.approx(3.0)
    assert [t.command_mm for t in beyond[19:]] == pytest.approx([3.0] * 21)
    assert all(t.flags & fp.ServoFlags.LIMITED for t in beyond)


@pytest.mark.parametrize("block", [2, 20])
def test_the_clips_hold_in_the_blocks_the_firmware_runs(dev: Device, block: int) -> None:
    """The same limits in blocks of 2 ticks (real time) and of 20 (a late device catching up,
    hal.pacing): a Setpoint from +2 mm to −2 mm ramps down through zero at 0.05 mm a tick, LIMITED
    until it arrives; one to 5 mm climbs at 0.05 mm a tick to the 3 mm travel and stays there,
    LIMITED throughout (the travel clip, then both at once). Then running a 5 mm, 1 Hz wave (peak
    31.4 mm/s) with the speed limit lowered to 10 mm/s: no two ticks' commands are more than
    0.01 mm apart (0.02 in telemetry's 0.01 mm steps), inside a block or across one."""
    dev.ack(fp.ConfigureLimits, servo=0, travel_mm=3.0, current_a=1.0, speed_mm_s=50.0)
    dev.ack(fp.ConfigureTelemetry, rate_hz=1000, servo_mask=0b01, status_rate_hz=10)
    dev.run(4, block)
    dev.send(fp.Setpoint(servo=0, seq=0, position_mm=2.0))
    dev.run(60, block)
    dev.send(fp.Heartbeat(seq=1))
    dev.send(fp.Setpoint(servo=0, seq=1, position_mm=-2.0))
    down = [t for t in dev.run(100, block) if isinstance(t, fp.Telemetry)]
    assert [t.command_mm for t in down[:80]] == pytest.approx([2.0 - 0.05 * (k + 1) for k in range(80)])
    assert [t.command_mm for t in down[80:]] == pytest.approx([-2.0] * 20)
    assert all(t.flags & fp.ServoFlags.LIMITED for t in down[:79])
    assert not any(t.flags & fp.ServoFlags.LIMITED for t in down[80:])
    dev.send(fp.Heartbeat(seq=2))
    dev.send(fp.Setpoint(servo=0, seq=2, position_mm=5.0))
    up = [t for t in dev.run(140, block) if isinstance(t, fp.Telemetry)]
    assert [t.command_mm for t in up[:100]] == pytest.approx([-2.0 + 0.05 * (k + 1) for k in range(100)])
    assert [t.command_mm for t in up[100:]] == pytest.approx([3.0] * 40)
    assert all(t.flags & fp.ServoFlags.LIMITED for t in up)
    dev.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
    dev.run(block, block)
    dev.ack(fp.ConfigureLimits, servo=0, travel_mm=15.0, current_a=10.0, speed_mm_s=1000.0)
    dev.stage(alpha_per_s=50.0)
    dev.ack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=0)
    dev.run(200, block)  # the amplitude at 5 mm (α = 50/s)
    dev.ack(fp.ConfigureLimits, servo=0, travel_mm=15.0, current_a=10.0, speed_mm_s=10.0)
    wave: list[float] = []
    for _ in range(10):
        dev.send(fp.Heartbeat(seq=3))
        wave += [t.command_mm for t in dev.run(100, block) if isinstance(t, fp.Telemetry)]
    assert dev.fw.state is S.RUNNING and len(wave) == 1000
    assert float(np.abs(np.diff(wave)).max()) <= 0.02 + 1e-9


def test_clear_fault_from_fault_and_while_running(dev: Device) -> None:
    dev.start_running()
    dev.ack(fp.ClearFault)  # while RUNNING: accepted, clears RESET, changes nothing else
    assert dev.fw.state is S.RUNNING and dev.fw.faults == fp.FaultFlags(0)


# ---------------------------------------------------------------------------------- streams


def test_telemetry_samples_and_sample_clock_on_the_device_clock(dev: Device) -> None:
    """At 500 Hz (every 2 ticks) from tick T: sample k is taken after tick T + 1 + 2k and carries
    seq k mod 256; a SampleClock at k = 0 and every 128 samples ties k to device time
    (T + 1 + 2k) ms; commands and positions in mm (the exact plant is where it was commanded)."""
    dev.send(fp.Setpoint(servo=1, seq=0, position_mm=-12.34))  # reached within the speed limit first
    dev.send(fp.Heartbeat(seq=1))
    dev.run(100)
    dev.send(fp.Heartbeat(seq=1))
    t0 = dev.fw.tick
    dev.ack(fp.ConfigureTelemetry, rate_hz=500, servo_mask=fp.ALL_SERVOS, status_rate_hz=10)
    frames: list[fp.Telemetry] = []
    clocks: list[fp.SampleClock] = []
    for _ in range(30):  # 600 ms, under the watchdog; heartbeats as a host sends them
        out = dev.run(20, block=2)
        dev.send(fp.Heartbeat(seq=1))
        frames += [m for m in out if isinstance(m, fp.Telemetry)]
        clocks += [m for m in out if isinstance(m, fp.SampleClock)]
    assert [(c.sample_index, c.device_time_us) for c in clocks] == [
        (k, (t0 + 1 + 2 * k) * 1000) for k in (0, 128, 256)
    ]
    rear = [f for f in frames if f.servo == 0]
    front = [f for f in frames if f.servo == 1]
    assert len(rear) == len(front) == 300
    assert [f.seq for f in rear] == [k % 256 for k in range(300)]
    assert all(
        f.position_mm == pytest.approx(-12.34) and f.command_mm == pytest.approx(-12.34) for f in front
    )
    assert all(f.current_a == pytest.approx(-2.468) for f in front)  # 200 A/m × −12.34 mm


def test_sample_clock_at_least_once_a_second_at_low_rates(dev: Device) -> None:
    """At 50 Hz, 128 samples would be 2.56 s: the once-a-second rule sends one every 50 samples."""
    dev.ack(fp.ConfigureTelemetry, rate_hz=50, servo_mask=fp.ALL_SERVOS, status_rate_hz=10)
    dev.run(2100, block=100)
    assert [c.sample_index for c in dev.sent(fp.SampleClock)] == [0, 50, 100]


def test_telemetry_rate_must_divide_the_control_rate(dev: Device) -> None:
    """1 kHz control: 300 Hz (3.33 ticks) is refused BAD_VALUE, detail 1 (the rate_hz field);
    250 Hz (4 ticks) and 0 (off) are accepted; off sends no telemetry."""
    assert dev.nack(fp.ConfigureTelemetry, rate_hz=300, servo_mask=3, status_rate_hz=10) == (
        fp.NackCode.BAD_VALUE,
        1,
    )
    dev.ack(fp.ConfigureTelemetry, rate_hz=250, servo_mask=3, status_rate_hz=10)
    dev.ack(fp.ConfigureTelemetry, rate_hz=0, servo_mask=3, status_rate_hz=10)
    dev.run(100)
    assert not dev.sent(fp.Telemetry)


def test_status_at_its_rate_with_its_fields(dev: Device) -> None:
    """10 Hz from boot: one Status every 100 ms, seq counting from 1; 25 Hz once configured (40 ms).
    Each carries state, latched faults, 6 V, the schema hash and the last Heartbeat's seq."""
    dev.run(1000, block=2)
    first = dev.sent(fp.Status)
    assert len(first) == 10 and [s.seq for s in first] == list(range(1, 11))
    assert first[0] == fp.Status(
        state=S.IDLE,
        faults=fp.FaultFlags.RESET,
        bus_voltage_v=6.0,
        schema_hash=fp.SCHEMA_HASH,
        heartbeat_seq=0,
        seq=1,
    )
    dev.ack(fp.ConfigureTelemetry, rate_hz=0, servo_mask=3, status_rate_hz=25)
    dev.send(fp.Heartbeat(seq=77))
    out = dev.run(1000, block=2)
    statuses = [m for m in out if isinstance(m, fp.Status)]
    assert len(statuses) == 25
    assert statuses[-1].heartbeat_seq == 77 and statuses[-1].seq == 35


def test_odometry_at_100_hz_counts_from_the_start(dev: Device) -> None:
    """PERIODIC Odometry every 10 ms: 100 in a second; its distance is since the last Start from IDLE
    (the exact plant: 1 mm per tick), and a Start while running does not reset it."""
    dev.run(500, block=2)
    dev.start_running()  # commits at tick 501
    start_tick = dev.fw.tick - 1
    dev.send(fp.Heartbeat(seq=1))
    out = dev.run(400, block=2)
    dev.ack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=0)
    dev.send(fp.Heartbeat(seq=2))
    out += dev.run(200, block=2)
    odo = [m for m in out if isinstance(m, fp.Odometry)]
    assert len(odo) == 60
    for o in odo:
        assert o.event == fp.OdometryEvent.PERIODIC
        assert o.distance_mm == pytest.approx(o.device_time_us / 1000 - start_tick, abs=0.05)


def test_odometry_from_boot_is_on_its_10_ms_grid_with_no_burst(dev: Device) -> None:
    """From boot: one at the first block (t = 2 ms, the grid's 0 ms being due), then one every 10 ms:
    11 in the first 100 ms, each at its grid time or at most one 2 ms block after it."""
    out = dev.run(100, block=2)
    times = [m.device_time_us for m in out if isinstance(m, fp.Odometry)]
    assert len(times) == 11, times
    assert all(0 <= t - 10_000 * k <= 2_000 for k, t in enumerate(times)), times


def test_finish_line_event_once_at_the_tick_it_is_crossed() -> None:
    """A finish line 250 mm out: the exact plant crosses it 250 ticks after the Start."""
    d = Device(finish_line_mm=250.0)
    try:
        assert d.fw.capabilities & fp.Capability.FINISH_LINE
        d.start_running()
        start_tick = d.fw.tick - 1
        d.run(400, block=7)
        finish = [o for o in d.sent(fp.Odometry) if o.event == fp.OdometryEvent.FINISH_LINE]
        assert finish == [
            fp.Odometry(
                device_time_us=(start_tick + 250) * 1000,
                distance_mm=250.0,
                event=fp.OdometryEvent.FINISH_LINE,
            )
        ]
    finally:
        d.close()


def test_no_odometry_on_a_device_without_it() -> None:
    d = Device(odometry=False)
    try:
        d.run(100, block=2)
        assert not d.sent(fp.Odometry)
        assert not d.fw.capabilities & fp.Capability.ODOMETRY
    finally:
        d.close()


def test_device_info_limits_and_time_sync(dev: Device) -> None:
    out = dev.send(fp.GetInfo())
    major, minor, patch = FIRMWARE_VERSION
    caps = (
        fp.Capability.OSCILLATOR
        | fp.Capability.DIRECT_SETPOINT
        | fp.Capability.CURRENT_SENSE
        | fp.Capability.ODOMETRY
        | fp.Capability.VIRTUAL
        | fp.Capability.PLANT_RESET
    )
    travel, current, speed = DEFAULT_MAXIMA
    assert out == [
        fp.DeviceInfo(
            firmware_major=major,
            firmware_minor=minor,
            firmware_patch=patch,
            protocol_version=fp.PROTOCOL_VERSION,
            schema_hash=fp.SCHEMA_HASH,
            servo_count=2,
            capabilities=caps,
        ),
        fp.DeviceTiming(control_period_us=1000),  # between DeviceInfo and the limits (v3)
        fp.DeviceLimits(servo=0, travel_mm=travel, current_a=current, speed_mm_s=speed),
        fp.DeviceLimits(servo=1, travel_mm=travel, current_a=current, speed_mm_s=speed),
    ]
    dev.run(1234)
    assert dev.send(fp.TimeSyncRequest(host_time_us=4242)) == [
        fp.TimeSyncResponse(host_time_us=4242, device_time_us=1_234_000)
    ]


def test_configure_limits_lowers_never_raises(dev: Device) -> None:
    travel, current, speed = DEFAULT_MAXIMA
    for fields in ({"travel_mm": travel + 0.01}, {"current_a": current + 0.001}, {"speed_mm_s": speed + 0.1}):
        limits = {"travel_mm": travel, "current_a": current, "speed_mm_s": speed, **fields}
        assert dev.nack(fp.ConfigureLimits, servo=1, **limits) == (fp.NackCode.LIMIT, 1), fields
    assert dev.nack(fp.ConfigureLimits, servo=2, travel_mm=1.0, current_a=1.0, speed_mm_s=1.0) == (
        fp.NackCode.BAD_SERVO,
        2,
    )
    dev.ack(fp.ConfigureLimits, servo=1, travel_mm=travel, current_a=current, speed_mm_s=speed)  # equal: fine
    dev.ack(fp.ConfigureLimits, servo=0, travel_mm=2.0, current_a=5.0, speed_mm_s=50.0)
    assert (dev.fw.cfg.travel_mm, dev.fw.cfg.current_a, dev.fw.cfg.speed_mm_s) == (
        [2.0, travel],
        [5.0, current],
        [50.0, speed],
    )
    # commands are clipped to ±travel
    dev.ack(fp.ConfigureTelemetry, rate_hz=1000, servo_mask=1, status_rate_hz=10)
    dev.send(fp.Setpoint(servo=0, seq=0, position_mm=-3.0))
    dev.run(45)  # at the 50 mm/s speed limit: 40 ticks to the travel
    last = dev.sent(fp.Telemetry)[-1]
    assert last.command_mm == pytest.approx(-2.0) and last.flags & fp.ServoFlags.LIMITED
    for kind in (fp.StageWaveform, fp.StageShape):
        fields = (
            {"amplitude_mm": 1.0, "frequency_hz": 1.0, "phase_deg": 0.0}
            if kind is fp.StageWaveform
            else {"offset_mm": 0.0, "duty": 0.5, "coupling_per_s": 0.0, "alpha_per_s": 1.0}
        )
        assert dev.nack(kind, servo=2, **fields) == (fp.NackCode.BAD_SERVO, 2)  # servos 0 and 1 only


def test_reset_plant_only_in_idle_and_the_clock_runs_on(dev: Device) -> None:
    dev.run(700)
    dev.ack(fp.ResetPlant, seed=9, stiffness_n_per_mm=7.54)
    assert dev.fw.tick == 700 and dev.plants[-1].seed == 9
    assert dev.plants[-1].stiffness_n_per_mm == pytest.approx(7.54)
    dev.ack(fp.ResetPlant, seed=1, stiffness_n_per_mm=0.0)
    assert dev.plants[-1].stiffness_n_per_mm is None  # 0 = a rigid spine
    dev.start_running()
    assert dev.nack(fp.ResetPlant, seed=1, stiffness_n_per_mm=0.0) == (fp.NackCode.BAD_STATE, int(S.RUNNING))


def test_a_device_claiming_another_protocol_says_so() -> None:
    d = Device(protocol_version=1, schema_hash=0x1234)
    try:
        (info, *_) = d.send(fp.GetInfo())
        assert isinstance(info, fp.DeviceInfo) and (info.protocol_version, info.schema_hash) == (1, 0x1234)
        d.run(100, block=2)
        assert d.sent(fp.Status)[0].schema_hash == 0x1234
    finally:
        d.close()


def _serve_until(dev: Device, done: Any) -> None:
    for _ in range(50):
        dev.fw.service(0.05)
        if done():
            return


def test_one_fault_comm_as_the_bit_is_set_and_none_for_intact_frames(dev: Device) -> None:
    """v3: three bad frames in a row send one Fault COMM (servo 0xFF, the bad frames since boot);
    an intact frame of a wrong length sets no COMM; after a ClearFault the next bad frame sends one
    again."""
    host = os.open(dev.port.slave_name, os.O_RDWR | os.O_NOCTTY)
    try:
        bad = bytearray(fp.encode_frame(fp.Heartbeat(seq=9)))
        bad[2] ^= 0x01
        mark = len(dev.port.out)
        os.write(host, bytes(bad) * 3 + fp.encode_frame(fp.Heartbeat(seq=9)))
        _serve_until(dev, lambda: dev.fw.heartbeat_seq == 9)
        comm = [f for f in dev.sent(fp.Fault, mark) if f.code == fp.FaultCode.COMM]
        # one Fault, whatever chunks the pty delivered the three in: the count when the bit was set
        assert len(comm) == 1 and comm[0].servo == 0xFF and 1 <= comm[0].value <= 3, comm
        dev.ack(fp.ClearFault)
        two_bytes = fp.encode_raw_frame(fp.Heartbeat.ID, b"\x0a\x0b")
        os.write(host, two_bytes + fp.encode_frame(fp.Heartbeat(seq=10)))
        _serve_until(dev, lambda: dev.fw.heartbeat_seq == 10)
        assert dev.fw.faults == fp.FaultFlags(0)  # the 2-byte Heartbeat was intact: dropped, no COMM
        mark = len(dev.port.out)
        os.write(host, bytes(bad))
        _serve_until(dev, lambda: bool(dev.fw.faults))
        assert [(f.code, f.value) for f in dev.sent(fp.Fault, mark)] == [(fp.FaultCode.COMM, 4)]
    finally:
        os.close(host)


def test_an_estop_of_any_length_e_stops(dev: Device) -> None:
    """v3: an intact frame of id 0x00 with a payload (which no EStop has) is an EStop all the same."""
    dev.start_running()
    host = os.open(dev.port.slave_name, os.O_RDWR | os.O_NOCTTY)
    try:
        mark = len(dev.port.out)
        os.write(host, fp.encode_raw_frame(fp.EStop.ID, b"\x01\x02"))
        _serve_until(dev, lambda: dev.fw.state is S.ESTOP)
        assert dev.fw.state is S.ESTOP
        assert [f.code for f in dev.sent(fp.Fault, mark)] == [fp.FaultCode.ESTOP]
    finally:
        os.close(host)


def test_masks_that_select_no_servo_are_refused_and_absent_bits_ignored(dev: Device) -> None:
    dev.stage()
    assert dev.nack(fp.Start, servo_mask=0x00, start_time_us=0) == (fp.NackCode.BAD_SERVO, 0xFF)
    assert dev.nack(fp.Start, servo_mask=0xF0, start_time_us=0) == (fp.NackCode.BAD_SERVO, 0xFF)
    tel = dict(rate_hz=100, status_rate_hz=10)
    assert dev.nack(fp.ConfigureTelemetry, servo_mask=0x00, **tel) == (fp.NackCode.BAD_SERVO, 0xFF)
    dev.ack(fp.ConfigureTelemetry, servo_mask=0x00, rate_hz=0, status_rate_hz=10)  # no stream: fine
    dev.ack(fp.Start, servo_mask=0x06, start_time_us=0)  # servo 1, and servo 2 it lacks: ignored
    dev.run(2)
    assert dev.fw.state is S.RUNNING and dev.fw.osc.running.tolist() == [False, True]


def test_reported_maxima_round_toward_zero_and_are_accepted_back() -> None:
    """A maximum the wire cannot carry (12.345 mm at 0.01 mm) is reported as 12.34, never 12.35
    (above what the firmware allows), and a ConfigureLimits of what was reported is accepted."""
    d = Device(maxima=(12.345, 2.0005, 99.99))
    try:
        lim = next(m for m in d.send(fp.GetInfo()) if isinstance(m, fp.DeviceLimits))
        assert (lim.travel_mm, lim.current_a, lim.speed_mm_s) == (12.34, 2.0, 99.9)
        d.ack(
            fp.ConfigureLimits,
            servo=0,
            travel_mm=lim.travel_mm,
            current_a=lim.current_a,
            speed_mm_s=lim.speed_mm_s,
        )
        assert d.nack(fp.ConfigureLimits, servo=0, travel_mm=12.35, current_a=1.0, speed_mm_s=1.0) == (
            fp.NackCode.LIMIT,
            0,
        )
    finally:
        d.close()


def test_a_setpoint_that_enters_direct_cancels_a_pending_start(dev: Device) -> None:
    dev.stage()
    dev.ack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=200_000)  # 200 ms ahead
    dev.send(fp.Setpoint(servo=0, seq=0, position_mm=0.0))
    assert dev.fw.state is S.DIRECT
    dev.run(300)  # past the Start's time: it never commits (a Start in DIRECT is refused)
    assert dev.fw.state is S.DIRECT and dev.fw.pending_start is None


def test_estop_freezes_the_command_where_it_was_measured_and_clear_fault_does_not_move_back(
    dev: Device,
) -> None:
    dev.start_running()
    dev.run(300)
    dev.send(fp.EStop())
    measured = dev.plants[-1].state().position_m.copy()
    dev.run(50)
    assert dev.fw.command.tolist() == pytest.approx(measured.tolist())
    dev.ack(fp.ClearFault)
    assert dev.fw.state is S.IDLE
    assert dev.fw.hold.tolist() == pytest.approx(dev.plants[-1].state().position_m.tolist())
    assert dev.fw.command.tolist() == pytest.approx(dev.fw.hold.tolist())


def test_nothing_staged_is_refused_before_the_limits_for_any_selected_servo(dev: Device) -> None:
    # servo 0 staged beyond its travel, servo 1 not staged at all: "nothing staged" comes first
    dev.stage(amplitude_mm=20.0, servos=(0,))
    assert dev.nack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=0) == (fp.NackCode.BAD_VALUE, 1)
    dev.stage(servos=(1,))
    assert dev.nack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=0) == (fp.NackCode.LIMIT, 0)


def test_bad_frames_set_the_comm_bit_and_unknown_ids_are_refused(dev: Device) -> None:
    """Bytes the host sends down the pty: a frame with a bad CRC sets COMM (informational); a
    host-bound id sent to the device is refused UNKNOWN_COMMAND with seq = its first payload byte
    (here the Ack's command_id, 3)."""
    host = os.open(dev.port.slave_name, os.O_RDWR | os.O_NOCTTY)
    try:
        good = fp.encode_frame(fp.Heartbeat(seq=9))
        bad = bytearray(fp.encode_frame(fp.Heartbeat(seq=9)))
        bad[2] ^= 0x01
        os.write(host, bytes(bad) + fp.encode_frame(fp.Ack(command_id=3, seq=0x55)) + good)
        for _ in range(50):
            dev.mark = len(dev.port.out)
            dev.fw.service(0.05)
            if dev.fw.heartbeat_seq == 9 and dev.sent(fp.Nack):
                break
        assert dev.fw.heartbeat_seq == 9  # the good frame after the bad one was read
        assert dev.fw.faults == fp.FaultFlags.RESET | fp.FaultFlags.COMM
        dev.ack(fp.ClearFault)
        os.write(host, fp.encode_frame(fp.Heartbeat(seq=10)))
        for _ in range(50):
            dev.fw.service(0.05)
            if dev.fw.heartbeat_seq == 10:
                break
        assert dev.fw.faults == fp.FaultFlags(0)  # no new bad frame: COMM stays clear
        bad[3] ^= 0x01
        os.write(host, bytes(bad))
        for _ in range(50):
            dev.fw.service(0.05)
            if dev.fw.faults:
                break
        assert dev.fw.faults == fp.FaultFlags.COMM  # a second bad frame sets it again
        assert dev.sent(fp.Nack) == [
            fp.Nack(command_id=fp.Ack.ID, seq=3, error=fp.NackCode.UNKNOWN_COMMAND, detail=0)
        ]
        assert dev.fw.state is S.IDLE
    finally:
        os.close(host)


def _first_start_at_tick_500(d: Device) -> None:
    d.ack(fp.ConfigureWatchdog, timeout_ms=10000)
    d.run(500, block=100)
    d.stage()
    d.ack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=0)  # commits at tick 500


def test_injected_faults_count_from_the_first_start() -> None:
    """Fault times are device seconds after the first Start (tick 500 here): over-current at 1.0 s
    fires at tick 1500 exactly, reporting 1.5 × servo 0's 2 A limit = 3000 mA; a reset at 1.2 s
    reboots at tick 1700 (IDLE, RESET bit, Fault RESET, limits back to the maxima)."""
    log = io.StringIO()
    d = Device(FaultPlan(overcurrent_at_s=1.0, reset_at_s=1.2), events=log)
    try:
        d.ack(fp.ConfigureLimits, servo=0, travel_mm=15.0, current_a=2.0, speed_mm_s=500.0)
        _first_start_at_tick_500(d)
        assert not d.fw._inject_faults()  # not started yet: nothing
        states: dict[int, S] = {}
        for _ in range(1300):
            assert not d.fw._inject_faults()
            states[d.fw.tick] = d.fw.state
            d.run(1)
        assert min(t for t, st in states.items() if st is S.FAULT) == 1500
        assert min(t for t, st in states.items() if st is S.IDLE and t > 1500) == 1700
        faults = d.sent(fp.Fault)
        assert faults[-2:] == [
            fp.Fault(code=fp.FaultCode.OVERCURRENT, servo=0, value=3000),
            fp.Fault(code=fp.FaultCode.RESET, servo=0xFF, value=0),
        ]
        assert d.fw.state is S.IDLE and d.fw.faults == fp.FaultFlags.RESET
        assert d.fw.cfg.current_a == [DEFAULT_MAXIMA[1]] * 2
    finally:
        d.close()
    events = [json.loads(line) for line in log.getvalue().splitlines()]
    tail = [(e["event"], e["t"]) for e in events if e["event"] in ("fault", "reset", "servos_stopped")]
    assert tail == [("servos_stopped", 1.5), ("fault", 1.5), ("reset", 1.7), ("servos_stopped", 1.7)]


def test_injected_die_closes_the_port_and_calls_back() -> None:
    died: list[bool] = []
    d = Device(FaultPlan(die_at_s=0.05), on_die=lambda: died.append(True))
    try:
        d.start_running()  # committed at tick 0, now tick 1
        d.run(48)
        assert not d.fw._inject_faults()  # 49 ms after the first Start
        d.run(1)
        assert d.fw._inject_faults() and died == [True]
    finally:
        d.close()


def test_injected_stall_silences_the_link_for_its_span() -> None:
    """stall=0.5@1.0: the link is quiet while 1.0 s ≤ t < 1.5 s after the first Start (tick 500):
    ticks 1500 to 1999, 500 of them, logged where it begins and ends."""
    log = io.StringIO()
    d = Device(FaultPlan(stall_at_s=1.0, stall_for_s=0.5), events=log)
    try:
        _first_start_at_tick_500(d)
        stalled = []
        for _ in range(2000):
            d.fw._inject_faults()
            if d.port.stalled:
                stalled.append(d.fw.tick)
            d.run(1)
        assert stalled == list(range(1500, 2000))
    finally:
        d.close()
    events = [json.loads(line) for line in log.getvalue().splitlines()]
    assert [(e["event"], e["t"]) for e in events if e["event"].startswith("stall")] == [
        ("stall_begin", 1.5),
        ("stall_end", 2.0),
    ]


def test_helpers_clip_and_unwrap() -> None:
    assert _clip_i16(1000.0, 0.01) == pytest.approx(327.67)  # i16 max × scale
    assert _clip_i16(-1000.0, 0.01) == pytest.approx(-327.67)
    assert _clip_i16(1.234, 0.01) == 1.234  # clamped only: the encoder rounds, by the spec's rule
    span = (1 << 32) * 1e-6  # 4294.967296 s
    assert _unwrap_near(0.05, span - 0.05) == pytest.approx(span + 0.05)
    assert _unwrap_near(span - 0.05, 0.05) == pytest.approx(-0.05)
    assert _unwrap_near(100.0, 100.5) == pytest.approx(100.0)


def test_speed_must_be_positive() -> None:
    port = PtyPort()
    try:
        with pytest.raises(ValueError, match="speed must be positive, not 0"):
            VirtualFirmware(port, ExactPlant, speed=0.0)
    finally:
        port.close()


def test_stop_in_direct_holds_the_last_command_and_idles_at_once(dev: Device) -> None:
    # v3: the last command after the limits. At 1000 mm/s a 4 mm setpoint is 1 mm per 1 ms tick:
    # three ticks in, the command is at 3 mm, and a Stop holds it there (v2 held the setpoint,
    # which the speed-clipped servo then went on moving to)
    dev.send(fp.Setpoint(servo=1, seq=0, position_mm=4.0))
    dev.run(3)
    dev.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
    assert dev.fw.state is S.IDLE
    dev.run(50)
    assert dev.plants[-1].position_m == pytest.approx([0.0, 3e-3])


def test_start_of_one_servo_leaves_the_other_holding(dev: Device) -> None:
    dev.ack(fp.ConfigureWatchdog, timeout_ms=10000)
    dev.stage(amplitude_mm=5.0, alpha_per_s=50.0)
    dev.ack(fp.Start, servo_mask=0b01, start_time_us=0)
    dev.run(300)
    assert dev.fw.state is S.RUNNING
    assert abs(dev.plants[-1].position_m[0]) > 1e-3 and dev.plants[-1].position_m[1] == 0.0


def test_messages_without_a_handler_are_ignored(dev: Device) -> None:
    assert dev.send(fp.Ack(command_id=3, seq=1)) == []
    assert dev.fw.state is S.IDLE and dev.fw.last_command is None


def test_events_log_says_what_happened_on_the_device_clock() -> None:
    """The JSON-lines log a test reads from the device side: the Start, the watchdog trip with its
    quiet time, the fault and where the servos stopped, each stamped with device time."""
    log = io.StringIO()
    d = Device(events=log)
    try:
        d.start_running()
        d.run(501)
    finally:
        d.close()
    events = [json.loads(line) for line in log.getvalue().splitlines()]
    kinds = [e["event"] for e in events]
    assert kinds == ["start", "watchdog_trip", "servos_stopped", "fault"]
    start, trip, stopped, fault = events
    assert start["t"] == 0.0 and start["phases"] == [0.0, 180.0]
    assert trip == {**trip, "t": 0.501, "last_heartbeat": 0.0, "quiet_ms": 501}
    assert fault == {**fault, "code": "WATCHDOG", "servo": 255, "value": 501}
    assert stopped["t"] == 0.501


def test_the_main_loop_paces_device_time_and_ends_on_die() -> None:
    """run() on its own thread at speed 1: a die fault 50 ms after the first Start ends the loop
    (the port closed, on_die called, 'halt' logged) after about 50 ticks of device time."""
    log = io.StringIO()
    died = threading.Event()
    d = Device(FaultPlan(die_at_s=0.05), events=log, on_die=died.set)
    d.stage()
    d.fw._handle(fp.Start(seq=1, servo_mask=fp.ALL_SERVOS, start_time_us=0))
    d.fw.start()
    try:
        assert died.wait(5.0)
        assert d.fw._thread is not None
        d.fw._thread.join(5.0)
        assert not d.fw._thread.is_alive()
    finally:
        d.fw.stop()
        d.close()
    kinds = [json.loads(line)["event"] for line in log.getvalue().splitlines()]
    assert kinds[0] == "boot" and kinds[-2:] == ["die", "halt"]
    assert 50 <= d.fw.tick <= 50 + d.fw.block_ticks


class StuckPort(RecordingPort):
    """A port whose read blocks until released (a driver hung in the kernel, say)."""

    def __init__(self) -> None:
        super().__init__()
        self.stuck = threading.Event()
        self.release = threading.Event()

    def read(self, timeout_s: float) -> list[fp.Message]:
        if self.stuck.is_set():
            self.release.wait(10.0)
        return super().read(timeout_s)


def test_the_main_loop_runs_on_a_named_daemon_thread_and_stops_on_either_event() -> None:
    """start() runs the loop on 'virtual-firmware' (a daemon: a forgotten firmware never holds the
    process); stop() ends it; run(event) ends when that event is set; stop() before start() is fine."""
    log = io.StringIO()
    d = Device(events=log)
    try:
        d.fw.stop()  # never started
        d.fw._stop.clear()
        d.fw.start()
        thread = d.fw._thread
        assert thread is not None and thread.name == "virtual-firmware" and thread.daemon
        time.sleep(0.05)
        d.fw.stop()
        assert not thread.is_alive()
        d.fw._stop.clear()
        outer = threading.Event()
        runner = threading.Thread(target=d.fw.run, args=(outer,))
        runner.start()
        time.sleep(0.05)
        outer.set()
        runner.join(2.0)
        assert not runner.is_alive()
    finally:
        d.close()
    boots = [json.loads(line) for line in log.getvalue().splitlines() if '"boot"' in line]
    assert [b["speed"] for b in boots] == [1.0, 1.0]


def test_stop_does_not_hang_on_a_stuck_loop() -> None:
    port = StuckPort()
    fw = VirtualFirmware(port, ExactPlant, speed=1.0)
    fw.start()
    try:
        time.sleep(0.02)
        port.stuck.set()
        time.sleep(0.05)
        t0 = time.monotonic()
        fw.stop(timeout_s=0.2)
        assert 0.19 <= time.monotonic() - t0 < 1.5
        assert fw._thread is not None and fw._thread.is_alive()
    finally:
        port.release.set()
        fw.stop()
        port.close()


@pytest.mark.parametrize("speed", [2.0, math.inf])
def test_the_main_loop_keeps_device_time_at_speed_times_wall_time(speed: float) -> None:
    """From device time 1.0 s, 0.5 s of wall time at speed 2 is 1.0 s of device time: never more
    (paced: at most two 4 ms blocks ahead), and not much less (the exact plant costs nothing). As
    fast as it can at speed inf: far more."""
    d = Device(speed=speed)
    try:
        d.run(1000, block=100)
        t0 = time.monotonic()  # before the loop takes its own start time
        d.fw.start()
        time.sleep(0.5)
        d.fw.stop()
        wall = time.monotonic() - t0
        device_s = d.fw.now_s - 1.0
        if math.isinf(speed):
            assert device_s > 5.0
        else:
            # ahead by at most the block in progress and the one that follows a stop
            ahead_s = 2 * d.fw.block_ticks * DT_S
            assert 0.5 * speed * wall <= device_s <= speed * wall + ahead_s, (device_s, wall)
    finally:
        d.close()


def test_events_log_of_commands_and_refusals(dev: Device) -> None:
    log = io.StringIO()
    dev.fw._events = log
    dev.ack(fp.ResetPlant, seed=3, stiffness_n_per_mm=7.5)
    dev.port.refusals.append(fp.Nack(command_id=0x11, seq=4, error=fp.NackCode.UNKNOWN_COMMAND, detail=0))
    dev.fw.service(0.0)
    dev.start_running()
    dev.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
    dev.send(fp.EStop())
    dev.ack(fp.ClearFault)
    dev.send(fp.Setpoint(servo=0, seq=0, position_mm=1.0))
    dev.send(fp.Stop(servo_mask=fp.ALL_SERVOS))  # from DIRECT: held at once
    events = [json.loads(line) for line in log.getvalue().splitlines()]
    for e in events:
        assert isinstance(e.pop("wall"), float) and e.pop("t") == pytest.approx(dev.fw.now_s, abs=0.0011)
    assert events == [
        {"event": "reset_plant", "seed": 3, "stiffness_n_per_mm": 7.5},
        {"event": "refused", "command_id": 0x11, "error": "UNKNOWN_COMMAND"},
        {"event": "start", "phases": [0.0, 180.0]},
        {"event": "stop"},
        {"event": "servos_stopped"},
        {"event": "estop"},
        {"event": "servos_stopped"},
    ]


def test_a_setpoint_from_idle_enters_direct_and_counts_as_the_first_start(dev: Device) -> None:
    dev.run(250)
    dev.send(fp.Setpoint(servo=2, seq=0, position_mm=1.0))  # no servo 2: ignored
    assert dev.fw.state is S.IDLE and dev.fw.first_start_s is None
    dev.send(fp.Setpoint(servo=1, seq=0, position_mm=1.0))
    assert dev.fw.state is S.DIRECT and dev.fw.first_start_s == pytest.approx(0.25)
    dev.send(fp.Setpoint(servo=2, seq=1, position_mm=1.0))  # in DIRECT too
    dev.run(10)
    dev.send(fp.Setpoint(servo=0, seq=1, position_mm=2.0))
    dev.run(2)  # 1 mm a tick at the 1000 mm/s speed limit
    assert dev.plants[-1].position_m == pytest.approx([2e-3, 1e-3])
    assert dev.fw.first_start_s == pytest.approx(0.25)  # the first one only


def test_the_staged_shape_is_the_waveform_that_runs(dev: Device) -> None:
    """A 5 mm, 1 Hz wave with offset 2 mm and duty 0.3 (α 50/s: settled within the first second).
    At t = 1.25 s, φ = 2π·1.25 mod 2π = π/2 ≤ 2πD, so θ = φ / (2D) = (π/2) / 0.6 = 150°, and
    x = 5 cos 150° + 2 = −2.3301 mm; servo 1 (p = 180°): φ = 3π/2 > 2πD, so
    θ = (φ + 2π(1 − 2D)) / (2(1 − D)) = (1.5π + 0.8π) / 1.4 = 295.71°, x = 5 cos θ + 2 = 4.1695 mm."""
    dev.ack(fp.ConfigureWatchdog, timeout_ms=10000)
    dev.stage(amplitude_mm=5.0, frequency_hz=1.0, duty=0.3, offset_mm=2.0, alpha_per_s=50.0)
    dev.ack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=0)
    dev.run(1250, block=50)
    theta1 = (1.5 * math.pi + 2 * math.pi * (1 - 0.6)) / (2 * 0.7)
    assert dev.plants[-1].position_m * 1e3 == pytest.approx(
        [5 * math.cos(math.radians(150)) + 2, 5 * math.cos(theta1) + 2], abs=1e-6
    )


def test_a_start_of_servo_1_alone(dev: Device) -> None:
    dev.ack(fp.ConfigureWatchdog, timeout_ms=10000)
    dev.stage(servos=(1,), alpha_per_s=50.0)
    dev.ack(fp.Start, servo_mask=0b10, start_time_us=0)
    dev.run(300)
    assert dev.plants[-1].position_m[0] == 0.0 and abs(dev.plants[-1].position_m[1]) > 1e-3


def test_zero_coupling_keeps_each_phase_where_it_was_after_a_retarget(dev: Device) -> None:
    """Staged coupling 0: a retarget from 180° to 90° apart changes nothing of the phases (nothing
    pulls them), so after 2 s they are still exactly π apart."""
    dev.ack(fp.ConfigureWatchdog, timeout_ms=10000)
    dev.stage(alpha_per_s=5.0)
    dev.ack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=0)
    dev.run(500, block=50)
    dev.ack(fp.StageWaveform, servo=1, amplitude_mm=5.0, frequency_hz=1.0, phase_deg=90.0)
    dev.ack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=0)
    dev.run(2000, block=50)
    phase = dev.fw.osc.phase_rad
    assert math.remainder(phase[1] - phase[0], 2 * math.pi) == pytest.approx(
        math.pi, abs=1e-9
    ) or math.remainder(phase[1] - phase[0], 2 * math.pi) == pytest.approx(-math.pi, abs=1e-9)


@pytest.mark.parametrize("stop", ["EStop", "fault"])
def test_an_estop_or_fault_cancels_a_start_not_yet_committed(dev: Device, stop: str) -> None:
    dev.stage()
    dev.ack(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=200_000)
    dev.run(100)
    if stop == "EStop":
        dev.send(fp.EStop())
    else:
        dev.fw._fault(fp.FaultCode.STALL, fp.FaultFlags.STALL, 0, 7)
    dev.ack(fp.ClearFault)
    dev.run(300)
    assert dev.fw.state is S.IDLE and dev.fw.first_start_s is None


def test_start_checks_only_the_selected_servos_and_both_halves_of_the_staging(dev: Device) -> None:
    assert dev.nack(fp.Start, servo_mask=0b10, start_time_us=0) == (fp.NackCode.BAD_VALUE, 1)
    dev.ack(fp.StageWaveform, servo=1, amplitude_mm=1.0, frequency_hz=1.0, phase_deg=0.0)
    assert dev.nack(fp.Start, servo_mask=0b10, start_time_us=0) == (fp.NackCode.BAD_VALUE, 1)  # no shape
    dev.ack(fp.StageShape, servo=1, offset_mm=0.0, duty=0.5, coupling_per_s=0.0, alpha_per_s=1.0)
    dev.ack(fp.Start, servo_mask=0b10, start_time_us=0)


def test_commands_are_clipped_to_the_travel_and_flagged_only_beyond_it(dev: Device) -> None:
    dev.ack(fp.ConfigureTelemetry, rate_hz=1000, servo_mask=fp.ALL_SERVOS, status_rate_hz=10)
    dev.send(fp.Setpoint(servo=0, seq=0, position_mm=15.0))  # exactly the travel: not clipped
    dev.send(fp.Setpoint(servo=1, seq=0, position_mm=20.0))
    dev.run(20)  # 1 mm a tick at the 1000 mm/s speed limit
    rear, front = dev.sent(fp.Telemetry)[-2:]
    assert rear.command_mm == pytest.approx(15.0) and not rear.flags & fp.ServoFlags.LIMITED
    assert front.command_mm == pytest.approx(15.0) and front.flags & fp.ServoFlags.LIMITED


def test_an_overdue_watchdog_trips_at_the_next_tick(dev: Device) -> None:
    """Should a deadline already be past (nothing in the firmware does this; a restart's window
    is always ahead), the next control period trips it rather than stepping nothing forever."""
    dev.start_running()
    dev.fw.watchdog_tick = dev.fw.tick - 1000
    dev.run(50, block=50)
    assert [f.value for f in _watchdog_faults(dev)] == [1001]


def test_a_reset_plant_holds_the_new_robot_where_it_is_and_measures_from_it(dev: Device) -> None:
    """Held at 4 mm, then ResetPlant: the new robot (its sliders at 0) is held at 0, not driven to
    the old 4 mm, and odometry counts from the new robot's start (1 mm a tick)."""
    dev.send(fp.Setpoint(servo=0, seq=0, position_mm=4.0))
    dev.run(5)
    dev.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
    dev.ack(fp.ResetPlant, seed=2, stiffness_n_per_mm=0.0)
    mark = len(dev.port.out)
    dev.run(20, block=2)
    assert dev.plants[-1].position_m == pytest.approx([0.0, 0.0])
    odo = dev.sent(fp.Odometry, mark)
    # reset at tick 5: the odometry at tick n says n − 5 mm
    assert odo and all(o.distance_mm == pytest.approx(o.device_time_us / 1000 - 5) for o in odo)


def test_telemetry_of_servo_1_alone_and_a_sample_clock_after_the_clock_wraps(dev: Device) -> None:
    """Mask 0b10: only servo 1's frames. Past the 32-bit wrap of the µs clock (2^32 µs = 4294.967 s),
    SampleClock carries the wrapped time."""
    wrap_ticks = (1 << 32) // 1000 + 1
    dev.fw.tick = wrap_ticks + 5
    dev.ack(fp.ConfigureTelemetry, rate_hz=1000, servo_mask=0b10, status_rate_hz=10)
    dev.run(4)
    (clock,) = dev.sent(fp.SampleClock)
    assert clock.device_time_us == (wrap_ticks + 6) * 1000 % (1 << 32)
    assert [t.servo for t in dev.sent(fp.Telemetry)] == [1, 1, 1, 1]


def test_a_starved_firmware_keeps_its_clock_with_longer_blocks(tmp_path: Path) -> None:
    """`crawler emulate` in another process, allowed to run 4 ms in every 80 (SIGSTOP/SIGCONT from
    here) for 2 s: stepping 2 ms blocks back to back it fell 0.8 s behind wall time in those 2 s
    (1.7 s in 3 s; measured before the catch-up); catching up in blocks of up to 20 ticks it stays
    within a few blocks of wall time (0.1 s at worst here), and says so when it halts (the halt
    event: how often it caught up, how far behind it fell)."""
    with emulator(tmp_path, "--serial") as emu:
        emu.wait_for("boot")
        try:
            end = time.monotonic() + 2.0
            while time.monotonic() < end:
                os.kill(emu.proc.pid, signal.SIGSTOP)
                time.sleep(0.076)
                os.kill(emu.proc.pid, signal.SIGCONT)
                time.sleep(0.004)
        finally:
            os.kill(emu.proc.pid, signal.SIGCONT)
        os.kill(emu.proc.pid, signal.SIGTERM)
        halt = emu.wait_for("halt", timeout_s=10.0)
    boot = emu.first("boot")
    assert boot is not None
    lag_s = (halt["wall"] - boot["wall"]) - (halt["t"] - boot["t"])
    assert halt["catch_ups"] > 20, halt
    assert halt["behind_max_s"] < 0.5, halt
    assert lag_s < 0.5, (lag_s, halt)
