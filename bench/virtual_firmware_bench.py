"""What the virtual firmware costs the host: CPU seconds per second of device time, run as fast as it
can (`speed` inf) in-process on a pty whose far end another process drains, against the bare plant
stepped in the same blocks (the baseline, measured in the same run).

    python bench/virtual_firmware_bench.py [--seconds 10] [--rounds 3] [--block-ticks N ...]

By default at two block sizes: the 2 ms block the firmware runs at speed 1, and the 20 ms block it
runs once it has fallen behind wall time (hal.pacing's catch-up). Two phases each: IDLE with no
telemetry, then RUNNING (both servos oscillating at 1 Hz, 180° apart) with telemetry at 1 kHz × 2
servos and Status at 10 Hz, a Heartbeat every 50 ms. At speed 1 the figure *is* the share of a core
the firmware needs (`crawler emulate` at real time, less the pacing loop's waits), so on a host where
it gets less than that share its clock falls behind real time until its blocks grow.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import time

import numpy as np

import firmware_protocol as fp
from crawler.wiring import stiffness_plant_factory
from hal.firmware.device_ports import PtyPort
from hal.firmware.virtual_firmware import VirtualFirmware
from hal.pacing import block_ticks, catch_up_ticks
from sim.params import SimParams


def _drive(fw: VirtualFirmware, device_s: float, heartbeat_every: int) -> float:
    """CPU seconds to advance `device_s` of device time, a Heartbeat every `heartbeat_every` blocks."""
    blocks = math.ceil(device_s / (fw.block_ticks * fw.dt))
    seq = 0
    t0 = time.process_time()
    for k in range(blocks):
        if heartbeat_every and k % heartbeat_every == 0:
            seq = (seq + 1) % 256
            fw._handle(fp.Heartbeat(seq=seq))
        fw.service(0.0)
        fw.block(fw.block_ticks)
    return (time.process_time() - t0) / (blocks * fw.block_ticks * fw.dt)


def _plant_only(fw: VirtualFirmware, device_s: float) -> float:
    plant = fw.make_plant(None)
    plant.reset(0)
    n = fw.block_ticks
    blocks = math.ceil(device_s / (n * fw.dt))
    t = np.arange(n) * fw.dt
    t0 = time.process_time()
    for k in range(blocks):
        phase = 2 * math.pi * (k * n * fw.dt + t)
        command = np.column_stack([4.5e-3 * np.cos(phase), 4.5e-3 * np.cos(phase + math.pi)])
        plant.step_block(command)
    return (time.process_time() - t0) / (blocks * n * fw.dt)


def _round(seconds: float, block_ticks: int) -> tuple[float, float, float]:
    """(bare plant, IDLE, RUNNING) in CPU seconds per device second, one fresh firmware."""
    port = PtyPort()
    drain = subprocess.Popen(["cat", port.slave_name], stdout=subprocess.DEVNULL)
    try:
        fw = VirtualFirmware(port, stiffness_plant_factory(SimParams()), speed=math.inf)
        fw.block_ticks = block_ticks
        port._heard_at = time.monotonic() + 1e9  # a host is listening: the session's backlog bound
        hb = max(1, round(0.05 / (fw.block_ticks * fw.dt)))
        idle = _drive(fw, seconds, 0)
        for msg in (
            fp.ConfigureWatchdog(seq=1, timeout_ms=500),
            fp.ConfigureTelemetry(seq=2, rate_hz=1000, servo_mask=fp.ALL_SERVOS, status_rate_hz=10),
            *(
                fp.StageWaveform(seq=3 + s, servo=s, amplitude_mm=4.5, frequency_hz=1.0, phase_deg=180.0 * s)
                for s in range(2)
            ),
            *(
                fp.StageShape(
                    seq=5 + s, servo=s, offset_mm=0.0, duty=0.5, coupling_per_s=0.0, alpha_per_s=5.0
                )
                for s in range(2)
            ),
            fp.Start(seq=7, servo_mask=fp.ALL_SERVOS, start_time_us=0),
        ):
            fw._handle(msg)
        running = _drive(fw, seconds, hb)
        assert fw.state == fp.DeviceState.RUNNING, fw.state
        plant = _plant_only(fw, seconds)
    finally:
        drain.terminate()
        drain.wait()
        port.close()
    return plant, idle, running


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="device seconds per phase and round")
    ap.add_argument("--rounds", type=int, default=3, help="fresh firmwares measured (medians shown)")
    ap.add_argument(
        "--block-ticks",
        type=int,
        action="append",
        help="plant steps per block (repeatable; default: as at speed 1, and the most a catch-up runs)",
    )
    args = ap.parse_args()
    dt_s = SimParams().dt_s
    for ticks in args.block_ticks or [block_ticks(1.0, dt_s), catch_up_ticks(1.0, dt_s)]:
        plant, idle, running = np.median([_round(args.seconds, ticks) for _ in range(args.rounds)], axis=0)
        print(f"virtual firmware, blocks of {ticks} ticks, median of {args.rounds} × {args.seconds:g} s")
        print(f"  bare plant.step_block (baseline)        {plant:.3f} CPU-s per device-s")
        print(f"  IDLE, no telemetry                      {idle:.3f}  ({idle / plant:.2f}× the plant)")
        print(f"  RUNNING, telemetry 1 kHz × 2, Status    {running:.3f}  ({running / plant:.2f}× the plant)")


if __name__ == "__main__":
    main()
