"""The hardware path on the virtual firmware over a pty, in real time.

    python bench/link_bench.py [--seconds 60] [--rate 1000]

Prints: telemetry at RATE Hz per servo for SECONDS with its loss and the host process's CPU use, and
the heartbeat's gaps over that stretch (the largest and the 99th percentile, against its period);
the command-to-telemetry latency (a Setpoint sent until the first telemetry sample showing it),
median and 99th percentile, beside the protocol's bare round trip (TimeSync) measured in the same
run; and the direct-setpoint stream's timing jitter at 250 and 500 Hz.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import threading
import time

import numpy as np

import firmware_protocol as fp
from crawler.wiring import open_robot
from hal.direct import SetpointStreamer
from hal.firmware.robot import DeviceRobot
from hal.firmware.session import SessionConfig
from hal.robot import Spine


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def telemetry_soak(robot: DeviceRobot, seconds: float, rate: int) -> None:
    robot.place(Spine("rigid"), 1)
    robot.start(robot.make_waveforms(amplitude_mm=8.0, frequency_hz=2.0, phase_deg=180.0))
    before = list(robot.session.loss.telemetry_received)
    c0, w0 = cpu_s(), time.monotonic()
    samples = 0
    while time.monotonic() - w0 < seconds:
        samples += len(robot.advance(0.5))
    cpu, wall = cpu_s() - c0, time.monotonic() - w0
    loss = robot.session.loss
    got = [a - b for a, b in zip(loss.telemetry_received, before, strict=True)]
    robot.stop()
    print(
        f"telemetry {rate} Hz × 2 servos for {wall:.1f} s: {samples} samples delivered, frames received "
        f"{got}, lost {loss.telemetry_lost}, bad frames {loss.bad_frames}"
    )
    print(f"  host CPU: {cpu:.2f} s over {wall:.1f} s = {cpu / wall:.1%} of one core")
    hb = robot.session.heartbeat.as_dict()
    print(
        f"  heartbeat (period {robot.session.config.heartbeat_period_s * 1e3:.0f} ms, watchdog "
        f"{robot.session.watchdog_ms} ms): {hb['heartbeats']} sent, largest gap "
        f"{hb['heartbeat_max_gap_ms']} ms, p99 {hb['heartbeat_p99_gap_ms']} ms, "
        f"{hb['heartbeat_late']} over twice the period, real-time priority {hb['heartbeat_realtime']}"
    )


def latency(robot: DeviceRobot, n: int) -> None:
    s = robot.session
    seen: dict[float, float] = {}
    waiting: list[float] = []
    cond = threading.Condition()

    def on_message(host_s: float, msg: fp.Message) -> None:
        if (
            isinstance(msg, fp.Telemetry)
            and msg.servo == 0
            and waiting
            and abs(msg.command_mm - waiting[0]) < 1e-6
        ):
            with cond:
                seen[waiting.pop()] = host_s
                cond.notify_all()

    s.on_message = on_message
    lat = []
    for k in range(n):
        target = round(0.5 + (k % 2), 2)
        with cond:
            waiting[:] = [target]
        t0 = time.monotonic()
        s.send(fp.Setpoint(servo=0, seq=k % 256, position_mm=target))
        with cond:
            cond.wait_for(lambda t=target: t in seen, 0.5)  # type: ignore[misc]
        if target in seen:
            lat.append(seen.pop(target) - t0)
        time.sleep(0.005)
    s.on_message = None
    s.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
    rtt = []
    for _ in range(n):
        before = s.clock.samples
        t0 = time.monotonic()
        s.sync_clock()
        with s._cond:
            s._cond.wait_for(lambda b=before: s.clock.samples > b, 0.5)  # type: ignore[misc]
        rtt.append(time.monotonic() - t0)
    a, b = np.array(lat) * 1e3, np.array(rtt) * 1e3
    print(
        f"command → telemetry latency over {len(a)} Setpoints: median {np.median(a):.2f} ms, "
        f"p99 {np.percentile(a, 99):.2f} ms"
    )
    print(
        f"  bare protocol round trip (TimeSync): median {np.median(b):.2f} ms, "
        f"p99 {np.percentile(b, 99):.2f} ms; "
        f"latency / round trip = {np.median(a) / np.median(b):.1f}×"
    )


def jitter(robot: DeviceRobot, rate: float, seconds: float) -> None:
    s = robot.session
    streamer = SetpointStreamer(s.send, 2, rate_hz=rate, drift=s.clock.drift, travel_m=[0.015, 0.015])
    wave = robot.make_waveforms(amplitude_mm=5.0, frequency_hz=1.0, phase_deg=180.0).waves
    streamer.start(wave, [0.0, 0.0])
    time.sleep(seconds)
    streamer.halt()
    s.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
    st = streamer.stats()
    print(
        f"direct setpoints at {rate:.0f} Hz for {seconds:.0f} s: {st.sent} sent, lateness median "
        f"{st.late_median_us:.0f} µs, p99 {st.late_p99_us:.0f} µs, max {st.late_max_us:.0f} µs, "
        f"interval sd {st.interval_sd_us:.0f} µs (period {1e6 / rate:.0f} µs)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--rate", type=int, default=1000)
    args = parser.parse_args()
    emu = subprocess.Popen(
        [sys.executable, "-m", "crawler", "emulate", "--serial", "--speed", "1"],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        assert emu.stdout is not None
        uri = emu.stdout.readline().strip()
        cfg = SessionConfig(telemetry_rate_hz=args.rate, status_rate_hz=20)
        with open_robot(uri, session_config=cfg) as robot:
            assert isinstance(robot, DeviceRobot)
            print(f"virtual firmware on {uri}, real time; schema 0x{fp.SCHEMA_HASH:04X}")
            telemetry_soak(robot, args.seconds, args.rate)
            latency(robot, 300)
            for rate in (250.0, 500.0):
                jitter(robot, rate, min(10.0, args.seconds))
    finally:
        emu.terminate()
        emu.wait(10)


if __name__ == "__main__":
    main()
