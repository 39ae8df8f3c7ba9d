"""Run the C reference firmware (`firmware/run posix|qemu …`) in its own process, as a user would."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from tests.emulator import device_process

FIRMWARE = Path(__file__).resolve().parent.parent / "firmware"
RUN = FIRMWARE / "run"


@contextmanager
def firmware(*args: str) -> Iterator[str]:
    """`firmware/run ARGS` in its own process; yields the URI from its first stdout line."""
    with firmware_process(*args) as (uri, _):
        yield uri


@contextmanager
def firmware_process(*args: str) -> Iterator[tuple[str, subprocess.Popen[str]]]:
    """`firmware/run ARGS` in its own process (the firmware itself: the script execs it); yields
    the URI and the process."""
    with device_process([str(RUN), *args]) as (uri, proc):
        yield uri, proc


# The POSIX build's device-side faults (`firmware/run posix --fault SPEC`), each breaking one rule
# of docs/protocol.md: the check that must fail on it, and checks beside it that must still pass
# (what the fault leaves alone). tests/test_conformance_c_firmware.py runs QUICK of them;
# bench/conformance_bench.py runs them all.
C_FAULTS: list[tuple[str, str, tuple[str, ...]]] = [
    ("retry-twice", "retry_answered_once", ("acked_within_10ms",)),
    ("ignore-limits", "limits_refused", ("direct_setpoints",)),
    ("no-speed-clip", "commands_clipped", ("direct_setpoints",)),
    ("start-late=2000", "start_at_device_time", ("telemetry_rate",)),
    ("phase-error=5", "phase_first_cycle", ("stop_decays_at_alpha",)),
    ("ignore-duty", "duty_factor", ("phase_first_cycle",)),
    ("silent-unknown", "garbage_and_unknown_ids", ("acked_within_10ms",)),
    ("telemetry-rate=2", "telemetry_rate", ("time_sync",)),
    ("no-sample-clock", "sample_clock_cadence", ("time_sync",)),
    ("drop-telemetry=400", "telemetry_zero_loss", ("sample_clock_cadence",)),
    ("odometry-backwards", "odometry_monotone", ("telemetry_rate",)),
    ("stop-abrupt", "stop_decays_at_alpha", ("phase_first_cycle",)),
    ("no-overcurrent", "overcurrent_faults", ("clear_fault",)),
    ("watchdog-late", "watchdog", ("clear_fault",)),
    ("clear-fault-ignored", "clear_fault", ("estop_both_servos",)),
    ("estop-one", "estop_both_servos", ("watchdog",)),
]
# A fault two checks cover: the late watchdog is late in DIRECT too.
C_ALSO: dict[str, tuple[str, ...]] = {"watchdog-late": ("watchdog_direct",)}
QUICK = ("no-speed-clip", "no-overcurrent", "ignore-duty")
