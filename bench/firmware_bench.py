"""The C reference firmware under load: telemetry at 1 kHz × 2 servos for a minute over the UART of
the Cortex-M3 image on QEMU (mps2-an385), beside the same soak over the POSIX build on a pty
measured in the same run as the baseline.

    python bench/firmware_bench.py [--seconds 60] [--rate 1000] [--only qemu|posix|tick]

Prints per device: samples delivered, telemetry frames received and lost, bad frames, Status lost,
the host process's CPU and the device process's CPU (QEMU's or the POSIX firmware's) as a share of
one core; the TimeSync round trip; then QEMU's figures as ratios of the POSIX baseline. Last, the
control tick's cost on the Cortex-M3 image: QEMU with -icount 5 (every instruction takes 32 ns,
about a 25 MHz M3 at 0.8 instructions per cycle) running the same soak for 10 s, read from the
firmware's own counters on UART1.
"""

from __future__ import annotations

import argparse
import os
import resource
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crawler.wiring import open_robot
from hal.firmware.robot import DeviceRobot
from hal.firmware.session import SessionConfig
from hal.robot import Spine

RUN = Path(__file__).resolve().parent.parent / "firmware" / "run"
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


@dataclass
class Soak:
    name: str
    wall_s: float
    samples: int
    received: list[int]
    lost: list[int]
    bad_frames: int
    status_lost: int
    host_cpu: float  # share of one core
    device_cpu: float
    rtt_ms: float
    diag: str  # the firmware's UART1 counter lines written while the soak ran


def host_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def process_cpu_s(pid: int) -> float:
    """utime + stime of a process and its children so far (from /proc)."""
    total = 0.0
    for p in [pid, *children(pid)]:
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / CLOCK_TICKS
    return total


def children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def soak(target: str, seconds: float, rate: int, *run_args: str, diag: Path | None = None) -> Soak:
    proc = subprocess.Popen([str(RUN), target, *run_args], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        uri = proc.stdout.readline().strip()
        cfg = SessionConfig(telemetry_rate_hz=rate, status_rate_hz=20)
        with open_robot(uri, session_config=cfg, yes=True) as robot:
            assert isinstance(robot, DeviceRobot)
            s = robot.session
            robot.place(Spine("rigid"), 1)
            robot.start(robot.make_waveforms(amplitude_mm=8.0, frequency_hz=2.0, phase_deg=180.0))
            before = list(s.loss.telemetry_received)
            lost0, bad0, status0 = list(s.loss.telemetry_lost), s.loss.bad_frames, s.loss.status_lost
            c0, d0, w0 = host_cpu_s(), process_cpu_s(proc.pid), time.monotonic()
            diag_from = diag.stat().st_size if diag is not None and diag.exists() else 0
            samples = 0
            while time.monotonic() - w0 < seconds:
                samples += len(robot.advance(0.5))
            wall = time.monotonic() - w0
            diag_to = diag.stat().st_size if diag is not None and diag.exists() else 0
            host, device = host_cpu_s() - c0, process_cpu_s(proc.pid) - d0
            loss = s.loss
            result = Soak(
                name=f"{target} ({uri})",
                wall_s=wall,
                samples=samples,
                received=[a - b for a, b in zip(loss.telemetry_received, before, strict=True)],
                lost=[a - b for a, b in zip(loss.telemetry_lost, lost0, strict=True)],
                bad_frames=loss.bad_frames - bad0,
                status_lost=loss.status_lost - status0,
                host_cpu=host / wall,
                device_cpu=device / wall,
                rtt_ms=s.clock.best_rtt_s * 1e3,
                diag=diag.read_bytes()[diag_from:diag_to].decode() if diag is not None else "",
            )
            robot.stop()
            return result
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(10)


def show(r: Soak, rate: int) -> None:
    expected = rate * r.wall_s
    lost = sum(r.lost)
    print(f"{r.name}: telemetry {rate} Hz × 2 servos for {r.wall_s:.1f} s")
    print(
        f"  {r.samples} samples delivered (~{expected:.0f} expected), frames received {r.received}, "
        f"lost {r.lost} ({lost / max(1, sum(r.received) + lost):.3%}), bad frames {r.bad_frames}, "
        f"Status lost {r.status_lost}"
    )
    print(
        f"  CPU: host process {r.host_cpu:.1%} of one core, device process {r.device_cpu:.1%}; "
        f"best TimeSync round trip {r.rtt_ms:.2f} ms"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--rate", type=int, default=1000)
    parser.add_argument("--only", choices=("qemu", "posix", "tick"))
    args = parser.parse_args()
    results = {}
    for target in ("posix", "qemu"):
        if args.only in (None, target):
            results[target] = soak(target, args.seconds, args.rate)
            show(results[target], args.rate)
    if len(results) == 2:
        q, p = results["qemu"], results["posix"]
        ratio = np.array([q.host_cpu / p.host_cpu, q.device_cpu / max(p.device_cpu, 1e-9)])
        print(
            f"qemu / posix: host CPU {ratio[0]:.2f}×, device CPU {ratio[1]:.1f}×, "
            f"frames lost {sum(q.lost)} vs {sum(p.lost)}"
        )
    if args.only in (None, "tick"):
        tick_cost(args.rate)


def tick_cost(rate: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        diag = Path(tmp) / "diag.txt"
        r = soak("qemu", 10.0, rate, "--icount", str(ICOUNT_SHIFT), "--diag", str(diag), diag=diag)
    lines = [
        {k: int(v) for k, v in (item.split("=") for item in line.split())}
        for line in r.diag.splitlines()
        if line.startswith("ticks=")
    ]
    ns = 1 << ICOUNT_SHIFT
    mean_us = float(np.mean([line["tick_mean_ns"] for line in lines])) / 1000
    max_us = max(line["tick_max_us"] for line in lines)
    print(
        f"control tick on the Cortex-M3 image, QEMU -icount {ICOUNT_SHIFT} ({ns} ns per instruction), "
        f"oscillating, telemetry {rate} Hz × 2 servos, {len(lines)} s:"
    )
    print(
        f"  mean {mean_us:.0f} µs = {mean_us * 1000 / ns:.0f} instructions, max {max_us} µs = "
        f"{max_us * 1000 / ns:.0f} instructions, of a {1000} µs period; frames lost {sum(r.lost)}, "
        f"ticks late {lines[-1]['ticks_late']}, tx dropped {lines[-1]['tx_dropped']}"
    )


ICOUNT_SHIFT = 5


if __name__ == "__main__":
    main()
