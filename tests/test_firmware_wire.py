"""The POSIX build of the C firmware, frame by frame over its pty: what docs/protocol.md's "Device
behaviour" asks, checked from the wire with the host's own codec (the device is C in another
process; nothing of the host's session logic is involved)."""

from __future__ import annotations

import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import serial
from cobs import cobs

import firmware_protocol as fp
from trials.trial import crossing_phase_deg

ROOT = Path(__file__).resolve().parent.parent
RUN = ROOT / "firmware" / "run"
S = fp.DeviceState


class Wire:
    """The host end of the pty: frames out, decoded messages in."""

    def __init__(self, port: str) -> None:
        self.port = serial.Serial(port, timeout=0)
        self.decoder = fp.SerialDecoder()
        self.seen: list[fp.Message] = []
        self.consumed: list[fp.Message] = []  # what wait_for went through, in order
        self.start_us = 0  # the last Start's requested time (tests of faults)
        self.port.write(b"\x00")

    def send(self, msg: fp.Message) -> None:
        self.port.write(fp.encode_frame(msg))

    def send_raw(self, msg_id: int, payload: bytes) -> None:
        body = bytes([msg_id]) + payload
        crc = fp.crc16(body)
        self.port.write(cobs.encode(body + bytes([crc & 0xFF, crc >> 8])) + b"\x00")

    def poll(self) -> None:
        data = self.port.read(65536)
        if data:
            self.decoder.feed(data)
            self.seen += list(self.decoder.messages())

    def wait_for(self, pred: Callable[[fp.Message], bool], timeout_s: float = 5.0) -> fp.Message:
        deadline = time.monotonic() + timeout_s
        while True:
            self.poll()
            for i, msg in enumerate(self.seen):
                if pred(msg):
                    self.consumed += self.seen[: i + 1]
                    del self.seen[: i + 1]
                    return msg
            if time.monotonic() > deadline:
                raise AssertionError("no matching message")
            time.sleep(0.002)

    def answer(self, command_id: int, seq: int, timeout_s: float = 5.0) -> fp.Ack | fp.Nack:
        msg = self.wait_for(
            lambda m: isinstance(m, fp.Ack | fp.Nack) and m.command_id == command_id and m.seq == seq,
            timeout_s,
        )
        assert isinstance(msg, fp.Ack | fp.Nack)
        return msg

    def status(self, timeout_s: float = 5.0) -> fp.Status:
        self.seen.clear()
        msg = self.wait_for(lambda m: isinstance(m, fp.Status), timeout_s)
        assert isinstance(msg, fp.Status)
        return msg

    def device_us(self) -> int:
        self.send(fp.TimeSyncRequest(host_time_us=12345))
        msg = self.wait_for(lambda m: isinstance(m, fp.TimeSyncResponse) and m.host_time_us == 12345)
        assert isinstance(msg, fp.TimeSyncResponse)
        return msg.device_time_us

    def relax_watchdog(self) -> None:
        """A 10 s watchdog, for tests not about it: a test process starved by a busy machine must
        not trip it between two Heartbeats."""
        self.send(fp.ConfigureWatchdog(seq=250, timeout_ms=10000))
        assert isinstance(self.answer(0x24, 250), fp.Ack)

    def stage(self, seq: int, phase_deg: float = 180.0, alpha_per_s: float = 5.0) -> None:
        for servo in (0, 1):
            self.send(
                fp.StageWaveform(
                    seq=seq, servo=servo, amplitude_mm=5.0, frequency_hz=2.0, phase_deg=phase_deg * servo
                )
            )
            assert isinstance(self.answer(0x25, seq), fp.Ack)
            seq += 1
            self.send(
                fp.StageShape(
                    seq=seq,
                    servo=servo,
                    offset_mm=0.0,
                    duty=0.5,
                    coupling_per_s=10.0,
                    alpha_per_s=alpha_per_s,
                )
            )
            assert isinstance(self.answer(0x26, seq), fp.Ack)
            seq += 1

    def stream(self) -> list[fp.Message]:
        """Everything received since `consumed` was last cleared, in order."""
        return self.consumed + self.seen

    def close(self) -> None:
        self.port.close()


@pytest.fixture
def wire() -> Iterator[Wire]:
    subprocess.run(["make", "-s", "-C", str(ROOT / "firmware"), "posix"], check=True, capture_output=True)
    proc = subprocess.Popen([str(RUN), "posix"], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        uri = proc.stdout.readline().strip()
        w = Wire(uri.removeprefix("serial:"))
        try:
            # as the spec asks of a host: wait for a Status that shows the device out of BOOT
            w.wait_for(lambda m: isinstance(m, fp.Status) and m.state != S.BOOT)
            yield w
        finally:
            w.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(10)
        if proc.stdout is not None:
            proc.stdout.close()


def test_get_info_is_answered_by_device_info_then_one_device_limits_per_servo(wire: Wire) -> None:
    wire.send(fp.GetInfo())
    info = wire.wait_for(lambda m: isinstance(m, fp.DeviceInfo))
    assert isinstance(info, fp.DeviceInfo)
    assert (info.protocol_version, info.schema_hash, info.servo_count) == (
        fp.PROTOCOL_VERSION,
        fp.SCHEMA_HASH,
        2,
    )
    limits = [wire.wait_for(lambda m: isinstance(m, fp.DeviceLimits)) for _ in range(2)]
    assert [lim.servo for lim in limits if isinstance(lim, fp.DeviceLimits)] == [0, 1]
    assert all(isinstance(lim, fp.DeviceLimits) and lim.travel_mm == 15.0 for lim in limits)


def test_what_a_device_does_not_expect_is_answered_as_the_spec_says(wire: Wire) -> None:
    wire.send_raw(0x50, bytes([7, 1, 2]))  # no such message
    nack = wire.answer(0x50, 7)
    assert isinstance(nack, fp.Nack) and (nack.error, nack.detail) == (fp.NackCode.UNKNOWN_COMMAND, 0)
    wire.send_raw(0xFF, bytes([8]))  # beyond 7 bits: named by its low 7 bits, as refusal_for does
    nack = wire.answer(0x7F, 8)
    assert nack == fp.refusal_for(0xFF, bytes([8]))
    wire.send_raw(0x09, bytes([9] * 8))  # a device → host id
    nack = wire.answer(0x09, 9)
    assert isinstance(nack, fp.Nack) and nack.error == fp.NackCode.UNKNOWN_COMMAND
    wire.send_raw(0x24, bytes([11, 5, 0]))  # ConfigureWatchdog timeout 5 ms: field 1 out of range
    nack = wire.answer(0x24, 11)
    assert isinstance(nack, fp.Nack) and (nack.error, nack.detail) == (fp.NackCode.BAD_VALUE, 1)
    wire.send_raw(0x24, bytes([12, 100]))  # wrong length
    nack = wire.answer(0x24, 12)
    assert isinstance(nack, fp.Nack) and (nack.error, nack.detail) == (fp.NackCode.BAD_VALUE, 0xFF)
    wire.send_raw(0x26, bytes([13, 0, 0, 0, 250, 0, 0, 25]))  # StageShape duty 1.0: field 3
    nack = wire.answer(0x26, 13)
    assert isinstance(nack, fp.Nack) and (nack.error, nack.detail) == (fp.NackCode.BAD_VALUE, 3)
    wire.send(fp.ConfigureTelemetry(seq=14, rate_hz=300, servo_mask=0xFF, status_rate_hz=10))
    nack = wire.answer(0x23, 14)  # 300 Hz does not divide the 1 kHz control rate
    assert isinstance(nack, fp.Nack) and (nack.error, nack.detail) == (fp.NackCode.BAD_VALUE, 1)
    wire.send(fp.ResetPlant(seq=15, seed=1, stiffness_n_per_mm=0.0))
    nack = wire.answer(0x28, 15)  # not a virtual device
    assert isinstance(nack, fp.Nack) and (nack.error, nack.detail) == (fp.NackCode.UNSUPPORTED, 6)
    wire.port.write(b"\x05\x01\x02\x03\x04\x00")  # garbage: a bad CRC
    assert wire.status().faults & fp.FaultFlags.COMM


def test_a_retry_is_answered_again_without_starting_twice(wire: Wire) -> None:
    wire.relax_watchdog()
    wire.send(fp.ConfigureTelemetry(seq=1, rate_hz=100, servo_mask=0xFF, status_rate_hz=20))
    assert isinstance(wire.answer(0x23, 1), fp.Ack)
    wire.stage(20)
    start = fp.Start(seq=30, servo_mask=0xFF, start_time_us=0)
    wire.send(start)
    assert isinstance(wire.answer(0x27, 30), fp.Ack)
    for k in range(75):  # 1.5 s: the soft start (α = 5/s) has the amplitude at 4.97 of 5 mm
        time.sleep(0.02)
        wire.send(fp.Heartbeat(seq=k))
    wire.send(start)  # the very same bytes: answered again, not a second start from rest
    assert isinstance(wire.answer(0x27, 30), fp.Ack)
    wire.seen.clear()
    peak = 0.0
    for k in range(15):  # 0.3 s, more than half a 2 Hz cycle: |command| passes its amplitude
        time.sleep(0.02)
        wire.send(fp.Heartbeat(seq=100 + k))
        wire.poll()
    for m in wire.seen:
        if isinstance(m, fp.Telemetry) and m.servo == 0:
            peak = max(peak, abs(m.command_mm))
    assert peak > 4.5  # restarted from rest it could not pass 3.6 mm within 0.3 s


def test_estop_reports_once_latches_and_clears(wire: Wire) -> None:
    wire.send(fp.EStop())
    fault = wire.wait_for(lambda m: isinstance(m, fp.Fault) and m.code == fp.FaultCode.ESTOP)
    assert isinstance(fault, fp.Fault) and (fault.servo, fault.value) == (0xFF, 0)
    wire.send(fp.EStop())  # already e-stopped: no second Fault
    time.sleep(0.1)
    wire.poll()
    assert not any(isinstance(m, fp.Fault) for m in wire.seen)
    status = wire.status()
    assert status.state == S.ESTOP and status.faults & fp.FaultFlags.ESTOP
    wire.send(fp.ConfigureWatchdog(seq=40, timeout_ms=300))
    nack = wire.answer(0x24, 40)
    assert isinstance(nack, fp.Nack) and (nack.error, nack.detail) == (
        fp.NackCode.FAULT_LATCHED,
        fp.FaultCode.ESTOP,
    )
    wire.send(fp.ClearFault(seq=41))
    assert isinstance(wire.answer(0x03, 41), fp.Ack)
    status = wire.status()
    assert status.state == S.IDLE and status.faults == 0


def test_start_in_the_past_on_the_wrapping_clock(wire: Wire) -> None:
    wire.relax_watchdog()
    wire.stage(50)
    now = wire.device_us()
    wire.send(fp.Start(seq=60, servo_mask=0xFF, start_time_us=(now - 2_000_000) % (1 << 32) or 1))
    nack = wire.answer(0x27, 60)
    assert isinstance(nack, fp.Nack) and nack.error == fp.NackCode.TIME_PAST
    assert wire.status().state == S.IDLE
    now = wire.device_us()
    wire.send(fp.Start(seq=61, servo_mask=0xFF, start_time_us=(now - 500_000) % (1 << 32) or 1))
    assert isinstance(wire.answer(0x27, 61), fp.Ack)  # up to 1 s late: commits at once
    wire.send(fp.Heartbeat(seq=1))
    assert wire.status().state == S.RUNNING
    wire.send(fp.Stop(servo_mask=0x01))  # any mask: every servo stops
    deadline = time.monotonic() + 3.0
    while (state := wire.status().state) != S.IDLE and time.monotonic() < deadline:
        wire.send(fp.Heartbeat(seq=2))
    assert state == S.IDLE


def test_the_watchdog_sleeps_in_idle_and_trips_while_running(wire: Wire) -> None:
    time.sleep(0.7)  # longer than the 500 ms default, no Heartbeat: IDLE does not trip
    status = wire.status()
    assert status.state == S.IDLE and not status.faults & fp.FaultFlags.WATCHDOG
    wire.send(fp.ConfigureWatchdog(seq=70, timeout_ms=100))
    assert isinstance(wire.answer(0x24, 70), fp.Ack)
    wire.stage(71)
    wire.send(fp.Start(seq=80, servo_mask=0xFF, start_time_us=0))
    assert isinstance(wire.answer(0x27, 80), fp.Ack)
    fault = wire.wait_for(lambda m: isinstance(m, fp.Fault) and m.code == fp.FaultCode.WATCHDOG, 1.0)
    assert isinstance(fault, fp.Fault)
    assert 100 <= fault.value <= 102  # the timeout plus at most one control period (1 ms), in ms
    status = wire.status()
    assert status.state == S.FAULT and status.faults & fp.FaultFlags.WATCHDOG


def test_the_phase_difference_is_exact_from_the_first_cycle(wire: Wire) -> None:
    wire.relax_watchdog()
    wire.send(fp.ConfigureTelemetry(seq=1, rate_hz=1000, servo_mask=0xFF, status_rate_hz=20))
    assert isinstance(wire.answer(0x23, 1), fp.Ack)
    wire.stage(2, phase_deg=150.0)
    wire.send(fp.Start(seq=10, servo_mask=0xFF, start_time_us=(wire.device_us() + 50_000) % (1 << 32) or 1))
    assert isinstance(wire.answer(0x27, 10), fp.Ack)
    samples: dict[int, list[float]] = {}
    k_full, last = 0, None
    for hb in range(60):  # 1.2 s: the first two and a half cycles at 2 Hz, amplitude still rising
        time.sleep(0.02)
        wire.send(fp.Heartbeat(seq=hb))
        wire.poll()
        for m in wire.seen:
            if isinstance(m, fp.Telemetry) and m.flags & fp.ServoFlags.OSCILLATING:
                if last is not None and m.seq != last:
                    k_full += (m.seq - last) % 256
                last = m.seq
                samples.setdefault(k_full, [np.nan, np.nan])[m.servo] = m.command_mm
        wire.seen.clear()
    ks = sorted(k for k, v in samples.items() if not np.isnan(v).any())
    t = np.array(ks) / 1000.0
    x = np.array([samples[k] for k in ks]) * 1e-3
    assert t[-1] - t[0] > 1.0
    # the commands: front (servo 1) leads rear by 150° from the first upward crossing on
    assert abs(crossing_phase_deg(t, x, 2.0) - 150.0) < 0.1


# ---------------------------------------------------------------------------------- device-side faults
# Each `--fault` of the POSIX build does the wrong thing docs/firmware.md says, seen on the wire, so a
# conformance suite can rely on them to show that its checks fail.


@contextmanager
def faulty(*faults: str) -> Iterator[Wire]:
    proc = subprocess.Popen(
        [str(RUN), "posix", *(f"--fault={f}" for f in faults)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        w = Wire(proc.stdout.readline().strip().removeprefix("serial:"))
        try:
            w.wait_for(lambda m: isinstance(m, fp.Status) and m.state != S.BOOT)
            yield w
        finally:
            w.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(10)
        if proc.stdout is not None:
            proc.stdout.close()


def _run(
    w: Wire, seconds: float, phase_deg: float = 180.0, rate_hz: int = 1000, amplitude_mm: float = 5.0
) -> None:
    """Telemetry on, both servos started from IDLE, heartbeats for `seconds`; every message from
    the telemetry's start on is in w.stream()."""
    w.consumed.clear()
    w.seen.clear()
    w.send(fp.ConfigureTelemetry(seq=200, rate_hz=rate_hz, servo_mask=0xFF, status_rate_hz=20))
    assert isinstance(w.answer(0x23, 200), fp.Ack)
    w.stage(201, phase_deg)
    start_us = (w.device_us() + 30_000) % (1 << 32) or 1
    w.send(fp.Start(seq=210, servo_mask=0xFF, start_time_us=start_us))
    assert isinstance(w.answer(0x27, 210), fp.Ack)
    w.start_us = start_us
    _heartbeats(w, seconds)


def _heartbeats(w: Wire, seconds: float) -> None:
    end = time.monotonic() + seconds
    k = 0
    while time.monotonic() < end:
        w.send(fp.Heartbeat(seq=k % 256))
        k += 1
        time.sleep(0.02)
        w.poll()


def _samples(w: Wire) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(device time s, command mm (N, 2), flags (N, 2)) of the telemetry in w.seen, from its SampleClock."""
    stream = w.stream()
    clock = next(m for m in stream if isinstance(m, fp.SampleClock))
    base_k, base_us = clock.sample_index, clock.device_time_us
    rows: dict[int, list[float]] = {}
    k_full, last = base_k, base_k % 256
    for m in stream[stream.index(clock) + 1 :]:
        if isinstance(m, fp.Telemetry):
            k_full += (m.seq - last) % 256
            last = m.seq
            rows.setdefault(k_full, [np.nan] * 4)[2 * m.servo : 2 * m.servo + 2] = [
                m.command_mm,
                int(m.flags),
            ]
    ks = sorted(k for k, r in rows.items() if not np.isnan(r).any())
    r = np.array([rows[k] for k in ks])
    t = (base_us + (np.array(ks) - base_k) * 1000) * 1e-6
    return t, r[:, [0, 2]], r[:, [1, 3]].astype(int)


def test_fault_slow_ack() -> None:
    with faulty("slow-ack=60") as w:
        t0 = time.monotonic()
        w.send(fp.ConfigureWatchdog(seq=1, timeout_ms=1000))
        assert isinstance(w.answer(0x24, 1), fp.Ack)
        assert time.monotonic() - t0 >= 0.06


def test_fault_retry_twice() -> None:
    # Start, Stop, then the Start again byte for byte (a host whose Ack was lost): a right device
    # answers it again and stays stopped; this one starts over.
    for faults, moving in (((), False), (("retry-twice",), True)):
        with faulty(*faults) as w:
            w.relax_watchdog()
            w.stage(1, alpha_per_s=25.0)
            start = fp.Start(seq=10, servo_mask=0xFF, start_time_us=0)  # on receipt, whenever
            w.send(start)
            assert isinstance(w.answer(0x27, 10), fp.Ack)
            _heartbeats(w, 0.3)
            w.send(fp.Stop(servo_mask=0xFF))
            _heartbeats(w, 0.8)  # 5 mm decaying at α = 25/s is below 1 µm after 0.34 s: IDLE
            assert w.status().state == S.IDLE
            w.send(start)
            assert isinstance(w.answer(0x27, 10), fp.Ack)
            _heartbeats(w, 0.2)
            assert (w.status().state == S.RUNNING) is moving


@pytest.mark.parametrize(
    ("fault", "lo_ms", "hi_ms"), [("watchdog-late", 399, 402), ("no-watchdog", None, None)]
)
def test_fault_watchdog(fault: str, lo_ms: int | None, hi_ms: int | None) -> None:
    with faulty(fault) as w:
        w.send(fp.ConfigureWatchdog(seq=1, timeout_ms=100))
        assert isinstance(w.answer(0x24, 1), fp.Ack)
        w.stage(2)
        w.send(fp.Start(seq=10, servo_mask=0xFF, start_time_us=0))
        assert isinstance(w.answer(0x27, 10), fp.Ack)
        if lo_ms is None or hi_ms is None:
            time.sleep(0.6)
            w.poll()
            assert not any(isinstance(m, fp.Fault) and m.code == fp.FaultCode.WATCHDOG for m in w.seen)
        else:
            fault_msg = w.wait_for(lambda m: isinstance(m, fp.Fault) and m.code == fp.FaultCode.WATCHDOG)
            assert isinstance(fault_msg, fp.Fault) and lo_ms <= fault_msg.value <= hi_ms


def test_fault_start_late_and_phase_error() -> None:
    with faulty("start-late=20000", "phase-error=10") as w:
        w.relax_watchdog()
        _run(w, 1.2, phase_deg=150.0)
        t, command, flags = _samples(w)
        first = t[np.argmax(np.all(flags & int(fp.ServoFlags.OSCILLATING) != 0, axis=1))]
        assert 0.019 <= first - w.start_us * 1e-6 <= 0.021  # 20 ms after the requested time
        assert abs(crossing_phase_deg(t, command * 1e-3, 2.0) - 160.0) < 0.5


def test_fault_ignore_limits() -> None:
    with faulty("ignore-limits") as w:
        for servo in (0, 1):
            w.send(
                fp.StageWaveform(seq=servo, servo=servo, amplitude_mm=20.0, frequency_hz=2.0, phase_deg=0.0)
            )
            w.answer(0x25, servo)
            w.send(
                fp.StageShape(
                    seq=10 + servo, servo=servo, offset_mm=0.0, duty=0.5, coupling_per_s=10.0, alpha_per_s=5.0
                )
            )
            w.answer(0x26, 10 + servo)
        w.send(fp.Start(seq=20, servo_mask=0xFF, start_time_us=0))
        assert isinstance(w.answer(0x27, 20), fp.Ack)  # 20 mm > the 15 mm travel: a right device Nacks LIMIT


def _telemetry_of(servo: int) -> Callable[[fp.Message], bool]:
    return lambda m: isinstance(m, fp.Telemetry) and m.servo == servo


def test_fault_estop_one() -> None:
    with faulty("estop-one") as w:
        w.send(fp.ConfigureTelemetry(seq=1, rate_hz=100, servo_mask=0xFF, status_rate_hz=20))
        w.answer(0x23, 1)
        w.send(fp.EStop())
        # the samples sent after the device said ESTOP (a loaded host reads older ones late)
        w.wait_for(lambda m: isinstance(m, fp.Status) and m.state == fp.DeviceState.ESTOP)
        w.seen.clear()
        tel = [w.wait_for(_telemetry_of(servo)) for servo in (0, 1)]
        enabled = [bool(m.flags & fp.ServoFlags.ENABLED) for m in tel if isinstance(m, fp.Telemetry)]
        assert enabled == [False, True]


def test_fault_stop_abrupt() -> None:
    with faulty("stop-abrupt") as w:
        w.relax_watchdog()
        _run(w, 0.5, rate_hz=100)
        w.send(fp.Stop(servo_mask=0xFF))
        time.sleep(0.1)
        assert w.status().state == S.IDLE  # decaying at α = 5/s would take more than a second


def test_fault_telemetry_rate_and_sample_clock() -> None:
    with faulty("telemetry-rate=2") as w:
        w.relax_watchdog()
        _run(w, 1.0, rate_hz=1000)
        clocks = [m for m in w.stream() if isinstance(m, fp.SampleClock)]
        (a, b) = clocks[0], clocks[-1]
        rate = (b.sample_index - a.sample_index) / ((b.device_time_us - a.device_time_us) * 1e-6)
        assert 975 < rate < 985  # 2 % slow
    with faulty("no-sample-clock") as w:
        w.relax_watchdog()
        _run(w, 1.4, rate_hz=100)
        assert sum(isinstance(m, fp.SampleClock) for m in w.stream()) == 1  # a right device: one a second


def test_fault_silent_unknown() -> None:
    with faulty("silent-unknown") as w:
        w.send_raw(0x50, bytes([7]))
        time.sleep(0.2)
        w.poll()
        assert not any(isinstance(m, fp.Nack) for m in w.seen)


def test_fault_odometry_backwards() -> None:
    with faulty("odometry-backwards") as w:
        w.relax_watchdog()
        _run(w, 1.5, rate_hz=100)
        odo = [m.distance_mm for m in w.stream() if isinstance(m, fp.Odometry)]
        assert odo[-1] < -10.0


def test_fault_clear_fault_ignored() -> None:
    with faulty("clear-fault-ignored") as w:
        w.send(fp.EStop())
        w.send(fp.ClearFault(seq=3))
        assert isinstance(w.answer(0x03, 3), fp.Ack)
        assert w.status().state == S.ESTOP
