"""Protocol v2 against a device written in C from the exported header alone (the reference firmware's
POSIX build, on a pty in another process): what issue "Protocol v2" asked to be shown with a device
that is not our Python.

- the watchdog/ClearFault sequence across host sessions in a row (a literal v1 device tripped
  between sessions and then refused the next session's ClearFault);
- device maxima below the host's defaults: `info` succeeds and reports them, a drive that needs
  more is refused with exit 2 before anything moves;
- Fault.value in its unit in the host's message.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time

import pytest

from crawler.wiring import open_robot
from hal.firmware.robot import DeviceRobot
from hal.robot import Spine
from tests.c_firmware import RUN, firmware

pytestmark = pytest.mark.skipif(
    not RUN.exists() or shutil.which("make") is None or shutil.which("cc") is None,
    reason="needs firmware/ and a C compiler (Debian: build-essential)",
)


def _crawler(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "crawler", *args], capture_output=True, text=True, timeout=timeout
    )


def test_watchdog_and_clear_fault_across_host_sessions() -> None:
    with firmware("posix") as uri:
        first = _crawler("info", "--device", uri, "--json")
        assert first.returncode == 0, first.stderr
        assert json.loads(first.stdout)["faults_at_connect"] == ["RESET"]  # fresh from power-on
        time.sleep(1.0)  # two default watchdog timeouts with no host: IDLE, so nothing trips
        second = _crawler("info", "--device", uri, "--json")
        assert second.returncode == 0, second.stderr
        assert json.loads(second.stdout)["faults_at_connect"] == []
        # A host that vanishes mid-run (as after kill -9): running, then silence, no Stop, no EStop.
        robot = open_robot(uri, yes=True)
        assert isinstance(robot, DeviceRobot)
        robot.place(Spine("rigid"), 1)
        robot.start(robot.make_waveforms(amplitude_mm=5.0, frequency_hz=2.0, phase_deg=180.0))
        assert len(robot.advance(0.5)) > 0
        robot.session.close()  # heartbeats stop and the link closes; nothing else is sent
        time.sleep(0.8)  # more than the 250 ms the host configured
        third = _crawler("info", "--device", uri, "--json")
        assert third.returncode == 0, third.stderr
        doc = json.loads(third.stdout)
        assert "WATCHDOG" in doc["faults_at_connect"] and doc["state_at_connect"] == "FAULT"
        assert doc["state"] == "IDLE" and doc["faults"] == []


def test_device_maxima_below_the_hosts_defaults() -> None:
    with firmware("posix", "--max-travel", "10", "--max-current", "3", "--max-speed", "300") as uri:
        info = _crawler("info", "--device", uri, "--json")
        assert info.returncode == 0, info.stderr
        doc = json.loads(info.stdout)
        mine = {"travel_mm": 10.0, "current_a": 3.0, "speed_mm_s": 300.0}
        assert doc["device_limits"] == [mine, mine]
        assert doc["limits"] == [mine, mine]  # the lower of the host's 15/5/400 and the device's
        refused = _crawler("drive", "--device", uri, "--amplitude", "11", "--duration", "1", "--yes")
        assert refused.returncode == 2, refused.stderr
        assert "travel limit of 10 mm (the device's maximum)" in refused.stderr
        # the device never moved: the next session finds it as the last one left it
        after = json.loads(_crawler("info", "--device", uri, "--json").stdout)
        assert after["faults_at_connect"] == [] and after["state_at_connect"] == "IDLE"


def test_fault_values_reach_the_user_in_their_units() -> None:
    # A 200 mA over-current threshold: the bench stand-in holds at 120 mA and draws about 0.4 A
    # at the drive's peak slider speed, so it trips once the sliders move.
    with firmware("posix", "--max-current", "0.2") as uri:
        got = _crawler("drive", "--device", uri, "--duration", "5", "--yes")
    assert got.returncode == 1, got.stderr
    assert "OVERCURRENT" in got.stderr and "over-current on servo" in got.stderr
    assert " A" in got.stderr.split("over-current on servo", 1)[1].splitlines()[0]
