"""The host session against the virtual firmware on a real pty (device end on a thread here, host
end through pyserial on the pty's slave): handshake, refusals, e-stop, retargeting, direct mode."""

from __future__ import annotations

import math
import os
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

import firmware_protocol as fp
from crawler.wiring import open_robot, sim_params, stiffness_plant_factory
from hal.errors import CommandRefused, LimitError, ProtocolMismatch
from hal.firmware.device_ports import PtyPort
from hal.firmware.robot import DeviceRobot
from hal.firmware.session import SessionConfig
from hal.firmware.virtual_firmware import VirtualFirmware
from hal.robot import Spine, TelemetryBlock
from trials.trial import crossing_phase_deg


@contextmanager
def firmware(speed: float = 10.0, **kwargs: object) -> Iterator[tuple[VirtualFirmware, str]]:
    port = PtyPort()
    fw = VirtualFirmware(port, stiffness_plant_factory(sim_params()), speed=speed, **kwargs)  # type: ignore[arg-type]
    fw.start()
    try:
        yield fw, port.describe()
    finally:
        fw.stop()
        port.close()


def test_mismatched_schema_is_refused_naming_both() -> None:
    with firmware(schema_hash=0x1234) as (_, uri), pytest.raises(ProtocolMismatch) as err:
        open_robot(uri)
    assert "0x1234" in str(err.value) and f"0x{fp.SCHEMA_HASH:04X}" in str(err.value)


def test_limits_are_checked_before_anything_is_sent() -> None:
    with firmware() as (_, uri), open_robot(uri) as robot:
        assert isinstance(robot, DeviceRobot)
        sent = robot.session.link.frames_sent
        with pytest.raises(LimitError, match="exceeds the travel limit of 15 mm"):
            robot.make_waveforms(amplitude_mm=16.0, frequency_hz=2.0, phase_deg=180.0)
        with pytest.raises(LimitError, match="speed limit"):
            robot.make_waveforms(amplitude_mm=10.0, frequency_hz=20.0, phase_deg=180.0)
        # only heartbeats and time syncs went out meanwhile: no command
        assert robot.session.link.frames_sent - sent < 10


def test_device_refuses_limits_above_its_own_maxima() -> None:
    with firmware() as (_, uri), open_robot(uri) as robot:
        assert isinstance(robot, DeviceRobot)
        with pytest.raises(CommandRefused, match="LIMIT"):
            robot.session.configure_limits(0, travel_mm=50.0, current_a=1.0, speed_mm_s=100.0)


def test_clock_estimate_finds_the_scaled_device_clock() -> None:
    with firmware(speed=5.0) as (_, uri), open_robot(uri) as robot:
        assert isinstance(robot, DeviceRobot)
        # The virtual firmware's clock is its simulated time: a thread starved of the CPU for 50 ms
        # falls 0.25 s of device time behind, then catches up, and answers meanwhile from the lagging
        # clock with a short round trip. Over 2 s of exchanges (about 10 s of device time) such a lag
        # moves the fitted drift by 2.5 %; a drift not fitted at all stays 1.0.
        time.sleep(2.0)
        assert robot.session.clock.drift == pytest.approx(5.0, rel=0.05)


def _run(robot: DeviceRobot, seconds: float, phase_deg: float = 180.0) -> TelemetryBlock:
    robot.place(Spine("rigid"), 1)
    robot.start(robot.make_waveforms(amplitude_mm=8.0, frequency_hz=2.0, phase_deg=phase_deg))
    return TelemetryBlock.concat([robot.advance(0.25) for _ in range(round(seconds / 0.25))])


def test_estop_latches_until_cleared() -> None:
    with firmware() as (_, uri), open_robot(uri) as robot:
        assert isinstance(robot, DeviceRobot)
        _run(robot, 1.0)
        robot.estop()
        deadline = time.monotonic() + 2.0  # the Fault ESTOP wakes waiters before the Status comes
        while robot.session.state is not fp.DeviceState.ESTOP and time.monotonic() < deadline:
            robot.session.wait_for_state({fp.DeviceState.ESTOP}, 0.1)
        assert robot.session.state is fp.DeviceState.ESTOP
        # v2: the device says so in a Fault ESTOP frame as well as in the fault bit
        assert any(f.code == fp.FaultCode.ESTOP for f in robot.session.fault_reports)
        assert robot.session.faults & fp.FaultFlags.ESTOP
        with pytest.raises(CommandRefused, match="FAULT_LATCHED"):
            robot.session.command(fp.ResetPlant, seed=1, stiffness_n_per_mm=0.0)
        robot.session.failure = None  # the e-stop was ours
        robot.session.command(fp.ClearFault)
        assert robot.session.wait_for_state({fp.DeviceState.IDLE}, 2.0)


def test_retarget_moves_the_phase_smoothly_while_running() -> None:
    with firmware() as (_, uri), open_robot(uri) as robot:
        assert isinstance(robot, DeviceRobot)
        _run(robot, 1.0, phase_deg=180.0)
        robot.retarget(robot.make_waveforms(amplitude_mm=8.0, frequency_hz=2.0, phase_deg=90.0))
        blk = TelemetryBlock.concat([robot.advance(0.25) for _ in range(12)])
        robot.stop()
    late = blk.time_s > blk.time_s[0] + 1.5
    assert (
        abs(math.remainder(crossing_phase_deg(blk.time_s[late], blk.command_m[late], 2.0) - 90.0, 360)) < 1.0
    )
    assert np.max(np.abs(np.diff(blk.command_m, axis=0))) < 8e-3 * 2 * math.pi * 2.0 * 0.002 * 3


def test_direct_setpoint_mode_drives_the_sliders_from_the_host() -> None:
    # A 1 s watchdog, not 250 ms: a test machine running several suites starves the host's threads
    # for a quarter second now and then, and the device rightly stops (not what this test is about).
    relaxed = SessionConfig(watchdog_ms=1000)
    with (
        firmware(speed=1.0) as (_, uri),
        open_robot(uri, direct_rate_hz=250.0, session_config=relaxed) as robot,
    ):
        assert isinstance(robot, DeviceRobot)
        blk = _run(robot, 2.0, phase_deg=180.0)
        robot.stop()
        stats = robot.streamer.stats()  # type: ignore[union-attr]
    assert stats.sent > 100
    late = blk.time_s > 1.0
    stroke = np.ptp(blk.command_m[late], axis=0)
    assert np.all(stroke > 2 * 8e-3 * 0.8)  # the device followed the streamed oscillator
    # The device takes each setpoint when it arrives: a host stalled for 20 ms near one of the late
    # second's two crossings per slider moves the mean by 7° (26° was seen in CI, the suite beside
    # it on two cores). A phase not applied would be 180° off: that is what this tells apart.
    assert (
        abs(math.remainder(crossing_phase_deg(blk.time_s[late], blk.command_m[late], 2.0) - 180.0, 360))
        < 45.0
    )


def test_a_second_session_on_the_same_device_is_not_taken_for_retries() -> None:
    """Each session's commands count from a random seq, and the device treats only a repeat of the
    very command it answered last as a retry: session after session, every Start acts."""
    from trials.spec import TrialSpec
    from trials.trial import run_trial

    spec = TrialSpec(spine="rigid", distance_mm=150.0)
    with firmware() as (fw, uri):
        for _ in range(4):
            with open_robot(uri) as robot:
                result = run_trial(robot, spec)
            assert result.status == "completed", result.reason
        assert fw.first_start_s is not None


def test_telemetry_after_a_long_gap_keeps_its_sample_index_and_counts_the_loss() -> None:
    """The 8-bit seq wraps every 256 samples: a shorter gap is told by the seq alone, a longer one
    by the SampleClock the device sends at least every 128 samples. Either way the samples keep their
    indices and device times, and the gap is counted as lost."""
    from hal.firmware.links import SerialLink
    from hal.firmware.session import DeviceSession

    link = SerialLink.open("loop://", 115200)
    session = DeviceSession(link)
    try:
        rate = 500
        session._rate_hz = rate
        session._dispatch(0.0, fp.Ack(command_id=fp.ConfigureTelemetry.ID, seq=1))  # the stream is ours
        session._dispatch(0.0, fp.SampleClock(sample_index=0, device_time_us=1_000_000))

        def sample(k: int, host_s: float) -> None:
            for servo in (0, 1):
                session._dispatch(
                    host_s,
                    fp.Telemetry(
                        seq=k % 256,
                        servo=servo,
                        flags=fp.ServoFlags.ENABLED,
                        position_mm=k * 0.01,
                        command_mm=0.0,
                        current_a=0.0,
                    ),
                )

        for k in range(100):
            sample(k, k / rate)
        for k in range(300, 350):  # 200 samples lost: within what the seq tells
            sample(k, k / rate)
        # 300 more lost; the device's next SampleClock (sample 650) re-anchors the count
        session._dispatch(650 / rate, fp.SampleClock(sample_index=650, device_time_us=1_000_000 + 650 * 2000))
        for k in range(650, 700):
            sample(k, k / rate)
        frames = session.take_telemetry(until_complete=False)
    finally:
        session.close()
    assert list(frames.sample_index) == [*range(100), *range(300, 350), *range(650, 700)]
    assert frames.time_s[-1] == pytest.approx(1.0 + 699 / rate)
    assert frames.position_m[-1, 0] == pytest.approx(6.99e-3)
    assert session.loss.telemetry_lost == [500, 500]


def test_a_pty_nobody_reads_keeps_a_bounded_backlog_of_whole_frames() -> None:
    """A real device drops what nobody reads: with no host, the pty's kernel buffer fills and the
    port keeps at most its idle backlog, dropping the oldest whole frames (never half of one)."""
    from hal.firmware.device_ports import IDLE_BACKLOG_BYTES

    port = PtyPort()
    try:
        status = fp.Status(
            state=fp.DeviceState.IDLE,
            faults=fp.FaultFlags(0),
            bus_voltage_v=6.0,
            schema_hash=0,
            heartbeat_seq=0,
            seq=0,
        )
        one = len(fp.encode_frame(status))
        for _ in range(200):  # 200 × 100 frames: far beyond any pty buffer
            port.write([status] * 100)
        assert len(port._out) <= IDLE_BACKLOG_BYTES + one
        # A host opens the port now: all it reads (the pty's buffer, then the backlog) is whole frames.
        host = os.open(port.slave_name, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
        seen = bytearray()
        try:
            for _ in range(1000):
                try:
                    seen += os.read(host, 65536)
                except BlockingIOError:
                    if not port._out:
                        break
                port._pump_out()
        finally:
            os.close(host)
        decoder = fp.SerialDecoder()
        decoder.feed(bytes(seen))
        events = list(decoder.events())
        assert len(events) > 100 and decoder.frames_bad == 0
        assert all(isinstance(e, fp.Decoded) and e.message == status for e in events)
    finally:
        port.close()


@pytest.mark.anywhere  # a bounded backlog and a handshake that works: no timing judged
def test_a_device_left_unread_after_a_session_still_answers_the_next_host() -> None:
    """After a host configured telemetry and left, the device streams into an unread pty; the next
    host's handshake must not have to wade through what piled up (at 20×, 5 s is 100 device s)."""
    with firmware(speed=20.0) as (fw, uri):
        with open_robot(uri) as robot:
            assert robot.info.virtual
        time.sleep(5.0)
        from hal.firmware.device_ports import IDLE_BACKLOG_BYTES

        assert isinstance(fw.port, PtyPort) and len(fw.port._out) <= 2 * IDLE_BACKLOG_BYTES
        with open_robot(uri) as again:
            assert again.info.virtual


def test_the_host_measures_its_heartbeat_and_keeps_the_watchdog_ahead_of_its_gaps() -> None:
    """The heartbeat's gaps are measured; a gap that comes near the watchdog (a busy host) raises the
    device's watchdog to three times it, in steps of at least half again, never past 1 s."""
    from hal.firmware.session import HeartbeatStats

    stats = HeartbeatStats(period_s=0.02)
    for gap in (0.02, 0.021, 0.05, 0.019):
        stats.record(gap)
    assert (stats.sent, stats.late, stats.max_gap_s) == (4, 1, 0.05)
    assert stats.as_dict()["heartbeat_max_gap_ms"] == 50.0 and stats.as_dict()["heartbeat_late"] == 1
    with firmware(speed=1.0) as (fw, uri), open_robot(uri) as robot:
        assert isinstance(robot, DeviceRobot)
        s = robot.session
        time.sleep(0.3)
        assert s.heartbeat.sent >= 10 and s.heartbeat.max_gap_s < 0.25
        assert s.watchdog_ms == 250 and fw.cfg.watchdog_s == pytest.approx(0.25)
        s.heartbeat.max_gap_s = 0.03  # gaps near the period (what a quiet host has): nothing to do
        assert s.keep_watchdog_ahead() is None
        s.heartbeat.max_gap_s = 0.2  # as if the host had stalled for 200 ms
        with pytest.warns(RuntimeWarning, match="left 200 ms between two heartbeats.*raised from 250 to"):
            raised = s.keep_watchdog_ahead()
        # 3 × 200 ms on the device clock (its drift estimate: 1 within 0.2 % on a quiet host, 2.7 %
        # and once 12 % off seen on a loaded CI machine, early in a session)
        assert 560 <= raised <= 700, raised
        time.sleep(0.05)
        assert s.watchdog_ms == raised and fw.cfg.watchdog_s == pytest.approx(raised / 1000)
        s.heartbeat.max_gap_s = 0.26  # 30 % more: a step of half again, not of 30 %
        with pytest.warns(RuntimeWarning):
            again = s.keep_watchdog_ahead()
        assert again == math.ceil(1.5 * raised)
        s.heartbeat.max_gap_s = 0.28  # within that step: no reconfiguration each stretch
        assert s.keep_watchdog_ahead() is None
        s.heartbeat.max_gap_s = 5.0  # a host that stalls for seconds: the watchdog stops at 1 s
        with pytest.warns(RuntimeWarning):
            capped = s.keep_watchdog_ahead()
        # 1 s of wall time on the device clock (the drift estimate, 1 within a few 0.1 % on a busy
        # host at real speed, may move between that call and this line)
        assert 1000 <= capped <= 1020, capped


def test_a_latency_timer_holds_what_the_device_sends_as_an_ftdi_adapter_does() -> None:
    """`--faults latency=MS`: bytes to the host go in USB packets of 62 at once, and fewer only once
    the oldest has waited the latency timer."""
    from hal.firmware.device_ports import FaultPlan, parse_faults

    assert parse_faults("latency=16").latency_s == pytest.approx(0.016)
    port = PtyPort(FaultPlan(latency_s=0.05))
    host = os.open(port.slave_name, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)

    def readable() -> int:
        try:
            return len(os.read(host, 65536))
        except BlockingIOError:
            return 0

    try:
        hb = fp.Heartbeat(seq=1)  # a short frame, well under a packet
        port.write([hb])
        port.flush_delayed()
        assert readable() == 0  # held
        time.sleep(0.06)
        port.flush_delayed()
        assert readable() == len(fp.encode_frame(hb))  # the timer ran out: sent
        port.write([hb] * 40)  # more than three packets' worth
        got = readable()
        assert got == 62 * (40 * len(fp.encode_frame(hb)) // 62)  # the full packets, at once
        time.sleep(0.06)
        port.flush_delayed()
        assert got + readable() == 40 * len(fp.encode_frame(hb))  # and the rest, after the timer
    finally:
        os.close(host)
        port.close()


def test_the_host_reads_a_usb_serial_adapter_s_latency_timer_and_says_how_to_lower_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On Linux the adapter's latency timer is in sysfs; above 2 ms the host says how to lower it.
    The sysfs here is a folder standing in for /sys/bus/usb-serial/devices, the port a real pty."""
    from hal.firmware import links

    adapter = tmp_path / "ttyUSB0"
    adapter.mkdir()
    (adapter / "latency_timer").write_text("16\n")
    link = tmp_path / "by-id"
    link.symlink_to(tmp_path / "ttyUSB0")  # a /dev/serial/by-id/… name resolves to the tty
    assert links.usb_latency_timer_ms(str(link), tmp_path) == 16
    assert links.usb_latency_timer_ms("/dev/null", tmp_path) is None
    assert links.usb_latency_timer_ms("socket://127.0.0.1:7", tmp_path) is None
    with firmware() as (_, uri):
        pty = uri.removeprefix("serial:")
        (tmp_path / Path(pty).name).mkdir()
        (tmp_path / Path(pty).name / "latency_timer").write_text("16\n")
        monkeypatch.setattr(links, "USB_SERIAL_SYSFS", tmp_path)
        with pytest.warns(RuntimeWarning, match=r"up to 16 ms \(its latency timer\).*echo 1 \| sudo tee"):
            opened = links.SerialLink.open(pty, 115200)
        try:
            assert opened.latency_timer_ms == 16
        finally:
            opened.close()
        (tmp_path / Path(pty).name / "latency_timer").write_text("1\n")
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # at 1 ms: nothing to say
            quiet = links.SerialLink.open(pty, 115200)
        quiet.close()


def test_a_serial_link_over_tcp_sends_each_command_at_once() -> None:
    """socket:// (a TCP serial bridge: ser2net, the POSIX build's --tcp, QEMU's UART): pyserial
    leaves Nagle's algorithm on, so a small command waited for the ACK of the one before it (the
    QEMU image's acks: p99 15–49 ms on a quiet host, 3.6–10 ms with it off). The link's own socket
    has TCP_NODELAY set, and a frame written arrives while the previous is still unread."""
    import socket

    from hal.firmware.links import SerialLink

    server = socket.create_server(("127.0.0.1", 0))
    try:
        port = server.getsockname()[1]
        link = SerialLink.open(f"socket://127.0.0.1:{port}", 1_000_000)
        peer, _ = server.accept()
        try:
            sock = link.port._socket
            assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
            link.send(fp.Heartbeat(seq=1))
            link.send(fp.Heartbeat(seq=2))  # Nagle would hold this one until the first is ACKed
            peer.settimeout(1.0)
            got = b""
            while got.count(b"\x00") < 3:  # the opening delimiter and two frames
                got += peer.recv(256)
        finally:
            link.close()
            peer.close()
    finally:
        server.close()
