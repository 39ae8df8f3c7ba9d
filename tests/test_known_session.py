"""Known answers for the host session: loss counters against drops of known size, retries, the
clock estimate, Nack reasons in words, the handshake and its checks, the heartbeat, and a device
that goes to ESTOP while a run is armed.

Two ways in, both through real parts. Exact counting is driven with frames we encode ourselves:
the session's own dispatch is fed decoded messages, as its reader thread feeds it. End to end, the
virtual firmware runs on a thread behind a real pty, and a port of ours between it and the wire drops
exactly the frames a test names (or slips in a message the device "received", such as a hardware
e-stop), so every counter has an answer known before the run.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import threading
import time
import tty
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest

import firmware_protocol as fp
from crawler.wiring import sim_params, stiffness_plant_factory
from hal.errors import AckTimeout, CommandRefused, DeviceFault, LinkError, LinkLost, ProtocolMismatch
from hal.firmware.device_ports import PtyPort
from hal.firmware.links import SerialLink
from hal.firmware.session import (
    ClockEstimate,
    DeviceSession,
    LossCounters,
    SessionConfig,
    _nack_detail,
    _Unwrapper,
)
from hal.firmware.virtual_firmware import VirtualFirmware
from tests.test_known_virtual_firmware import ExactPlant

S = fp.DeviceState
Drop = Callable[[fp.Message], bool]


# ---------------------------------------------------------------------------------- helpers


class ScriptedPort(PtyPort):
    """The firmware's pty, with a script between it and the wire: `drop` decides, message by
    message, what never reaches the host; `inject` hands the firmware messages as if received;
    `garble` puts raw bytes on the wire with the next frames."""

    def __init__(self) -> None:
        super().__init__()
        self.drop: Drop = lambda m: False
        self.heard: list[tuple[float, fp.Message]] = []  # what the host sent, with arrival times
        self._inject: list[fp.Message] = []
        self._garbage: list[bytes] = []
        self._lock = threading.Lock()

    def write(self, msgs: list[fp.Message]) -> None:
        with self._lock:
            garbage, self._garbage = self._garbage, []
        if garbage:
            self._send(garbage)
        super().write([m for m in msgs if not self.drop(m)])

    def garble(self, raw: bytes) -> None:
        with self._lock:
            self._garbage.append(raw)

    def read(self, timeout_s: float) -> list[fp.Message]:
        msgs = super().read(timeout_s)
        now = time.monotonic()
        with self._lock:
            self.heard += [(now, m) for m in msgs]
            extra, self._inject = self._inject, []
        return msgs + extra

    def inject(self, msg: fp.Message) -> None:
        with self._lock:
            self._inject.append(msg)

    def heard_kinds(self) -> list[type[fp.Message]]:
        with self._lock:
            return [type(m) for _, m in self.heard]


class DropNext:
    """Drop the next `count` messages matching `match` (once `armed`), and count them."""

    def __init__(self, count: int, match: Callable[[fp.Message], bool]) -> None:
        self.count, self.match = count, match
        self.dropped: list[fp.Message] = []
        self.armed = False

    def __call__(self, msg: fp.Message) -> bool:
        if self.armed and len(self.dropped) < self.count and self.match(msg):
            self.dropped.append(msg)
            return True
        return False


@contextmanager
def device(
    speed: float = 1.0, exact: bool = False, **kwargs: Any
) -> Iterator[tuple[VirtualFirmware, ScriptedPort, str]]:
    """The virtual firmware on its own thread; `exact` swaps the pymunk crawler for the exact plant
    of test_known_virtual_firmware (cheap enough for 100× scaled time)."""
    port = ScriptedPort()
    plants = ExactPlant if exact else stiffness_plant_factory(sim_params())
    fw = VirtualFirmware(port, plants, speed=speed, **kwargs)
    fw.start()
    try:
        yield fw, port, port.describe()
    finally:
        fw.stop()
        port.close()


@contextmanager
def session(
    uri: str, config: SessionConfig | None = None, *, open_it: bool = True
) -> Iterator[DeviceSession]:
    link = SerialLink.open(uri.removeprefix("serial:"), 1_000_000)
    s = DeviceSession(link, config)
    try:
        if open_it:
            s.open()
        yield s
    finally:
        s.close()


def wait_until(what: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if what():
            return True
        time.sleep(0.005)
    return what()


@pytest.fixture
def bare() -> Iterator[DeviceSession]:
    """A session whose dispatch we feed by hand (its link is loop://, nothing else reads it),
    counting telemetry as it does once its ConfigureTelemetry is acked, before any stream."""
    s = DeviceSession(SerialLink.open("loop://", 115200))
    s._counting = True
    yield s
    s.close()


def telemetry(
    seq: int, servo: int, position_mm: float = 0.0, command_mm: float = 0.0, current_a: float = 0.0
) -> fp.Telemetry:
    return fp.Telemetry(
        seq=seq % 256,
        servo=servo,
        flags=fp.ServoFlags.ENABLED,
        position_mm=position_mm,
        command_mm=command_mm,
        current_a=current_a,
    )


def status(seq: int, state: S = S.IDLE, schema_hash: int = fp.SCHEMA_HASH) -> fp.Status:
    return fp.Status(
        state=state,
        faults=fp.FaultFlags(0),
        bus_voltage_v=6.0,
        schema_hash=schema_hash,
        heartbeat_seq=0,
        seq=seq % 256,
    )


# ---------------------------------------------------------------------------------- loss counting, exact


def test_status_loss_counts_exactly_the_gap(bare: DeviceSession) -> None:
    """Status seq 250…255, then 3 (wrapped; 0, 1, 2 lost), 4, then 9 (5…8 lost): 3 + 4 = 7 lost.
    A repeated Status (the same seq twice) and a late one (seq 2 after 9) are no loss."""
    for seq in [250, 251, 252, 253, 254, 255, 3, 4, 4, 9, 2, 10]:
        bare._dispatch(0.0, status(seq))
    assert bare.loss.status_lost == 7
    assert bare.status_count == 12


def test_telemetry_loss_per_servo_and_a_late_frame_is_not_lost(bare: DeviceSession) -> None:
    """Samples 0…19 on both servos, with servo 0's frames 5, 6, 7 dropped and servo 1's 12 arriving
    after 15 (late): servo 0 lost 3, servo 1 lost 0; a duplicated frame counts once."""
    bare._rate_hz = 100
    bare._dispatch(0.0, fp.SampleClock(sample_index=0, device_time_us=2_000_000))
    for k in range(20):
        if k not in (5, 6, 7):
            bare._dispatch(0.0, telemetry(k, 0, position_mm=k))
        if k == 12:
            continue
        bare._dispatch(0.0, telemetry(k, 1))
        if k == 15:
            bare._dispatch(0.0, telemetry(12, 1))
    bare._dispatch(0.0, telemetry(19, 1))  # the same frame again
    assert bare.loss.telemetry_lost == [3, 0]
    assert bare.loss.telemetry_received == [17, 20]
    frames = bare.take_telemetry(until_complete=False)
    assert list(frames.sample_index) == list(range(20))
    # t_k = device_time + (k − sample_index) / rate = 2.0 + k / 100
    assert frames.time_s == pytest.approx(2.0 + np.arange(20) / 100)
    assert np.isnan(frames.position_m[5:8, 0]).all() and list(frames.flags[5:8, 0]) == [-1, -1, -1]
    assert frames.position_m[8, 0] == pytest.approx(8e-3)
    assert int(frames.flags[8, 0]) == int(fp.ServoFlags.ENABLED)


def test_frames_lost_right_after_the_sample_clock_are_counted(bare: DeviceSession) -> None:
    """The first sample after SampleClock(k = 40) is 40: if 40, 41 of servo 0 never arrive, that
    is 2 lost, not a late start."""
    bare._rate_hz = 100
    bare._dispatch(0.0, fp.SampleClock(sample_index=40, device_time_us=0))
    for k in range(40, 50):
        if k >= 42:
            bare._dispatch(0.0, telemetry(k, 0))
        if k == 41:
            bare._dispatch(0.0, telemetry(41, 1))
            bare._dispatch(0.0, telemetry(40, 1))  # the first one, late: not lost
        elif k != 40:
            bare._dispatch(0.0, telemetry(k, 1))
    assert bare.loss.telemetry_lost == [2, 0]
    bare._dispatch(0.0, telemetry(39, 0))  # from before the clock: too late, and no loss of the count
    assert bare.loss.telemetry_lost == [2, 0]
    assert list(bare.take_telemetry(until_complete=False).sample_index) == list(range(40, 50))


def test_the_stream_a_previous_host_left_running_is_not_counted() -> None:
    """A device still streams what the last host configured (seq 50…, a SampleClock at 384) while
    this session opens: none of it is this session's. From its ConfigureTelemetry's Ack the count
    starts at 0, and its SampleClock(0), even one that came before the Ack, anchors the samples.
    (Counted from the stale stream, `crawler info` reported 256 lost in five of nine later
    sessions on `crawler emulate`.)"""
    s = DeviceSession(SerialLink.open("loop://", 115200))
    try:
        s._rate_hz = 100
        for k in (50, 51, 52):
            s._dispatch(0.0, telemetry(k, 0))
            s._dispatch(0.0, telemetry(k, 1))
        s._dispatch(0.0, fp.SampleClock(sample_index=384, device_time_us=9_000_000))
        s._dispatch(0.0, telemetry(128, 0))  # k = 384 of the old stream
        s._telemetry_cfg_sent_s = 1.0  # our ConfigureTelemetry leaves at host time 1.0 …
        s._dispatch(1.001, fp.SampleClock(sample_index=0, device_time_us=3_000_000))  # … its clock first
        s._dispatch(1.002, fp.Ack(command_id=fp.ConfigureTelemetry.ID, seq=7))
        for k in range(10):
            s._dispatch(1.003, telemetry(k, 0))
            s._dispatch(1.003, telemetry(k, 1))
        assert s.loss.telemetry_lost == [0, 0] and s.loss.telemetry_received == [10, 10]
        frames = s.take_telemetry(until_complete=False)
        assert list(frames.sample_index) == list(range(10))
        assert frames.time_s == pytest.approx(3.0 + np.arange(10) / 100)  # from the new SampleClock(0)
    finally:
        s.close()


def test_a_sample_already_delivered_is_not_taken_again(bare: DeviceSession) -> None:
    bare._rate_hz = 100
    bare._dispatch(0.0, fp.SampleClock(sample_index=0, device_time_us=0))
    for k in range(5):
        bare._dispatch(0.0, telemetry(k, 0))
        bare._dispatch(0.0, telemetry(k, 1))
    first = bare.take_telemetry()  # holds back the newest (4): its other frame may be on the wire
    assert list(first.sample_index) == [0, 1, 2, 3]
    bare._dispatch(0.0, telemetry(3, 1))  # a straggler of the last sample delivered
    bare._dispatch(0.0, telemetry(5, 0))
    rest = bare.take_telemetry(until_complete=False)
    assert list(rest.sample_index) == [4, 5]
    assert np.isnan(rest.position_m[1, 1]) and rest.flags[1, 1] == -1  # 5 of servo 1: not (yet) received
    assert rest.flags.dtype == np.int64 and rest.sample_index.dtype == np.int64
    empty = bare.take_telemetry()
    assert len(empty.sample_index) == 0 and empty.sample_index.dtype == np.int64
    assert empty.position_m.shape == (0, 2)
    assert bare.newest_sample_s() == pytest.approx(0.05)


def test_the_device_clock_wrap_does_not_break_sample_times(bare: DeviceSession) -> None:
    """SampleClock at 2^32 − 1000 µs, then after the wrap (sample 128 at 500 Hz, 256 ms later) at
    255 000 µs: times run on, 4294.966296 s + k / 500."""
    bare._rate_hz = 500
    t0_us = (1 << 32) - 1000
    bare._dispatch(0.0, fp.SampleClock(sample_index=0, device_time_us=t0_us))
    for k in range(200):
        if k == 128:
            bare._dispatch(
                0.0, fp.SampleClock(sample_index=128, device_time_us=(t0_us + 256_000) % (1 << 32))
            )
        bare._dispatch(0.0, telemetry(k, 0))
        bare._dispatch(0.0, telemetry(k, 1))
    frames = bare.take_telemetry(until_complete=False)
    assert frames.time_s == pytest.approx(t0_us * 1e-6 + np.arange(200) / 500, abs=1e-9)
    assert bare.wait_for_sample(t0_us * 1e-6 + 199 / 500, 0.0)
    assert not bare.wait_for_sample(t0_us * 1e-6 + 200 / 500, 0.0)


def test_an_accepted_configure_telemetry_restarts_the_count_even_if_its_sample_clock_is_lost(
    bare: DeviceSession,
) -> None:
    """Old telemetry (samples 5000…) is forgotten at the Ack; the new stream counts from 0 though
    SampleClock(0) never came, and SampleClock(128) gives every sample its time: 7.0 + (k − 128)/500."""
    bare._rate_hz = 500
    bare._dispatch(0.0, fp.SampleClock(sample_index=5000, device_time_us=1_000_000))
    for k in range(5000, 5010):
        bare._dispatch(0.0, telemetry(k, 0))
        bare._dispatch(0.0, telemetry(k, 1))
    bare._dispatch(0.0, fp.Ack(command_id=fp.ConfigureTelemetry.ID, seq=17))
    for k in range(200):
        if k == 128:
            bare._dispatch(0.0, fp.SampleClock(sample_index=128, device_time_us=7_000_000))
        bare._dispatch(0.0, telemetry(k, 0))
        if k == 150:
            bare._dispatch(0.0, fp.Ack(command_id=fp.ConfigureTelemetry.ID, seq=17))  # a retry's Ack
        bare._dispatch(0.0, telemetry(k, 1))
    frames = bare.take_telemetry(until_complete=False)
    assert list(frames.sample_index) == list(range(200))
    assert frames.time_s == pytest.approx(7.0 + (np.arange(200) - 128) / 500)
    assert bare.loss.telemetry_lost == [0, 0]


def test_a_lost_periodic_sample_clock_changes_nothing(bare: DeviceSession) -> None:
    bare._rate_hz = 500
    bare._dispatch(0.0, fp.Ack(command_id=fp.ConfigureTelemetry.ID, seq=1))
    bare._dispatch(0.0, fp.SampleClock(sample_index=0, device_time_us=3_000_000))
    for k in range(300):  # the SampleClock at 128 and 256 lost
        bare._dispatch(0.0, telemetry(k, 0))
        bare._dispatch(0.0, telemetry(k, 1))
    frames = bare.take_telemetry(until_complete=False)
    assert list(frames.sample_index) == list(range(300))
    assert frames.time_s[-1] == pytest.approx(3.0 + 299 / 500)
    assert bare.loss.telemetry_lost == [0, 0]


def test_telemetry_for_a_servo_the_device_does_not_have_is_ignored(bare: DeviceSession) -> None:
    bare._dispatch(0.0, telemetry(0, 2))  # two servos: 0 and 1
    bare._dispatch(0.0, telemetry(0, 3))
    assert bare.loss.telemetry_received == [0, 0]


def test_loss_counters_as_a_dict() -> None:
    loss = LossCounters(
        telemetry_lost=[1, 2], telemetry_received=[3, 4], status_lost=5, bad_frames=6, ack_retries=7
    )
    assert loss.as_dict() == {
        "telemetry_lost": [1, 2],
        "telemetry_received": [3, 4],
        "status_lost": 5,
        "bad_frames": 6,
        "ack_retries": 7,
    }


# ---------------------------------------------------------------------------------- unwrapping, clock


def test_unwrapper_edges() -> None:
    """8 bits, 16 behind: 250, 255, 3 → 250, 255, 259; 16 behind the newest is late (243), 17
    behind is taken as ahead (242 → 498); the newest never goes back."""
    u = _Unwrapper(8, behind=16)
    assert [u(v) for v in (250, 255, 3)] == [250, 255, 259]
    assert u((259 - 16) % 256) == 243 and u.last == 259
    assert u((259 - 17) % 256) == 498 and u.last == 498
    hinted = _Unwrapper(8, behind=16)
    assert hinted(650 % 256, 650) == 650  # the hint places the first value
    assert hinted(651 % 256) == 651
    wide = _Unwrapper(32)  # behind defaults to half the range
    assert wide.behind == 1 << 31
    assert wide((1 << 32) - 10) == (1 << 32) - 10
    assert wide(5) == (1 << 32) + 5


def test_clock_estimate_fits_offset_and_drift_exactly() -> None:
    """Exchanges at host 10.0, 10.1 … 10.5 s (round trip 2 ms) of a device at 5 + 2·host: drift 2,
    offset 5, and the device time at host 11 s is 27 s (anchored at the latest exchange)."""
    c = ClockEstimate()
    assert c.device_time(3.0) == 3.0 and math.isnan(c.best_rtt_s)
    for i in range(6):
        mid = 10.0 + 0.1 * i
        c.add(mid - 0.001, mid + 0.001, 5.0 + 2.0 * mid)
    assert c.samples == 6
    assert c.drift == pytest.approx(2.0, abs=1e-9)
    assert c.offset_s == pytest.approx(5.0, abs=1e-7)
    assert c.device_time(11.0) == pytest.approx(27.0, abs=1e-9)
    assert c.best_rtt_s == pytest.approx(0.002)


def test_clock_estimate_with_exchanges_too_close_keeps_the_drift() -> None:
    """Two exchanges 10 ms apart (≤ 50 ms) say nothing of drift: it stays 1, the offset follows
    the latest (device 100.02 at host 0.02: offset 100.0)."""
    c = ClockEstimate()
    c.add(0.0, 0.0, 100.0)
    c.add(0.01, 0.03, 100.02)
    assert c.drift == 1.0
    assert c.offset_s == pytest.approx(100.0)
    assert c.device_time(1.02) == pytest.approx(101.02)


def test_clock_estimate_drops_exchanges_delayed_on_the_way() -> None:
    """Four exchanges with a 1 ms round trip on device = host + 7, plus two whose round trip
    (5.5 ms, more than 3 × 1 ms + 2 ms) hid a 40 ms error: the fit ignores them. One at exactly
    3 × best + 2 ms is kept, and pulls the fit."""
    c = ClockEstimate()
    best = 2.0**-10  # a round trip exact in binary, so the threshold is exact too
    for i in range(4):
        send = 1.0 + 0.25 * i
        c.add(send, send + best, send + best / 2 + 7.0)
    c.add(3.0, 3.0055, 3.00275 + 7.04)  # 5.5 ms: above 3 × 0.98 + 2 = 4.93 ms (below 4 × 0.98 + 2)
    c.add(3.25, 3.2555, 3.25275 + 7.04)
    assert c.drift == pytest.approx(1.0, abs=1e-9)
    assert c.offset_s == pytest.approx(7.0, abs=1e-9)
    kept = ClockEstimate()
    for i in range(4):
        send = 1.0 + 0.25 * i
        kept.add(send, send + best, send + best / 2 + 7.0)
    limit = 3 * best + 2e-3
    kept.add(0.0, limit, limit / 2 + 7.5)  # on the limit: kept
    assert kept.drift != pytest.approx(1.0, abs=1e-6)


def test_clock_estimate_falls_back_to_every_exchange_when_too_few_are_good() -> None:
    """Three exchanges: one quick, two slow (20 ms). Only one is 'good': too few, so all three are
    fitted — device = 2·host exactly."""
    c = ClockEstimate()
    c.add(0.0, 0.001, 2 * 0.0005)
    c.add(0.1, 0.12, 2 * 0.11)
    c.add(0.2, 0.22, 2 * 0.21)
    assert c.drift == pytest.approx(2.0, abs=1e-9)
    assert c.offset_s == pytest.approx(0.0, abs=1e-9)


# ---------------------------------------------------------------------------------- refusals in words


@pytest.mark.parametrize(
    ("kind", "code", "detail", "words"),
    [
        (fp.ConfigureTelemetry, fp.NackCode.BAD_VALUE, 1, "field rate_hz"),
        (fp.StageShape, fp.NackCode.BAD_VALUE, 0xFF, "wrong payload length"),
        (fp.StageShape, fp.NackCode.BAD_VALUE, 9, "detail 9"),
        (fp.Start, fp.NackCode.BAD_VALUE, 1, "servo 1 has nothing staged"),
        (fp.Start, fp.NackCode.BAD_STATE, 4, "the device is in DIRECT"),
        (fp.Start, fp.NackCode.LIMIT, 1, "servo 1"),
        (fp.StageWaveform, fp.NackCode.BAD_SERVO, 3, "servo 3"),
        (fp.ResetPlant, fp.NackCode.UNSUPPORTED, 6, "no capability PLANT_RESET"),
        (fp.Start, fp.NackCode.FAULT_LATCHED, 1, "WATCHDOG is latched or persists"),
        (fp.Start, fp.NackCode.FAULT_LATCHED, 0, "a fault is latched: clear it first"),
        (fp.Start, fp.NackCode.TIME_PAST, 0, "its start time is more than 1 s in the past"),
        (fp.Start, fp.NackCode.UNKNOWN_COMMAND, 0, "the device does not know this command"),
        (fp.Start, fp.NackCode.BAD_STATE, 99, "detail 99"),  # no such state: the number
        (fp.StageShape, fp.NackCode.BAD_VALUE, 5, "field alpha_per_s"),  # the last of its 6 fields
        (fp.StageShape, fp.NackCode.BAD_VALUE, 6, "detail 6"),
        (fp.Start, fp.NackCode.FAULT_LATCHED, 99, "detail 99"),  # no such FaultCode
        (fp.ResetPlant, fp.NackCode.UNSUPPORTED, 9, "detail 9"),  # no such Capability bit
        (fp.Start, fp.NackCode.UNSUPPORTED, 7, "no capability CAN_FD"),  # the highest bit
    ],
)
def test_each_refusal_reason_in_words(
    kind: type[fp.Message], code: fp.NackCode, detail: int, words: str
) -> None:
    assert _nack_detail(kind, code, detail) == words


# ---------------------------------------------------------------------------------- faults, status


def test_a_device_fault_ends_the_run_only_once_the_session_is_armed(bare: DeviceSession) -> None:
    bare._dispatch(0.0, fp.Fault(code=fp.FaultCode.OVERCURRENT, servo=1, value=2500))
    bare._dispatch(0.0, status(1, S.FAULT))
    assert bare.failure is None and len(bare.fault_reports) == 1  # before the handshake: recorded only
    bare._armed = True
    bare._dispatch(0.0, fp.Fault(code=fp.FaultCode.OVERCURRENT, servo=1, value=2500))
    assert isinstance(bare.failure, DeviceFault)
    what = fp.describe_fault(fp.FaultCode.OVERCURRENT, 1, 2500)
    assert str(bare.failure) == f"device fault OVERCURRENT: {what}"
    with pytest.raises(DeviceFault):
        bare.check()


def test_a_reset_during_the_run_says_so(bare: DeviceSession) -> None:
    bare._armed = True
    bare._dispatch(0.0, fp.Fault(code=fp.FaultCode.RESET, servo=0xFF, value=0))
    assert str(bare.failure) == "the device reset during the run (state lost)"


@pytest.mark.parametrize("state", [S.ESTOP, S.FAULT])
def test_status_alone_says_the_device_stopped(bare: DeviceSession, state: S) -> None:
    """The Fault message may be lost: a Status in ESTOP or FAULT while armed ends the run, naming
    the state and the latched bits; RUNNING or STOPPING do not."""
    bare._armed = True
    for seq, ok in enumerate((S.RUNNING, S.STOPPING, S.IDLE)):
        bare._dispatch(0.0, status(seq, ok))
    assert bare.failure is None
    bare._dispatch(
        0.0,
        fp.Status(
            state=state,
            faults=fp.FaultFlags.ESTOP | fp.FaultFlags.RESET,
            bus_voltage_v=6.0,
            schema_hash=fp.SCHEMA_HASH,
            heartbeat_seq=0,
            seq=9,
        ),
    )
    assert isinstance(bare.failure, DeviceFault)
    assert str(bare.failure) == f"device is in {state.name} (faults: ESTOP, RESET)"
    assert bare.state is state and bare.bus_voltage_v == pytest.approx(6.0)


def test_a_status_with_another_schema_is_a_mismatch(bare: DeviceSession) -> None:
    bare._dispatch(0.0, status(1, schema_hash=0x1234))
    assert isinstance(bare.failure, ProtocolMismatch)
    assert str(bare.failure) == "device Status carries schema 0x1234"


def test_the_first_failure_is_kept(bare: DeviceSession) -> None:
    bare._armed = True
    bare._dispatch(0.0, fp.Fault(code=fp.FaultCode.ESTOP, servo=0xFF, value=0))
    bare._dispatch(0.0, fp.Fault(code=fp.FaultCode.RESET, servo=0xFF, value=0))
    assert "ESTOP" in str(bare.failure)


def test_odometry_and_limits_and_info_are_stored(bare: DeviceSession) -> None:
    bare._dispatch(
        0.0, fp.Odometry(device_time_us=1_500_000, distance_mm=12.3, event=fp.OdometryEvent.PERIODIC)
    )
    assert list(bare.odometry) == [(1.5, pytest.approx(0.0123), 0)]
    limits = fp.DeviceLimits(servo=1, travel_mm=10.0, current_a=2.0, speed_mm_s=300.0)
    bare._dispatch(0.0, limits)
    assert bare.device_limits == {1: limits}


# ---------------------------------------------------------------------------------- end to end


def test_handshake_order_and_configuration_values() -> None:
    """docs/protocol.md, 'For the host': GetInfo, a Heartbeat, Stop, ClearFault, time syncs, then
    ConfigureWatchdog (250 ms: at least 10 heartbeats of 20 ms) and ConfigureTelemetry (500 Hz,
    every servo, Status at 20 Hz); heartbeats keep coming."""
    with device() as (fw, port, uri), session(uri) as s:
        assert s.info is not None and s.info.servo_count == 2 and s.n_servos == 2
        assert s.state_at_connect is S.IDLE and s.faults_at_connect & fp.FaultFlags.RESET
        assert len(s.device_limits) == 2
        kinds = port.heard_kinds()
        first = [k for i, k in enumerate(kinds) if k not in kinds[:i]]
        assert first[:4] == [fp.GetInfo, fp.Heartbeat, fp.Stop, fp.ClearFault]
        assert (
            kinds.index(fp.ClearFault) < kinds.index(fp.TimeSyncRequest) < kinds.index(fp.ConfigureWatchdog)
        )
        # open() syncs 7 times; the heartbeat's own syncs start 0.5 s later (one may slip in on a
        # loaded machine before the ConfigureWatchdog)
        assert 7 <= kinds[: kinds.index(fp.ConfigureWatchdog)].count(fp.TimeSyncRequest) <= 8
        heard = [m for _, m in port.heard]
        (wd,) = [m for m in heard if isinstance(m, fp.ConfigureWatchdog)]
        (tm,) = [m for m in heard if isinstance(m, fp.ConfigureTelemetry)]
        assert wd.timeout_ms == 250 and s.watchdog_ms == 250
        assert (tm.rate_hz, tm.servo_mask, tm.status_rate_hz) == (500, 0xFF, 20)
        assert fw.cfg.watchdog_s == 0.25 and fw.cfg.telemetry_hz == 500
        # a device at speed 1 (it may fall a little behind on a loaded machine)
        assert s.clock.samples >= 5 and s.clock.drift == pytest.approx(1.0, abs=0.3)
        assert abs(s.device_now_s(fresh=True) - fw.now_s) < 0.25
        assert s._armed


def test_heartbeat_every_20_ms_with_consecutive_seqs_and_a_time_sync_every_half_second() -> None:
    """Over 1 s, a heartbeat every 20 ms is 50; however loaded the machine, the loop cannot send
    more than 51 (a badly loaded one sends fewer). Each seq is the last one + 1 (mod 256)."""
    with device() as (_, port, uri), session(uri) as s:
        s._hb_seq = 240  # so that the window sees the seq wrap
        time.sleep(0.1)  # the beat in flight when it was set is not in the window
        t0 = time.monotonic()
        time.sleep(1.0)
        t1 = time.monotonic()
        with port._lock:
            beats = [m for t, m in port.heard if isinstance(m, fp.Heartbeat) and t0 <= t < t1]
            syncs = [m for t, m in port.heard if isinstance(m, fp.TimeSyncRequest) and t0 <= t < t1]
        assert s._heartbeat.is_alive()
        # every time_sync_period_s (0.5 s) a TimeSyncRequest rides with a heartbeat: 2 in 1 s (1 to
        # 3 allowing for where the window starts), not one per heartbeat
        assert 1 <= len(syncs) <= 3, len(syncs)
        assert 10 <= len(beats) <= 51, len(beats)  # (fewer than 50 only when the machine is loaded)
        seqs = [b.seq for b in beats]
        assert all((b - a) % 256 == 1 for a, b in itertools.pairwise(seqs)), seqs


def test_another_protocol_version_is_refused_naming_both() -> None:
    with (
        device(protocol_version=1) as (_, _, uri),
        session(uri, open_it=False) as s,
        pytest.raises(ProtocolMismatch) as err,
    ):
        s.open()
    assert str(err.value).endswith(
        f"device speaks protocol v1 schema 0x{fp.SCHEMA_HASH:04X}; this host speaks v{fp.PROTOCOL_VERSION} "
        f"schema 0x{fp.SCHEMA_HASH:04X}. Update the firmware or the host so they match."
    )


def test_dropped_status_and_telemetry_are_counted_exactly() -> None:
    """Drop 3 Status frames and 5 of servo 1's Telemetry frames once the session is open: the
    counters say 3 and [0, 5]; nothing else was lost."""
    status_drop = DropNext(3, lambda m: isinstance(m, fp.Status))
    tele_drop = DropNext(5, lambda m: isinstance(m, fp.Telemetry) and m.servo == 1)
    with device() as (_, port, uri):
        port.drop = lambda m: status_drop(m) or tele_drop(m)
        with session(uri) as s:
            base_status = s.loss.status_lost
            base_tele = list(s.loss.telemetry_lost)
            status_drop.armed = tele_drop.armed = True
            assert wait_until(lambda: len(status_drop.dropped) == 3 and len(tele_drop.dropped) == 5)
            seen = s.status_count
            received = list(s.loss.telemetry_received)
            assert wait_until(
                lambda: s.status_count >= seen + 3 and s.loss.telemetry_received[1] > received[1] + 50
            )
            assert s.loss.status_lost - base_status == 3
            assert [a - b for a, b in zip(s.loss.telemetry_lost, base_tele, strict=True)] == [0, 5]
            assert s.loss.bad_frames == 0


def test_a_lost_ack_is_retried_and_the_device_acts_once() -> None:
    """The first Ack of ConfigureWatchdog is dropped: the host resends the same command byte for
    byte (one retry counted), the device answers again without acting twice."""
    drop = DropNext(1, lambda m: isinstance(m, fp.Ack) and m.command_id == fp.ConfigureLimits.ID)
    cfg = SessionConfig(ack_timeout_s=0.1)
    with device() as (fw, port, uri):
        port.drop = drop
        with session(uri, cfg) as s:
            drop.armed = True
            before = s.loss.ack_retries
            ack = s.command(fp.ConfigureLimits, servo=0, travel_mm=10.0, current_a=5.0, speed_mm_s=500.0)
            assert isinstance(ack, fp.Ack) and len(drop.dropped) == 1
            assert s.loss.ack_retries - before == 1
            sent = [m for _, m in port.heard if isinstance(m, fp.ConfigureLimits)]
            assert len(sent) == 2 and sent[0] == sent[1]
            assert fw.cfg.travel_mm[0] == 10.0


def test_no_answer_at_all_is_an_ack_timeout_after_every_try() -> None:
    drop = DropNext(99, lambda m: isinstance(m, fp.Ack | fp.Nack) and m.command_id == fp.StageWaveform.ID)
    cfg = SessionConfig(ack_timeout_s=0.05, ack_retries=3)
    with device() as (_, port, uri):
        port.drop = drop
        with session(uri, cfg) as s:
            drop.armed = True
            before = s.loss.ack_retries  # (a loaded machine may have made the handshake retry too)
            with pytest.raises(AckTimeout) as err:
                s.command(fp.StageWaveform, servo=0, amplitude_mm=1.0, frequency_hz=1.0, phase_deg=0.0)
            assert str(err.value).endswith("no answer to StageWaveform after 4 tries")
            assert s.loss.ack_retries - before == 3
            assert len([m for _, m in port.heard if isinstance(m, fp.StageWaveform)]) == 4


def test_a_refusal_is_raised_in_words() -> None:
    with device() as (_, _, uri), session(uri) as s:
        with pytest.raises(CommandRefused) as err:
            s.command(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=0)
        assert str(err.value) == "device refused Start: BAD_VALUE (servo 0 has nothing staged)"
        with pytest.raises(CommandRefused) as err:
            s.configure_limits(1, travel_mm=50.0, current_a=1.0, speed_mm_s=100.0)
        assert str(err.value) == "device refused ConfigureLimits: LIMIT (servo 1)"


def test_estop_while_a_start_is_armed_ends_the_run_at_once() -> None:
    """Start staged for 3 s ahead; before it commits the device is e-stopped (its own input) and its
    Fault ESTOP frame is lost. The Status that says ESTOP ends the run well before the start time:
    the host does not wait for a start that will never come."""
    drop = DropNext(1, lambda m: isinstance(m, fp.Fault) and m.code == fp.FaultCode.ESTOP)
    with device() as (fw, port, uri):
        port.drop = drop
        with session(uri) as s:
            for servo in (0, 1):
                s.command(fp.StageWaveform, servo=servo, amplitude_mm=5.0, frequency_hz=1.0, phase_deg=0.0)
                s.command(
                    fp.StageShape, servo=servo, offset_mm=0.0, duty=0.5, coupling_per_s=0.0, alpha_per_s=5.0
                )
            at_s = s.device_now_s(fresh=True) + 3.0
            s.command(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=int(at_s * 1e6) % (1 << 32))
            drop.armed = True
            t0 = time.monotonic()
            port.inject(fp.EStop())
            assert s.wait_for_sample(at_s + 1.0, 2.5)  # woken by the failure, not by a sample
            waited = time.monotonic() - t0
            assert isinstance(s.failure, DeviceFault) and "ESTOP" in str(s.failure)
            assert len(drop.dropped) == 1 and not any(f.code == fp.FaultCode.ESTOP for f in s.fault_reports)
            assert waited < 2.5
            with pytest.raises(DeviceFault):
                s.check()
            assert fw.state is S.ESTOP and fw.first_start_s is None  # the Start never committed


def test_a_device_gone_quiet_is_e_stopped_and_the_link_declared_lost() -> None:
    """Every Status dropped after the handshake: after link_timeout_s (0.3 s) with none, the host
    sends EStop first, then fails with LinkLost."""
    drop = DropNext(10**9, lambda m: isinstance(m, fp.Status))
    cfg = SessionConfig(link_timeout_s=0.3)
    with device() as (fw, port, uri):
        port.drop = drop
        with session(uri, cfg) as s:
            drop.armed = True
            assert wait_until(lambda: s.failure is not None, 3.0)
            assert isinstance(s.failure, LinkLost)
            assert str(s.failure).endswith("s; e-stop sent")
            assert wait_until(lambda: fw.state is S.ESTOP, 2.0)


def test_a_link_lost_while_clearing_faults_stays_lost() -> None:
    """The firmware stops while a ClearFault waits for its Ack (5 tries of 0.3 s): the link is
    declared lost 0.3 s in, and clearing the device's faults does not clear that."""
    cfg = SessionConfig(link_timeout_s=0.3)
    with device() as (fw, _, uri), session(uri, cfg) as s:
        fw.stop()
        with pytest.raises(AckTimeout):
            s.clear_faults()
        assert isinstance(s.failure, LinkLost)
        with pytest.raises(LinkLost):
            s.check()


def test_clear_faults_returns_to_idle_and_forgets_the_failure() -> None:
    with device() as (_, port, uri), session(uri) as s:
        port.inject(fp.EStop())
        assert wait_until(lambda: s.state is S.ESTOP and isinstance(s.failure, DeviceFault))
        assert s.clear_faults()
        assert s.failure is None and s.state is S.IDLE and s._armed


def test_telemetry_before_any_sample_clock_counts_from_the_first_frame(bare: DeviceSession) -> None:
    """No SampleClock yet: indices come from the seq (the first frame seen is 7), losses count from
    there (8 lost on servo 0), and no time is invented — NaN, nothing to wait for."""
    bare._rate_hz = 100
    for k in (7, 8, 9, 18):
        bare._dispatch(0.0, telemetry(k, 0))
    bare._dispatch(0.0, telemetry(6, 0))  # before the first: not a late frame of the count
    assert bare.loss.telemetry_lost == [8, 0]
    assert bare.newest_sample_s() is None
    assert not bare.wait_for_sample(0.0, 0.0)
    frames = bare.take_telemetry(until_complete=False)
    assert list(frames.sample_index) == [6, 7, 8, 9, 18]  # nothing was delivered yet: 6 is kept
    assert np.isnan(frames.time_s).all()


def test_no_device_info_is_a_link_error_after_five_requests() -> None:
    """Nobody at the other end of the pty: five GetInfo, 0.4 s apart, then a LinkError that says
    what to check."""
    master, slave = os.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    try:
        with session("serial:" + name, open_it=False) as s:
            t0 = time.monotonic()
            with pytest.raises(LinkError) as err:
                s.open()
            waited = time.monotonic() - t0
            assert 5 * 0.4 - 0.05 <= waited < 4.0, waited  # five waits of 0.4 s
            assert str(err.value) == (
                f"{name}: no DeviceInfo from the device (is it powered, is this the right port, "
                "baud rate or CAN bitrate and node?)"
            )
            time.sleep(0.05)
            decoder = fp.SerialDecoder()
            decoder.feed(os.read(master, 65536))
            assert [type(m) for m in decoder.messages()] == [fp.GetInfo] * 5
    finally:
        os.close(master)
        os.close(slave)


def test_a_link_that_fails_under_the_session_is_its_failure() -> None:
    """The device end of the pty goes away: the host's reads fail, the session's failure is that
    LinkError, check() raises it, and estop() (best effort) does not."""
    with device() as (fw, port, uri), session(uri) as s:
        fw.stop()
        os.close(port._slave_keepalive)
        os.close(port.master)
        assert wait_until(lambda: s.failure is not None, 3.0)
        assert isinstance(s.failure, LinkError)
        with pytest.raises(LinkError):
            s.check()
        s.estop()
        with pytest.raises(LinkError):
            s.send(fp.Heartbeat(seq=1))


def test_the_watchdog_covers_ten_heartbeats_on_a_fast_device_clock() -> None:
    """A device 5× faster than us: 10 heartbeats of 20 ms are 10 × 0.02 × drift s of its time
    (about 1000 ms), more than the 250 ms asked for. (No periodic sync: the drift the host used
    is the one it still holds.) Asked for 20 s, the host sends the protocol's 10 000 ms maximum."""
    quiet = SessionConfig(time_sync_period_s=10.0)
    with device(speed=5.0, exact=True) as (fw, _, uri), session(uri, quiet) as s:
        assert s.clock.drift > 2.0  # about 5 (less if the device falls behind on a loaded machine)
        # at least ten heartbeats; more where this host's own gaps while opening called for it
        # (three times the largest: a loaded test machine), never past the protocol's 10 s
        assert math.ceil(10 * 0.02 * s.clock.drift * 1000) <= s.watchdog_ms <= 10_000
        assert fw.cfg.watchdog_s == s.watchdog_ms / 1000
    with device(exact=True) as (fw, _, uri), session(uri, SessionConfig(watchdog_ms=20_000)) as s:
        assert s.watchdog_ms == 10000 and fw.cfg.watchdog_s == 10.0


def test_another_schema_is_refused_naming_both() -> None:
    with (
        device(schema_hash=0x1234) as (_, _, uri),
        session(uri, open_it=False) as s,
        pytest.raises(ProtocolMismatch) as err,
    ):
        s.open()
    assert f"schema 0x1234; this host speaks v{fp.PROTOCOL_VERSION} schema 0x{fp.SCHEMA_HASH:04X}" in str(
        err.value
    )


def test_open_without_clearing_faults_keeps_them() -> None:
    with device() as (fw, port, uri), session(uri, open_it=False) as s:
        s.open(clear_faults=False)
        assert fp.ClearFault not in port.heard_kinds()
        assert fw.faults & fp.FaultFlags.RESET
        first_beat = next(m for _, m in port.heard if isinstance(m, fp.Heartbeat))
        assert first_beat.seq == 1
        assert s._heartbeat.daemon and s._drain.daemon  # an unclosed session never holds the process


def test_bad_frames_on_the_link_are_counted_and_every_message_is_passed_on() -> None:
    """Two garbled frames from the device: bad_frames says 2; on_message sees what was dispatched."""
    with device() as (_, port, uri), session(uri) as s:
        seen: list[fp.Message] = []
        s.on_message = lambda host_s, msg: seen.append(msg)
        port.garble(b"\x05\x01\x02\x03\x00\x04\xff\xfe\x00")
        assert wait_until(lambda: s.loss.bad_frames == 2 and any(isinstance(m, fp.Status) for m in seen))
        time.sleep(0.1)
        assert s.loss.bad_frames == 2


def test_time_sync_bookkeeping_is_bounded(bare: DeviceSession) -> None:
    """At most 64 requests are remembered: with 66 outstanding, an answer to one leaves 65 and all
    are forgotten; with 65, an answer leaves 64 and they are kept. The answer updates the clock."""
    for n, left in ((66, 0), (65, 64)):
        bare._sync_sent = {i: 1.0 for i in range(n)}
        before = bare.clock.samples
        bare._dispatch(1.002, fp.TimeSyncResponse(host_time_us=0, device_time_us=5_000_000))
        assert len(bare._sync_sent) == left
        assert bare.clock.samples == before + 1
    bare._dispatch(2.0, fp.TimeSyncResponse(host_time_us=12345, device_time_us=0))  # not ours: ignored
    assert bare.clock.samples == 2


def test_the_clock_estimate_forgets_all_but_the_last_32_exchanges() -> None:
    """Eight exchanges on device = host, then 32 on device = 3 + 2·host: only the 32 are fitted."""
    c = ClockEstimate()
    for i in range(8):
        c.add(0.1 * i, 0.1 * i + 0.001, 0.1 * i + 0.0005)
    for i in range(32):
        mid = 1.0 + 0.1 * i
        c.add(mid - 0.0005, mid + 0.0005, 3.0 + 2.0 * mid)
    assert c.drift == pytest.approx(2.0, abs=1e-9) and c.offset_s == pytest.approx(3.0, abs=1e-7)


def test_host_times_of_samples_and_the_odometry_bound(bare: DeviceSession) -> None:
    """A sample's host time is that of its first frame; the odometry store keeps the last 20 000."""
    bare._rate_hz = 100
    bare._dispatch(0.0, fp.SampleClock(sample_index=0, device_time_us=0))
    for k in range(3):
        bare._dispatch(10.0 + k, telemetry(k, 0))
        bare._dispatch(20.0 + k, telemetry(k, 1))
    assert list(bare.take_telemetry(until_complete=False).host_time_s) == [10.0, 11.0, 12.0]
    for i in range(20_001):
        bare._on_odometry(
            0.0, fp.Odometry(device_time_us=i, distance_mm=0.0, event=fp.OdometryEvent.PERIODIC)
        )
    assert len(bare.odometry) == 20_000 and bare.odometry[0][0] == pytest.approx(1e-6)


def test_a_fault_with_no_bits_says_none(bare: DeviceSession) -> None:
    bare._armed = True
    bare._dispatch(0.0, status(1, S.FAULT))
    assert str(bare.failure) == "device is in FAULT (faults: none)"


def test_samples_carry_position_command_and_current_in_si(bare: DeviceSession) -> None:
    """Telemetry in mm and A becomes metres and amperes, per servo column."""
    bare._rate_hz = 100
    bare._dispatch(0.0, fp.SampleClock(sample_index=40, device_time_us=1_000_000))
    for k in range(40, 46):
        bare._dispatch(0.0, telemetry(k, 0, position_mm=1.5, command_mm=2.5, current_a=0.125))
        bare._dispatch(0.0, telemetry(k, 1, position_mm=-1.5, command_mm=-2.5, current_a=-0.25))
    # the newest sample, 45, is 5 samples after the clock's: 1.0 s + 5 / 100 Hz
    assert bare.newest_sample_s() == pytest.approx(1.05)
    assert bare.wait_for_sample(1.05, 0.0) and not bare.wait_for_sample(1.0500001, 0.0)
    f = bare.take_telemetry(until_complete=False)
    assert f.position_m[0] == pytest.approx([1.5e-3, -1.5e-3])
    assert f.command_m[0] == pytest.approx([2.5e-3, -2.5e-3])
    assert f.current_a[0] == pytest.approx([0.125, -0.25])
    assert f.time_s == pytest.approx(1.0 + np.arange(6) / 100)


def test_the_newest_sample_at_index_zero_and_without_a_rate(bare: DeviceSession) -> None:
    bare._dispatch(0.0, fp.SampleClock(sample_index=0, device_time_us=2_000_000))
    bare._dispatch(0.0, telemetry(0, 0))
    assert bare.newest_sample_s() is None  # no rate configured: no time
    assert not bare.wait_for_sample(0.0, 0.0)
    bare._rate_hz = 50
    assert bare.newest_sample_s() == pytest.approx(2.0)  # sample 0 is the clock's own instant
    assert bare.wait_for_sample(2.0, 0.0)


def test_clock_estimate_is_anchored_at_the_latest_exchange() -> None:
    """Drift from the fit (2.0), position from the latest exchange: a device clock that wandered
    10 ms off the line at its last exchange is followed, 27.01 s at host 11 s."""
    c = ClockEstimate()
    for i in range(5):
        mid = 10.0 + 0.1 * i
        c.add(mid - 0.001, mid + 0.001, 5.0 + 2.0 * mid)
    c.add(10.5 - 0.001, 10.5 + 0.001, 5.0 + 2.0 * 10.5 + 0.01)
    assert c.device_time(11.0) == pytest.approx(26.0 + 0.01 + c.drift * 0.5, abs=1e-9)
    assert c.device_time(10.5) == pytest.approx(26.01, abs=1e-9)


def test_check_wait_and_fresh_clock_on_a_quiet_session(bare: DeviceSession) -> None:
    """No failure: check() is silent, waiting for a state not reached times out (False); a link
    failure not yet seen becomes the session's; a fresh clock reading with nobody answering waits
    its 0.5 s and no more."""
    bare.check()
    assert not bare.wait_for_state({S.RUNNING}, 0.01)
    t0 = time.monotonic()
    bare.device_now_s()  # not fresh: the estimate as it is, no exchange, no wait
    assert time.monotonic() - t0 < 0.2 and not bare._sync_sent
    t0 = time.monotonic()
    bare.device_now_s(fresh=True)
    waited = time.monotonic() - t0
    assert 0.45 <= waited < 1.4, waited
    bare.link.failure = LinkError("loop://: gone")
    with pytest.raises(LinkError, match="gone"):
        bare.check()
    assert bare.failure is bare.link.failure
    assert bare.wait_for_state({S.RUNNING}, 0.01)  # a failure ends every wait


def test_a_fresh_clock_reading_waits_for_its_answer() -> None:
    with device() as (_, _, uri), session(uri) as s:
        before = s.clock.samples
        t0 = time.monotonic()
        s.device_now_s(fresh=True)
        assert s.clock.samples > before
        assert time.monotonic() - t0 < 0.48  # not the 0.5 s it waits for an answer that never comes


def test_clear_faults_ignores_a_stale_fault_status_and_waits_for_idle() -> None:
    """A Status still saying ESTOP arrives after the ClearFault (it was on its way): it is not a
    new failure, and clear_faults waits for the IDLE that follows."""
    with device() as (_, port, uri), session(uri) as s:
        port.inject(fp.EStop())
        assert wait_until(lambda: s.state is S.ESTOP and isinstance(s.failure, DeviceFault))
        stale = {"left": 1}

        original_write = port.write

        def write(msgs: list[fp.Message]) -> None:
            out = []
            for m in msgs:
                if isinstance(m, fp.Status) and fp.ClearFault in port.heard_kinds() and stale["left"]:
                    stale["left"] -= 1
                    m = fp.Status(
                        state=S.ESTOP,
                        faults=fp.FaultFlags.ESTOP,
                        bus_voltage_v=m.bus_voltage_v,
                        schema_hash=m.schema_hash,
                        heartbeat_seq=m.heartbeat_seq,
                        seq=m.seq,
                    )
                out.append(m)
            original_write(out)

        port.write = write  # type: ignore[method-assign]
        assert s.clear_faults()
        assert stale["left"] == 0 and s.failure is None and s.state is S.IDLE


def test_clear_faults_gives_up_after_its_timeout() -> None:
    """The device never says IDLE (its Status lost): False after timeout_s, not a hang."""
    drop = DropNext(10**9, lambda m: isinstance(m, fp.Status))
    with device() as (_, port, uri):
        port.drop = drop
        with session(uri, SessionConfig(link_timeout_s=30.0)) as s:
            port.inject(fp.EStop())
            assert wait_until(lambda: s.state is S.ESTOP and isinstance(s.failure, DeviceFault))
            drop.armed = True
            t0 = time.monotonic()
            assert not s.clear_faults(timeout_s=0.3)
            assert time.monotonic() - t0 < 2.0


def test_a_first_sample_clock_places_the_count_and_a_repeat_changes_nothing(bare: DeviceSession) -> None:
    """The first SampleClock says sample 650: seq 650 mod 256 = 138 is sample 650. The same
    SampleClock again (a repeated frame) is not a restart: nothing is forgotten."""
    bare._rate_hz = 500
    clock = fp.SampleClock(sample_index=650, device_time_us=4_000_000)
    bare._dispatch(0.0, clock)
    assert bare.newest_sample_s() is None  # no sample yet
    for k in range(650, 660):
        bare._dispatch(0.0, telemetry(k, 0))
        bare._dispatch(0.0, telemetry(k, 1))
        if k == 655:
            bare._dispatch(0.0, clock)
    frames = bare.take_telemetry(until_complete=False)
    assert list(frames.sample_index) == list(range(650, 660))
    assert frames.time_s == pytest.approx(4.0 + np.arange(10) / 500)


def test_a_device_that_restarts_its_telemetry_is_followed(bare: DeviceSession) -> None:
    """A SampleClock whose index is below the last one: the device restarted the stream. What was
    not yet taken is dropped, and counting (over more than one wrap of the seq) starts again."""
    bare._rate_hz = 500
    bare._dispatch(0.0, fp.SampleClock(sample_index=0, device_time_us=1_000_000))
    for k in range(1000):
        if k and k % 128 == 0:
            bare._dispatch(0.0, fp.SampleClock(sample_index=k, device_time_us=1_000_000 + 2000 * k))
        bare._dispatch(0.0, telemetry(k, 0))
        bare._dispatch(0.0, telemetry(k, 1))
    bare._dispatch(0.0, fp.SampleClock(sample_index=3, device_time_us=9_000_000))
    assert bare.newest_sample_s() is None and not bare.wait_for_sample(0.0, 0.0)
    for k in range(3, 303):  # the 128-sample SampleClocks of the new stream lost: the seq carries it
        bare._dispatch(0.0, telemetry(k, 0))
        if k == 10:
            bare._dispatch(0.0, telemetry(2, 0))  # from before the restart (8 behind): dropped
        bare._dispatch(0.0, telemetry(k, 1))
    frames = bare.take_telemetry(until_complete=False)
    assert list(frames.sample_index) == list(range(3, 303))
    assert frames.time_s == pytest.approx(9.0 + (np.arange(3, 303) - 3) / 500)
    assert bare.loss.telemetry_lost == [0, 0]


def test_frames_more_than_16_behind_are_taken_as_ahead(bare: DeviceSession) -> None:
    """The seq can only say so much: a frame 16 samples behind the newest is late (kept), one 17
    behind is read as 239 ahead — the design's bound on reordering (SEQ_BEHIND)."""
    bare._rate_hz = 100
    bare._dispatch(0.0, fp.SampleClock(sample_index=0, device_time_us=0))
    for k in range(41):
        if k not in (24, 23):
            bare._dispatch(0.0, telemetry(k, 0))
    bare._dispatch(0.0, telemetry(24, 0))  # 16 behind 40
    assert bare.loss.telemetry_lost == [1, 0]
    bare._dispatch(0.0, telemetry(23, 0))  # 17 behind: sample 279
    assert bare.loss.telemetry_lost == [1 + 279 - 41, 0]


def test_a_long_gap_is_counted_through_the_sample_clock(bare: DeviceSession) -> None:
    """300 samples lost (more than the seq tells): the SampleClock at 650 re-anchors the count."""
    bare._rate_hz = 500
    bare._dispatch(0.0, fp.SampleClock(sample_index=0, device_time_us=0))
    for k in [*range(100), *range(650, 700)]:
        if k == 650:
            bare._dispatch(0.0, fp.SampleClock(sample_index=650, device_time_us=1_300_000))
        bare._dispatch(0.0, telemetry(k, 0))
        bare._dispatch(0.0, telemetry(k, 1))
    assert bare.loss.telemetry_lost == [550, 550]
    frames = bare.take_telemetry(until_complete=False)
    assert list(frames.sample_index) == [*range(100), *range(650, 700)]


def test_fault_reports_keep_every_fault_message(bare: DeviceSession) -> None:
    fault = fp.Fault(code=fp.FaultCode.WATCHDOG, servo=0xFF, value=251)
    bare._dispatch(0.0, fault)
    assert bare.fault_reports == [fault]


def test_acked_commands_count_their_seq_up_by_one_and_wrap() -> None:
    """The host increments seq per command (from a random start): ClearFault, ConfigureWatchdog and
    ConfigureTelemetry of the handshake are consecutive; after 255 comes 0."""
    with device() as (_, port, uri), session(uri) as s:
        acked = [m for _, m in port.heard if m.ACKED]
        seqs = [m.seq for m in acked]  # type: ignore[attr-defined]
        assert [type(m) for m in acked] == [fp.ClearFault, fp.ConfigureWatchdog, fp.ConfigureTelemetry]
        assert [(b - a) % 256 for a, b in itertools.pairwise(seqs)] == [1, 1]
        s._seq = 254
        assert s.command(fp.ConfigureWatchdog, timeout_ms=250).seq == 255
        assert s.command(fp.ConfigureWatchdog, timeout_ms=250).seq == 0


class BootingFirmware(VirtualFirmware):
    """A device in BOOT for its first `boot_s` of device time: its Status says BOOT and it answers
    every acked command with Nack BAD_STATE (detail 0), as docs/protocol.md says."""

    boot_s = 0.4

    def _booting(self) -> bool:
        return self.now_s < self.boot_s

    def _handle(self, msg: fp.Message) -> None:
        if msg.ACKED and self._booting():
            self._send(fp.Nack(command_id=msg.ID, seq=msg.seq, error=fp.NackCode.BAD_STATE, detail=0))  # type: ignore[attr-defined]
            return
        super()._handle(msg)

    def _send(self, msg: fp.Message) -> None:
        if isinstance(msg, fp.Status) and self._booting():
            msg = fp.Status(
                state=S.BOOT,
                faults=msg.faults,
                bus_voltage_v=msg.bus_voltage_v,
                schema_hash=msg.schema_hash,
                heartbeat_seq=msg.heartbeat_seq,
                seq=msg.seq,
            )
        super()._send(msg)


class OneServoFirmware(VirtualFirmware):
    """Says it has one servo (its info and limits); the second's frames still go out."""

    def _send(self, msg: fp.Message) -> None:
        if isinstance(msg, fp.DeviceInfo):
            msg = dataclasses.replace(msg, servo_count=1)
        if isinstance(msg, fp.DeviceLimits) and msg.servo == 1:
            return
        super()._send(msg)


@contextmanager
def firmware_of(kind: type[VirtualFirmware]) -> Iterator[tuple[VirtualFirmware, ScriptedPort, str]]:
    port = ScriptedPort()
    fw = kind(port, ExactPlant, speed=1.0)
    fw.start()
    try:
        yield fw, port, port.describe()
    finally:
        fw.stop()
        port.close()


def test_the_host_waits_out_a_device_in_boot() -> None:
    """The first Status says BOOT (for 0.4 s): the host sends no acked command until a Status shows
    another state, so nothing is refused; it remembers the device said BOOT when it connected."""
    with firmware_of(BootingFirmware) as (fw, port, uri), session(uri) as s:
        assert s.state_at_connect is S.BOOT
        clear_at = next(t for t, m in port.heard if isinstance(m, fp.ClearFault))
        assert fw.now_s >= 0.4 and s.state is S.IDLE
        assert not [m for _, m in port.heard if isinstance(m, fp.StageWaveform)]
        assert clear_at > 0  # it was sent, and acknowledged (open() returned)


def test_a_device_stuck_in_boot_is_waited_for_1_5_s_then_refuses() -> None:
    """BOOT lasts at most 1 s, the spec says: the host waits 1.5 s, then its ClearFault is
    refused in words."""

    class StuckInBoot(BootingFirmware):
        boot_s = 1e9

    with firmware_of(StuckInBoot) as (_, _, uri), session(uri, open_it=False) as s:
        t0 = time.monotonic()
        with pytest.raises(CommandRefused) as err:
            s.open()
        waited = time.monotonic() - t0
    assert str(err.value) == "device refused ClearFault: BAD_STATE (the device is in BOOT)"
    assert 1.5 <= waited < 2.45, waited


def test_a_one_servo_device_gives_one_column() -> None:
    with firmware_of(OneServoFirmware) as (_, _, uri), session(uri) as s:
        assert s.n_servos == 1
        assert wait_until(lambda: s.loss.telemetry_received[0] > 20)
        frames = s.take_telemetry()
        assert frames.position_m.shape[1] == 1
        assert np.diff(frames.time_s) == pytest.approx(1 / 500)  # 500 Hz on the device clock
        assert len(s.loss.telemetry_received) == 1  # one counter: the device's servo 1 frames are not ours


def test_what_arrived_before_the_session_is_discarded() -> None:
    """A stale DeviceInfo waiting in the link (a device that spoke before anyone listened) is not
    taken for the answer to our GetInfo."""
    with device() as (_, _, uri), session(uri, open_it=False) as s:
        stale = fp.DeviceInfo(
            firmware_major=9,
            firmware_minor=9,
            firmware_patch=9,
            protocol_version=1,
            schema_hash=0x1234,
            servo_count=2,
            capabilities=fp.Capability(0),
        )
        s.link.inbox.put((0.0, stale))
        s.open()
        assert s.info is not None and s.info.schema_hash == fp.SCHEMA_HASH


def test_open_syncs_the_clock_exactly_seven_times() -> None:
    """Seven exchanges 20 ms apart (> 100 ms, so a scaled clock's drift shows); with the periodic
    sync 10 s away none of the heartbeat's own syncs can mix in."""
    with device() as (_, port, uri), session(uri, SessionConfig(time_sync_period_s=10.0)):
        kinds = port.heard_kinds()
        assert kinds.count(fp.TimeSyncRequest) == 7


def test_the_drift_range_is_what_the_round_trips_allow() -> None:
    """A device clock at exactly 2 × the host's, stamped anywhere within each 1 ms round trip:
    the range holds 2, and is no wider than the two exchanges 0.3 s apart allow with 1 ms of
    reach between them; a clock that jumps 10 ms between exchanges fits no steady rate
    at any stamp resolution the spec allows (NaN)."""
    est = ClockEstimate()
    for i, where in enumerate((0.0, 1.0, 0.5, 0.2)):  # where in the round trip the device stamped
        send = 10.0 + 0.1 * i
        est.add(send, send + 0.001, 2.0 * (send + where * 0.001))
    lo, hi = est.drift_bounds
    assert lo <= 2.0 <= hi
    # no wider than the first and last exchange alone allow: 0.6004 / 0.301 … 0.6004 / 0.299
    assert lo >= 0.6004 / 0.301 - 1e-9 and hi <= 0.6004 / 0.299 + 1e-9, (lo, hi)
    jumpy = ClockEstimate()
    for i in range(4):
        send = 10.0 + 0.1 * i
        jumpy.add(send, send + 0.001, send + 0.0005 + (0.010 if i == 2 else 0.0))
    assert all(math.isnan(x) for x in jumpy.drift_bounds)


def test_clock_estimate_edges_of_the_fit() -> None:
    """Three good exchanges are enough to leave a slow one out; two exchanges 0.1 s apart already
    give the drift (device = 2·host); two whose host times are only 40 ms apart do not (the device
    span, 80 ms, is not what counts)."""
    three = ClockEstimate()
    for i in range(3):
        send = 1.0 + 0.25 * i
        three.add(send, send + 0.001, send + 0.0005 + 7.0)
    three.add(2.0, 2.0055, 2.00275 + 7.04)
    assert three.drift == pytest.approx(1.0, abs=1e-9) and three.offset_s == pytest.approx(7.0, abs=1e-9)
    two = ClockEstimate()
    two.add(1.0, 1.001, 2 * 1.0005)
    two.add(1.1, 1.101, 2 * 1.1005)
    assert two.drift == pytest.approx(2.0, abs=1e-9)
    close = ClockEstimate()
    close.add(1.0, 1.001, 2 * 1.0005)
    close.add(1.04, 1.041, 2 * 1.0405)
    assert close.drift == 1.0
