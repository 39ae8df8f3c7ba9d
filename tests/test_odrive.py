"""ODrive over CANSimple: the message table against ODrive's documented ids and a DBC reader
(cantools), a trial's candump log decoded with it (positions match the commands), the five
Table 3 cases against the sim, the axes' own watchdog when the host is killed, `log=` on a
today's `can:` URI too."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hal.odrive.messages import BY_NAME, arbitration_id, encode, export_dbc
from tests.emulator import emulator
from tests.servo_helpers import (
    COURSE_MM,
    run,
    run_json,
    sim_times,
    trial_beside_the_sim,
)

cantools = pytest.importorskip("cantools")
DBC = Path(__file__).parent.parent / "hal" / "odrive" / "odrive.dbc"
BAD_URI = "odrive:virtual:x?nodes=0,64"


def test_the_table_has_odrives_documented_ids_and_the_dbc_is_its_export() -> None:
    # CAN Protocol page: "an Axis ID of 0x01 with a command of 0x0C would result in a message ID 0x2C"
    assert arbitration_id(1, BY_NAME["Set_Input_Pos"].cmd_id) == 0x2C
    ids = {name: m.cmd_id for name, m in BY_NAME.items()}
    assert ids["Heartbeat"] == 0x01 and ids["Estop"] == 0x02 and ids["Set_Axis_State"] == 0x07
    assert ids["Get_Encoder_Estimates"] == 0x09 and ids["Set_Controller_Mode"] == 0x0B
    assert ids["Get_Iq"] == 0x14 and ids["Clear_Errors"] == 0x18
    assert DBC.read_text() == export_dbc((0, 1))  # the committed file is the table's export
    db = cantools.database.load_file(str(DBC))
    cmd, data = encode("Set_Input_Pos", Input_Pos=-1.25, Vel_FF=0.5, Torque_FF=-0.002)
    assert data.hex() == "0000a0bff401feff"  # float32 LE, then int16 × 0.001
    decoded = db.get_message_by_frame_id(arbitration_id(1, cmd)).decode(data)
    assert decoded == pytest.approx({"Input_Pos": -1.25, "Vel_FF": 0.5, "Torque_FF": -0.002})


def test_a_trial_log_decodes_against_the_table_and_positions_follow_commands(tmp_path: Path) -> None:
    log = tmp_path / "odrive.log"
    with emulator(tmp_path, "--odrive", "serve:127.0.0.1:0", "--speed", "2") as emu:
        assert emu.uri.startswith("odrive:socketcand:")
        doc = run_json(
            "trial",
            "--spine",
            "rigid",
            "--distance",
            str(COURSE_MM),
            "--device",
            f"{emu.uri}&rate=400&log={log}",
            "--out",
            str(tmp_path / "t"),
            "--rerun",
            "off",
        )
    assert doc["status"] == "completed", doc["reason"]
    assert doc["time_s"] == pytest.approx(sim_times()["rigid"], rel=0.03)  # as the sim crawls it
    bus = doc["loss"]["bus"]  # the servo bus's own statistics, where our firmware has its link's
    assert bus["rate_hz"] == 400 and bus["cycles"] > 0.5 * 400 * doc["time_s"] / 2  # device time 2× wall
    assert bus["failed_cycles"] == 0 and doc["loss"]["clean"]
    assert doc["loss"]["summary"].startswith(f"servo bus: {bus['cycles']} cycles at 400 Hz, none failed")
    import can

    db = cantools.database.load_file(str(DBC))
    names = {m.frame_id: m.name for m in db.messages}
    series: dict[str, list[tuple[float, float]]] = {}
    unknown = 0
    for msg in can.LogReader(str(log)):
        if msg.arbitration_id not in names:
            unknown += 1
            continue
        name = names[msg.arbitration_id]
        sig = db.decode_message(msg.arbitration_id, msg.data)
        if name.endswith("Set_Input_Pos"):
            series.setdefault(name, []).append((msg.timestamp, sig["Input_Pos"]))
        elif name.endswith("Get_Encoder_Estimates"):
            series.setdefault(name, []).append((msg.timestamp, sig["Pos_Estimate"]))
        elif name.endswith("Heartbeat"):
            series.setdefault(name, []).append((msg.timestamp, sig["Axis_State"]))
    assert unknown == 0  # every frame on the bus is in the table
    for axis in (0, 1):
        cmd = np.array(series[f"Axis{axis}_Set_Input_Pos"])
        est = np.array(series[f"Axis{axis}_Get_Encoder_Estimates"])
        assert 8 in {s for _, s in series[f"Axis{axis}_Heartbeat"]}  # CLOSED_LOOP_CONTROL
        # the stroke: ±11 mm on a 40 mm/turn belt, commanded and measured
        assert np.ptp(cmd[:, 1]) * 40 == pytest.approx(22.0, rel=0.05)
        assert np.ptp(est[:, 1]) * 40 == pytest.approx(22.0, rel=0.05)
        # each estimate is where a command went a lookahead (30 ms of device time, 15 ms of wall
        # time at --speed 2) earlier, plus the servo's own lag: find the delay, then the misfit
        moving = est[(est[:, 0] > cmd[0, 0] + 0.3) & (est[:, 0] < cmd[-1, 0])]
        lags = np.arange(0.0, 0.06, 0.001)
        rms = [
            np.sqrt(np.mean((moving[:, 1] - np.interp(moving[:, 0] - lag, cmd[:, 0], cmd[:, 1])) ** 2))
            for lag in lags
        ]
        best = int(np.argmin(rms))
        assert 0.010 <= lags[best] <= 0.040, lags[best]
        assert rms[best] * 40 < 1.5, rms[best] * 40  # mm, of a 22 mm stroke (a wrong sign or scale: ~15)
        lagged = np.interp(moving[:, 0] - lags[best], cmd[:, 0], cmd[:, 1])
        assert np.corrcoef(moving[:, 1], lagged)[0, 1] > 0.95  # the other axis (180° apart): −1


def test_a_trial_crawls_as_in_the_sim_at_the_commanded_phase(tmp_path: Path) -> None:
    """In real time at 100 goals a second, the paper's 7.54 N/mm: within 3 % of the sim (0.2-0.8 %
    measured). The five Table 3 cases, in the paper's order, are `python bench/servo_table3_bench.py`'s."""
    got = trial_beside_the_sim(tmp_path, ["--odrive", "serve:127.0.0.1:0"], family="odrive")
    doc = got["doc"]
    assert doc["time_s"] == pytest.approx(got["sim_s"], rel=0.03), (doc["time_s"], got["sim_s"])
    assert abs(doc["measured_phase_deg"] - 180) < 5
    assert doc["loss"]["bus"]["failed_cycles"] == 0
    assert got["resets"] == [7.54]  # placed anew with the case's spring


def test_killing_the_host_idles_the_axes_by_their_own_watchdog(tmp_path: Path) -> None:
    with emulator(tmp_path, "--odrive", "serve:127.0.0.1:0?watchdog_s=0.2") as emu:
        host = subprocess.Popen(
            [sys.executable, "-m", "crawler", "drive", "--device", emu.uri, "--duration", "60"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            emu.wait_for("mark", 60)
            time.sleep(1.0)
            killed_at = time.time()
            os.kill(host.pid, signal.SIGKILL)
            host.wait(10)
            emu.wait_for("watchdog_trip", 10)
            time.sleep(0.3)
        finally:
            if host.poll() is None:
                host.kill()
                host.wait()
        trips = [e for e in emu.events() if e["event"] == "watchdog_trip"]
    assert {e["node"] for e in trips} == {0, 1}
    for e in trips:
        assert 200 <= e["quiet_ms"] <= 215  # watchdog_timeout 0.2 s
        assert e["wall"] - killed_at < 1.0


def test_closing_idles_the_axes(tmp_path: Path) -> None:
    with emulator(tmp_path, "--odrive", "serve:127.0.0.1:0", "--speed", "2") as emu:
        info = run("info", "--device", emu.uri)
        assert info.returncode == 0, info.stderr
        (limits,) = [line for line in info.stdout.splitlines() if line.startswith("device limits:")]
        assert "travel not reported" in limits and "e+06" not in limits, limits  # an ODrive has no travel
        proc = run("drive", "--device", emu.uri, "--duration", "1")
        assert proc.returncode == 0, proc.stderr
        # the emulator logs the host's last requests as it handles them: on a busy machine that can
        # be after the host has gone (0.3 s of sleep was once too little)
        emu.wait_for("idle", 10.0, nth=2)
        kinds = [(e["event"], e.get("node")) for e in emu.events()]
    assert ("closed_loop", 0) in kinds and ("closed_loop", 1) in kinds
    assert kinds.index(("idle", 0)) > kinds.index(("closed_loop", 0))
    assert ("idle", 1) in kinds and not any(k == "watchdog_trip" for k, _ in kinds)


def test_log_on_a_can_uri_records_the_bus(tmp_path: Path) -> None:
    log = tmp_path / "bus.asc"
    with emulator(tmp_path, "--can", "serve:127.0.0.1:0") as emu:
        proc = run("info", "--device", f"{emu.uri}&log={log}")
    assert proc.returncode == 0, proc.stderr
    decoded = run_json("decode", "can", str(log))
    types = {m["type"] for m in decoded["messages"]}
    assert {"GetInfo", "DeviceInfo", "Status"} <= types


@pytest.mark.parametrize(
    ("uri", "says"),
    [
        ("odrive:socketcan?nodes=0,1", "expected odrive:INTERFACE:CHANNEL"),
        ("odrive:virtual:x?nodes=0,64", "two different node ids 0..63"),
        ("odrive:virtual:x?log=run.txt", "the suffix must be"),
        ("can:virtual:x?log=run.txt", "the suffix must be"),
    ],
)
def test_bad_uris_are_refused_before_anything_opens(uri: str, says: str) -> None:
    from hal.errors import DeviceUriError
    from hal.uri import parse_device_uri

    with pytest.raises(DeviceUriError, match=says):
        parse_device_uri(uri)


def test_the_command_line_says_so_in_one_line_and_exits_2() -> None:
    proc = run("info", "--device", BAD_URI)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and BAD_URI in proc.stderr
