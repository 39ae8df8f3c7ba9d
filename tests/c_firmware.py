"""Run the C reference firmware (`firmware/run posix|qemu …`) in its own process, as a user would."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from hal.conformance import check_names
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
    ("watchdog-any-range", "garbage_and_unknown_ids", ("acked_within_10ms",)),
    ("stop-clears-latch", "latched_state", ("clear_fault",)),
    ("slow-status", "status_rate", ("time_sync",)),
    ("clear-fault-ignored", "clear_fault", ("estop_both_servos",)),
    ("estop-one", "estop_both_servos", ("watchdog",)),
    # protocol v3's rules
    ("estop-exact-length", "estop_any_length", ("estop_both_servos",)),
    ("comm-fault-every", "garbage_and_unknown_ids", ("acked_within_10ms",)),
    ("accept-unstaged", "limits_refused", ("direct_setpoints",)),
    ("empty-mask", "limits_refused", ("direct_setpoints",)),
    ("latched-first", "latched_state", ("clear_fault",)),
    ("fault-flag-one", "watchdog", ("clear_fault",)),
    ("running-before-commit", "start_at_device_time", ("telemetry_rate",)),
    ("clock-before-ack", "sample_clock_cadence", ("time_sync",)),
    ("hold-command", "overcurrent_faults", ("clear_fault",)),
    ("no-coupling", "waveform_coupling", ("phase_first_cycle",)),
    ("read-at-ack", "staged_at_commit", ("start_at_device_time",)),
    ("comm-on-intact", "garbage_and_unknown_ids", ("acked_within_10ms",)),
    ("start-in-direct", "direct_setpoints", ("limits_refused",)),
    ("past-start-commits", "limits_refused", ("direct_setpoints",)),
    ("limits-raised", "limits_refused", ("direct_setpoints",)),
    ("absent-servo-limits", "limits_refused", ("direct_setpoints",)),
    ("empty-telemetry-mask", "limits_refused", ("direct_setpoints",)),
    ("length-detail-zero", "garbage_and_unknown_ids", ("acked_within_10ms",)),
    ("latched-accepts", "estop_both_servos", ("clear_fault",)),
    ("watchdog-in-idle", "watchdog", ("clear_fault",)),
    ("clear-stops-running", "clear_fault", ("estop_both_servos",)),
    ("slow-ack=60", "acked_within_10ms", ("time_sync",)),
    ("setpoint-ignored", "direct_setpoints", ("limits_refused",)),
    ("watchdog-in-latched", "latched_state", ("clear_fault",)),
    ("seq-skip", "telemetry_zero_loss", ("time_sync",)),
    ("no-clock-at-start", "sample_clock_cadence", ("time_sync",)),
    ("sync-echo-off", "time_sync", ("acked_within_10ms",)),
    ("clock-rate=2", "time_sync", ("phase_first_cycle",)),
    ("stage-starts", "start_at_device_time", ("direct_setpoints",)),
    ("direct-stop-zero", "direct_setpoints", ("limits_refused",)),
    ("latched-no-info", "latched_state", ("clear_fault",)),
    ("watchdog-range-wide", "garbage_and_unknown_ids", ("acked_within_10ms",)),
    ("limits-one-servo", "handshake", ()),
    ("nack-unacked", "garbage_and_unknown_ids", ("acked_within_10ms",)),
    ("bad-frame-stops", "garbage_and_unknown_ids", ("acked_within_10ms",)),
    ("triangle-wave", "phase_first_cycle", ("direct_setpoints",)),
]
# Faults more than one check covers: the late watchdog is late in DIRECT too; telemetry 2 % slow puts its
# samples' times, by the spec's t_k from their SampleClock, up to 2.6 ms off, and the first
# OSCILLATING sample so before the Start's time.
# A phase 5° off on servo 1 is, to the start check's fit of the staged phases, a start 6.9 ms late.
# SampleClocks only at the start leave the soak's device rate untimed. A ClearFault that clears
# nothing leaves the device latched from the first trip (watchdog_direct's) on: every check after
# it that needs a moving device fails.
C_ALSO: dict[str, tuple[str, ...]] = {
    "watchdog-late": ("watchdog_direct",),
    "telemetry-rate=2": ("start_at_device_time",),
    "phase-error=5": ("start_at_device_time", "waveform_coupling"),  # the coupling holds it 5° off
    "no-sample-clock": ("telemetry_rate",),
    "slow-status": ("latched_state",),  # which times the Status in FAULT too
    "hold-command": ("watchdog",),  # which judges the hold after its trip too
    "watchdog-any-range": ("latched_state",),  # its bad 9 ms answered BAD_VALUE 0 there too
    "estop-one": ("estop_any_length",),
    "running-before-commit": ("waveform_coupling",),  # the suite retargets a Start not yet committed
    "latched-accepts": ("watchdog",),  # whose latch is judged by a refused command too
    "length-detail-zero": ("latched_state",),  # whose 2-byte ClearFault gets detail 0 too
    "setpoint-ignored": ("watchdog_direct", "commands_clipped"),  # which need DIRECT too
    "clear-stops-running": ("garbage_and_unknown_ids",),  # which clears COMM with a ClearFault while running
    # answers held 60 ms in one slot: answers sent meanwhile are lost (the garbage battery's, the
    # latched state's), the ConfigureTelemetry Ack comes after the new stream, and the restaging
    # before a deferred commit takes longer than the check allows
    "slow-ack=60": ("garbage_and_unknown_ids", "latched_state", "sample_clock_cadence", "staged_at_commit"),
    # Telemetry.seq is how every check places a sample in time (t_k from its SampleClock): counted
    # by two, each sample is put at twice its time, and whatever is judged on the stream's clock fails
    "seq-skip": (
        "duty_factor",
        "estop_both_servos",
        "garbage_and_unknown_ids",
        "latched_state",
        "phase_first_cycle",
        "staged_at_commit",
        "start_at_device_time",
        "start_late_commits",
        "start_while_running",
        "status_rate",
        "stop_decays_at_alpha",
        "telemetry_rate",
        "watchdog",
        "watchdog_direct",
        "waveform_coupling",
    ),
    "no-clock-at-start": ("retry_answered_once",),  # which sees a restart of telemetry by its SampleClock(0)
    # no echo the host can match: no time sync, so no Start at a device time (each lands in the past)
    "sync-echo-off": (
        "clear_fault",
        "duty_factor",
        "estop_any_length",
        "estop_both_servos",
        "garbage_and_unknown_ids",
        "limits_refused",
        "overcurrent_faults",
        "phase_first_cycle",
        "staged_at_commit",
        "start_at_device_time",
        "start_late_commits",
        "start_while_running",
        "stop_decays_at_alpha",
        "watchdog",
        "waveform_coupling",
    ),
    # each restaging in IDLE starts the servo there and then: the refused Starts see it move, the
    # first cycle is not from rest at the Start's time, the distance is not reset at the Start
    "stage-starts": (
        "limits_refused",
        "odometry_monotone",
        "phase_first_cycle",
        "start_while_running",
        "waveform_coupling",
    ),
    "watchdog-range-wide": ("latched_state",),  # whose 9 ms ConfigureWatchdog is then valid, so latched
    # the suite stops at the handshake: with a servo's limits unknown nothing may be driven
    "limits-one-servo": tuple(n for n in check_names() if n != "handshake"),
    # every check that fits a cosine to the commanded wave, or times its crossings, meets the triangle
    "triangle-wave": (
        "duty_factor",
        "garbage_and_unknown_ids",
        "staged_at_commit",
        "start_while_running",
        "stop_decays_at_alpha",
        "waveform_coupling",
    ),
    "clear-fault-ignored": (
        "commands_clipped",
        "duty_factor",
        "estop_any_length",
        "estop_both_servos",
        "garbage_and_unknown_ids",
        "overcurrent_faults",
        "phase_first_cycle",
        "start_at_device_time",
        "start_while_running",
        "stop_decays_at_alpha",
        "staged_at_commit",
        "watchdog",
        "waveform_coupling",
    ),
}
# Checks a fault may fail too, by how its error falls, and so neither must nor must not: telemetry
# 2 % slow puts each sample up to 2.6 ms from where the spec's t_k puts it, so a phase fitted over a
# cycle of those samples (the garbage check's before and after, the retarget's) can move by 0.4–0.5°
# against a 0.5° limit.
C_MAY: dict[str, tuple[str, ...]] = {
    "telemetry-rate=2": (
        "garbage_and_unknown_ids",
        "start_while_running",
        "phase_first_cycle",
        "start_late_commits",
    ),
}
QUICK = (
    "no-overcurrent",
    "ignore-duty",
    "slow-status",
    "estop-exact-length",
    "triangle-wave",  # the first cycle's amplitude and shape, not its phase alone
    "clock-rate=2",  # the device clock's rate, bounded by the time syncs
)  # the virtual quick set has no-speed-clip
