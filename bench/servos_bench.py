"""Off-the-shelf servo buses on their emulators: the sustained streaming rate, the
position-to-feedback latency and the host's CPU, at each bus's default speed (DYNAMIXEL 57,600 baud,
the X-series factory setting; ODrive CAN 250 kbit/s, its factory setting) and at a fast setting.

The baseline, measured in the same run, is the wire's own bound: the packets of one period at the
bus's bit rate (DYNAMIXEL: Sync Write + Fast Sync Read and its answer; ODrive: four 8-byte frames
of the host's and the cyclic ones). Ratios are achieved / bound. Columns: the bus cycle (goals
written → both feedbacks read back), goal→pos (a goal is sent a lookahead ahead of its time: from
sending it until the measured slider is there), misfit (RMS of measured against commanded
position once aligned), host CPU (this process, % of one core), rt (the bus thread got SCHED_FIFO).

    python bench/servos_bench.py [--seconds 3]
"""

from __future__ import annotations

import argparse
import os
import resource
import signal
import subprocess
import sys
import time
from typing import Any

import numpy as np


def _emulator(*args: str) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "crawler", "emulate", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    assert proc.stdout is not None
    return proc, proc.stdout.readline().strip()


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def measure(uri: str, rate_hz: float, seconds: float) -> dict[str, Any]:
    from crawler.wiring import open_robot
    from hal.robot import Spine, TelemetryBlock

    robot = open_robot(f"{uri}&rate={rate_hz:g}")
    with robot:
        robot.place(Spine("rigid"), 1)
        cmd = robot.make_waveforms(amplitude_mm=8.0, frequency_hz=2.0, phase_deg=180)
        cpu0, wall0 = _cpu_s(), time.perf_counter()
        sent0 = robot.stream_stats().jitter.sent
        robot.start(cmd)
        blocks = [robot.advance(0.25) for _ in range(int(seconds / 0.25))]
        wall = time.perf_counter() - wall0
        cpu = _cpu_s() - cpu0
        stats = robot.stream_stats()
        robot.stop()
    blk = TelemetryBlock.concat(blocks)
    keep = blk.time_s > 1.0  # past the soft start
    t, cmd_m, pos_m = blk.time_s[keep], blk.command_m[keep, 0], blk.position_m[keep, 0]
    lags = np.arange(0.0, 0.15, 0.0005)
    rms = [np.sqrt(np.mean((pos_m - np.interp(t - lag, t, cmd_m)) ** 2)) for lag in lags]
    best = int(np.argmin(rms))
    return {
        "achieved_hz": (stats.jitter.sent - sent0) / wall,
        "asked_hz": rate_hz,
        "cycle_median_ms": stats.cycle_median_us / 1e3,
        "cycle_p99_ms": stats.cycle_p99_us / 1e3,
        "late_p99_ms": stats.jitter.late_p99_us / 1e3,
        "missed": stats.missed,
        # a goal is sent a lookahead before its time; the slider is there `lag` after that time
        "latency_ms": (robot.lookahead_s + lags[best]) * 1e3,
        "misfit_mm": rms[best] * 1e3,
        "cpu_pct": 100 * cpu / wall,
        "realtime": stats.realtime,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    args = ap.parse_args()
    from hal.dynamixel.bus import default_rate_hz, wire_cycle_s

    rows = []
    for baud in (57600, 1_000_000, 4_000_000):
        proc, uri = _emulator("--dynamixel", f"?baudrate={baud}")
        try:
            bound = 1 / wire_cycle_s(baud)
            for rate in (default_rate_hz(baud), min(1000.0, bound)):
                m = measure(uri, rate, args.seconds)
                rows.append((f"dynamixel {baud} baud", bound, m))
        finally:
            os.kill(proc.pid, signal.SIGTERM)
            proc.wait(10)
    for bitrate in (250_000, 1_000_000):
        proc, uri = _emulator("--odrive", f"serve:127.0.0.1:0?bitrate={bitrate}")
        try:
            host_bits = 4 * (47 + 64)
            cyclic_bits_s = 2 * (1 / 0.010 + 1 / 0.010 + 1 / 0.1) * (47 + 64)
            bound = (bitrate - cyclic_bits_s) / host_bits
            for rate in (100.0, min(1000.0, bound)):
                m = measure(uri, rate, args.seconds)
                rows.append((f"odrive {bitrate // 1000} kbit/s", bound, m))
        finally:
            os.kill(proc.pid, signal.SIGTERM)
            proc.wait(10)
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    head = (
        "bus                     wire bound  asked  achieved  ratio  cycle med/p99 ms  goal→pos ms"
        "  misfit mm  host CPU  rt"
    )
    print(head)
    for name, bound, m in rows:
        print(
            f"{name:<24}{bound:>8.0f} Hz {m['asked_hz']:>6.0f} {m['achieved_hz']:>8.0f}"
            f" {m['achieved_hz'] / bound:>6.2f}  {m['cycle_median_ms']:>6.2f}/{m['cycle_p99_ms']:<6.2f}"
            f"   {m['latency_ms']:>8.1f}   {m['misfit_mm']:>8.3f}"
            f"  {m['cpu_pct']:>6.1f} %  {'y' if m['realtime'] else 'n'}"
        )


if __name__ == "__main__":
    main()
