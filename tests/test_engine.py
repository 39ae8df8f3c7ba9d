"""The one campaign engine: the phase search as an adaptive source (same trials as the sequential
search, resumable after kill -9, parallel), worker processes that die with their parent, an
interrupt that lands just after a trial was committed, and the package layering it rests on."""

from __future__ import annotations

import ast
import math
import os
import signal
import sqlite3
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest

from crawler.wiring import open_robot
from tests.commands import crawler, run_json
from trials.phase import PhaseSearch
from trials.spec import TrialSpec
from trials.store import ResultsStore
from trials.trial import run_trial

ROOT = Path(__file__).resolve().parents[1]
SHORT = ["--set", "trial.distance_mm=400"]


def rows(folder: Path) -> list[dict[str, Any]]:
    con = sqlite3.connect(folder / "results.sqlite")
    con.row_factory = sqlite3.Row
    try:
        return [dict(r) for r in con.execute("SELECT * FROM trials ORDER BY id")]
    finally:
        con.close()


def test_find_phase_runs_the_trials_the_sequential_search_chooses(tmp_path: Path) -> None:
    """The engine-driven search against the search stepped by hand, trial by trial, on a sim robot."""
    doc = run_json(
        "find-phase", "--spine", "spring", "--stiffness", "7.54", "--budget", "9", "--seed", "2",
        "--out", str(tmp_path / "f"), "--rerun", "off", *SHORT,
    )  # fmt: skip
    base = TrialSpec(spine="spring", stiffness_n_per_mm=7.54, distance_mm=400.0, seed=2)

    def measure(phase: float, i: int) -> float:
        with open_robot("sim") as robot:
            r = run_trial(robot, base.replace(phase_deg=phase, repetition=i, seed=base.seed + i))
        return r.time_s if r.status == "completed" else math.nan

    fit, points = PhaseSearch(budget=9, seed=2).run(measure)
    assert [(p["phase_deg"], p["time_s"]) for p in doc["points"]] == points
    assert doc["best_phase_deg"] == fit.best_phase_deg and doc["ci_deg"] == list(fit.ci_deg)
    keys = [r["key"] for r in rows(tmp_path / "f")]
    assert keys == [f"trial{i:02d}@{p:g}" for i, (p, _) in enumerate(points)]


def test_find_phase_resume_after_kill_9_repeats_no_finished_trial(tmp_path: Path) -> None:
    out = tmp_path / "k"
    args = ["find-phase", "--spine", "spring", "--stiffness", "7.54", "--budget", "16", "--seed", "4", *SHORT]
    proc = subprocess.Popen(
        [sys.executable, "-m", "crawler", *args, "--out", str(out), "--rerun", "save"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 120
    before: list[dict[str, Any]] = []
    while time.monotonic() < deadline:
        time.sleep(0.02)
        try:
            before = rows(out) if (out / "results.sqlite").exists() else []
        except sqlite3.OperationalError:
            continue
        if len(before) >= 7:  # past the spread: the adaptive part has begun
            break
    proc.kill()  # SIGKILL: no cleanup at all
    proc.wait()
    before = rows(out)
    assert 7 <= len(before) < 16, "the search must be killed mid-way"
    resumed = run_json(*args, "--out", str(out), "--resume", "--rerun", "save")
    after = rows(out)
    assert len(after) == 16 and len({r["key"] for r in after}) == 16
    kept = {r["key"]: r for r in after}
    for r in before:
        assert kept[r["key"]]["started_at"] == r["started_at"]  # not run again
        assert kept[r["key"]]["time_s"] == r["time_s"]
    whole = run_json(*args, "--out", str(tmp_path / "whole"), "--rerun", "off")
    assert resumed["points"] == whole["points"] and resumed["best_phase_deg"] == whole["best_phase_deg"]


def test_find_phase_on_two_workers_proposes_pairs_and_repeats_itself(tmp_path: Path) -> None:
    args = ["find-phase", "--spine", "rigid", "--budget", "10", "--workers", "2", "--rerun", "off", *SHORT]
    one = run_json(*args, "--out", str(tmp_path / "a"))
    two = run_json(*args, "--out", str(tmp_path / "b"))
    assert one["trials"] == 10 and one["points"] == two["points"]
    assert one["best_phase_deg"] == two["best_phase_deg"]
    # resuming a two-worker search with one worker would be another search: refused
    refused = crawler(
        "find-phase", "--spine", "rigid", "--budget", "10", "--rerun", "off", *SHORT,
        "--out", str(tmp_path / "a"), "--resume",
    )  # fmt: skip
    assert refused.returncode == 2 and "same campaign" in refused.stderr


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads the process table from /proc")
def test_worker_processes_die_with_their_parent_after_kill_9(tmp_path: Path) -> None:
    out = tmp_path / "w"
    proc = subprocess.Popen(
        [sys.executable, "-m", "crawler", "table3", "--reps", "50", "--workers", "2", "--out", str(out),
         "--rerun", "off"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )  # fmt: skip
    workers: list[int] = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # well into the campaign: workers busy, trials committed
        time.sleep(0.1)
        workers = _children(proc.pid)
        try:
            if len(workers) >= 2 and (out / "results.sqlite").exists() and len(rows(out)) >= 6:
                break
        except sqlite3.OperationalError:
            continue
    assert len(workers) >= 2, "the pool's workers must have started"
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.1)
    left = [w for w in workers if _alive(w)]
    for w in left:
        os.kill(w, signal.SIGKILL)
    assert not left, "worker processes outlived their parent"


def test_an_interrupt_just_after_the_commit_reaches_the_caller_as_an_interrupt(tmp_path: Path) -> None:
    """Ctrl-C landing after COMMIT returned, still inside record(): the trial is kept, and the
    caller sees KeyboardInterrupt, not sqlite's "cannot rollback - no transaction is active"."""
    spec = TrialSpec(spine="rigid", distance_mm=100.0)
    with open_robot("sim") as robot:
        result = run_trial(robot, spec)
    campaign = {"name": "x", "kind": "trial", "device": "sim", "reps": 1, "cases": []}
    store = ResultsStore.create(tmp_path / "s", campaign)
    armed = {"commit": False}
    conn = store._conn
    assert conn is not None
    conn.set_trace_callback(lambda sql: armed.update(commit=sql == "COMMIT"))

    def profile(frame: Any, event: str, arg: Any) -> None:
        if event == "c_return" and getattr(arg, "__name__", "") == "execute" and armed["commit"]:
            armed["commit"] = False
            raise KeyboardInterrupt("after the commit")

    sys.setprofile(profile)
    try:
        with pytest.raises(KeyboardInterrupt):
            store.record("a", "rigid", result, started_at=datetime.now(UTC), wall_s=0.1, rrd=None)
    finally:
        sys.setprofile(None)
        conn.set_trace_callback(None)
    assert [r["key"] for r in store.rows()] == ["a"]
    store.close()


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return names


def test_no_import_circle_in_crawler_and_no_trial_running_outside_trials() -> None:
    """Every import (top level or inside a function) between crawler's modules forms no cycle; and
    only trials/ calls run_trial or commits trials to a store."""
    modules = {p.stem: p for p in (ROOT / "crawler").glob("*.py")}
    graph = {
        name: {m.split(".")[1] for m in _imports(path) if m.startswith("crawler.") and m.count(".") == 1}
        for name, path in modules.items()
    }
    state: dict[str, int] = {}

    def visit(node: str, trail: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            assert state.get(nxt) != 1, f"import circle: {' -> '.join([*trail, node, nxt])}"
            if nxt not in state:
                visit(nxt, [*trail, node])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [])
    for path in (ROOT / "crawler").glob("*.py"):
        text = path.read_text(encoding="utf-8")
        for call in ("run_trial(", ".record(", "robot.recover(", "TrialAborted"):
            assert call not in text, f"{path.name} runs trials itself ({call})"
