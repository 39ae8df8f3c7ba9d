"""Reports from real results folders: the case summary, table.md and the PNG plots, for a small Table-3-like
campaign and for a phase sweep, all from real sim trials."""

from __future__ import annotations

import json
import math
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pytest

from crawler.wiring import open_robot
from trials.phase_fit import fit_response
from trials.report import _arc_spans, case_table, phase_fits, phase_table, write_report
from trials.spec import TrialSpec
from trials.stats import case_stats, improvement
from trials.store import ResultsStore, ResultsStoreError
from trials.trial import run_trial

COURSE_MM = 300.0
REPS = 2
PAPER: list[
    tuple[str, Literal["rigid", "spring"], float | None, float, float]
] = [  # Table 3: name, spine, K (N/mm), time (s), improvement (%)
    ("case 1", "spring", 7.54, 16.11, 8.05),
    ("case 2", "spring", 16.42, 16.46, 6.05),
    ("case 3", "spring", 3.60, 17.31, 1.20),
    ("case 4", "rigid", None, 17.52, 0.00),
    ("case 5", "spring", 0.51, 17.84, -1.83),
]
ENTRY_KEYS = {
    "name",
    "spine",
    "stiffness_n_per_mm",
    "times_s",
    "mean_time_s",
    "sd_time_s",
    "ci_time_s",
    "improvement_pct",
    "improvement_ci_pct",
    "paper_time_s",
    "paper_improvement_pct",
    "status",
}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def table3_campaign(**extra: Any) -> dict[str, Any]:
    return {
        "name": "Table 3 (short course)",
        "kind": "table3",
        "device": "sim",
        "reps": REPS,
        "trial_defaults": {"distance_mm": COURSE_MM},
        "cases": [
            {"name": n, "spine": s, "stiffness_n_per_mm": k, "paper_time_s": t, "paper_improvement_pct": p}
            for n, s, k, t, p in PAPER
        ],
        **extra,
    }


def run_into(store: ResultsStore, key: str, case: str, spec: TrialSpec) -> None:
    with open_robot("sim") as robot:
        t0 = time.monotonic()
        result = run_trial(robot, spec)
    store.record(key, case, result, started_at=datetime.now(UTC), wall_s=time.monotonic() - t0, rrd=None)


@pytest.fixture(scope="module")
def table3(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """5 cases × 2 repetitions of real sim trials over a short course."""
    folder = tmp_path_factory.mktemp("report") / "table3"
    with ResultsStore.create(folder, table3_campaign()) as store:
        for name, spine, k, *_ in PAPER:
            for rep in range(REPS):
                spec = TrialSpec(
                    spine=spine, stiffness_n_per_mm=k, distance_mm=COURSE_MM, repetition=rep, seed=rep + 1
                )
                run_into(store, f"{name}/{rep}", name, spec)
    return folder


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A phase sweep of the normal spring, 0° to 315° in 45° steps, one trial each."""
    folder = tmp_path_factory.mktemp("report") / "sweep"
    case = "spring 7.54 N/mm"
    campaign = {
        "name": "phase sweep",
        "kind": "sweep-phase",
        "device": "sim",
        "reps": 1,
        "trial_defaults": {"distance_mm": COURSE_MM},
        "cases": [
            {
                "name": case,
                "spine": "spring",
                "stiffness_n_per_mm": 7.54,
                "paper_time_s": None,
                "paper_improvement_pct": None,
            }
        ],
    }
    with ResultsStore.create(folder, campaign) as store:
        for phase in np.arange(0.0, 360.0, 45.0):
            spec = TrialSpec(
                spine="spring", stiffness_n_per_mm=7.54, phase_deg=float(phase), distance_mm=COURSE_MM
            )
            run_into(store, f"{phase:g}", case, spec)
    return folder


def rows_of(folder: Path) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    with ResultsStore.open(folder) as store:
        return store.rows(), store.campaign


def test_case_table_is_the_table3_json(table3: Path) -> None:
    rows, campaign = rows_of(table3)
    entries = case_table(rows, campaign)
    assert [e["name"] for e in entries] == [p[0] for p in PAPER]
    json.dumps(entries, allow_nan=False)  # the table3 command prints these as they are
    times = {e["name"]: e["times_s"] for e in entries}
    rigid = case_stats(times["case 4"])
    for e, (name, spine, k, paper_t, paper_i) in zip(entries, PAPER, strict=True):
        assert set(e) >= ENTRY_KEYS
        assert (e["spine"], e["stiffness_n_per_mm"]) == (spine, k)
        assert (e["paper_time_s"], e["paper_improvement_pct"]) == (paper_t, paper_i)
        assert e["status"] == "ok" and len(e["times_s"]) == REPS
        expected_times = [r["time_s"] for r in rows if r["case_name"] == name]
        assert e["times_s"] == expected_times
        st = case_stats(e["times_s"])
        assert e["mean_time_s"] == pytest.approx(st.mean_s) == pytest.approx(np.mean(expected_times))
        assert e["sd_time_s"] == pytest.approx(st.sd_s)
        lo, hi = e["ci_time_s"]
        assert lo < e["mean_time_s"] < hi
        imp = improvement(st, rigid)
        assert e["improvement_pct"] == pytest.approx(imp.pct)
        if spine == "rigid":  # the reference against itself: exactly zero, no spread
            assert e["improvement_ci_pct"] == [0.0, 0.0]
        else:
            assert e["improvement_ci_pct"] == pytest.approx(list(imp.ci_pct))
        assert e["phases_deg"] == [180.0]
    rigid_entry = entries[3]
    assert rigid_entry["stiffness_n_per_mm"] is None and rigid_entry["improvement_pct"] == 0.0
    # the sim's short course already shows the paper's shape: the normal spring beats rigid
    assert entries[0]["mean_time_s"] < rigid_entry["mean_time_s"]


def test_case_table_says_what_did_not_complete(tmp_path: Path) -> None:
    campaign = table3_campaign(cases=table3_campaign()["cases"][:2] + table3_campaign()["cases"][3:4])
    with ResultsStore.create(tmp_path / "partial", campaign) as store:
        spec = TrialSpec(spine="spring", stiffness_n_per_mm=7.54, distance_mm=COURSE_MM)
        run_into(store, "case 1/0", "case 1", spec)
        run_into(store, "case 1/1", "case 1", spec.replace(timeout_s=0.5, repetition=1, seed=2))
        run_into(store, "case 4/0", "case 4", TrialSpec(spine="rigid", distance_mm=COURSE_MM))
        run_into(store, "extra/0", "extra", TrialSpec(spine="rigid", distance_mm=COURSE_MM, phase_deg=90.0))
        rows = store.rows()
    entries = {e["name"]: e for e in case_table(rows, campaign)}
    assert list(entries) == ["case 1", "case 2", "case 4", "extra"]  # campaign order, then the rest
    assert (
        entries["case 1"]["status"] == "1/2 completed, 1 timeout" and len(entries["case 1"]["times_s"]) == 1
    )
    assert entries["case 1"]["sd_time_s"] is None and entries["case 1"]["ci_time_s"] == [None, None]
    assert entries["case 1"]["improvement_pct"] is not None  # a mean, but no interval from one trial
    assert entries["case 1"]["improvement_ci_pct"] == [None, None]
    assert entries["case 2"]["status"] == "0/2 completed" and entries["case 2"]["mean_time_s"] is None
    assert entries["extra"]["spine"] == "rigid" and entries["extra"]["paper_time_s"] is None
    json.dumps(list(entries.values()), allow_nan=False)


def assert_png(path: Path, min_px: tuple[int, int] = (600, 400)) -> None:
    import matplotlib.image

    assert path.read_bytes()[:8] == PNG_MAGIC
    img = matplotlib.image.imread(path)
    assert img.shape[1] >= min_px[0] and img.shape[0] >= min_px[1]
    assert float(np.std(img[..., :3])) > 0.05  # something was drawn


def test_report_for_a_table3_campaign(table3: Path) -> None:
    written = write_report(table3)
    names = sorted(p.name for p in written)
    assert names == ["results.csv", "table.md", "table3.png"]  # one phase only: no phase response
    assert all(p.parent == table3 and p.stat().st_size > 0 for p in written)
    assert_png(table3 / "table3.png")
    md = (table3 / "table.md").read_text()
    rows, campaign = rows_of(table3)
    for e in case_table(rows, campaign):
        line = next(x for x in md.splitlines() if x.startswith(f"| {e['name']} |"))
        assert f"{e['mean_time_s']:.2f} ± {e['sd_time_s']:.2f}" in line
        assert f"{e['paper_time_s']:.2f}" in line and f"{e['improvement_pct']:.2f}" in line
        assert line.endswith("| ok |")
    assert "table3.png" in md
    assert write_report(table3) == written  # redrawn from the folder alone, as often as asked


def test_report_for_a_phase_sweep(sweep: Path) -> None:
    written = write_report(sweep)
    assert sorted(p.name for p in written) == ["phase_response.png", "results.csv", "table.md"]
    assert_png(sweep / "phase_response.png")
    rows, _ = rows_of(sweep)
    points = phase_table(rows)
    assert [p["phase_deg"] for p in points] == list(np.arange(0.0, 360.0, 45.0))
    assert all(len(p["times_s"]) == 1 and p["mean_time_s"] == p["times_s"][0] for p in points)
    (name, fit), *others = phase_fits(rows).items()
    assert not others and name == "spring 7.54 N/mm"
    direct = fit_response([p["phase_deg"] for p in points], [p["mean_time_s"] for p in points], seed=0)
    assert fit.best_phase_deg == direct.best_phase_deg
    lo, hi = fit.ci_deg
    assert lo <= fit.best_phase_deg <= hi
    md = (sweep / "table.md").read_text()
    assert f"Best phase {fit.best_phase_deg:.0f}°" in md and "phase_response.png" in md
    assert "0–315 (8 phases)" in md


def test_report_reads_a_campaign_while_it_runs(tmp_path: Path) -> None:
    folder = tmp_path / "running"
    with ResultsStore.create(folder, table3_campaign()) as writer:
        run_into(writer, "case 4/0", "case 4", TrialSpec(spine="rigid", distance_mm=COURSE_MM))
        write_report(folder)  # a second connection, the writer still open
        assert "| case 4 |" in (folder / "table.md").read_text()
        run_into(
            writer,
            "case 1/0",
            "case 1",
            TrialSpec(spine="spring", stiffness_n_per_mm=7.54, distance_mm=COURSE_MM),
        )
        write_report(folder)
        md = (folder / "table.md").read_text()
    line = next(x for x in md.splitlines() if x.startswith("| case 1 |"))
    assert line.endswith("| 1/2 completed |")
    assert not math.isnan(float(line.split("|")[6].split("±")[0]))


def test_report_refuses_a_folder_that_is_not_results(tmp_path: Path) -> None:
    with pytest.raises(ResultsStoreError, match="not a results folder"):
        write_report(tmp_path)


def test_an_interval_on_the_circle_is_drawn_within_0_to_360() -> None:
    assert _arc_spans(170.0, 190.0) == [(170.0, 190.0)]
    assert _arc_spans(-10.0, 20.0) == [(350.0, 360.0), (0.0, 20.0)]
    assert _arc_spans(340.0, 370.0) == [(340.0, 360.0), (0.0, 10.0)]
    assert _arc_spans(-200.0, 200.0) == [(0.0, 360.0)]
