"""The experiment commands as a user runs them on the sim: real processes, real results folders (the
refusals of bad input through the command line's `main` in this process: tests/commands.py
`in_process`). The same on the virtual firmware in another process: tests/test_trials_cli_device.py."""

from __future__ import annotations

import math
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from tests.commands import in_process, run_json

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
    result = in_process(*args, "--out", str(tmp_path / "x"))
    assert result.returncode == 2, result.stderr
    assert message in result.stderr and result.stdout == ""


def test_campaign_file_errors_name_the_problem(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'name = "x"\nreps = 2\n[[case]]\nname = "a"\nspine = "spring"\nstiffness_n_per_mm = 0.01\n'
    )
    result = in_process("campaign", str(bad), "--out", str(tmp_path / "y"))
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
