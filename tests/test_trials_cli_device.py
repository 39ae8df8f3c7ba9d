"""The experiment commands as a user runs them on the virtual firmware in another process (a real
pty, real results folders), beside the sim's answers (tests/test_trials_cli.py). Paced in real
time: in the real-time group of tests/conftest.py."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from tests.commands import crawler, run_json
from tests.emulator import emulator
from tests.test_trials_cli import SHORT, rows


@pytest.fixture(scope="module")
def table3_sim(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """`crawler table3 --reps 1` on the sim, on the short course: the answers the device must give."""
    out = tmp_path_factory.mktemp("table3") / "t3"
    return out, run_json("table3", "--reps", "1", "--out", str(out), "--rerun", "off", *SHORT)


def test_table3_on_the_virtual_firmware_matches_the_sim(
    tmp_path: Path, table3_sim: tuple[Path, dict[str, Any]]
) -> None:
    _, sim = table3_sim
    # 10× device time: five trials of the short course in about 2 s, and a host busy with other
    # tests beside it still has 25 ms of wall time for each 250 ms of the device's watchdog
    with emulator(tmp_path, "--serial", "--speed", "10") as emu:
        dev = run_json(
            "table3", "--reps", "1", "--device", emu.uri, "--out", str(tmp_path / "dev"), "--rerun", "save",
            *SHORT,
        )  # fmt: skip
    assert dev["device"] == emu.uri
    for s, d in zip(sim["cases"], dev["cases"], strict=True):
        # at --speed 10 the pty carries 20,000 Telemetry frames a second: a host starved by other
        # suites on the machine may miss some, and the case then says so ("ok, 1 with telemetry loss")
        assert s["name"] == d["name"] and d["status"].startswith("ok"), d["status"]
        assert d["mean_time_s"] == pytest.approx(s["times_s"][0], rel=0.02), s["name"]
    assert len(list((tmp_path / "dev" / "rrd").glob("*.rrd"))) == 5


def test_a_fault_the_device_can_clear_is_marked_and_the_campaign_carries_on(tmp_path: Path) -> None:
    # 2 s after the first Start: within the first trial (3.7 s of crawl on the short course). At
    # 10×, not 20×: with the whole suite beside it a 20× link was once lost in a later trial
    with emulator(tmp_path, "--serial", "--speed", "10", "--faults", "overcurrent=2") as emu:
        doc = run_json(
            "table3",
            "--reps",
            "1",
            "--device",
            emu.uri,
            "--out",
            str(tmp_path / "f"),
            "--rerun",
            "off",
            *SHORT,
            ok=(1,),
        )
    statuses = [r["status"] for r in rows(tmp_path / "f")]
    assert statuses[0] == "fault" and statuses[1:] == ["completed"] * 4
    assert "OVERCURRENT" in rows(tmp_path / "f")[0]["reason"]
    assert doc["cases"][0]["status"] != "ok"


def test_a_lost_link_stops_the_campaign_keeping_what_was_done(tmp_path: Path) -> None:
    # The device dies 27 s (device time) after the first Start: the rigid trial crawls 17.5 s, so
    # it dies during the second. At 10x that leaves the host about 0.9 s of wall time either side
    # to end the first trial and start the second (at 20x with death at 20 s, 0.12 s: a loaded CI
    # host once took longer, and the first trial was the one that died).
    with emulator(tmp_path, "--serial", "--speed", "10", "--faults", "die=27") as emu:
        result = crawler(
            "table3", "--reps", "1", "--device", emu.uri, "--out", str(tmp_path / "g"), "--rerun", "off"
        )
    assert result.returncode == 1
    assert "Link" in result.stderr and str(tmp_path / "g") in result.stderr
    statuses = [r["status"] for r in rows(tmp_path / "g")]
    assert statuses[0] == "completed" and statuses[-1] == "fault" and len(statuses) < 5


def test_ctrl_c_stops_the_robot_records_the_trial_as_aborted_and_exits_130(tmp_path: Path) -> None:
    out = tmp_path / "i"
    with emulator(tmp_path, "--serial", "--speed", "4") as emu:
        host = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "crawler",
                "table3",
                "--device",
                emu.uri,
                "--out",
                str(out),
                "--rerun",
                "off",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        emu.wait_for("start")
        time.sleep(0.5)
        host.send_signal(signal.SIGINT)
        _, err = host.communicate(timeout=30)
        time.sleep(0.3)
        kinds = [e["event"] for e in emu.events()]
    assert host.returncode == 130, err
    assert "stop" in kinds[kinds.index("start") :] and "servos_stopped" in kinds[kinds.index("start") :]
    recorded = rows(out)
    assert [r["status"] for r in recorded] == ["aborted"]
    resumed = crawler("table3", "--reps", "1", "--out", str(out), "--resume", "--rerun", "off", "--json")
    assert resumed.returncode == 2 and "same campaign" in resumed.stderr  # --reps differs: refused


def test_a_finish_line_sensor_times_a_robot_without_odometry(tmp_path: Path) -> None:
    sim = run_json(
        "trial", "--spine", "rigid", "--distance", "500", "--out", str(tmp_path / "s"), "--rerun", "off"
    )
    with emulator(tmp_path, "--serial", "--speed", "20", "--no-odometry", "--finish-line", "500") as emu:
        dev = run_json(
            "trial",
            "--spine",
            "rigid",
            "--distance",
            "500",
            "--device",
            emu.uri,
            "--out",
            str(tmp_path / "d"),
            "--rerun",
            "off",
        )
        assert emu.first("finish_line") is not None
    assert dev["status"] == "completed"
    assert dev["time_s"] == pytest.approx(sim["time_s"], rel=0.02)


def test_the_operator_marks_the_finish_when_the_robot_cannot(tmp_path: Path) -> None:
    with emulator(tmp_path, "--serial", "--speed", "5", "--no-odometry") as emu:
        host = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "crawler",
                "trial",
                "--spine",
                "rigid",
                "--device",
                emu.uri,
                "--yes",
                "--out",
                str(tmp_path / "o"),
                "--rerun",
                "off",
                "--json",
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        emu.wait_for("start")
        time.sleep(1.0)  # about 5 s of robot time at --speed 5
        assert host.stdin is not None
        host.stdin.write("\n")
        host.stdin.flush()
        out, err = host.communicate(timeout=30)
    assert host.returncode == 0, err
    assert "Press Enter when the robot crosses the finish line" in err
    doc = json.loads(out)
    assert doc["status"] == "completed"
    assert 3.0 < doc["time_s"] < 8.0  # the press, on the device's clock


def test_a_robot_only_the_operator_can_time_is_refused_when_nobody_is_at_stdin(tmp_path: Path) -> None:
    """No odometry, no finish-line sensor, stdin at its end: each trial would wait its whole timeout
    for an Enter that cannot come, and report a distance it cannot measure. Refused before anything
    moves; with somebody at stdin who never presses, the trial times out, its distance unmeasured."""
    argv = [sys.executable, "-m", "crawler", "trial", "--spine", "rigid", "--yes", "--rerun", "off", "--json"]
    with emulator(tmp_path, "--serial", "--speed", "5", "--no-odometry") as emu:
        argv += ["--device", emu.uri]
        refused = subprocess.run(
            [*argv, "--out", str(tmp_path / "r")],
            stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert emu.first("start") is None  # nothing moved
        with (tmp_path / "w.json").open("w") as out:
            waited = subprocess.Popen(
                [*argv, "--timeout", "2", "--out", str(tmp_path / "w")], stdin=subprocess.PIPE, stdout=out,
                stderr=subprocess.PIPE, text=True,
            )  # fmt: skip
            assert waited.stderr is not None
            err = waited.stderr.read()  # (stdin held open: somebody there, who never presses Enter)
            waited.wait(timeout=60)
    assert refused.returncode == 2, refused.stderr
    line = refused.stderr.strip().splitlines()[-1]
    assert "neither odometry nor a finish-line sensor" in line and "stdin is at its end" in line, line
    assert json.loads(refused.stdout)["status"] == "error"
    assert not (tmp_path / "r").exists()
    assert waited.returncode == 1, err
    doc = json.loads((tmp_path / "w.json").read_text())
    assert doc["status"] == "timeout" and doc["distance_mm"] is None, doc  # not 0.0: nothing measured it


def test_after_a_device_reset_the_campaign_configures_it_again_and_carries_on(tmp_path: Path) -> None:
    # 2 s after the first Start: within the first trial (3.7 s of crawl on the short course)
    with emulator(tmp_path, "--serial", "--speed", "20", "--faults", "reset=2") as emu:
        run_json(
            "table3",
            "--reps",
            "1",
            "--device",
            emu.uri,
            "--out",
            str(tmp_path / "r"),
            "--rerun",
            "off",
            *SHORT,
            ok=(1,),
        )
    recorded = rows(tmp_path / "r")
    assert [r["status"] for r in recorded] == ["fault"] + ["completed"] * 4
    assert "reset" in recorded[0]["reason"].lower()
    assert all(r["telemetry_received_rear"] > 100 for r in recorded[1:])
