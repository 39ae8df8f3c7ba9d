"""What a first-time user and an attacker tried that crashed, flooded or half-worked, each now one
clear refusal (exit 2, one line on stderr, one JSON document under --json) or done right: plots to a
path that is not an image, report on a damaged or unwritable folder, a second emulator on a live
link, a socketcand port that refuses, a server bound beyond loopback, two writers of one folder,
more workers than cores, case names in other scripts or too long for a file name, a campaign file
with a byte-order mark, a paper figure corrected before --resume."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from tests.commands import in_process
from tests.emulator import emulator, free_port

PY = sys.executable
TINY = ["--distance", "20", "--rerun", "off"]


def crawler(*args: str, cwd: Path | None = None, timeout_s: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [PY, "-m", "crawler", *args], capture_output=True, text=True, timeout=timeout_s, cwd=cwd
    )


def refused(proc: subprocess.CompletedProcess[str], *words: str) -> str:
    """The one line a refusal prints; asserts exit 2, no traceback, and each of `words` in it."""
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, lines
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def done(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished one-trial results folder on the sim."""
    folder = tmp_path_factory.mktemp("guards") / "done"
    made = crawler("trial", "--spine", "rigid", *TINY, "--out", str(folder))
    assert made.returncode == 0, made.stderr
    return folder


# ------------------------------------------------------------------ compare and report


@pytest.mark.parametrize("target", ["x.txt", "results.sqlite", "cmp.json", "/dev/full"])
def test_compare_refuses_a_plot_that_is_not_an_image(done: Path, tmp_path: Path, target: str) -> None:
    path = target if target.startswith("/") else str(tmp_path / target)
    proc = in_process("compare", str(done), str(done), "--plot", path)
    refused(proc, f"--plot {path}", ".png, .svg, .pdf")
    assert proc.stdout == ""
    if not target.startswith("/"):
        assert not (tmp_path / target).exists()


def test_compare_draws_svg_and_pdf_too(done: Path, tmp_path: Path) -> None:
    for suffix, magic in ((".svg", b"<?xml"), (".pdf", b"%PDF")):
        proc = in_process("compare", str(done), str(done), "--json", "--plot", str(tmp_path / f"c{suffix}"))
        assert proc.returncode == 0, proc.stderr
        assert json.loads(proc.stdout)["plot"] == str(tmp_path / f"c{suffix}")
        assert (tmp_path / f"c{suffix}").read_bytes().startswith(magic)


def test_report_that_cannot_write_its_table_is_an_error(done: Path, tmp_path: Path) -> None:
    folder = tmp_path / "r"
    shutil.copytree(done, folder)
    (folder / "table.md").mkdir()  # where the table must go
    proc = in_process("report", str(folder), "--json")
    line = refused(proc, str(folder), "tables and plots not written")
    assert "table.md" in line
    doc = json.loads(proc.stdout)
    assert doc["status"] == "error"


def test_report_on_a_row_edited_by_hand_names_the_folder(done: Path, tmp_path: Path) -> None:
    folder = tmp_path / "r"
    shutil.copytree(done, folder)
    with sqlite3.connect(folder / "results.sqlite") as db:
        db.execute("UPDATE trials SET time_s = 'fast'")
    db.close()
    refused(in_process("report", str(folder)), str(folder), "damaged")


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads every folder whatever its mode")
def test_report_on_an_unreadable_folder_names_it(done: Path, tmp_path: Path) -> None:
    folder = tmp_path / "r"
    shutil.copytree(done, folder)
    (folder / "results.sqlite").chmod(0)
    try:
        refused(in_process("report", str(folder)), str(folder))
    finally:
        (folder / "results.sqlite").chmod(0o644)


# ------------------------------------------------------------------ emulators and links


def test_a_second_emulator_does_not_take_over_a_live_link(tmp_path: Path) -> None:
    link = tmp_path / "robot"
    with emulator(tmp_path, "--serial", str(link), "--speed", "20"):
        target = os.readlink(link)
        second = crawler("emulate", "--serial", str(link), timeout_s=30)
        refused(second, f"--serial {link}", "running emulator", "nothing was changed")
        assert os.readlink(link) == target  # still the first one's
    assert not os.path.lexists(link)  # the first removed its own link as it stopped
    os.symlink("/dev/pts/999999", link)  # one left by an emulator that died: taken over
    with emulator(tmp_path, "--serial", str(link), "--speed", "20") as emu:
        assert os.readlink(link) != "/dev/pts/999999"
        assert crawler("info", "--device", emu.uri).returncode == 0


@pytest.mark.parametrize("family", ["can", "odrive"])
def test_a_socketcand_port_that_refuses_is_one_line(family: str) -> None:
    port = free_port()  # nobody listens there
    uri = f"{family}:socketcand:vcan0?host=127.0.0.1&port={port}"
    proc = crawler("info", "--device", uri, timeout_s=60)
    assert proc.returncode == 1, proc.stderr  # unreachable (DESIGN.md: a device that is not there)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, lines[:5]
    assert f"127.0.0.1:{port}" in lines[0] and "refused" in lines[0].lower(), lines[0]


@pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("unshare") is None,
    reason="needs root and unshare(1) for a network namespace of the test's own",
)
@pytest.mark.parametrize(
    "argv",
    [["--tcp", "0.0.0.0:0"], ["--can", "serve:0.0.0.0:0"], ["--odrive", "serve:0.0.0.0:0"]],
    ids=["tcp", "can", "odrive"],
)
def test_a_server_bound_beyond_loopback_says_so(argv: list[str]) -> None:
    # In a network namespace made for this test (its only interface: loopback), so that binding
    # every interface exposes nothing of this computer.
    proc = subprocess.Popen(
        ["unshare", "--net", PY, "-m", "crawler", "emulate", *argv, "--speed", "5"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        uri = proc.stdout.readline()  # printed once it listens
        assert uri, proc.stderr.read() if proc.stderr else ""
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    assert "warning: listening on 0.0.0.0:" in err and "every network interface" in err, err


def test_a_loopback_server_says_nothing() -> None:
    from hal.device_io import OneClientServer, warn_if_exposed

    server = OneClientServer("127.0.0.1", 0)
    server.server.close()
    assert warn_if_exposed("127.0.0.1", 1) is False and warn_if_exposed("::1", 1) is False
    assert warn_if_exposed("localhost", 1) is False


# ------------------------------------------------------------------ campaigns


def _rows(folder: Path) -> int:
    try:
        with sqlite3.connect(f"file:{folder / 'results.sqlite'}?mode=ro", uri=True) as db:
            return int(db.execute("SELECT count(*) FROM trials").fetchone()[0])
    except sqlite3.Error:
        return 0


def test_two_writers_of_one_folder_the_second_refused(tmp_path: Path) -> None:
    out = tmp_path / "c"
    argv = ["table3", "--reps", "20", "--workers", "1", "--rerun", "off", "--set", "trial.distance_mm=100"]
    first = subprocess.Popen(
        [PY, "-m", "crawler", *argv, "--out", str(out), "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        while _rows(out) < 1 and time.monotonic() < deadline and first.poll() is None:
            time.sleep(0.05)
        assert first.poll() is None, "the first campaign ended before the second could try"
        second = crawler(*argv, "--out", str(out), "--resume", "--json")
        refused(second, str(out), "being written by another crawler")
        assert json.loads(second.stdout)["status"] == "error"
    finally:
        first.send_signal(signal.SIGTERM)
        first.communicate(timeout=60)
    assert first.returncode == 130
    # once the first has ended, the folder may be continued
    resumed = crawler(*argv[:2], "1", *argv[3:], "--out", str(out), "--resume", "--json", timeout_s=300)
    assert resumed.returncode != 2 or "being written" not in resumed.stderr, resumed.stderr


def test_more_workers_than_cores_run_one_per_core_and_say_so(tmp_path: Path) -> None:
    cores = os.cpu_count() or 1
    proc = crawler(
        "sweep-phase", "--spine", "rigid", "--phases", "0:360:180", *TINY,
        "--workers", str(cores + 1), "--out", str(tmp_path / "w"), "--json",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert f"--workers {cores + 1}: running {cores}, one per core" in proc.stderr


def _campaign(tmp_path: Path, names: list[str], *, bom: bool = False, paper: float = 16.0) -> Path:
    cases = "".join(f'[[case]]\nname = "{n}"\nspine = "rigid"\npaper_time_s = {paper}\n' for n in names)
    text = f'name = "names"\nreps = 1\n[trial]\ndistance_mm = 20\n{cases}'
    path = tmp_path / "c.toml"
    path.write_bytes((b"\xef\xbb\xbf" if bom else b"") + text.encode())
    return path


def _case_names(doc: dict[str, Any]) -> list[str]:
    return [c["name"] for c in doc["cases"]]


def test_case_names_in_any_script_each_their_own_files(tmp_path: Path) -> None:
    names = ["柔らかい", "ñ1", "é1"]
    out = tmp_path / "u"
    proc = crawler("campaign", str(_campaign(tmp_path, names, bom=True)), "--out", str(out), "--json",
                   "--rerun", "save", "--workers", "1")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert _case_names(json.loads(proc.stdout)) == names
    files = sorted(p.name for p in (out / "rrd").glob("*.rrd"))
    assert len(files) == 3 and any(f.startswith("柔らかい") for f in files), files


def test_a_case_name_too_long_for_a_file_name_is_refused(tmp_path: Path) -> None:
    name = "柔" * 85  # 255 bytes in UTF-8
    proc = in_process("campaign", str(_campaign(tmp_path, [name])), "--out", str(tmp_path / "l"))
    refused(proc, "255 bytes in UTF-8", "at most 120")
    assert not (tmp_path / "l").exists()


def test_a_corrected_paper_figure_does_not_stop_resume(tmp_path: Path) -> None:
    out = tmp_path / "p"
    typo = _campaign(tmp_path, ["a"], paper=61.0)
    first = crawler("campaign", str(typo), "--out", str(out), "--rerun", "off")
    assert first.returncode == 0, first.stderr
    fixed = crawler(
        "campaign", str(_campaign(tmp_path, ["a"], paper=16.1)), "--out", str(out), "--resume", "--json",
        "--rerun", "off",
    )  # fmt: skip
    assert fixed.returncode == 0, fixed.stderr
    assert "the paper's figures in campaign.json updated" in fixed.stderr
    assert json.loads((out / "campaign.json").read_text())["cases"][0]["paper_time_s"] == 16.1
    report = crawler("report", str(out), "--json")
    assert report.returncode == 0, report.stderr
    assert json.loads(report.stdout)["cases"][0]["paper_time_s"] == 16.1
    # what decides a trial still must not change
    other = _campaign(tmp_path, ["a"], paper=16.1)
    other.write_text(other.read_text().replace("distance_mm = 20", "distance_mm = 30"))
    refused(in_process("campaign", str(other), "--out", str(out), "--resume"), "same campaign")


def test_config_limits_table_is_applied_and_set_wins_over_it(tmp_path: Path) -> None:
    config = tmp_path / "c.toml"
    config.write_text("[trial]\ndistance_mm = 20\n[limits]\ncurrent_a = 0.0001\n")  # no [sim] table
    tight = in_process("drive", "--config", str(config), "--duration", "0.3", "--json")
    assert tight.returncode == 1, tight.stderr  # the sim's guard trips at the limit the file asked
    assert "above the limit 0.0001 A" in json.loads(tight.stdout)["error"]["message"]
    loose = in_process(
        "drive", "--config", str(config), "--set", "limits.current_a=5", "--duration", "0.3", "--json"
    )
    assert loose.returncode == 0, loose.stderr


def test_a_campaign_file_sets_the_report_s_fit_order(tmp_path: Path) -> None:
    path = _campaign(tmp_path, ["a"])
    path.write_text(path.read_text().replace("reps = 1\n", "reps = 1\nfit_order = 3\n"))
    out = tmp_path / "o"
    assert crawler("campaign", str(path), "--out", str(out), "--rerun", "off").returncode == 0
    assert json.loads((out / "campaign.json").read_text())["fit_order"] == 3
    bad = tmp_path / "bad.toml"
    bad.write_text(path.read_text().replace("fit_order = 3", "fit_order = 9"))
    refused(in_process("campaign", str(bad), "--out", str(tmp_path / "b")), "fit_order", "1 to 4")


def test_resume_refuses_another_phase_grid_and_adds_nothing(tmp_path: Path) -> None:
    """A sweep resumed with another grid would mix two sweeps' trials in one folder (and one
    answer): refused, naming what differs; the folder keeps its four trials; the same grid resumes."""
    from tests.test_signals import _campaign_rows as _trial_count

    out = tmp_path / "s"
    grid = ["sweep-phase", "--spine", "rigid", "--out", str(out), *TINY]
    assert crawler(*grid, "--phases", "0:360:90").returncode == 0
    assert _trial_count(out) == 4
    refused(in_process(*grid, "--phases", "0:360:45", "--resume"), "same campaign", "phases_deg")
    assert _trial_count(out) == 4
    again = crawler(*grid, "--phases", "0:360:90", "--resume", "--json")
    assert again.returncode == 0, again.stderr
    assert _trial_count(out) == 4  # nothing left to run


def test_the_default_results_folder_is_named_by_the_date_and_time_it_started(tmp_path: Path) -> None:
    """runs/<date-time>-<kind> (docs/cli.md): YYYYMMDD-HHMMSS of the local clock, to the second."""
    from datetime import datetime

    before = datetime.now().replace(microsecond=0)
    done = crawler("trial", "--spine", "rigid", *TINY, cwd=tmp_path)
    after = datetime.now()
    assert done.returncode == 0, done.stderr
    (folder,) = (tmp_path / "runs").iterdir()
    stamp, _, kind = folder.name.rpartition("-")
    assert kind == "trial"
    assert before <= datetime.strptime(stamp, "%Y%m%d-%H%M%S") <= after, folder.name
