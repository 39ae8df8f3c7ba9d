"""The report worker: a child process that loads the plotting libraries while a sim campaign runs and
then draws the folder's report. Its report is the one `write_report` draws; whatever goes wrong
with it, the caller gets what `write_report` gives (the files, or its error); it never outlives
its use."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.commands import run_json
from trials.report import write_report
from trials.report_worker import ReportWorker
from trials.store import ResultsStoreError


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real phase sweep on the sim (three trials on a short course), its report drawn by the
    command line, so by a worker."""
    out = tmp_path_factory.mktemp("sweep") / "r"
    doc = run_json(
        "sweep-phase", "--spine", "spring", "--stiffness", "7.54", "--phases", "0:360:120",
        "--rerun", "off", "--set", "trial.distance_mm=120", "--out", str(out),
    )  # fmt: skip
    assert doc["status"] == "ok" and len(doc["points"]) == 3
    return out


def _gone(pid: int, within_s: float = 5.0) -> bool:
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.02)
    return False


def _report_files(folder: Path) -> dict[str, bytes]:
    return {name: (folder / name).read_bytes() for name in ("table.md", "results.csv", "phase_response.png")}


def test_the_command_s_report_is_the_one_write_report_draws(sweep: Path, tmp_path: Path) -> None:
    by_command = _report_files(sweep)
    assert by_command["phase_response.png"].startswith(b"\x89PNG")
    again = tmp_path / "again"
    shutil.copytree(sweep, again)
    for name in by_command:
        (again / name).unlink()
    written = write_report(again)  # drawn here, in this process
    assert sorted(p.name for p in written) == sorted(by_command)
    redrawn = _report_files(again)
    assert redrawn["table.md"] == by_command["table.md"]
    assert redrawn["results.csv"] == by_command["results.csv"]
    assert redrawn["phase_response.png"] == by_command["phase_response.png"]  # Agg draws alike


def test_a_worker_returns_what_write_report_returns(sweep: Path, tmp_path: Path) -> None:
    folder = tmp_path / "copy"
    shutil.copytree(sweep, folder)
    with ReportWorker() as worker:
        assert worker._proc is not None
        pid = worker._proc.pid
        files = worker.write(folder)
    assert files == write_report(folder)
    assert _gone(pid), "the worker outlived its report"


def test_a_folder_the_worker_cannot_report_raises_what_write_report_raises(tmp_path: Path) -> None:
    missing = tmp_path / "no-such-results"
    with pytest.raises(ResultsStoreError) as direct:
        write_report(missing)
    with ReportWorker() as worker, pytest.raises(ResultsStoreError) as through:
        worker.write(missing)
    assert str(through.value) == str(direct.value)


def test_a_worker_that_died_leaves_the_report_to_this_process(sweep: Path, tmp_path: Path) -> None:
    folder = tmp_path / "copy"
    shutil.copytree(sweep, folder)
    (folder / "table.md").unlink()
    worker = ReportWorker()
    assert worker._proc is not None
    worker._proc.kill()
    worker._proc.wait()
    files = worker.write(folder)
    assert (folder / "table.md") in files and (folder / "table.md").read_text().startswith("# ")


def test_a_worker_asked_for_nothing_ends(tmp_path: Path) -> None:
    worker = ReportWorker()
    assert worker._proc is not None
    pid = worker._proc.pid
    worker.close()
    assert _gone(pid)
    # a parent that is gone: the child sees its stdin close and exits by itself, with nothing written
    child = subprocess.Popen(
        [sys.executable, "-m", "trials.report_worker"], stdin=subprocess.DEVNULL, cwd=tmp_path
    )
    assert child.wait(timeout=60) == 0
    assert list(tmp_path.iterdir()) == []


def test_a_command_that_draws_no_report_starts_no_worker(tmp_path: Path) -> None:
    """`crawler trial` writes no report: it must not leave a worker importing matplotlib behind (the
    command's own process tree is all that runs, and it ends with the command)."""
    code = (
        "import sys, trials.report_worker as w\n"
        "started = []\n"
        "orig = w.ReportWorker.__init__\n"
        "def init(self): started.append(1); orig(self)\n"
        "w.ReportWorker.__init__ = init\n"
        "from crawler.cli import main\n"
        "code = main(sys.argv[1:])\n"
        "print(len(started))\n"
        "sys.exit(code)\n"
    )
    common = ["--rerun", "off", "--set", "trial.distance_mm=60", "--json"]
    trial = subprocess.run(
        [sys.executable, "-c", code, "trial", "--spine", "rigid", *common, "--out", str(tmp_path / "t")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert trial.returncode == 0, trial.stderr
    assert trial.stdout.strip().splitlines()[-1] == "0"
    sweep_args = ["sweep-phase", "--spine", "rigid", "--phases", "0:360:180", *common]
    sweep = subprocess.run(
        [sys.executable, "-c", code, *sweep_args, "--out", str(tmp_path / "s")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert sweep.returncode == 0, sweep.stderr
    assert sweep.stdout.strip().splitlines()[-1] == "1"
