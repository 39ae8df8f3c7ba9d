"""The same trial through the in-process sim, the virtual firmware over a pty in another process,
and over the cross-process CAN route (a socketcand server on 127.0.0.1)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from crawler.wiring import open_robot
from tests.emulator import emulator, free_port
from trials.spec import TrialSpec
from trials.trial import crossing_phase_deg, run_trial

SPEC = TrialSpec(spine="spring", stiffness_n_per_mm=7.54, seed=3, distance_mm=1200.0)


@pytest.fixture(scope="module")
def sim_result() -> float:
    with open_robot("sim") as robot:
        result = run_trial(robot, SPEC)
    assert result.status == "completed"
    return result.time_s


def _check(result: object, sim_time_s: float) -> None:
    r = result  # TrialResult
    assert r.status == "completed", r.reason  # type: ignore[attr-defined]
    assert r.time_s == pytest.approx(sim_time_s, rel=0.02)  # type: ignore[attr-defined]
    assert abs(r.measured_phase_deg - 180.0) < 0.5  # type: ignore[attr-defined]


def test_pty_in_another_process_matches_the_sim(tmp_path: Path, sim_result: float) -> None:
    with emulator(tmp_path, "--serial", str(tmp_path / "robot"), "--speed", "20") as emu:
        assert emu.uri == f"serial:{tmp_path / 'robot'}"
        with open_robot(emu.uri) as robot:
            result = run_trial(robot, SPEC)
        _check(result, sim_result)
        # at 20× the pty carries 40,000 Telemetry frames a wall second: a host starved by the
        # machine may miss one or two (1 was seen on a loaded CI run), and the trial says so
        lost, received = result.loss["telemetry_lost"], result.loss["telemetry_received"]
        assert sum(lost) <= 0.001 * sum(received), (lost, received)
        assert result.device["virtual"] is True
        start = emu.first("start")
        assert start is not None and start["phases"] == [0.0, 180.0]


def test_tcp_serial_in_another_process_matches_the_sim(tmp_path: Path, sim_result: float) -> None:
    port = free_port()
    with emulator(tmp_path, "--tcp", f"127.0.0.1:{port}", "--speed", "20") as emu:
        assert emu.uri == f"serial:socket://127.0.0.1:{port}"
        with open_robot(emu.uri) as robot:
            result = run_trial(robot, SPEC)
        _check(result, sim_result)


def test_can_across_processes_matches_the_sim(tmp_path: Path, sim_result: float) -> None:
    port = free_port()
    with emulator(tmp_path, "--can", f"serve:127.0.0.1:{port}", "--speed", "20") as emu:
        assert emu.uri == f"can:socketcand:vcan0?host=127.0.0.1&port={port}"
        log = tmp_path / "bus.blf"
        with open_robot(emu.uri, can_log=log) as robot:
            result = run_trial(robot, SPEC)
        _check(result, sim_result)
    # the raw traffic was logged and can be read back
    from crawler.decode import decode_can_log

    report = decode_can_log(log)
    types = {m["type"] for m in report["messages"]}
    assert {"Start", "Telemetry", "Heartbeat", "Status", "Ack"} <= types
    assert not report["errors"]


def test_synchronized_start_phase_is_exact_at_other_phases(tmp_path: Path) -> None:
    """The device's commanded positions (as it reports them in telemetry) keep the commanded phase
    difference to well under 0.5° from the first cycle; the measured slider positions lag by the
    servos' own dynamics (the two bodies load their servos differently), as they do in the sim."""
    with emulator(tmp_path, "--serial", "--speed", "20") as emu, open_robot(emu.uri) as robot:
        for phase in (90.0, 270.0):
            result = run_trial(robot, SPEC.replace(phase_deg=phase, distance_mm=200.0))
            assert result.status == "completed", result.reason
            tel = result.telemetry
            first_cycle = tel.time_s < 1.5 / SPEC.frequency_hz  # each slider crosses upward once
            assert first_cycle.sum() > 100
            commanded = crossing_phase_deg(tel.time_s, tel.command_m, SPEC.frequency_hz)
            assert abs(math.remainder(commanded - phase, 360.0)) < 0.5, (phase, commanded)
            on_first_cycle = crossing_phase_deg(
                tel.time_s[first_cycle], tel.command_m[first_cycle], SPEC.frequency_hz
            )
            assert abs(math.remainder(on_first_cycle - phase, 360.0)) < 0.5, (phase, on_first_cycle)
            # the sliders themselves follow with the servos' own lag, exactly as in the sim
            with open_robot("sim") as sim:
                reference = run_trial(sim, SPEC.replace(phase_deg=phase, distance_mm=200.0))
            assert abs(math.remainder(result.measured_phase_deg - reference.measured_phase_deg, 360.0)) < 0.5
