"""seek-phase through the virtual firmware in another process over a real pty: the phase retargeted
over the protocol while the robot crawls, and a robot without odometry refused before it moves.
Paced in real time: in the real-time group of tests/conftest.py."""

from __future__ import annotations

from pathlib import Path

from tests.commands import crawler, run_json
from tests.emulator import emulator


def test_on_the_virtual_firmware_it_settles_near_the_sims_answer(tmp_path: Path) -> None:
    # 6× device time: about 60 s of crawl in 10 s; the sim's answer is 178.6° (docs/seek.md). At 10×
    # the device's watchdog (ten heartbeats of its clock) is 200 ms of wall time, and twice a host
    # starved by the whole suite beside it on two cores left a gap that long (WATCHDOG latched).
    with emulator(tmp_path, "--serial", "--speed", "6") as emu:
        doc = run_json(
            "seek-phase", "--spine", "spring", "--stiffness", "7.54", "--start", "90",
            "--device", emu.uri, "--out", str(tmp_path / "s"), "--rerun", "off", ok=(0, 1),
        )  # fmt: skip
        # (exit 1 too: a run that did not settle says why in its document, asserted below)
        starts = [e for e in emu.events() if e["event"] == "start"]
    assert doc["outcome"] == "settled", doc
    assert abs(doc["phase_deg"] - 180.0) < 5.0 and doc["ci_deg"][0] <= doc["phase_deg"] <= doc["ci_deg"][1]
    assert doc["device_info"]["virtual"] and "ODOMETRY" in doc["device_info"]["capabilities"]
    # one run: the first Start begins it, every later phase is a retarget (a Start while RUNNING)
    assert len(starts) >= doc["levels"]


def test_a_robot_without_odometry_is_refused_before_it_moves(tmp_path: Path) -> None:
    with emulator(tmp_path, "--serial", "--speed", "10", "--no-odometry") as emu:
        r = crawler("seek-phase", "--spine", "rigid", "--device", emu.uri, "--out", str(tmp_path / "n"))
        starts = [e for e in emu.events() if e["event"] == "start"]
    assert r.returncode == 2 and "reports no odometry" in r.stderr and "find-phase" in r.stderr
    assert starts == []
