"""Every exit code of every command, through the real command line (DESIGN.md: 0 done, 1 a trial
failed or faulted, 2 bad usage or bad input, 130 interrupted with the servos stopped first).

One table: each command's cheapest path to each code it can give, on the sim or on the virtual
firmware in another process. Each row is the command line's `main` with the row's argv, in this
process, one after another (tests/commands.py `in_process`: the exit code and output `python -m
crawler` gives, without 42 Python start-ups). The interrupts (130) are real processes sent SIGTERM.
With --json, stdout holds exactly one document on every path, and its "status" agrees with the code.
Then a table of bad argument values, each refused (exit 2, one line, no traceback) with a message
naming what is wrong.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from tqdm import tqdm

from crawler.cli import main
from tests.commands import in_process
from tests.emulator import Emulator, emulator

PY = sys.executable
TINY = ["--distance", "20", "--rerun", "off"]  # a sim trial of 20 mm: about a third of a second
TIMEOUT = ["--set", "trial.timeout_s=0.1", "--set", "trial.distance_mm=500", "--rerun", "off"]
# A device that cannot be reached: an argument check that went missing fails fast (exit 1) on it
# instead of running trials.
NOWHERE = ["--device", "serial:/dev/no-such-port"]
STATUS = {0: "ok", 1: "failed", 2: "error", 130: "interrupted"}


def crawler(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([PY, "-m", "crawler", *args], capture_output=True, text=True, timeout=120, cwd=cwd)


def documents(stdout: str) -> list[dict[str, Any]]:
    return [json.loads(line) for line in stdout.splitlines() if line.strip()]


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with a finished one-trial results folder (`done`, with a recording) and a campaign."""
    folder = tmp_path_factory.mktemp("exit-codes")
    made = crawler("trial", "--spine", "rigid", "--distance", "20", "--out", "done", cwd=folder)
    assert made.returncode == 0, made.stderr
    (folder / "tiny.toml").write_text(
        'name = "tiny"\nreps = 1\n[trial]\ndistance_mm = 20\n[[case]]\nname = "a"\nspine = "rigid"\n'
    )
    return folder


@pytest.fixture(scope="module")
def device(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Emulator]:
    """The virtual firmware in its own process, on a pty, at 20× speed."""
    with emulator(tmp_path_factory.mktemp("exit-device"), "--serial", "--speed", "20") as emu:
        yield emu


# (command line, exit code); {dev} is the emulator's URI. Each code a command can give, cheapest path.
CASES: list[tuple[list[str], int]] = [
    (["trial", "--spine", "rigid", *TINY, "--out", "t0"], 0),
    (["trial", "--spine", "rigid", *TIMEOUT, "--out", "t1"], 1),  # timed out: the trial failed
    (["trial", "--spine", "rigid", "--duty", "2"], 2),
    (
        [
            "table3",
            "--reps",
            "1",
            "--set",
            "trial.distance_mm=20",
            "--rerun",
            "off",
            "--workers",
            "1",
            "--out",
            "s0",
        ],
        0,
    ),
    (["table3", "--reps", "1", *TIMEOUT, "--workers", "1", "--out", "s1"], 1),
    (["table3", "--reps", "0"], 2),
    (["campaign", "tiny.toml", "--rerun", "off", "--workers", "1", "--out", "c0"], 0),
    (["campaign", "tiny.toml", *TIMEOUT, "--workers", "1", "--out", "c1"], 1),
    (["campaign", "missing.toml"], 2),
    (["sweep-phase", "--spine", "rigid", "--phases", "0:360:180", *TINY, "--workers", "1", "--out", "w0"], 0),
    (
        [
            "sweep-phase",
            "--spine",
            "rigid",
            "--phases",
            "0:360:180",
            *TIMEOUT,
            "--workers",
            "1",
            "--out",
            "w1",
        ],
        1,
    ),
    (["sweep-phase", "--spine", "rigid", "--phases", "0:360"], 2),
    (["find-phase", "--spine", "rigid", "--budget", "6", *TINY, "--out", "f0"], 0),
    (["find-phase", "--spine", "rigid", "--budget", "6", *TIMEOUT, "--out", "f1"], 1),
    (["find-phase", "--spine", "rigid", "--budget", "5"], 2),
    (["seek-phase", "--spine", "rigid", "--rerun", "off", "--out", "k0"], 0),  # settled
    (["seek-phase", "--spine", "rigid", "--start", "60", "--duration", "5", "--out", "k1"], 1),  # not settled
    (["seek-phase", "--spine", "rigid", "--dither", "0"], 2),
    (["report", "done"], 0),
    (["report", "nothing"], 2),
    (["compare", "done", "done", "--plot", "off"], 0),
    (["compare", "done", "nothing"], 2),
    (["view", "done"], 1),  # no display on this machine: no viewer can open
    (["view", "nothing"], 2),
    (["export", "dbc"], 0),
    (["export", "dbc", "--node", "99"], 2),
    (["decode", "serial", "capture.bin"], 0),
    (["decode", "serial", "nothing.bin"], 2),
    (["drive", "--duration", "0.3"], 0),
    (["drive", "--duration", "0.3", "--set", "limits.current_a=0.0001"], 1),  # over-current fault
    (["drive", "--duration", "0"], 2),
    (["info", "--device", "{dev}"], 0),
    (["info", "--device", "serial:/dev/no-such-port"], 1),  # unreachable
    (["info", "--device", "bogus"], 2),
    (["monitor", "--device", "{dev}", "--duration", "0.3"], 0),
    (["monitor", "--device", "sim"], 2),  # nothing to monitor in process
    (["conformance", "--device", "{dev}", "--only", "handshake"], 0),
    (["conformance", "--device", "serial:/dev/no-such-port", "--only", "handshake"], 1),
    (["conformance", "--device", "{dev}", "--only", "nosuch"], 2),
    (["emulate", "--serial", "--speed", "0"], 2),
    (["nosuch-command"], 2),
    ([], 2),
]

NO_JSON = {"view"}  # opens a viewer: it has no --json
JSON_LINES = {"monitor"}  # --json prints a line per reading, not one document


def _check_case(work: Path, uri: str, argv: list[str], code: int) -> str | None:
    """Run one row of CASES; what is wrong with its outcome, or None."""
    args = [a.replace("{dev}", uri) for a in argv]
    cmd = args[0] if args else ""
    as_json = cmd not in NO_JSON
    result = in_process(*args, *(["--json"] if as_json else []), cwd=work)
    where = f"crawler {' '.join(argv)}"
    if result.returncode != code:
        return f"{where}: exit {result.returncode}, not {code}: {result.stderr[-600:]}"
    if "Traceback" in result.stderr:
        return f"{where}: a traceback: {result.stderr[-600:]}"
    if cmd not in JSON_LINES or code != 0:
        docs = documents(result.stdout)
        if len(docs) != (1 if as_json else 0):
            return f"{where}: {len(docs)} JSON documents on stdout: {result.stdout[:300]}"
        doc = docs[0] if docs else {}
        if cmd == "trial":  # the trial's own status (DESIGN.md's trial shape)
            want = "completed" if code == 0 else "timeout" if code == 1 else "error"
            if doc["status"] != want:
                return f"{where}: status {doc['status']!r}, not {want!r}"
        elif cmd == "find-phase" and code == 1 and not (doc["best_phase_deg"] is None and doc["failed"]):
            return f"{where}: no trial finished, yet {doc}"
        elif cmd == "conformance" and code == 0 and doc.get("passed") is not True:
            return f"{where}: exit 0 but not passed: {doc}"
        elif "status" in doc and cmd != "conformance" and doc["status"] != STATUS[code]:
            return f"{where}: status {doc['status']!r} with exit {code}"
    if code == 1 and as_json and not [ln for ln in result.stderr.splitlines() if ln.startswith("crawler")]:
        # with --json the document is for scripts; a person reading the terminal still hears why
        return f"{where}: exit 1 with --json, and no line on stderr saying what failed"
    if code == 2 and not result.stderr.strip().splitlines()[-1].startswith("crawler"):
        return f"{where}: the last line of stderr does not say what is wrong: {result.stderr[-300:]}"
    return None


def test_each_command_exits_with_its_documented_code(work: Path, device: Emulator) -> None:
    """The whole table, one row after another in this process (the device's rows on its one
    device). Three processes at a time took 40–90 s here, most of it Python starting up."""
    (work / "capture.bin").write_bytes(bytes.fromhex("02 08 03 a6 94 00"))  # one Heartbeat frame
    outcomes = [_check_case(work, device.uri, *case) for case in CASES]
    wrong = [o for o in outcomes if o is not None]
    assert not wrong, "\n".join(wrong)
    assert {code for _, code in CASES} == {0, 1, 2}  # 130: the test below


# Commands that run until stopped, and those that can be caught mid-run: SIGTERM → 130.
INTERRUPTIBLE: list[tuple[list[str], str]] = [
    (
        [
            "trial",
            "--spine",
            "rigid",
            "--distance",
            "100000",
            "--timeout",
            "3600",
            "--rerun",
            "off",
            "--out",
            "i-trial",
            "--json",
        ],
        "i-trial/results.sqlite",
    ),
    (["drive", "--device", "{dev}", "--yes", "--duration", "600", "--json"], ""),  # the sim: done in 3 s
    (["monitor", "--device", "{dev}", "--duration", "600"], ""),
    (["emulate", "--serial"], ""),
]


@pytest.mark.parametrize(("argv", "ready"), INTERRUPTIBLE, ids=lambda x: x[0] if isinstance(x, list) else "")
def test_an_interrupted_command_exits_130(work: Path, device: Emulator, argv: list[str], ready: str) -> None:
    args = [a.replace("{dev}", device.uri) for a in argv]
    starts = len([e for e in device.events() if e["event"] == "start"])
    proc = subprocess.Popen(
        [PY, "-m", "crawler", *args],
        cwd=work,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        deadline = time.monotonic() + 60
        if args[0] in ("emulate", "monitor"):
            assert proc.stdout is not None
            assert proc.stdout.readline().strip(), "no first line"
        elif ready:
            while not (work / ready).exists() and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.5)
        else:  # drive prints nothing until it ends: the device says when its sliders started
            while time.monotonic() < deadline:
                if len([e for e in device.events() if e["event"] == "start"]) > starts:
                    break
                time.sleep(0.05)
            time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr, stderr
    if "--json" in args:
        docs = documents(stdout)
        assert len(docs) == 1 and docs[0]["status"] in ("interrupted", "aborted"), stdout


# Bad values: exit 2, and the last line of stderr names the option (or field) and what is wrong.
BAD: list[tuple[list[str], list[str]]] = [
    (["trial", "--spine", "rigid", "--stiffness", "5", *NOWHERE], ["stiffness", "rigid"]),
    (["trial", "--spine", "spring", *NOWHERE], ["stiffness", "0.1 to 1000 N/mm"]),
    (["trial", "--spine", "rigid", "--frequency", "30", *NOWHERE], ["frequency_hz", "30", "0.05..20 Hz"]),
    (["trial", "--spine", "rigid", "--amplitude", "50"], ["amplitude 50 mm", "travel limit of 15 mm"]),
    (
        ["trial", "--spine", "rigid", "--frequency", "10", "--amplitude", "10"],
        ["peak slider speed", "400 mm/s"],
    ),
    (["trial", "--spine", "rigid", "--distance", "0", *NOWHERE], ["distance_mm", "1..1e+06 mm"]),
    (["trial", "--spine", "rigid", "--timeout", "nan", *NOWHERE], ["timeout_s", "nan"]),
    (["trial", "--spine", "rigid", "--seed", "-1", *NOWHERE], ["--seed -1", "0 to"]),
    (["trial", "--spine", "rigid", "--rerun", "maybe", *NOWHERE], ["--rerun 'maybe'", "off, save or live"]),
    (["trial", "--spine", "rigid", "--resume", *NOWHERE], ["--resume", "--out"]),
    (["trial", "--spine", "rigid", "--set", "sim.nosuch=1", *NOWHERE], ["nosuch", "sim parameter"]),
    (["trial", "--spine", "rigid", "--set", "nodot=1", *NOWHERE], ["--set 'nodot=1'", "SECTION.KEY=VALUE"]),
    (
        ["trial", "--spine", "rigid", "--set", "limits.current_a=x", *NOWHERE],
        ["limits.current_a=x", "positive number"],
    ),
    (["trial", "--spine", "rigid", "--set", "limits.torque=1", *NOWHERE], ["limits.torque", "unknown limit"]),
    (["trial", "--spine", "rigid", "--device", "bogus"], ["'bogus'", "sim"]),
    (["table3", "--reps", "0", *NOWHERE], ["--reps 0", "1 to 1000"]),
    (["table3", "--workers", "0", *NOWHERE], ["--workers 0", "at least 1"]),
    (["table3", "--seed", "-4", *NOWHERE], ["--seed -4"]),
    (["table3", "--retry-failed", *NOWHERE], ["--retry-failed", "--resume"]),
    (
        ["sweep-phase", "--spine", "rigid", "--phases", "10:5:1", *NOWHERE],
        ["--phases '10:5:1'", "START < STOP"],
    ),
    (["find-phase", "--spine", "rigid", "--budget", "1001", *NOWHERE], ["--budget 1001", "at most 1000"]),
    (["find-phase", "--spine", "rigid", "--workers", "0", *NOWHERE], ["--workers 0", "at least 1"]),
    (["drive", "--duration", "nan", *NOWHERE], ["--duration nan", "finite"]),
    (["drive", "--duty", "0", *NOWHERE], ["--duty 0", "between 0 and 1"]),
    (["drive", "--amplitude", "40"], ["amplitude 40 mm", "travel limit"]),
    (["emulate", "--serial", "--speed", "fast"], ["--speed 'fast'", "positive number or 'max'"]),
    (["emulate", "--tcp", "127.0.0.1:99999"], ["--tcp 127.0.0.1:99999", "0–65535"]),
    (["emulate", "--serial", "--faults", "drop=2"], ["drop", "between 0 and 1"]),
    (["emulate", "--serial", "--maxima", "1,2"], ["--maxima '1,2'", "TRAVEL_MM,CURRENT_A,SPEED_MM_S"]),
    (["emulate", "--serial", "--maxima", "1,2,-3"], ["--maxima '1,2,-3'", "positive"]),
    (["emulate", "--serial", "--events", "/nonexistent/e.jsonl"], ["--events /nonexistent/e.jsonl"]),
    (["emulate", "--serial", "--maxima", "1e9,1e9,1e9"], ["--maxima '1e9,1e9,1e9'", "at most 15,10,1000"]),
    (["emulate", "--serial", "--finish-line", "-5"], ["--finish-line -5", "> 0"]),
    (["emulate", "--serial", "--finish-line", "nan"], ["--finish-line nan", "> 0"]),
    (["emulate", "--serial", "--faults", "die=-1"], ["die", "-1 is not a time"]),
    (["emulate", "--serial", "--faults", "delay=-1"], ["delay", "-1 is not a time"]),
    (["emulate", "--serial", "--faults", "overcurrent=nan"], ["overcurrent", "nan is not a time"]),
    (["emulate", "--dynamixel", "?ids="], ["ids= has no value"]),
    (["emulate", "--dynamixel", "?zero=-1"], ["zero='-1'", "0..4095"]),
    (["emulate", "--odrive", "serve:127.0.0.1:0?watchdog_s=-1"], ["watchdog_s=-1", "0 or more"]),
    (["emulate", "--odrive", "serve:127.0.0.1:0?encoder_ms=0"], ["encoder_ms=0", "more than 0"]),
    (["trial", "--spine", "rigid", "--amplitude", "0", *NOWHERE], ["amplitude_mm = 0.0", "0.1..100 mm"]),
    (["trial", "--spine", "rigid", "--out", "", *NOWHERE], ["--out ''", "empty folder name"]),
    (["drive", "--frequency", "0", *NOWHERE], ["--frequency 0", "above 0 Hz"]),
    (["drive", "--duration", "1e9", *NOWHERE], ["--duration 1e+09", "at most 3600"]),
    (["info", "--device", "dynamixel:/dev/x?ids="], ["ids= has no value"]),
    (["conformance", "--device", "serial:/dev/x", "--soak", "0.1"], ["--soak 0.1", "0.5 to 600"]),
    (
        ["conformance", "--device", "serial:/dev/x", "--host-allowance", "-1"],
        ["--host-allowance -1", "0 to 100"],
    ),
    (["export", "nosuch"], ["nosuch", "invalid choice"]),
    (["decode", "can", "nothing.log"], ["nothing.log", "no such file"]),
]


@pytest.mark.parametrize(("argv", "words"), BAD, ids=lambda x: " ".join(x) if isinstance(x, list) else "")
def test_a_bad_value_is_refused_naming_what_is_wrong(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    argv: list[str],
    words: list[str],
) -> None:
    # In this process (refused before anything runs, so nothing needs a process of its own).
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(tqdm, "monitor_interval", 0)  # no tqdm monitor thread left behind
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    for w in words:
        assert w in last, f"{w!r} not in {last!r}"
    assert not (tmp_path / "runs").exists()  # nothing was made
