"""Under each injected fault the host reports it, the virtual firmware's servos stop within two
watchdog periods of the link going quiet (checked from the device's own event log), and no
exception escapes unexplained: the trial ends with a status and a reason."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from crawler.wiring import open_robot
from tests.emulator import Emulator, emulator
from trials.spec import TrialSpec
from trials.trial import TrialResult, run_trial

SPEC = TrialSpec(spine="spring", stiffness_n_per_mm=7.54, seed=2, distance_mm=600.0, timeout_s=20.0)
SPEED = "20"


def _trial(emu: Emulator) -> tuple[TrialResult, float]:
    with open_robot(emu.uri) as robot:
        watchdog_s = robot.session.watchdog_ms / 1000  # type: ignore[attr-defined]
        result = run_trial(robot, SPEC)
    return result, watchdog_s


@pytest.mark.parametrize(
    ("faults", "loss_key"),
    [
        ("drop=0.03,seed=4", "telemetry_lost"),
        ("corrupt=0.03,seed=5", "bad_frames"),
        ("delay=0.005", None),
        ("latency=16", None),  # an FTDI adapter at its default latency timer
    ],
)
def test_lossy_links_still_complete_and_count_the_loss(
    tmp_path: Path, faults: str, loss_key: str | None
) -> None:
    with emulator(tmp_path, "--serial", "--speed", SPEED, "--faults", faults) as emu:
        result, _ = _trial(emu)
    assert result.status == "completed", result.reason
    if loss_key == "telemetry_lost":
        assert sum(result.loss["telemetry_lost"]) > 0
    elif loss_key == "bad_frames":
        assert result.loss["bad_frames"] > 0
    assert abs(result.measured_phase_deg - 180.0) < 1.0


def test_stalled_link_trips_the_device_watchdog_and_the_host_reports_it(tmp_path: Path) -> None:
    with emulator(tmp_path, "--serial", "--speed", SPEED, "--faults", "stall=40@2") as emu:
        result, watchdog_s = _trial(emu)
        time.sleep(0.5)
        events = emu.events()
    assert result.status == "fault"
    assert "LinkLost" in result.reason or "no Status" in result.reason, result.reason
    quiet = next(e for e in events if e["event"] == "stall_begin")
    trip = next(e for e in events if e["event"] == "watchdog_trip")
    stopped = next(e for e in events if e["event"] == "servos_stopped" and e["t"] >= quiet["t"])
    assert stopped["t"] - quiet["t"] <= 2 * watchdog_s, (quiet, trip, stopped, watchdog_s)
    assert trip["t"] >= quiet["t"]


def test_firmware_that_dies_is_reported_as_a_lost_link(tmp_path: Path) -> None:
    with emulator(tmp_path, "--serial", "--speed", SPEED, "--faults", "die=2") as emu:
        result, _ = _trial(emu)
        assert emu.proc.wait(10) == 3
    assert result.status == "fault"
    assert "Link" in result.reason, result.reason


def test_firmware_reset_mid_run_is_reported_and_the_servos_hold(tmp_path: Path) -> None:
    with emulator(tmp_path, "--serial", "--speed", SPEED, "--faults", "reset=2") as emu:
        result, _ = _trial(emu)
        events = emu.events()
    assert result.status == "fault"
    assert "reset" in result.reason.lower(), result.reason
    reset = next(e for e in events if e["event"] == "reset")
    assert any(e["event"] == "servos_stopped" and e["t"] == reset["t"] for e in events)


def test_overcurrent_fault_stops_the_servos_and_ends_the_trial(tmp_path: Path) -> None:
    with emulator(tmp_path, "--serial", "--speed", SPEED, "--faults", "overcurrent=2") as emu:
        result, _ = _trial(emu)
        events = emu.events()
    assert result.status == "fault"
    assert "OVERCURRENT" in result.reason, result.reason
    assert "over-current on servo 0: 7.5 A" in result.reason, result.reason  # Fault.value in its unit (mA)
    fault = next(e for e in events if e["event"] == "fault")
    assert fault["code"] == "OVERCURRENT"
    assert any(e["event"] == "servos_stopped" and e["t"] == fault["t"] for e in events)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupting_the_host_stops_the_robot_and_exits_130(tmp_path: Path, sig: signal.Signals) -> None:
    with emulator(tmp_path, "--serial", "--speed", "2") as emu:
        host = subprocess.Popen(
            [sys.executable, "-m", "crawler", "drive", "--device", emu.uri, "--duration", "600"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        emu.wait_for("start")
        host.send_signal(sig)
        _, err = host.communicate(timeout=20)
        assert host.returncode == 130, err
        assert "servos stopped" in err
        time.sleep(0.3)
        kinds = [e["event"] for e in emu.events()]
    after_start = kinds[kinds.index("start") :]
    assert "stop" in after_start or "estop" in after_start
    assert "servos_stopped" in after_start
    assert "watchdog_trip" not in after_start  # it was stopped by the host, not by its watchdog
