"""Feetech STS3215 through the command line in real time: a trial against the sim, and the host
killed mid-run (what servos without a watchdog do)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.emulator import emulator
from tests.servo_helpers import trial_beside_the_sim
from tests.test_feetech import _sdk_port, sdk


def test_a_trial_crawls_as_in_the_sim(tmp_path: Path) -> None:
    """`crawler trial` through feetech at the paper's 7.54 N/mm: within 3 % of the sim's time, at the
    commanded phase. In real time at 100 goals a second: no slot missed on a host slowed to a third
    of its speed, 0.5-0.6 % off the sim; at 200 (--speed 2, rate=400) the emulator fell behind
    (4-5 ms cycles) and the crawl was 1-5 % slower. The five Table 3 cases, in the paper's order,
    are `python bench/servo_table3_bench.py`'s (0.2-1 % off the sim in real time, docs/servos.md)."""
    got = trial_beside_the_sim(tmp_path, ["--kind", "feetech"], family="feetech")
    doc = got["doc"]
    assert doc["time_s"] == pytest.approx(got["sim_s"], rel=0.03), (doc["time_s"], got["sim_s"])
    assert abs(doc["measured_phase_deg"] - 180) < 5
    assert doc["loss"]["bus"]["cycles"] > 0 and doc["loss"]["bus"]["failed_cycles"] == 0
    assert got["resets"] == [7.54]  # placed anew with the case's spring
    assert "no watchdog of their own" in got["stderr"]


def test_a_killed_host_leaves_the_servos_torqued_at_their_last_goals(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """What the STS3215 does, emulated: no watchdog, so nothing stops it."""
    with emulator(tmp_path, "--kind", "feetech") as emu:
        host = subprocess.Popen(
            [sys.executable, "-m", "crawler", "drive", "--device", emu.uri, "--duration", "60"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            emu.wait_for("mark", 60)  # the run started
            time.sleep(0.5)
            os.kill(host.pid, signal.SIGKILL)  # no stop, no torque off
            _, stderr = host.communicate(timeout=10)
        finally:
            if host.poll() is None:
                host.kill()
                host.wait()
        assert "no watchdog of their own" in stderr  # it was said before anything moved
        time.sleep(0.3)
        port = _sdk_port(emu.uri, monkeypatch)
        ph = sdk.PacketHandler(0)
        try:
            for sid in (1, 2):
                torque, result, _ = ph.read1ByteTxRx(port, sid, 40)
                assert (torque, result) == (1, sdk.COMM_SUCCESS)  # still powered
                goal, _, _ = ph.read2ByteTxRx(port, sid, 42)
                pos, _, _ = ph.read2ByteTxRx(port, sid, 56)
                assert abs(pos - goal) <= 3, (sid, pos, goal)  # holding the last goal it was sent
        finally:
            port.closePort()
    assert not [e for e in emu.events() if e["event"] == "torque_off"]
