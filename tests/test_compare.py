"""`crawler compare`: the same small campaign on the sim and on the virtual firmware behind a real
pty (another process, as a bench robot would be), compared through the command line."""

from __future__ import annotations

import json
import math
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from crawler.cli import main
from tests.emulator import emulator
from trials.compare import compare_folders
from trials.report import case_table
from trials.store import ResultsStore

CAMPAIGN = """name = "small"
reps = 2
base_seed = 1
[trial]
distance_mm = 300.0
[[case]]
name = "linear, normal"
spine = "spring"
stiffness_n_per_mm = 7.54
[[case]]
name = "rigid"
spine = "rigid"
"""


def crawler(*args: str, timeout_s: float = 300.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "crawler", *args], capture_output=True, text=True, timeout=timeout_s
    )


@pytest.fixture(scope="module")
def folders(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A: the campaign on the sim; B: the same campaign on the virtual firmware over a pty."""
    tmp = tmp_path_factory.mktemp("compare")
    toml = tmp / "small.toml"
    toml.write_text(CAMPAIGN)
    a, b = tmp / "sim", tmp / "bench"
    done = crawler("campaign", str(toml), "--out", str(a), "--rerun", "off", "--workers", "1")
    assert done.returncode == 0, done.stderr
    with emulator(tmp, "--serial", "--speed", "max") as emu:
        done = crawler("campaign", str(toml), "--out", str(b), "--rerun", "off", "--device", emu.uri, "--yes")
    assert done.returncode == 0, done.stderr
    return a, b


def _rows(folder: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    with ResultsStore.open(folder) as store:
        return store.campaign, store.rows()


def test_sim_and_bench_side_by_side_as_one_json_document(folders: tuple[Path, Path], tmp_path: Path) -> None:
    a, b = folders
    plot = tmp_path / "cmp.png"
    done = crawler("compare", str(a), str(b), "--json", "--plot", str(plot))
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)  # one document, nothing else on stdout
    camp_a, rows_a = _rows(a)
    camp_b, rows_b = _rows(b)
    assert camp_a["device"] == "sim" and str(camp_b["device"]).startswith("serial:")
    assert doc["a"]["device"] == "sim" and doc["b"]["device"] == camp_b["device"]
    assert doc["matched"] == 4 and doc["a_only"] == [] and doc["b_only"] == []
    assert [c["name"] for c in doc["cases"]] == ["linear, normal", "rigid"]
    table_a = {e["name"]: e for e in case_table(rows_a, camp_a)}
    table_b = {e["name"]: e for e in case_table(rows_b, camp_b)}
    for case in doc["cases"]:
        name = case["name"]
        assert case["pairs"] == 2
        by_rep_a = {r["repetition"]: r for r in rows_a if r["case_name"] == name}
        by_rep_b = {r["repetition"]: r for r in rows_b if r["case_name"] == name}
        for key in ("time_s", "energy_j"):  # matched by case and repetition: paired differences
            s = case["measures"][key]
            diffs = [by_rep_b[r][key] - by_rep_a[r][key] for r in (0, 1)]
            assert s["a_mean"] == pytest.approx(np.mean([by_rep_a[r][key] for r in (0, 1)]))
            assert s["b_mean"] == pytest.approx(np.mean([by_rep_b[r][key] for r in (0, 1)]))
            assert s["diff"] == pytest.approx(np.mean(diffs))
            lo, hi = s["diff_ci"]
            assert lo <= s["diff"] <= hi
            half = 12.706 * np.std(diffs, ddof=1) / math.sqrt(2)  # t(0.975, 1 dof)
            assert hi - lo == pytest.approx(2 * half, rel=1e-3, abs=1e-12)
        current = case["measures"]["mean_current_a"]
        want = np.mean(
            [(r["mean_current_rear_a"] + r["mean_current_front_a"]) / 2 for r in by_rep_a.values()]
        )
        assert current["a_mean"] == pytest.approx(want)
        phase = case["measures"]["measured_phase_deg"]
        assert abs(phase["diff"]) < 10.0 and abs(phase["a_mean"] - 180.0) < 10.0  # wrapped, not ±360
        imp = case["measures"]["improvement_pct"]
        assert imp["a_mean"] == pytest.approx(table_a[name]["improvement_pct"])
        assert imp["b_mean"] == pytest.approx(table_b[name]["improvement_pct"])
    assert doc["plot"] == str(plot)
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and plot.stat().st_size > 20_000


def test_the_text_fits_a_terminal_and_names_every_measure(
    folders: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    a, b = folders
    assert main(["compare", str(a), str(b), "--plot", "off"]) == 0
    out = capsys.readouterr().out
    for text in (
        "linear, normal",
        "rigid",
        "B − A (95 % CI)",
        "crawl time (s)",
        "improvement over rigid (%)",
    ):
        assert text in out
    for text in ("measured phase (°)", "mean |current|, both servos (A)", "energy (J)"):
        assert text in out
    assert "4 trials matched by case and repetition" in out
    assert max(len(line) for line in out.splitlines() if not line.startswith(("A: ", "B: "))) <= 80


def test_trials_only_one_side_has_are_listed_not_matched(folders: tuple[Path, Path], tmp_path: Path) -> None:
    a, b = folders
    partial = tmp_path / "partial"
    shutil.copytree(b, partial)  # as a campaign stopped before its last trial
    with sqlite3.connect(partial / "results.sqlite") as db:
        db.execute("DELETE FROM trials WHERE case_name = 'rigid' AND repetition = 1")
    db.close()
    doc = compare_folders(a, partial)
    assert doc["matched"] == 3 and doc["a_only"] == ["rigid rep 1"] and doc["b_only"] == []
    rigid = next(c for c in doc["cases"] if c["name"] == "rigid")
    assert rigid["pairs"] == 1 and rigid["measures"]["time_s"]["diff_ci"] == [None, None]
    # improvement over rigid on both sides from the matched trials only: A's rigid rep 1, which B
    # lacks, enters neither A's nor B's figure
    _, rows_a = _rows(a)
    _, rows_p = _rows(partial)

    def time(rows: list[dict[str, Any]], case: str, rep: int) -> float:
        return next(float(r["time_s"]) for r in rows if r["case_name"] == case and r["repetition"] == rep)

    spring = next(c for c in doc["cases"] if c["name"] == "linear, normal")["measures"]["improvement_pct"]
    assert spring["n"] == 2 and spring["n_reference"] == 1 and spring["reference"] == "rigid"
    for side, rows in (("a", rows_a), ("b", rows_p)):
        case_mean = (time(rows, "linear, normal", 0) + time(rows, "linear, normal", 1)) / 2
        want = 100 * (1 - case_mean / time(rows, "rigid", 0))
        assert spring[f"{side}_mean"] == pytest.approx(want, rel=1e-9)
    assert spring["diff"] == pytest.approx(spring["b_mean"] - spring["a_mean"], abs=1e-9)
    assert spring["diff_ci"] == [None, None]  # one reference pair: no spread to measure
