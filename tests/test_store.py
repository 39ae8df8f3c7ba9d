"""The results store on real SQLite files with real sim trials: round trip, kill -9, resume, CSV, docs."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import re
import signal
import sqlite3
import subprocess
import sys
import textwrap
from datetime import UTC, datetime
from importlib.metadata import version
from pathlib import Path
from typing import Any

import pytest

from crawler.wiring import open_robot
from trials.spec import TrialSpec
from trials.store import (
    CSV_COLUMNS,
    RESULTS_SCHEMA_VERSION,
    TRIAL_COLUMNS,
    ResultsStore,
    ResultsStoreError,
)
from trials.trial import TrialResult, run_trial

DOC = Path(__file__).resolve().parents[1] / "docs" / "results.md"
COURSE_MM = 300.0  # short courses: a sim trial in a few hundredths of a second
STARTED = datetime(2026, 3, 1, 12, 0, 0, tzinfo=UTC)


def campaign(**extra: Any) -> dict[str, Any]:
    return {
        "name": "store test",
        "kind": "campaign",
        "device": "sim",
        "reps": 2,
        "trial_defaults": {"distance_mm": COURSE_MM},
        "cases": [
            {
                "name": "spring 7.54",
                "spine": "spring",
                "stiffness_n_per_mm": 7.54,
                "paper_time_s": 16.11,
                "paper_improvement_pct": 8.05,
            },
            {
                "name": "rigid",
                "spine": "rigid",
                "stiffness_n_per_mm": None,
                "paper_time_s": 17.52,
                "paper_improvement_pct": 0.0,
            },
        ],
        **extra,
    }


@pytest.fixture(scope="module")
def results() -> dict[str, TrialResult]:
    """Real sim trials: two spring repetitions, one rigid, and one that times out."""
    specs = {
        "spring/0": TrialSpec(spine="spring", stiffness_n_per_mm=7.54, distance_mm=COURSE_MM, seed=1),
        "spring/1": TrialSpec(
            spine="spring", stiffness_n_per_mm=7.54, distance_mm=COURSE_MM, repetition=1, seed=2
        ),
        "rigid/0": TrialSpec(spine="rigid", distance_mm=COURSE_MM, seed=1),
        "rigid/timeout": TrialSpec(spine="rigid", distance_mm=COURSE_MM, timeout_s=0.5, repetition=1, seed=2),
    }
    with open_robot("sim") as robot:
        return {key: run_trial(robot, spec) for key, spec in specs.items()}


def record(store: ResultsStore, key: str, result: TrialResult, rrd: str | None = None) -> None:
    case = "rigid" if result.spec.spine == "rigid" else "spring 7.54"
    store.record(key, case, result, started_at=STARTED, wall_s=0.05, rrd=rrd)


def test_record_and_read_back(tmp_path: Path, results: dict[str, TrialResult]) -> None:
    folder = tmp_path / "run"
    with ResultsStore.create(folder, campaign()) as store:
        for key, res in results.items():
            record(store, key, res)
        assert store.done_keys() == set(results)
    assert sorted(p.name for p in folder.iterdir()) == ["campaign.json", "results.sqlite"]  # WAL folded in
    assert json.loads((folder / "campaign.json").read_text()) == campaign()

    with ResultsStore.open(folder) as store:
        assert store.campaign == campaign()
        assert store.meta["schema_version"] == str(RESULTS_SCHEMA_VERSION)
        rows = store.rows()
    assert [r["key"] for r in rows] == list(results)  # oldest first
    for row, res in zip(rows, results.values(), strict=True):
        spec = res.spec
        assert set(row) == set(TRIAL_COLUMNS)
        assert (row["status"], row["reason"], row["attempt"]) == (res.status, res.reason, 1)
        assert (row["spine"], row["stiffness_n_per_mm"], row["phase_deg"]) == (
            spec.spine,
            spec.stiffness_n_per_mm,
            spec.phase_deg,
        )
        assert (row["repetition"], row["seed"], row["course_mm"]) == (spec.repetition, spec.seed, COURSE_MM)
        assert row["distance_mm"] == pytest.approx(res.distance_mm)
        assert row["mean_current_rear_a"] == res.mean_current_a[0]
        assert row["mean_current_front_a"] == res.mean_current_a[1]
        assert row["rms_current_front_a"] == res.rms_current_a[1]
        assert (row["slip_rear_mm"], row["slip_front_mm"]) == tuple(res.slip_mm)
        assert row["energy_j"] == res.energy_j
        assert row["measured_phase_deg"] == pytest.approx(res.measured_phase_deg)
        # provenance
        assert json.loads(row["spec_json"]) == spec.as_dict()
        assert TrialSpec.from_dict(json.loads(row["spec_json"])) == spec
        assert json.loads(row["device_json"]) == res.device
        assert json.loads(row["loss_json"]) == res.loss
        assert row["software_version"] == version("crawler")
        assert (row["device_uri"], row["device_virtual"], row["schema_hash"]) == (
            "sim",
            1,
            res.device["schema_hash"],
        )
        assert row["protocol_version"] == res.device["protocol_version"]
        assert datetime.fromisoformat(row["started_at"]) == STARTED
        assert datetime.fromisoformat(row["recorded_at"]).tzinfo is not None
        assert row["wall_s"] == 0.05
    completed = [r for r in rows if r["status"] == "completed"]
    assert len(completed) == 3
    for row in completed:
        res = results[row["key"]]
        assert row["time_s"] == res.time_s
        assert row["mean_speed_mm_s"] == pytest.approx(COURSE_MM / res.time_s)
    timeout = rows[-1]
    assert timeout["status"] == "timeout" and "did not cover" in timeout["reason"]
    assert timeout["time_s"] is None  # NaN is stored as NULL, not as a float no reader agrees on


def test_aborted_trials_are_not_done_and_are_repeated(
    tmp_path: Path, results: dict[str, TrialResult]
) -> None:
    done = results["spring/0"]
    aborted = dataclasses.replace(done, status="aborted", reason="KeyboardInterrupt")
    with ResultsStore.create(tmp_path / "run", campaign()) as store:
        record(store, "spring/0", aborted)
        record(store, "rigid/0", results["rigid/0"])
        assert store.done_keys() == {"rigid/0"}
        record(store, "spring/0", aborted)  # interrupted again on the next resume
        record(store, "spring/0", done)  # and finished on the one after
        assert store.done_keys() == {"rigid/0", "spring/0"}
        rows = store.rows()
        assert [(r["key"], r["status"], r["attempt"]) for r in rows] == [
            ("rigid/0", "completed", 1),
            ("spring/0", "completed", 3),
        ]
        with pytest.raises(ResultsStoreError, match="already recorded"):
            record(store, "spring/0", done)
        assert len(store.rows()) == 2  # the refused record left nothing behind


_WRITER = textwrap.dedent(
    """
    import sys, time
    from datetime import datetime, UTC
    from pathlib import Path
    from crawler.wiring import open_robot
    from trials.spec import TrialSpec
    from trials.store import ResultsStore
    from trials.trial import run_trial

    folder, campaign = Path(sys.argv[1]), eval(sys.argv[2])
    store = ResultsStore.create(folder, campaign)
    with open_robot("sim") as robot:
        for i in range(10_000):
            spec = TrialSpec(spine="spring", stiffness_n_per_mm=7.54, distance_mm=300.0,
                             repetition=i, seed=i + 1)
            t0 = time.monotonic()
            result = run_trial(robot, spec)
            store.record(f"spring/{i}", "spring 7.54", result, started_at=datetime.now(UTC),
                         wall_s=time.monotonic() - t0, rrd=None)
            print(f"spring/{i} {result.time_s!r}", flush=True)
    """
)


def test_recorded_trials_survive_kill_9(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    child = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(folder), repr(campaign())],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    seen: dict[str, float] = {}
    try:
        assert child.stdout is not None
        for line in child.stdout:
            key, time_text = line.split()
            seen[key] = float(time_text)
            if len(seen) == 6:  # mid-campaign: the writer is already running the next trial
                child.send_signal(signal.SIGKILL)
                break
    finally:
        if child.poll() is None:
            child.kill()
        _, err = child.communicate(timeout=30)
    assert child.returncode == -signal.SIGKILL, err
    assert (folder / "results.sqlite-wal").exists()  # it died with its trials in the WAL only

    db = sqlite3.connect(folder / "results.sqlite")
    assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    db.close()
    with ResultsStore.open(folder) as store:
        rows = {r["key"]: r for r in store.rows()}
        assert set(seen) <= store.done_keys()
    assert len(rows) - len(seen) <= 1  # at most one recorded between the last line and the kill
    for key, time_s in seen.items():
        row = rows[key]
        assert row["status"] == "completed" and row["time_s"] == time_s
        spec = TrialSpec.from_dict(json.loads(row["spec_json"]))
        assert f"spring/{spec.repetition}" == key


def test_csv_columns_and_units(tmp_path: Path, results: dict[str, TrialResult]) -> None:
    with ResultsStore.create(tmp_path / "run", campaign()) as store:
        for key, res in results.items():
            record(store, key, res)
        path = store.export_csv()
        other = store.export_csv(tmp_path / "elsewhere.csv")
    assert path == tmp_path / "run" / "results.csv" and other.read_text() == path.read_text()
    with open(path, newline="") as fh:
        table = list(csv.DictReader(fh))
    assert list(table[0]) == list(CSV_COLUMNS)
    assert not {c for c in CSV_COLUMNS if c.endswith("_json")} and "id" not in CSV_COLUMNS
    for row, (key, res) in zip(table, results.items(), strict=True):
        assert row["key"] == key and row["status"] == res.status
        assert float(row["course_mm"]) == COURSE_MM  # millimetres, as the name says
        assert float(row["frequency_hz"]) == res.spec.frequency_hz
        assert float(row["amplitude_mm"]) == res.spec.amplitude_mm
        assert float(row["energy_j"]) == pytest.approx(res.energy_j)
        if res.status == "completed":
            assert float(row["time_s"]) == res.time_s
            assert float(row["distance_mm"]) == pytest.approx(COURSE_MM)
            assert float(row["mean_speed_mm_s"]) == pytest.approx(COURSE_MM / res.time_s)
        else:
            assert row["time_s"] == ""  # NULL as an empty cell
            assert 0 < float(row["distance_mm"]) < COURSE_MM
    assert {row["stiffness_n_per_mm"] for row in table} == {"7.54", ""}
    assert {row["telemetry_lost_rear"] for row in table} == {""}  # the sim has no link to lose samples


def test_open_refuses_what_is_not_a_results_folder(tmp_path: Path) -> None:
    with pytest.raises(ResultsStoreError, match="no such results folder"):
        ResultsStore.open(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ResultsStoreError, match="not a results folder"):
        ResultsStore.open(tmp_path / "empty")

    garbage = tmp_path / "garbage"
    garbage.mkdir()
    (garbage / "campaign.json").write_text(json.dumps(campaign()))
    (garbage / "results.sqlite").write_bytes(b"this is not a database" * 100)
    with pytest.raises(ResultsStoreError, match="not a results database"):
        ResultsStore.open(garbage)

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "campaign.json").write_text(json.dumps(campaign()))
    db = sqlite3.connect(foreign / "results.sqlite")
    db.execute("CREATE TABLE something (x)")
    db.commit()
    db.close()
    with pytest.raises(ResultsStoreError, match="not a results database"):
        ResultsStore.open(foreign)


def test_open_refuses_a_newer_schema_and_create_refuses_existing(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    ResultsStore.create(folder, campaign()).close()
    db = sqlite3.connect(folder / "results.sqlite")
    db.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(RESULTS_SCHEMA_VERSION + 1),))
    db.commit()
    db.close()
    with pytest.raises(ResultsStoreError, match=rf"version {RESULTS_SCHEMA_VERSION + 1}.*upgrade"):
        ResultsStore.open(folder)
    with pytest.raises(ResultsStoreError, match="already holds results"):
        ResultsStore.create(folder, campaign())
    with pytest.raises(ResultsStoreError, match="JSON"):
        ResultsStore.create(tmp_path / "bad", campaign(when=datetime.now(UTC)))
    with pytest.raises(ResultsStoreError, match="kind"):
        ResultsStore.create(tmp_path / "bad", {**campaign(), "kind": "tabel3"})
    assert not (tmp_path / "bad").exists()


def test_closed_store_and_relative_recordings(tmp_path: Path, results: dict[str, TrialResult]) -> None:
    folder = tmp_path / "run"
    with ResultsStore.create(folder, campaign()) as store:
        record(store, "spring/0", results["spring/0"], rrd=str(folder / "rrd" / "spring-0.rrd"))
        record(store, "rigid/0", results["rigid/0"], rrd="/elsewhere/rigid-0.rrd")
        assert [r["rrd"] for r in store.rows()] == ["rrd/spring-0.rrd", "/elsewhere/rigid-0.rrd"]
    store.close()  # twice is fine
    with pytest.raises(ResultsStoreError, match="closed"):
        store.rows()


# -- docs/results.md is the spec: it must say what the code writes -----------------------------------


def _section(heading: str) -> str:
    text = DOC.read_text(encoding="utf-8")
    m = re.search(rf"^##+ {re.escape(heading)}\n(.*?)(?=^## |\Z)", text, re.M | re.S)
    assert m, f"docs/results.md has no section {heading!r}"
    return m.group(1)


def _table(heading: str) -> list[list[str]]:
    """The rows of the first Markdown table in a section whose first cell is `code`."""
    rows = []
    for line in _section(heading).splitlines():
        if line.startswith("| `"):
            cells = re.split(r"(?<!\\)\|", line.strip()[1:-1])  # a \| inside a cell is not a border
            rows.append([c.strip() for c in cells])
    return rows


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("doc") / "run"
    ResultsStore.create(folder, campaign()).close()
    return folder


def test_docs_version_matches() -> None:
    text = DOC.read_text(encoding="utf-8")
    versions = {int(v) for v in re.findall(r"[Rr]esults schema version (\d+)", text)}
    assert versions == {RESULTS_SCHEMA_VERSION}


def test_docs_trials_columns_match_the_database(written: Path) -> None:
    db = sqlite3.connect(written / "results.sqlite")
    real = [(name, decl_type) for _, name, decl_type, *_ in db.execute("PRAGMA table_info(trials)")]
    meta_keys = {k for (k,) in db.execute("SELECT key FROM meta")}
    sql = dict(
        db.execute("SELECT name, sql FROM sqlite_master WHERE sql IS NOT NULL AND name NOT LIKE 'sqlite_%'")
    )
    db.close()
    documented = [(r[0].strip("`"), r[1]) for r in _table("The trials table")]
    assert documented == real  # every column, in order, with its type; nothing extra
    documented_csv = [r[0].strip("`") for r in _table("The trials table") if r[3] == "yes"]
    assert documented_csv == list(CSV_COLUMNS)
    assert {r[0].strip("`") for r in _table("The meta table")} == meta_keys
    # the schema as SQL, verbatim as SQLite holds it
    block = re.search(r"```sql\n(.*?)```", _section("Schema as SQL"), re.S)
    assert block, "no ```sql block"
    statements = [s.strip() for s in block.group(1).split(";") if s.strip()]
    assert sorted(statements) == sorted(s.strip() for s in sql.values())


def test_docs_csv_header_matches_the_export(written: Path) -> None:
    with ResultsStore.open(written) as store:
        header = store.export_csv(written.parent / "h.csv").read_text().splitlines()[0].split(",")
    documented_csv = [r[0].strip("`") for r in _table("The trials table") if r[3] == "yes"]
    assert header == documented_csv
    units = {r[0].strip("`"): r[2] for r in _table("The trials table")}
    for name in header:  # a documented unit is the one the name carries
        unit = units[name]
        suffix = {"s": "_s", "mm": "_mm", "deg": "_deg", "Hz": "_hz", "A": "_a", "J": "_j"}.get(unit)
        if suffix and name not in ("started_at", "recorded_at"):
            assert name.endswith(suffix), (name, unit)


def test_docs_folder_layout_names_the_files(written: Path) -> None:
    layout = _section("Folder layout")
    for name in (
        "campaign.json",
        "results.sqlite",
        "results.csv",
        "table.md",
        "table3.png",
        "phase_response.png",
    ):
        assert name in layout


def test_docs_rerun_entity_paths() -> None:
    try:
        from trials.recording import ENTITY_PATHS  # type: ignore[import-not-found, unused-ignore]
    except ImportError:
        pytest.skip("trials/recording.py is not there yet")
    documented = {r[0].strip("`") for r in _table("Rerun entity paths")}
    assert documented == set(ENTITY_PATHS)  # path -> what it shows


def test_docs_pandas_lines_load_the_folder(written: Path, results: dict[str, TrialResult]) -> None:
    pd = pytest.importorskip("pandas")
    folder = written.parent / "pandas"
    with ResultsStore.create(folder, campaign()) as store:
        for key, res in results.items():
            record(store, key, res)
        store.export_csv()
    block = re.search(r"```python\n(.*?)```", _section("Loading it into pandas"), re.S)
    assert block
    code = block.group(1).replace("results/table3/", f"{folder}/")
    assert len([line for line in code.splitlines() if line.strip()]) <= 3
    scope: dict[str, Any] = {}
    exec(code, scope)
    trials = scope["trials"]
    assert isinstance(trials, pd.DataFrame) and list(trials["key"]) == list(results)
    assert math.isnan(trials["time_s"].iloc[-1])
