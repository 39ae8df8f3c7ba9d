"""`crawler conformance` against the C reference firmware's POSIX build (a firmware we did not write in
Python): it conforms, and builds broken on purpose (`--fault`) fail the check that covers them."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from tests.c_firmware import C_FAULTS, QUICK, firmware, firmware_process
from tests.test_conformance import HOST_EXCUSE, conformance, fails_only

pytestmark = pytest.mark.skipif(
    shutil.which("make") is None or shutil.which("cc") is None,
    reason="needs make and a C compiler (Debian: build-essential)",
)


def test_the_c_firmware_conforms() -> None:
    """Every check passes, or, on a host too busy to time some (CI ran this beside a loaded suite:
    the firmware process, starved, skipped 54 of 1000 ticks), those are inconclusive, each naming
    the stall that excuses it; none fails."""
    with firmware("posix") as uri:
        code, doc = conformance(uri, "--soak", "1", "--host-allowance", "40")
    failed = [c for c in doc["checks"] if not c["passed"] and not c["inconclusive"]]
    assert not failed and doc["verdict"] in ("conforms", "inconclusive"), failed
    assert (code == 0) == (doc["verdict"] == "conforms")
    for c in doc["checks"]:
        if c["inconclusive"]:  # the stall, or the heartbeats it held back
            assert HOST_EXCUSE.match(c["detail"]), c
    assert {c["name"] for c in doc["checks"] if c.get("skipped")} == {"reset_plant"}  # no PLANT_RESET
    assert doc["host"]["samples"] > 1000  # the monitor sampled the whole run (every 5 ms)


QUICK_FAULTS = [f for f in C_FAULTS if f[0] in QUICK]


@pytest.mark.anywhere  # judged on the device's own record (device clock, values), not on its timing
@pytest.mark.parametrize(("fault", "check", "beside"), QUICK_FAULTS, ids=[f[0] for f in QUICK_FAULTS])
def test_a_c_firmware_broken_on_purpose_fails_the_check_that_covers_it(
    fault: str, check: str, beside: tuple[str, ...]
) -> None:
    """The POSIX build with one device-side fault (`--fault`) fails the check for the rule it
    breaks and passes the checks beside it (bench/conformance_bench.py runs every fault)."""
    from hal.conformance import SuiteOptions, run_suite

    with firmware("posix", "--fault", fault) as uri:
        report = run_suite(uri, SuiteOptions(soak_s=1.0, host_allowance_s=0.040), only=[check, *beside])
    doc = report.as_dict()
    assert {c["name"] for c in doc["checks"]} == {"handshake", check, *beside}
    assert not [c["name"] for c in doc["checks"] if c["skipped"]]
    fails_only(doc, check)


# what a control period changes: where a Start lands, the phase, the sampling, the trip, the limits
PERIOD_CHECKS = [
    "start_at_device_time", "phase_first_cycle", "telemetry_rate", "status_rate", "duty_factor",
    "commands_clipped", "watchdog",
]  # fmt: skip


def test_the_c_firmware_conforms_with_a_2_ms_control_period() -> None:
    """The spec allows a control period of 0.5 to 2 ms. Built for 2 ms (`--tick-us 2000`), the
    firmware reports 2000 µs in its DeviceTiming, the suite runs at the 500 Hz that period allows
    (1 kHz is not a whole number of periods), and every check that the period touches passes
    (bench/conformance_bench.py runs the whole table at 0.5 and 2 ms). A host session asking for
    1 kHz streams at 500 Hz too, and its telemetry flows."""
    from hal.conformance import SuiteOptions, run_suite
    from hal.firmware.links import open_link
    from hal.firmware.session import DeviceSession, SessionConfig
    from hal.uri import parse_device_uri

    with firmware("posix", "--tick-us", "2000") as uri:
        report = run_suite(uri, SuiteOptions(soak_s=1.0, host_allowance_s=0.040), only=PERIOD_CHECKS)
        session = DeviceSession(open_link(parse_device_uri(uri)), SessionConfig(telemetry_rate_hz=1000))
        try:
            session.open()
            time.sleep(0.3)
            timing, rate, received = (
                session.timing,
                session.telemetry_rate_hz,
                session.loss.telemetry_received,
            )
        finally:
            session.close()
    assert timing is not None and timing.control_period_us == 2000
    assert rate == 500 and min(received) > 50, received
    doc = report.as_dict()
    assert doc["telemetry_rate_hz"] == 500 and doc["asked_telemetry_rate_hz"] == 1000
    assert "dt 2000 µs" in doc["checks"][0]["measured"]
    assert {c["name"] for c in doc["checks"]} == {"handshake", *PERIOD_CHECKS}
    failed = {c["name"]: c["detail"] for c in doc["checks"] if not c["passed"] and not c["inconclusive"]}
    assert not failed, failed


STREAMS = "telemetry_rate,telemetry_zero_loss,sample_clock_cadence"


def _graded_with_a_pause(uri: str, pid: int | None, pause_s: float) -> tuple[int, str]:
    """`crawler conformance` on the stream checks (a soak of the pause and 2 s), with one process
    (the suite's own when `pid` is None) stopped by the OS for `pause_s` half a second into the soak
    (from the line it prints as the soak begins), as a host starved by other work stops it.
    Returns the exit code and the text it printed."""
    began = time.monotonic()
    proc = subprocess.Popen(
        [sys.executable, "-m", "crawler", "conformance", "--device", uri, "--only", STREAMS,
         "--soak", f"{pause_s + 2:g}", "--host-allowance", "40"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert proc.stdout is not None
    first = proc.stdout.readline()
    assert "handshake" in first, first + (proc.stderr.read() if proc.stderr else "")
    soak = proc.stdout.readline()  # "… soak: …", printed as the soak begins
    read_at = time.monotonic()
    assert "soak:" in soak, first + soak + (proc.stderr.read() if proc.stderr else "")
    time.sleep(0.5)
    target = proc.pid if pid is None else pid
    os.kill(target, signal.SIGSTOP)
    stopped_at = time.monotonic()
    time.sleep(pause_s)
    os.kill(target, signal.SIGCONT)
    resumed_at = time.monotonic()
    out, err = proc.communicate(timeout=120)
    if stopped_at - read_at > 1.5:  # this test itself was held off the CPU: the stop may miss the soak
        pytest.skip(f"the test process was {stopped_at - read_at - 0.5:.1f} s late to stop its target")
    when = (
        f"\n(this test: soak line read {read_at - began:.2f} s after the start, the target stopped "
        f"{stopped_at - began:.2f}–{resumed_at - began:.2f} s, the suite ended "
        f"{time.monotonic() - began:.2f} s)"
    )
    return proc.returncode, first + soak + out + err + when


@pytest.mark.anywhere  # the stall is forced, seconds long: no load beside it decides the verdict
@pytest.mark.skipif(sys.platform == "win32", reason="SIGSTOP is POSIX")
def test_a_host_too_busy_to_read_the_stream_makes_the_stream_checks_inconclusive() -> None:
    """The suite's process stopped 5 s while the firmware streams (2.5 s passes: the firmware's
    64 KiB transmit ring and the pty hold it): the firmware drops what no longer fits, and the
    suite's own timers were 5 s late over the same window. The stream checks say BUSY, the verdict
    INCONCLUSIVE (exit 1) with the advice to rerun on a quiet host; nothing is a device fault."""
    with firmware_process("posix") as (uri, _):
        code, text = _graded_with_a_pause(uri, None, 5.0)
    assert code == 1, text
    assert "INCONCLUSIVE" in text and "DOES NOT CONFORM" not in text and "FAIL" not in text, text
    assert "BUSY  telemetry_zero_loss" in text, text
    assert "rerun on a quiet host" in text and "the host itself stalled" in text, text


@pytest.mark.anywhere  # the firmware's 2.5 s of loss is far beyond what a loaded host stalls
@pytest.mark.skipif(sys.platform == "win32", reason="SIGSTOP is POSIX")
def test_a_firmware_that_stalls_while_the_host_keeps_time_does_not_conform() -> None:
    """A pause of 2.5 s in the firmware alone: past its 2 s of catch-up it drops the ticks it
    missed, and the suite's host kept time, so those samples are the device's loss: FAIL."""
    with firmware_process("posix") as (uri, fw):
        code, text = _graded_with_a_pause(uri, fw.pid, 2.5)
    assert code == 1, text
    assert "DOES NOT CONFORM" in text and "FAIL  telemetry_zero_loss" in text, text
    assert "BUSY" not in text and "INCONCLUSIVE" not in text, text
