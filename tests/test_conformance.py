"""`crawler conformance` against real devices in other processes, in real time: the virtual firmware
passes every check; firmwares broken in one way each fail the check that covers it, and only it.

The virtual firmware runs the whole table with a short soak (`--soak 1`). Each broken firmware runs
the check that covers it together with the checks that share what it breaks (the state it leaves
behind, the commands it mishandles, the stream it spoils), as `--only` does, with the suite in
this process: where a wrong verdict could come from, it would show here. The whole table on every
broken firmware takes a minute: `python bench/conformance_bench.py` runs it and fails unless each
fails exactly the checks that cover it. The
host allowance is raised to 40 ms for these runs (the test machine runs several suites at once,
and a virtual firmware on a loaded host answers late); none of the broken behaviours is within
reach of it.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from tests.emulator import device_process, emulator

ROOT = Path(__file__).resolve().parents[1]
SUITE_ARGS = ("--soak", "1", "--host-allowance", "40")


def conformance(uri: str, *args: str) -> tuple[int, dict[str, Any]]:
    proc = subprocess.run(
        [sys.executable, "-m", "crawler", "conformance", "--device", uri, "--json", *args],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.stdout.strip(), proc.stderr
    doc = json.loads(proc.stdout)
    if proc.returncode == 1:  # --json: the verdict on stderr too, in one line, for the reader
        lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("crawler: conformance: ")]
        assert len(lines) == 1 and ("NOT CONFORM" in lines[0] or "INCONCLUSIVE" in lines[0]), proc.stderr
    return proc.returncode, doc


def failed(doc: dict[str, Any]) -> set[str]:
    return {c["name"] for c in doc["checks"] if not c["passed"]}


# How an inconclusive check says why: the host stalled, or a watchdog tripped while this host sent no
# Heartbeat (hal/conformance/__init__.py, _host_excuse)
HOST_EXCUSE = re.compile(r"inconclusive: (the host itself stalled|the device's watchdog tripped)")


def fails_only(doc: dict[str, Any], check: str) -> None:
    """`check` failed, and every other check passed, or (a check the fault leaves alone, on a host
    that stalled while it was timed: 263 ms of a starved heartbeat thread was seen beside the suite)
    is inconclusive naming the stall: no verdict against the device but the one expected."""
    others = {c["name"]: c for c in doc["checks"] if not c["passed"] and c["name"] != check}
    assert check in failed(doc), {c["name"]: c["detail"] for c in doc["checks"]}
    for c in others.values():
        assert c["inconclusive"] and HOST_EXCUSE.match(c["detail"]), {
            n: o["detail"] for n, o in others.items()
        }


@contextmanager
def broken(kind: str) -> Iterator[str]:
    """`python -m tests.broken_firmware KIND` in a subprocess; yields its device URI."""
    with device_process([sys.executable, "-m", "tests.broken_firmware", kind], cwd=ROOT) as (uri, _):
        yield uri


def test_the_virtual_firmware_passes_every_check(tmp_path: Path) -> None:
    with emulator(tmp_path, "--serial", "--speed", "1") as emu:
        code, doc = conformance(emu.uri, *SUITE_ARGS)
    # every check passes, or (on a host too busy to time it) is inconclusive naming the stall; none fails
    assert not [c for c in doc["checks"] if not c["passed"] and not c["inconclusive"]], doc["checks"]
    assert doc["verdict"] in ("conforms", "inconclusive") and (code == 0) == (doc["verdict"] == "conforms")
    assert doc["passed"] is (doc["verdict"] == "conforms")
    for c in doc["checks"]:
        if c["inconclusive"]:  # each names the stall (or the heartbeats it held back) excusing it
            assert HOST_EXCUSE.match(c["detail"]), c
    names = [c["name"] for c in doc["checks"]]
    from hal.conformance import check_names

    assert names == check_names()  # every check ran, in the table's order
    for c in doc["checks"]:
        assert {"name", "passed", "measured", "limit", "section"} <= c.keys()
        assert c["section"]
    # the virtual firmware advertises PLANT_RESET, so nothing is skipped
    assert not [c["name"] for c in doc["checks"] if c["skipped"]]
    by_name = {c["name"]: c for c in doc["checks"] if c["passed"]}  # (what the host could time)
    assert by_name.get("telemetry_zero_loss", {"measured": 0})["measured"] == 0
    # 200 ms configured; measured from when this host sent its last Heartbeat, which a busy host
    # stamps a little late (198.2 ms was seen with a core kept busy beside the suite)
    assert 190 <= by_name.get("watchdog", {"measured": 200})["measured"] <= 240
    assert abs(by_name["phase_first_cycle"]["measured"]) <= 0.5


# Each broken firmware: the check that covers it, and the checks beside it that meet the same fault.
BROKEN: list[tuple[str, str, tuple[str, ...]]] = [
    # the watchdog trips late: ClearFault from the FAULT it leaves latched still works
    ("late-watchdog", "watchdog", ("clear_fault",)),
    # EStop ignored: the watchdog's latch and its ClearFault are not the EStop's
    ("ignores-estop", "estop_both_servos", ("watchdog", "clear_fault")),
    # no watchdog in DIRECT: the RUNNING watchdog and the Setpoints themselves are fine
    ("no-direct-watchdog", "watchdog_direct", ("direct_setpoints", "watchdog")),
    # commands clipped to the travel only: the travel half of the same check, and Setpoints, are fine
    ("no-speed-clip", "commands_clipped", ("direct_setpoints",)),
    # a Stop undoes a latch: the latch itself (the watchdog's) and ClearFault are as ever
    ("stop-clears-latch", "latched_state", ("watchdog", "clear_fault")),
    # one bad Telemetry frame in 400: the soak's rate and SampleClock cadence stay right
    ("corrupts-telemetry", "telemetry_zero_loss", ("telemetry_rate", "sample_clock_cadence")),
]


# More, each failing one check, that only bench/conformance_bench.py runs (the tests' time goes to
# those above; the C firmware's quick subset in tests/test_conformance_c_firmware.py breaks the
# over-current, duty and Status rules).
BENCH_BROKEN: list[tuple[str, str, tuple[str, ...]]] = [
    # StageShape is never acked: the checks that stage an oscillator must still run it and judge it
    ("silent-stage-shape", "acked_within_10ms", ("start_at_device_time", "phase_first_cycle")),
    # a repeat is carried out again: only the retry can tell; fresh commands are answered as ever
    ("retry-acts-twice", "retry_answered_once", ("acked_within_10ms",)),
    # over-current flagged, never faulted: the other latches (watchdog) and their ClearFault work
    ("no-overcurrent", "overcurrent_faults", ("clear_fault",)),
    # every wave a pure sinusoid: a wave at D = 0.5 starts and keeps its phase as ever
    ("ignores-duty", "duty_factor", ("phase_first_cycle",)),
    # Status at half its rate: the device's clock and time syncs are right
    ("slow-status", "status_rate", ("time_sync",)),
    ("no-comm-bit", "garbage_and_unknown_ids", ()),
    ("any-telemetry-rate", "limits_refused", ()),
    ("late-start-waits", "start_late_commits", ()),
    ("restart-on-retarget", "start_while_running", ()),
    # ResetPlant taken while running: the oscillator itself starts and stops as ever
    ("reset-any-state", "reset_plant", ("start_at_device_time",)),
]

# judged on the device's own record, not on its timing: these run beside the real-time group
UNTIMED = {"no-speed-clip", "stop-clears-latch"}


@pytest.mark.parametrize(
    ("kind", "check", "beside"),
    [pytest.param(*b, marks=[pytest.mark.anywhere] if b[0] in UNTIMED else []) for b in BROKEN],
    ids=[b[0] for b in BROKEN],
)
def test_a_broken_firmware_fails_the_check_that_covers_it(
    kind: str, check: str, beside: tuple[str, ...]
) -> None:
    # the suite in this process (the command line's own path is the tests above; this spares a
    # Python start-up per firmware)
    from hal.conformance import SuiteOptions, run_suite

    with broken(kind) as uri:
        report = run_suite(uri, SuiteOptions(soak_s=1.0, host_allowance_s=0.040), only=[check, *beside])
    doc = report.as_dict()
    assert report.passed is False and doc["passed"] is False
    assert {c["name"] for c in doc["checks"]} == {"handshake", check, *beside}  # each ran, none skipped
    assert not [c["name"] for c in doc["checks"] if c["skipped"]]
    fails_only(doc, check)


@pytest.mark.anywhere  # 862 of 2000 samples: far from any host's jitter
def test_a_stream_that_stops_part_way_through_the_soak_fails_the_stream_checks() -> None:
    """Telemetry and SampleClock cease 1.5 s into the stream while the device lives (Status and
    Acks go on). Judged between the first and the last sample received, rate and loss looked
    perfect (the issue's 991 of 10,000 samples passed as 1000.0 Hz, 0 lost); judged over the soak's
    window, each stream check fails, saying how much of the soak was missing."""
    with broken("mutes-telemetry") as uri:
        code, doc = conformance(
            uri, "--only", "telemetry_rate,telemetry_zero_loss,sample_clock_cadence", "--soak", "2",
            "--host-allowance", "40",
        )  # fmt: skip
    assert code == 1
    by_name = {c["name"]: c for c in doc["checks"]}
    assert failed(doc) == {"telemetry_rate", "telemetry_zero_loss", "sample_clock_cadence"}
    rate = by_name["telemetry_rate"]
    assert rate["measured"] < 0.9 * 1000, rate  # the soak's own rate, not the device clock's 1000.0
    assert "samples due arrived" in rate["detail"]
    assert by_name["telemetry_zero_loss"]["measured"] > 2 * 200, by_name["telemetry_zero_loss"]
    assert "none in the soak's last" in by_name["sample_clock_cadence"]["detail"]


@pytest.mark.anywhere  # −47 ms: far from any host's jitter
def test_an_estop_that_took_effect_before_it_was_sent_is_not_a_pass() -> None:
    """SampleClock stamped 50 ms early against the device's own TimeSync clock: read through it, the
    servos went unpowered before the EStop left the host. That passed (−47 ms is within 10 ms +
    the allowance); a latency that cannot be is a measurement error, and fails naming it."""
    with broken("early-sample-clock") as uri:
        code, doc = conformance(uri, "--only", "estop_both_servos", *SUITE_ARGS)
    assert code == 1
    (estop,) = [c for c in doc["checks"] if c["name"] == "estop_both_servos"]
    # 50 ms early less what the EStop really took (11 ms on a loaded CI host): beyond the −21 ms bound
    assert not estop["passed"] and estop["measured"] < -21, estop
    assert "before the send" in estop["detail"], estop


@pytest.mark.anywhere  # the device trips with the host's Heartbeats 20 ms apart: no host stall does that
def test_a_watchdog_that_trips_while_the_heartbeat_goes_fails_naming_it() -> None:
    """A watchdog deaf to Heartbeats while RUNNING trips 100 ms into the run, before the suite pauses
    its heartbeat. That read as "no Fault WATCHDOG" (it came before the pause) and a trip time
    measured from a pause that never mattered; it is named, and with the host's own Heartbeats
    20 ms apart no host stall excuses it. (A loaded CI host whose heartbeat thread stalled past the
    timeout once tripped a healthy device so; the same line then asks for that stall.)"""
    with broken("deaf-watchdog") as uri:
        code, doc = conformance(uri, "--only", "watchdog", *SUITE_ARGS)
    assert code == 1
    (wd,) = [c for c in doc["checks"] if c["name"] == "watchdog"]
    assert not wd["passed"] and not wd["inconclusive"], wd
    assert "tripped before the heartbeat was paused" in wd["detail"], wd


@pytest.mark.anywhere  # a Start 0.6 s ahead, the Stop sent at once: no host is that late
def test_a_stop_that_does_not_cancel_a_deferred_start_fails_the_refusals() -> None:
    with broken("stop-keeps-start") as uri:
        code, doc = conformance(uri, "--only", "limits_refused", *SUITE_ARGS)
    assert code == 1
    (lim,) = [c for c in doc["checks"] if c["name"] == "limits_refused"]
    assert not lim["passed"] and "a deferred Start went ahead after a Stop" in lim["detail"], lim


@pytest.mark.anywhere  # 50 ms late on every answer: a loaded host only makes them later
def test_late_answers_fail_the_ack_deadline(tmp_path: Path) -> None:
    # Every frame the device sends leaves 50 ms late (the emulator's own fault injection), twice the
    # 10 ms + 15 ms allowed: 60 acked commands wait that long each.
    with emulator(tmp_path, "--serial", "--speed", "1", "--faults", "delay=0.05") as emu:
        code, doc = conformance(emu.uri, "--only", "acked_within_10ms,time_sync", "--host-allowance", "15")
    assert code == 1
    by_name = {c["name"]: c for c in doc["checks"]}
    assert by_name["handshake"]["passed"]
    assert not by_name["acked_within_10ms"]["passed"] and by_name["acked_within_10ms"]["measured"] >= 50
    assert not by_name["time_sync"]["passed"]
    # every answer late: no host stalls once per answer by 25 ms, so the device is blamed, not the host
    assert not by_name["acked_within_10ms"]["inconclusive"] and not by_name["time_sync"]["inconclusive"]
    assert doc["verdict"] == "does not conform"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--device", "sim"], "give a serial: or can: URI"),
        (["--device", "serial:/dev/null", "--only", "no_such_check"], "no such check"),
        (["--device", "serial:/dev/null", "--soak", "0"], "--soak"),
        (["--device", "bogus"], "expected 'sim'"),
    ],
)
def test_bad_usage_exits_2_before_touching_a_device(args: list[str], message: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "crawler", "conformance", *args], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2
    assert message in proc.stderr and proc.stdout == ""


def test_over_can_the_frame_level_checks_use_can_frames(tmp_path: Path) -> None:
    # The virtual firmware as a node behind a socketcand server: unknown ids and bad payloads go out
    # as CAN frames (no serial garbage on CAN), and a device → host id is ignored, as the spec says.
    with emulator(tmp_path, "--can", "serve:127.0.0.1:0", "--speed", "1") as emu:
        code, doc = conformance(emu.uri, "--only", "garbage_and_unknown_ids,retry_answered_once", *SUITE_ARGS)
    assert code == 0, [c for c in doc["checks"] if not c["passed"]]
    garbage = next(c for c in doc["checks"] if c["name"] == "garbage_and_unknown_ids")
    assert garbage["measured"].startswith("7/7 Nacks")  # no COBS or CRC on CAN; the two watchdog ranges
