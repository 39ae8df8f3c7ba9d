"""The experiment commands as a user runs them: real processes, real results folders, the sim and
the virtual firmware in another process."""

from __future__ import annotations

import json
import math
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from tests.commands import crawler, run_json
from tests.emulator import emulator

SHORT = ["--set", "trial.distance_mm=500"]
PAPER_ORDER = ["linear, normal", "linear, hard", "linear, soft", "rigid", "linear, very soft"]


def rows(folder: Path) -> list[dict[str, Any]]:
    con = sqlite3.connect(folder / "results.sqlite")
    con.row_factory = sqlite3.Row
    try:
        return [dict(r) for r in con.execute("SELECT * FROM trials ORDER BY id")]
    finally:
        con.close()


@pytest.fixture(scope="module")
def table3_sim(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """`crawler table3` on the sim as it comes (3 repetitions, the full course): its folder and JSON.
    Each repetition has its own seed, so the first is what `--reps 1` gives (tests compare with it)."""
    out = tmp_path_factory.mktemp("table3") / "t3"
    return out, run_json("table3", "--out", str(out), "--rerun", "off")


@pytest.fixture(scope="module")
def short_in_order(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """`table3 --reps 1 --workers 1` on a short course: the trials one after another, in process."""
    out = tmp_path_factory.mktemp("short") / "a"
    return run_json("table3", "--reps", "1", "--workers", "1", "--out", str(out), "--rerun", "off", *SHORT)


def test_table3_on_the_sim(table3_sim: tuple[Path, dict[str, Any]]) -> None:
    out, doc = table3_sim
    assert doc["device"] == "sim" and doc["out"] == str(out)
    cases = {c["name"]: c for c in doc["cases"]}
    assert list(cases) == PAPER_ORDER
    for c in doc["cases"]:
        for key in (
            "spine",
            "stiffness_n_per_mm",
            "times_s",
            "mean_time_s",
            "sd_time_s",
            "improvement_pct",
            "paper_time_s",
            "paper_improvement_pct",
            "status",
        ):
            assert key in c
        assert len(c["times_s"]) == 3 and c["status"] == "ok"
    assert cases["rigid"]["stiffness_n_per_mm"] is None
    by_time = sorted(cases, key=lambda n: cases[n]["mean_time_s"])
    assert by_time == PAPER_ORDER
    for c in doc["cases"]:
        assert abs(c["improvement_pct"] - c["paper_improvement_pct"]) < 2.5
    assert 15 < cases["rigid"]["mean_time_s"] < 20
    for name in ("results.sqlite", "results.csv", "campaign.json", "table3.png", "table.md"):
        assert (out / name).is_file(), name
    assert len(rows(out)) == 15


def test_workers_do_not_change_results(tmp_path: Path, short_in_order: dict[str, Any]) -> None:
    one = short_in_order
    two = run_json(
        "table3", "--reps", "1", "--workers", "2", "--out", str(tmp_path / "b"), "--rerun", "off", *SHORT
    )
    assert [c["times_s"] for c in one["cases"]] == [c["times_s"] for c in two["cases"]]


def test_dask_cluster_on_loopback_runs_the_same_campaign(
    tmp_path: Path, short_in_order: dict[str, Any]
) -> None:
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        host="127.0.0.1", n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        remote = run_json(
            "table3",
            "--reps",
            "1",
            "--dask",
            cluster.scheduler_address,
            "--out",
            str(tmp_path / "d"),
            "--rerun",
            "off",
            *SHORT,
        )
    local = short_in_order
    assert [c["times_s"] for c in remote["cases"]] == [c["times_s"] for c in local["cases"]]


def test_kill_9_then_resume_keeps_every_finished_trial_and_repeats_none(tmp_path: Path) -> None:
    out = tmp_path / "k"
    args = [
        sys.executable,
        "-m",
        "crawler",
        "table3",
        "--reps",
        "4",
        "--workers",
        "1",
        "--out",
        str(out),
        "--rerun",
        "save",
        *SHORT,
    ]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    before: list[dict[str, Any]] = []
    while time.monotonic() < deadline:
        time.sleep(0.05)
        if (out / "results.sqlite").exists():
            try:
                before = rows(out)
            except sqlite3.OperationalError:
                continue
            if len(before) >= 5:
                break
    proc.kill()  # SIGKILL: no cleanup at all
    proc.wait()
    before = rows(out)
    assert 5 <= len(before) < 20, "the campaign must be killed mid-way"
    doc = run_json(
        "table3", "--reps", "4", "--workers", "1", "--out", str(out), "--resume", "--rerun", "save", *SHORT
    )
    after = rows(out)
    assert len(after) == 20 and len({r["key"] for r in after}) == 20
    kept = {r["key"]: r for r in after}
    for r in before:
        if r["status"] != "aborted":
            assert kept[r["key"]]["started_at"] == r["started_at"]  # not run again
            assert kept[r["key"]]["time_s"] == r["time_s"]
    assert all(len(c["times_s"]) == 4 for c in doc["cases"])


def test_find_phase_lands_near_the_grid_optimum_with_a_third_of_the_trials(tmp_path: Path) -> None:
    grid = run_json(
        "sweep-phase",
        "--spine",
        "spring",
        "--stiffness",
        "7.54",
        "--phases",
        "0:360:10",
        "--out",
        str(tmp_path / "grid"),
        "--rerun",
        "off",
        *SHORT,  # the phase response of 500 mm is that of the full course (best 180°, 170° and 190° next)
    )
    assert len(grid["points"]) == 36
    found = run_json(
        "find-phase",
        "--spine",
        "spring",
        "--stiffness",
        "7.54",
        "--budget",
        "12",
        "--out",
        str(tmp_path / "find"),
        "--rerun",
        "off",
        *SHORT,
    )
    assert found["trials"] <= 12 and len(found["points"]) == found["trials"]
    assert abs(math.remainder(found["best_phase_deg"] - grid["best_phase_deg"], 360.0)) <= 10.0
    lo, hi = found["ci_deg"]
    assert lo <= found["best_phase_deg"] <= hi
    assert abs(grid["best_phase_deg"] - 180.0) <= 15.0
    assert (tmp_path / "find" / "phase_response.png").is_file()


def test_single_trial_json_shape(tmp_path: Path) -> None:
    doc = run_json(
        "trial", "--spine", "spring", "--stiffness", "7.54", "--distance", "400", "--out", str(tmp_path / "t")
    )
    assert doc["status"] == "completed" and doc["reason"] == ""
    for key in (
        "time_s",
        "distance_mm",
        "mean_speed_mm_s",
        "measured_phase_deg",
        "mean_current_a",
        "energy_j",
        "slip_mm",
        "rrd",
        "spec",
    ):
        assert key in doc
    assert doc["spec"]["distance_mm"] == 400.0 and doc["spec"]["frequency_hz"] > 0  # defaults included
    assert Path(doc["rrd"]).is_file()
    assert abs(doc["measured_phase_deg"] - 180.0) < 2.0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["trial", "--spine", "spring"], "stiffness_n_per_mm"),
        (["trial", "--spine", "rigid", "--phase", "400"], "phase_deg"),
        (["trial", "--spine", "rigid", "--amplitude", "40"], "travel limit"),
        (["sweep-phase", "--spine", "rigid", "--phases", "10:5:1"], "--phases"),
        (["table3", "--set", "trial.speed=3"], "unknown trial field"),
        (["table3", "--set", "sim.mu_sideways=3"], "mu_sideways"),
        (["table3", "--rerun", "loud"], "--rerun"),
        (["trial", "--spine", "rigid", "--device", "usb:x"], "unknown kind"),
    ],
)
def test_bad_input_is_refused_before_anything_moves(tmp_path: Path, args: list[str], message: str) -> None:
    result = crawler(*args, "--out", str(tmp_path / "x"))
    assert result.returncode == 2, result.stderr
    assert message in result.stderr and result.stdout == ""


def test_campaign_file_errors_name_the_problem(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'name = "x"\nreps = 2\n[[case]]\nname = "a"\nspine = "spring"\nstiffness_n_per_mm = 0.01\n'
    )
    result = crawler("campaign", str(bad), "--out", str(tmp_path / "y"))
    assert result.returncode == 2 and "case 'a'" in result.stderr and "stiffness" in result.stderr
    assert not (tmp_path / "y").exists()


def test_a_campaign_of_ones_own(tmp_path: Path) -> None:
    mine = tmp_path / "mine.toml"
    mine.write_text(
        'name = "stiff-or-not"\nreps = 2\n[trial]\ndistance_mm = 400\n'
        '[[case]]\nname = "rigid"\nspine = "rigid"\n'
        '[[case]]\nname = "k10"\nspine = "spring"\nstiffness_n_per_mm = 10\n'
    )
    doc = run_json("campaign", str(mine), "--out", str(tmp_path / "c"), "--rerun", "off")
    assert [c["name"] for c in doc["cases"]] == ["rigid", "k10"]
    assert all(len(c["times_s"]) == 2 for c in doc["cases"])


# ------------------------------------------------------------------ on the virtual firmware


def test_table3_on_the_virtual_firmware_matches_the_sim(
    tmp_path: Path, table3_sim: tuple[Path, dict[str, Any]]
) -> None:
    _, sim = table3_sim  # its first repetition is `--reps 1`
    # 10× device time: five full trials in about 9 s, and a host busy with other tests beside it
    # still has 25 ms of wall time for each 250 ms of the device's watchdog
    with emulator(tmp_path, "--serial", "--speed", "10") as emu:
        dev = run_json(
            "table3", "--reps", "1", "--device", emu.uri, "--out", str(tmp_path / "dev"), "--rerun", "save"
        )
    assert dev["device"] == emu.uri
    for s, d in zip(sim["cases"], dev["cases"], strict=True):
        # at --speed 10 the pty carries 20,000 Telemetry frames a second: a host starved by other
        # suites on the machine may miss some, and the case then says so ("ok, 1 with telemetry loss")
        assert s["name"] == d["name"] and d["status"].startswith("ok"), d["status"]
        assert d["mean_time_s"] == pytest.approx(s["times_s"][0], rel=0.02), s["name"]
    assert len(list((tmp_path / "dev" / "rrd").glob("*.rrd"))) == 5


def test_a_fault_the_device_can_clear_is_marked_and_the_campaign_carries_on(tmp_path: Path) -> None:
    # 2 s after the first Start: within the first trial (3.7 s of crawl on the short course)
    with emulator(tmp_path, "--serial", "--speed", "20", "--faults", "overcurrent=2") as emu:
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
    with emulator(tmp_path, "--serial", "--speed", "20", "--faults", "die=20") as emu:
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
