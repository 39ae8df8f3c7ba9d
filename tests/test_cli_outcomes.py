"""What a user meets at the command line: results folders that never collide or vanish, bad input
refused in one line before anything runs, one JSON document on every exit path, interrupts that say
how to go on, and output a person can read. Real processes throughout, but for the refusals of bad
input: the command line's `main` in this process (tests/commands.py `in_process`), the same exit
code and output without a Python start-up each."""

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
from tests.emulator import emulator

SHORT = ["--set", "trial.distance_mm=300"]
PY = sys.executable


def crawler(
    *args: str, cwd: Path | None = None, timeout: float = 300, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [PY, "-m", "crawler", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
        env=None if env is None else {**os.environ, **env},
    )


def one_json(result: subprocess.CompletedProcess[str]) -> dict[str, Any]:
    """stdout holds exactly one JSON document."""
    lines = [x for x in result.stdout.splitlines() if x.strip()]
    assert len(lines) == 1, result.stdout
    doc = json.loads(lines[0])
    assert isinstance(doc, dict)
    return doc


def one_line_error(result: subprocess.CompletedProcess[str], code: int, *words: str) -> None:
    assert result.returncode == code, result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    for w in words:
        assert w in result.stderr, result.stderr


def rows(folder: Path) -> list[dict[str, Any]]:
    con = sqlite3.connect(folder / "results.sqlite")
    con.row_factory = sqlite3.Row
    try:
        return [dict(r) for r in con.execute("SELECT * FROM trials ORDER BY id")]
    finally:
        con.close()


def read_only(folder: Path, *args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """`crawler ARGS` with `folder` mounted read-only (a user and mount namespace: works as root)."""
    if shutil.which("unshare") is None or subprocess.run(["unshare", "-r", "-m", "true"]).returncode:
        pytest.skip("needs unprivileged user and mount namespaces (unshare -r -m)")
    script = (
        f'mount --bind "{folder}" "{folder}" && mount -o remount,bind,ro "{folder}" "{folder}" && '
        f'cd "{cwd or folder}" && exec "{PY}" -m crawler "$@"'
    )
    return subprocess.run(
        ["unshare", "-r", "-m", "sh", "-c", script, "sh", *args], capture_output=True, text=True, timeout=120
    )


# ------------------------------------------------------------------------- data loss, wrong results


def test_default_results_folders_never_collide(tmp_path: Path) -> None:
    """Three trials started in the same second, side by side: three folders, every one exit 0."""
    procs = [
        subprocess.Popen(
            [
                PY,
                "-m",
                "crawler",
                "trial",
                "--spine",
                "spring",
                "--stiffness",
                k,
                "--distance",
                "100",
                "--rerun",
                "off",
                "--json",
            ],
            cwd=tmp_path,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for k in ("3", "5", "7")
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], [e for _, e in outs]
    folders = {json.loads(o)["out"] for o, _ in outs}
    assert len(folders) == 3 and len(list((tmp_path / "runs").iterdir())) == 3


def test_improvement_compares_like_with_like(tmp_path: Path) -> None:
    """A rigid sweep shows no improvement of rigid over itself; a spring case is compared with the
    rigid case at its own phase, not with the first rigid case."""
    sweep = one_json(crawler("sweep-phase", "--spine", "rigid", "--phases", "0:360:90", "--out",
                             str(tmp_path / "s"), "--rerun", "off", "--json", *SHORT))  # fmt: skip
    assert len(sweep["points"]) == 4
    report = one_json(crawler("report", str(tmp_path / "s"), "--json"))
    assert [c["improvement_pct"] for c in report["cases"]] == [0.0]
    mine = tmp_path / "mine.toml"
    mine.write_text(
        "reps = 1\n[trial]\ndistance_mm = 300\n"
        '[[case]]\nname = "rigid 180"\nspine = "rigid"\n'
        '[[case]]\nname = "rigid 90"\nspine = "rigid"\nphase_deg = 90\n'
        '[[case]]\nname = "k7 90"\nspine = "spring"\nstiffness_n_per_mm = 7.54\nphase_deg = 90\n'
        '[[case]]\nname = "k7 2Hz"\nspine = "spring"\nstiffness_n_per_mm = 7.54\nfrequency_hz = 2.0\n'
    )
    doc = one_json(crawler("campaign", str(mine), "--out", str(tmp_path / "c"), "--rerun", "off", "--json"))
    cases = {c["name"]: c for c in doc["cases"]}
    t90, tk = cases["rigid 90"]["mean_time_s"], cases["k7 90"]["mean_time_s"]
    assert cases["k7 90"]["improvement_pct"] == pytest.approx(100 * (t90 - tk) / t90)
    assert cases["k7 90"]["reference"] == "rigid 90"
    assert cases["k7 2Hz"]["improvement_pct"] is None  # no rigid case at 2 Hz


def test_sweep_phase_draws_its_phase_response(tmp_path: Path) -> None:
    doc = one_json(crawler("sweep-phase", "--spine", "spring", "--stiffness", "7.54", "--phases", "0:360:60",
                           "--out", str(tmp_path / "s"), "--rerun", "off", "--json", *SHORT))  # fmt: skip
    assert len(doc["points"]) == 6
    assert (tmp_path / "s" / "phase_response.png").is_file()
    assert not (tmp_path / "s" / "table3.png").exists()  # one case: nothing to compare side by side
    assert len({r["case_name"] for r in rows(tmp_path / "s")}) == 1


def test_find_phase_report_draws_the_fit_that_chose_the_phase(tmp_path: Path) -> None:
    from trials.report import phase_fits
    from trials.store import ResultsStore

    one_json(crawler("find-phase", "--spine", "spring", "--stiffness", "7.54", "--out", str(tmp_path / "f"),
                     "--rerun", "off", "--json", *SHORT))  # fmt: skip
    md = (tmp_path / "f" / "table.md").read_text()
    with ResultsStore.open(tmp_path / "f", readonly=True) as store:
        fit = phase_fits(store.rows())["find-phase"]
    assert fit.local is not None
    assert f"Best phase {fit.best_phase_deg:.0f}°" in md and "vertex of a quadratic" in md
    assert "Fourier fit, order" not in md.split("Best phase")[1].split(":")[0]  # not credited to Fourier


def test_case_names_that_share_a_key_are_refused_up_front(tmp_path: Path) -> None:
    mine = tmp_path / "m.toml"
    mine.write_text('[[case]]\nname = "a b"\nspine = "rigid"\n[[case]]\nname = "a_b"\nspine = "rigid"\n')
    result = in_process("campaign", str(mine), "--out", str(tmp_path / "x"))
    one_line_error(result, 2, "'a b'", "'a_b'", "too alike")
    assert not (tmp_path / "x").exists()


def test_resume_can_retry_the_trials_that_faulted(tmp_path: Path) -> None:
    out = tmp_path / "f"
    link = tmp_path / "robot"  # one device URI for both sessions (the campaign keeps its device)
    two = tmp_path / "two.toml"
    two.write_text(
        'reps = 1\n[[case]]\nname = "rigid"\nspine = "rigid"\n'
        '[[case]]\nname = "k7"\nspine = "spring"\nstiffness_n_per_mm = 7.54\n'
    )
    args = ["campaign", str(two), "--device", f"serial:{link}", "--out", str(out), "--rerun", "off", "--json"]
    with emulator(tmp_path, "--serial", str(link), "--speed", "20", "--faults", "overcurrent=1"):
        first = crawler(*args, *SHORT)
    assert first.returncode == 1, first.stderr
    assert [r["status"] for r in rows(out)] == ["fault", "completed"]
    if link.is_symlink():
        link.unlink()
    with emulator(tmp_path, "--serial", str(link), "--speed", "20"):  # one session per emulator
        plain = crawler(*args, *SHORT, "--resume")  # a plain resume keeps the fault: nothing to run
    assert plain.returncode == 1 and one_json(plain)["cases"][0]["status"] != "ok", plain.stderr
    if link.is_symlink():
        link.unlink()
    with emulator(tmp_path, "--serial", str(link), "--speed", "20"):
        retried = crawler(*args, *SHORT, "--resume", "--retry-failed")
    assert retried.returncode == 0, retried.stderr
    recorded = rows(out)
    assert [r["status"] for r in recorded] == ["completed"] * 2
    assert sorted(r["attempt"] for r in recorded) == [1, 2]


def test_an_interrupted_campaign_says_how_to_go_on_and_reports_what_finished(tmp_path: Path) -> None:
    out = tmp_path / "i"
    proc = subprocess.Popen(
        [PY, "-m", "crawler", "table3", "--reps", "30", "--workers", "1", "--out", str(out), "--rerun", "off",
         "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        time.sleep(0.05)
        try:
            if (out / "results.sqlite").exists() and len(rows(out)) >= 2:
                break
        except sqlite3.OperationalError:
            continue
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert "--resume" in stderr and str(out) in stderr
    doc = json.loads(stdout)
    assert doc["status"] == "interrupted" and doc["out"] == str(out)
    # the table of what finished at once; its plots too if the report's helper process had loaded
    # matplotlib by then (else, within the second an interrupt has, table.md says how to draw them)
    table = (out / "table.md").read_text()
    assert (out / "table3.png").is_file() or f"`crawler report {out}` draws them" in table
    assert "| case" in table or "| #" in table or "|---" in table
    aborted = [r for r in rows(out) if r["status"] == "aborted"]
    assert all("interrupted ()" not in r["reason"] for r in aborted)


# --------------------------------------------------------------------------------- errors in one line


@pytest.mark.parametrize(
    ("setup", "args", "code", "words"),
    [
        ("file", ["trial", "--spine", "rigid", "--out", "{tmp}/afile"], 2, ["afile", "not a folder"]),
        (None, ["export", "dbc", "-o", "/nonexistent-dir/x.dbc"], 2, ["/nonexistent-dir/x.dbc"]),
        (None, ["export", "dbc", "--node", "999"], 2, ["--node 999", "out of range"]),
        ("blf", ["decode", "can", "{tmp}/garbage.blf"], 2, ["garbage.blf", "cannot read"]),
        ("latin1", ["campaign", "{tmp}/latin1.toml"], 2, ["UTF-8"]),
        ("seed_text", ["campaign", "{tmp}/seed.toml"], 2, ["base_seed"]),
        ("seed_negative", ["campaign", "{tmp}/seed.toml"], 2, ["base_seed", "-1"]),
        ("paper_text", ["campaign", "{tmp}/paper.toml"], 2, ["paper_time_s", "'fast'"]),
        (None, ["table3", "--reps", "100000"], 2, ["--reps 100000", "1000"]),
        (None, ["sweep-phase", "--spine", "rigid", "--phases", "0:360:0.001"], 2, ["--phases", "3600"]),
        (None, ["table3", "--seed", "-4"], 2, ["--seed -4"]),
        (None, ["trial", "--spine", "rigid", "--duty", "2"], 2, ["duty"]),
        (None, ["report", "{tmp}/nothing"], 2, ["nothing"]),
    ],
)
def test_bad_input_is_one_line_and_makes_nothing(
    tmp_path: Path, setup: str | None, args: list[str], code: int, words: list[str]
) -> None:
    files = {
        "file": ("afile", b"x"),
        "blf": ("garbage.blf", os.urandom(2048)),
        "latin1": (
            "latin1.toml",
            'name = "caf\xe9"\n[[case]]\nname = "a"\nspine = "rigid"\n'.encode("latin-1"),
        ),
        "seed_text": ("seed.toml", b'base_seed = "one"\n[[case]]\nname = "a"\nspine = "rigid"\n'),
        "seed_negative": ("seed.toml", b'base_seed = -1\n[[case]]\nname = "a"\nspine = "rigid"\n'),
        "paper_text": ("paper.toml", b'[[case]]\nname = "a"\nspine = "rigid"\npaper_time_s = "fast"\n'),
    }
    if setup is not None:
        name, data = files[setup]
        (tmp_path / name).write_bytes(data)
    argv = [a.replace("{tmp}", str(tmp_path)) for a in args]
    started = time.monotonic()
    result = in_process(*argv, cwd=tmp_path)
    one_line_error(result, code, *words)
    assert time.monotonic() - started < 30  # refused up front, not after running anything
    assert not (tmp_path / "runs").exists()
    as_json = in_process(*argv, "--json", cwd=tmp_path)
    doc = one_json(as_json)
    assert as_json.returncode == code and doc["status"] == "error" and doc["error"]["kind"] == "UsageError"


def test_an_unreachable_dask_scheduler_is_one_line(tmp_path: Path) -> None:
    # Dask's own connect timeout, 1 s instead of the 10 s the command waits by default.
    result = crawler(
        "table3", "--reps", "1", "--dask", "tcp://127.0.0.1:9", "--out", str(tmp_path / "d"),
        env={"DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "1s"},
    )  # fmt: skip
    one_line_error(result, 1, "--dask", "127.0.0.1:9")
    assert not (tmp_path / "d").exists()


def test_no_results_folder_is_named_when_none_was_made(tmp_path: Path) -> None:
    result = crawler("table3", "--reps", "1", "--device", f"serial:{tmp_path}/no-such-port", cwd=tmp_path)
    one_line_error(result, 1)
    assert "results so far" not in result.stderr and not (tmp_path / "runs").exists()


def test_report_reads_a_read_only_folder_and_names_a_damaged_database(tmp_path: Path) -> None:
    folder = tmp_path / "r"
    assert (
        crawler(
            "trial", "--spine", "rigid", "--distance", "200", "--out", str(folder), "--rerun", "off"
        ).returncode
        == 0
    )
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    result = read_only(folder, "report", str(folder), "--json")
    assert result.returncode == 0, result.stderr
    doc = one_json(result)
    assert doc["cases"][0]["n"] == 1 and doc["files"] == []
    assert "not written" in result.stderr
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    # a read-only working directory: the default results folder cannot be made there
    made = read_only(
        tmp_path, "trial", "--spine", "rigid", "--distance", "100", "--rerun", "off", cwd=tmp_path
    )
    one_line_error(made, 2, "cannot make the results folder")
    db = folder / "results.sqlite"
    data = bytearray(db.read_bytes())
    data[len(data) // 2 :] = b"\x00garbage" * (len(data[len(data) // 2 :]) // 8) + b"\x00" * (len(data) % 8)
    db.write_bytes(bytes(data[: len(db.read_bytes())]))
    damaged = crawler("report", str(folder))
    one_line_error(damaged, 2, "results.sqlite")


def test_resume_needs_a_folder_it_may_write(tmp_path: Path) -> None:
    folder = tmp_path / "w"
    args = ["trial", "--spine", "rigid", "--distance", "100", "--out", str(folder), "--rerun", "off"]
    assert crawler(*args).returncode == 0
    result = read_only(folder, *args, "--resume")
    assert result.returncode in (0, 2), result.stderr
    assert "Traceback" not in result.stderr


# --------------------------------------------------------------------------------- one JSON document


def test_trial_json_when_the_device_dies_mid_trial(tmp_path: Path) -> None:
    with emulator(tmp_path, "--serial", "--speed", "20", "--faults", "die=2") as emu:
        result = crawler("trial", "--spine", "rigid", "--device", emu.uri, "--out", str(tmp_path / "d"),
                         "--rerun", "off", "--json")  # fmt: skip
    assert result.returncode == 1, result.stderr
    doc = one_json(result)
    assert doc["status"] == "fault" and doc["out"] == str(tmp_path / "d")
    assert doc["error"]["kind"] and "Link" in doc["error"]["message"]
    assert doc["spec"]["spine"] == "rigid" and "loss" in doc


def test_a_trial_with_telemetry_loss_says_so(tmp_path: Path) -> None:
    with emulator(tmp_path, "--serial", "--speed", "20", "--faults", "drop=0.05,seed=3") as emu:
        doc = one_json(crawler("trial", "--spine", "rigid", "--distance", "400", "--device", emu.uri,
                               "--out", str(tmp_path / "l"), "--rerun", "off", "--json"))  # fmt: skip
        text = crawler("trial", "--spine", "rigid", "--distance", "400", "--device", emu.uri,
                       "--out", str(tmp_path / "t"), "--rerun", "off")  # fmt: skip
    if doc["status"] != "completed":
        pytest.skip(f"the lossy link ended the trial: {doc['reason']}")
    loss = doc["loss"]
    assert not loss["clean"] and sum(loss["telemetry_lost"]) > 0 and 0 < loss["telemetry_lost_pct"] < 50
    assert "LOSS" in text.stdout and "samples lost" in text.stdout
    report = one_json(crawler("report", str(tmp_path / "l"), "--json"))
    assert "telemetry loss" in report["cases"][0]["status"]
    assert "Trials with telemetry loss" in (tmp_path / "l" / "table.md").read_text()


def test_find_phase_names_the_trials_that_timed_out_and_still_gives_its_answer(tmp_path: Path) -> None:
    # a timeout shorter than the slow phases take: some trials time out, the fit goes on without
    # them, and the search's answer stands (it was reported `failed`, exit 1, with its best phase)
    args = ("find-phase", "--spine", "spring", "--stiffness", "7.54", "--timeout", "2.6", "--rerun", "off")
    result = crawler(*args, "--out", str(tmp_path / "f"), "--json", *SHORT)
    assert result.returncode == 0, result.stderr
    doc = one_json(result)
    assert doc["status"] == "ok" and doc["search"] == "found" and doc["best_phase_deg"] is not None
    assert doc["ci_deg"][0] <= doc["best_phase_deg"] <= doc["ci_deg"][1]
    assert doc["failed"] and all(f["status"] == "timeout" for f in doc["failed"])
    assert doc["timed_out"] == len(doc["failed"])
    assert sum(p["time_s"] is None for p in doc["points"]) == doc["timed_out"]
    for f in doc["failed"]:
        assert f["key"] in result.stderr
    assert "timeout" in result.stderr
    # the text says the same: the answer, then what timed out
    text = crawler(*args, "--out", str(tmp_path / "t"), *SHORT)
    assert text.returncode == 0
    assert f"best phase {doc['best_phase_deg']:g}°" in text.stdout
    assert f"{doc['timed_out']} trial(s) timed out (slower than 2.6 s at their phase)" in text.stdout


def test_find_phase_on_its_spread_alone_says_it_cannot_place_the_minimum(tmp_path: Path) -> None:
    # --budget 6 is the spread alone, 60° apart: no two trials within the local fit's ±45° of the
    # fastest, so the answer is the fitted curve's lowest point, and the command says so
    result = crawler("find-phase", "--spine", "rigid", "--budget", "6", "--distance", "20", "--rerun", "off",
                     "--out", str(tmp_path / "f"))  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "no minimum pinned down: too few trials near the fastest" in result.stdout
    assert "a larger --budget places it" in result.stdout
    again = one_json(crawler("find-phase", "--spine", "rigid", "--budget", "6", "--distance", "20",
                             "--rerun", "off", "--out", str(tmp_path / "j"), "--json"))  # fmt: skip
    assert again["search"] == "undecided" and again["status"] == "ok" and again["timed_out"] == 0


def test_a_closed_pipe_ends_quietly(tmp_path: Path) -> None:
    capture = tmp_path / "c.bin"
    capture.write_bytes(os.urandom(1 << 18))  # noise: thousands of bad frames, a long JSON document
    pipe = subprocess.run(
        f'"{PY}" -m crawler decode serial --json "{capture}" | head -c 600',
        shell=True,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert len(pipe.stdout) <= 600
    assert "Traceback" not in pipe.stderr and "BrokenPipe" not in pipe.stderr, pipe.stderr


def test_argument_errors_with_json_are_one_document() -> None:
    result = crawler("trial", "--spine", "wobbly", "--json")
    assert result.returncode == 2
    doc = one_json(result)
    assert doc["status"] == "error" and "wobbly" in doc["error"]["message"]


def test_export_takes_json(tmp_path: Path) -> None:
    doc = one_json(in_process("export", "dbc", "--json"))
    assert doc["status"] == "ok" and "BO_" in doc["text"]
    path = tmp_path / "x.dbc"
    doc = one_json(in_process("export", "dbc", "-o", str(path), "--json"))
    assert doc["path"] == str(path) and path.read_text().count("BO_") > 3


# ----------------------------------------------------------------------------------- readable output


def test_trial_text_is_a_summary_with_units(tmp_path: Path) -> None:
    result = crawler("trial", "--spine", "spring", "--stiffness", "7.54", "--distance", "300", "--out",
                     str(tmp_path / "t"), "--rerun", "off")  # fmt: skip
    assert result.returncode == 0
    assert not list((tmp_path / "t").glob("results.sqlite-*")), "a finished folder is self-contained"
    out = result.stdout
    assert "time_s:" not in out and "{" not in out and "[" not in out
    assert " s" in out and " mm" in out and " A" in out and "°" in out
    for line in out.splitlines():
        for number in [w for w in line.replace(",", " ").split() if w.replace(".", "").isdigit()]:
            assert len(number.split(".")[-1]) <= 3 or "." not in number, line  # sensible precision


def test_the_case_table_fits_an_80_column_terminal() -> None:
    from trials.report import markdown_table

    entry = {
        "name": "linear, very soft", "spine": "spring", "stiffness_n_per_mm": 0.51, "phases_deg": [180.0],
        "n": 3, "mean_time_s": 17.52, "sd_time_s": 0.02, "ci_time_s": [17.4, 17.6], "improvement_pct": -1.83,
        "improvement_ci_pct": [-2.1, -1.5], "paper_time_s": 17.84, "paper_improvement_pct": -1.83,
        "status": "ok",
    }  # fmt: skip
    assert max(len(x) for x in markdown_table([entry]).splitlines()) > 80  # the full table does not
    fitted = markdown_table([entry], width=80)
    assert max(len(x) for x in fitted.splitlines()) <= 80
    assert "17.52" in fitted and "-1.83" in fitted and "linear, very soft" in fitted


def test_help_names_no_missing_document_and_warnings_are_one_line(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[1]
    help_text = crawler("--help").stdout
    for doc in ("DESIGN.md", "README.md", "docs/"):
        if doc in help_text:
            assert (root / doc.rstrip("/")).exists(), doc
    result = crawler("trial", "--spine", "rigid", "--distance", "100", "--out", str(tmp_path / "w"),
                     "--rerun", "live=rerun+http://127.0.0.1:9/proxy")  # fmt: skip
    assert result.returncode == 0, result.stderr
    warning = [x for x in result.stderr.splitlines() if "no rerun viewer" in x]
    assert len(warning) == 1 and "warnings.warn" not in result.stderr and ".py:" not in result.stderr


def test_the_test_suite_leaves_no_home_folder_behind(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    done = subprocess.run(
        [PY, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_hal_uri.py"],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout[-2000:]
    assert not list(tmp_path.glob("crawler-test-home-*"))
