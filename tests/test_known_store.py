"""Known answers for the results store (trials/store.py): every column of a recorded trial read back
exactly, the resume rules for each trial status, the CSV export's columns and units, the results
folder's claiming, and the refusal of folders that are not results, damaged, or from a newer format.

Trials are written by hand (TrialResult with chosen numbers), so each expected value is the one put
in, not one the code computed.
"""

from __future__ import annotations

import csv
import ctypes
import json
import math
import os
import sqlite3
import subprocess
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import pytest

from hal.robot import TelemetryBlock
from trials.spec import TrialSpec
from trials.store import (
    CAMPAIGN_FILE,
    CSV_COLUMNS,
    DATABASE_FILE,
    DONE_STATUSES,
    RESULTS_SCHEMA_VERSION,
    TRIAL_COLUMNS,
    ResultsStore,
    ResultsStoreError,
    claim_folder,
    software_version,
)
from trials.trial import TrialResult

CAMPAIGN: dict[str, Any] = {"name": "known", "kind": "campaign", "reps": 1, "cases": [{"name": "a"}]}
STARTED = datetime(2026, 3, 1, 12, 0, 0, 250000, tzinfo=UTC)
STATUSES = ("completed", "timeout", "fault", "aborted")

DEVICE = {
    "uri": "serial:/dev/pts/7",
    "virtual": False,
    "can_reset": False,
    "servo_count": 2,
    "firmware": "crawler-fw 1.2",
    "protocol_version": 2,
    "schema_hash": "0x1A2B",
    "capabilities": ["ODOMETRY"],
}
LOSS = {
    "telemetry_lost": [3, 4],
    "telemetry_received": [1000, 1001],
    "status_lost": 2,
    "bad_frames": 1,
    "ack_retries": 5,
}


def result(status: str = "completed", **kw: Any) -> TrialResult:
    spec = kw.pop(
        "spec",
        TrialSpec(
            spine="spring",
            stiffness_n_per_mm=7.54,
            phase_deg=170.0,
            frequency_hz=2.25,
            amplitude_mm=9.5,
            duty=0.45,
            distance_mm=1234.5,
            timeout_s=42.0,
            coupling_per_s=11.0,
            alpha_per_s=4.5,
            repetition=2,
            seed=77,
        ),
    )
    fields: dict[str, Any] = {
        "status": status,
        "reason": "" if status == "completed" else f"the reason for {status}",
        "spec": spec,
        "time_s": 16.123456789012345 if status == "completed" else math.nan,
        "distance_mm": 1234.5,
        "mean_speed_mm_s": 76.56712345678901,
        "measured_phase_deg": 179.87654321,
        "mean_current_a": [0.4321, 0.6543],
        "rms_current_a": [0.5432, 0.7654],
        "energy_j": 13.482,
        "cost_of_transport": 0.880969,
        "slip_mm": [3.003, 1.5015],
        "telemetry": TelemetryBlock.empty(),
        "loss": dict(LOSS),
        "device": dict(DEVICE),
    }
    fields.update(kw)
    return TrialResult(**fields)


def record(store: ResultsStore, key: str, res: TrialResult, **kw: Any) -> dict[str, Any]:
    return store.record(
        key,
        "a",
        res,
        started_at=kw.pop("started_at", STARTED),
        wall_s=kw.pop("wall_s", 1.25),
        rrd=kw.pop("rrd", None),
        **kw,
    )


# -- what goes in comes out ---------------------------------------------------------------------------


def test_every_column_of_a_trial_is_read_back_exactly(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    with ResultsStore.create(folder, CAMPAIGN) as store:
        returned = record(store, "a/2", result(), rrd=str(folder / "rrd" / "a-2.rrd"))
    with ResultsStore.open(folder) as store:
        (row,) = store.rows()
    expected = {
        "id": 1,
        "key": "a/2",
        "case_name": "a",
        "repetition": 2,
        "attempt": 1,
        "status": "completed",
        "reason": "",
        "spine": "spring",
        "stiffness_n_per_mm": 7.54,
        "phase_deg": 170.0,
        "frequency_hz": 2.25,
        "amplitude_mm": 9.5,
        "duty": 0.45,
        "course_mm": 1234.5,
        "timeout_s": 42.0,
        "coupling_per_s": 11.0,
        "alpha_per_s": 4.5,
        "seed": 77,
        "time_s": 16.123456789012345,
        "distance_mm": 1234.5,
        "mean_speed_mm_s": 76.56712345678901,
        "measured_phase_deg": 179.87654321,
        "mean_current_rear_a": 0.4321,
        "mean_current_front_a": 0.6543,
        "rms_current_rear_a": 0.5432,
        "rms_current_front_a": 0.7654,
        "energy_j": 13.482,
        "cost_of_transport": 0.880969,
        "slip_rear_mm": 3.003,
        "slip_front_mm": 1.5015,
        "telemetry_lost_rear": 3,
        "telemetry_lost_front": 4,
        "telemetry_received_rear": 1000,
        "telemetry_received_front": 1001,
        "status_lost": 2,
        "bad_frames": 1,
        "ack_retries": 5,
        "started_at": "2026-03-01T12:00:00.250+00:00",
        "wall_s": 1.25,
        "rrd": "rrd/a-2.rrd",  # relative to the folder, so it moves with it
        "software_version": software_version(),
        "device_uri": "serial:/dev/pts/7",
        "device_virtual": 0,
        "firmware": "crawler-fw 1.2",
        "protocol_version": 2,
        "schema_hash": "0x1A2B",
    }
    assert set(row) == set(TRIAL_COLUMNS)
    assert {k: row[k] for k in expected} == expected
    assert json.loads(row["spec_json"]) == result().spec.as_dict()
    assert json.loads(row["device_json"]) == DEVICE
    assert json.loads(row["loss_json"]) == LOSS
    recorded = datetime.fromisoformat(row["recorded_at"])
    assert recorded.utcoffset() == timedelta(0) and abs(datetime.now(UTC) - recorded) < timedelta(minutes=5)
    assert row["recorded_at"].endswith("+00:00") and len(row["recorded_at"]) == len(
        "2026-03-01T12:00:00.250+00:00"
    )
    assert returned == {k: v for k, v in row.items() if k != "id"}  # record() returns the row as stored


def test_missing_numbers_are_null_and_short_lists_leave_the_front_empty(tmp_path: Path) -> None:
    res = result(
        "timeout",
        distance_mm=math.inf,
        mean_speed_mm_s=math.nan,
        mean_current_a=[0.4],
        rms_current_a=[],
        slip_mm=[math.nan, 2.0],
        loss={"telemetry_lost": [9]},
        device={"uri": "sim", "virtual": True},
    )
    with ResultsStore.create(tmp_path / "run", CAMPAIGN) as store:
        record(store, "a/0", res, rrd="/elsewhere/a.rrd")
        (row,) = store.rows()
    assert row["time_s"] is None and row["distance_mm"] is None and row["mean_speed_mm_s"] is None
    assert (row["mean_current_rear_a"], row["mean_current_front_a"]) == (0.4, None)
    assert (row["rms_current_rear_a"], row["rms_current_front_a"]) == (None, None)
    assert (row["slip_rear_mm"], row["slip_front_mm"]) == (None, 2.0)
    assert (row["telemetry_lost_rear"], row["telemetry_lost_front"]) == (9, None)
    assert (row["telemetry_received_rear"], row["status_lost"], row["bad_frames"], row["ack_retries"]) == (
        None,
        None,
        None,
        None,
    )
    assert (row["device_uri"], row["device_virtual"], row["firmware"], row["protocol_version"]) == (
        "sim",
        1,
        None,
        None,
    )
    assert row["rrd"] == "/elsewhere/a.rrd"  # outside the folder: kept as given
    assert row["reason"] == "the reason for timeout"
    # no "virtual" key at all: unknown, not False
    with ResultsStore.create(tmp_path / "run2", CAMPAIGN) as store:
        record(store, "a/0", result(device={"uri": "x"}))
        assert store.rows()[0]["device_virtual"] is None


def test_times_are_stored_in_utc(tmp_path: Path) -> None:
    """A start time in UTC+2 (14:00) is 12:00 UTC; milliseconds kept."""
    start = datetime(2026, 3, 1, 14, 0, 0, 123456, tzinfo=timezone(timedelta(hours=2)))
    with ResultsStore.create(tmp_path / "run", CAMPAIGN) as store:
        record(store, "a/0", result(), started_at=start)
        assert store.rows()[0]["started_at"] == "2026-03-01T12:00:00.123+00:00"


def test_provenance_that_is_not_json_is_refused_and_nothing_is_written(tmp_path: Path) -> None:
    with ResultsStore.create(tmp_path / "run", CAMPAIGN) as store:
        with pytest.raises(ResultsStoreError, match=r"^trial 'a/0': provenance is not JSON-serialisable"):
            record(store, "a/0", result(device={"uri": "x", "when": datetime.now(UTC)}))
        with pytest.raises(ResultsStoreError, match="not JSON-serialisable"):
            record(store, "a/0", result(loss={"status_lost": math.nan}))
        assert store.rows() == []


# -- resume: which trials are repeated ---------------------------------------------------------------


def _one_of_each(folder: Path) -> ResultsStore:
    store = ResultsStore.create(folder, CAMPAIGN)
    for status in STATUSES:
        record(store, f"a/{status}", result(status))
    return store


def test_resume_repeats_only_aborted_trials() -> None:
    assert DONE_STATUSES == ("completed", "timeout", "fault")


def test_which_statuses_resume_skips(tmp_path: Path) -> None:
    """--resume: completed, timeout and fault have ended (skipped); aborted has not (repeated).
    --retry-failed: fault is repeated too; completed and timeout never are."""
    with _one_of_each(tmp_path / "run") as store:
        assert store.done_keys() == {"a/completed", "a/timeout", "a/fault"}
        ended = store.ended_rows()
        assert list(ended) == ["a/completed", "a/timeout", "a/fault"]  # in the order they ran
        assert {k: r["status"] for k, r in ended.items()} == {
            "a/completed": "completed",
            "a/timeout": "timeout",
            "a/fault": "fault",
        }
        assert set(ended["a/completed"]) == set(TRIAL_COLUMNS)
        assert ended["a/completed"]["time_s"] == 16.123456789012345
        retry = store.ended_rows(retry_failed=True)
        assert list(retry) == ["a/completed", "a/timeout"]
        assert store.ended_rows(retry_failed=False) == ended


@pytest.mark.parametrize(
    ("old", "replace_failed", "allowed"),
    [
        ("aborted", False, True),
        ("aborted", True, True),
        ("fault", False, False),
        ("fault", True, True),
        ("timeout", False, False),
        ("timeout", True, False),
        ("completed", False, False),
        ("completed", True, False),
    ],
)
def test_recording_over_each_status(tmp_path: Path, old: str, replace_failed: bool, allowed: bool) -> None:
    """A trial already recorded may be recorded again only if it did not end (aborted), or ended in a
    fault and --retry-failed asks for it: the row is replaced and its attempt counts on."""
    with ResultsStore.create(tmp_path / "run", CAMPAIGN) as store:
        record(store, "a/0", result(old))
        record(store, "b/0", result("completed"))
        again = result("completed", time_s=17.5)
        if allowed:
            row = record(store, "a/0", again, replace_failed=replace_failed)
            assert row["attempt"] == 2
            rows = store.rows()
            assert [(r["key"], r["status"], r["attempt"]) for r in rows] == [
                ("b/0", "completed", 1),
                ("a/0", "completed", 2),
            ]
            assert rows[1]["time_s"] == 17.5
        else:
            with pytest.raises(ResultsStoreError, match=rf"^trial 'a/0' is already recorded as {old}$"):
                record(store, "a/0", again, replace_failed=replace_failed)
            rows = store.rows()  # the refused record rolled back: the old row stands, untouched
            assert [(r["key"], r["status"], r["attempt"]) for r in rows] == [
                ("a/0", old, 1),
                ("b/0", "completed", 1),
            ]
        # the store is usable after either (no transaction left open)
        record(store, "c/0", result())
        assert len(store.rows()) == 3


def test_attempts_count_on_over_several_resumes(tmp_path: Path) -> None:
    with ResultsStore.create(tmp_path / "run", CAMPAIGN) as store:
        record(store, "a/0", result("aborted"))
        record(store, "a/0", result("aborted"))
        record(store, "a/0", result("fault"))
        record(store, "a/0", result("fault"), replace_failed=True)
        row = record(store, "a/0", result("completed"), replace_failed=True)
        assert row["attempt"] == 5 and [r["attempt"] for r in store.rows()] == [5]


def test_a_resumed_store_sees_what_the_first_one_recorded(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    _one_of_each(folder).close()
    with ResultsStore.open(folder) as store:
        assert store.done_keys() == {"a/completed", "a/timeout", "a/fault"}
        record(store, "a/aborted", result("completed"))
        assert store.rows()[-1]["attempt"] == 2
    with ResultsStore.open(folder, readonly=True) as store:
        assert store.done_keys() == {"a/completed", "a/timeout", "a/fault", "a/aborted"}


# -- the CSV export ----------------------------------------------------------------------------------


def test_csv_has_the_scalar_columns_in_table_order_with_their_units(tmp_path: Path) -> None:
    assert (
        tuple(c for c in TRIAL_COLUMNS if c not in ("id", "spec_json", "device_json", "loss_json"))
        == CSV_COLUMNS
    )
    assert CSV_COLUMNS[:3] == ("key", "case_name", "repetition") and CSV_COLUMNS[-1] == "schema_hash"
    folder = tmp_path / "run"
    with ResultsStore.create(folder, CAMPAIGN) as store:
        record(store, "a/0", result())
        record(store, "a/1", result("timeout", mean_current_a=[0.4]))
        path = store.export_csv()
        rows = store.rows()
    assert path == folder / "results.csv"
    assert sorted(p.name for p in folder.iterdir()) == [
        CAMPAIGN_FILE,
        "results.csv",
        DATABASE_FILE,
    ]  # no .tmp
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        table = list(reader)
    assert header == list(CSV_COLUMNS)
    first = dict(zip(header, table[0], strict=True))
    # every number exactly (repr round-trips), in the units its name says
    assert float(first["time_s"]) == 16.123456789012345  # seconds
    assert float(first["course_mm"]) == 1234.5 and float(first["amplitude_mm"]) == 9.5  # millimetres
    assert float(first["frequency_hz"]) == 2.25 and float(first["phase_deg"]) == 170.0
    assert float(first["mean_current_front_a"]) == 0.6543 and float(first["energy_j"]) == 13.482
    assert first["device_virtual"] == "0" and first["telemetry_lost_front"] == "4" and first["attempt"] == "1"
    assert first["started_at"] == "2026-03-01T12:00:00.250+00:00"
    for line, row in zip(table, rows, strict=True):
        for name, cell in zip(header, line, strict=True):
            value = row[name]
            assert cell == ("" if value is None else str(value)), name  # NULL is an empty cell
    second = dict(zip(header, table[1], strict=True))
    assert second["time_s"] == "" and second["mean_current_front_a"] == ""


def test_csv_export_elsewhere_and_again(tmp_path: Path) -> None:
    with ResultsStore.create(tmp_path / "run", CAMPAIGN) as store:
        record(store, "a/0", result())
        other = store.export_csv(tmp_path / "out.csv")
        assert other == tmp_path / "out.csv" and not (tmp_path / "out.csv.tmp").exists()
        record(store, "a/1", result())
        store.export_csv(other)  # rewritten whole, with both
    assert len(other.read_text().splitlines()) == 3


# -- making and opening folders ----------------------------------------------------------------------


def test_create_writes_the_campaign_and_the_meta(tmp_path: Path) -> None:
    folder = tmp_path / "deep" / "run"
    with ResultsStore.create(folder, CAMPAIGN) as store:
        assert store.campaign == CAMPAIGN and store.folder == folder
        meta = store.meta
        assert repr(store) == f"ResultsStore({str(folder)!r}, kind='campaign')"
    assert (folder / CAMPAIGN_FILE).read_text() == json.dumps(CAMPAIGN, indent=2) + "\n"
    assert meta["schema_version"] == str(RESULTS_SCHEMA_VERSION) == "1"
    assert meta["software_version"] == software_version()
    created = datetime.fromisoformat(meta["created_at"])
    assert created.utcoffset() == timedelta(0) and abs(datetime.now(UTC) - created) < timedelta(minutes=5)
    db = sqlite3.connect(folder / DATABASE_FILE)
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    db.close()
    assert sorted(p.name for p in folder.iterdir()) == [CAMPAIGN_FILE, DATABASE_FILE]  # WAL folded in


def test_create_refuses_folders_with_results_and_bad_campaigns(tmp_path: Path) -> None:
    half = tmp_path / "half"
    half.mkdir()
    (half / CAMPAIGN_FILE).write_text("{}")  # only a campaign.json: still taken
    with pytest.raises(ResultsStoreError, match=rf"^{half} already holds results; open it to resume"):
        ResultsStore.create(half, CAMPAIGN)
    db_only = tmp_path / "db"
    db_only.mkdir()
    (db_only / DATABASE_FILE).write_bytes(b"")
    with pytest.raises(ResultsStoreError, match="already holds results"):
        ResultsStore.create(db_only, CAMPAIGN)
    with pytest.raises(
        ResultsStoreError,
        match=r"^campaign kind: expected one of table3, campaign, sweep-phase, find-phase, trial, "
        r"got 'tabel3'$",
    ):
        ResultsStore.create(tmp_path / "k", {**CAMPAIGN, "kind": "tabel3"})
    with pytest.raises(ResultsStoreError, match="got None"):
        ResultsStore.create(tmp_path / "k", {"name": "no kind"})
    with pytest.raises(ResultsStoreError, match=r"^campaign is not JSON-serialisable"):
        ResultsStore.create(tmp_path / "k", {**CAMPAIGN, "x": math.nan})
    assert not (tmp_path / "k").exists()  # refused before anything was made
    for kind in ("table3", "campaign", "sweep-phase", "find-phase", "trial"):
        ResultsStore.create(tmp_path / kind, {**CAMPAIGN, "kind": kind}).close()


def test_open_refuses_what_is_not_a_whole_results_folder(tmp_path: Path) -> None:
    with pytest.raises(ResultsStoreError, match=r"^.*missing: no such results folder$"):
        ResultsStore.open(tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(
        ResultsStoreError, match=r"is not a results folder \(no results.sqlite or campaign.json\)$"
    ):
        ResultsStore.open(empty)
    folder = tmp_path / "run"
    ResultsStore.create(folder, CAMPAIGN).close()
    (folder / CAMPAIGN_FILE).rename(tmp_path / "kept.json")
    with pytest.raises(ResultsStoreError, match=r"\(no campaign.json\)$"):
        ResultsStore.open(folder)
    (folder / CAMPAIGN_FILE).write_text("{not json")
    with pytest.raises(ResultsStoreError, match=r"campaign.json: unreadable campaign: "):
        ResultsStore.open(folder)
    (folder / CAMPAIGN_FILE).write_text("[1, 2]")
    with pytest.raises(ResultsStoreError, match=r"campaign.json: expected a JSON object$"):
        ResultsStore.open(folder)
    (tmp_path / "kept.json").rename(folder / CAMPAIGN_FILE)
    with ResultsStore.open(folder) as store:
        assert store.campaign == CAMPAIGN


def _set_version(folder: Path, value: str | None) -> None:
    db = sqlite3.connect(folder / DATABASE_FILE)
    if value is None:
        db.execute("DELETE FROM meta WHERE key = 'schema_version'")
    else:
        db.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (value,))
    db.commit()
    db.close()


def test_open_refuses_a_newer_format_and_reads_its_own(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    ResultsStore.create(folder, CAMPAIGN).close()
    ResultsStore.open(folder).close()  # version 1: its own
    _set_version(folder, "2")
    db = folder / DATABASE_FILE
    message = (
        f"{db} has results schema version 2; this crawler ({software_version()}) reads up to version 1: "
        "upgrade crawler"
    )
    for readonly in (False, True):
        with pytest.raises(ResultsStoreError) as err:
            ResultsStore.open(folder, readonly=readonly)
        assert str(err.value) == message
    _set_version(folder, "0")  # an older format is not refused by the version check
    ResultsStore.open(folder).close()
    for bad in ("one", "", None):
        _set_version(folder, bad)
        with pytest.raises(
            ResultsStoreError, match=r"is not a results database \(no schema_version in meta\)$"
        ):
            ResultsStore.open(folder)
        if bad is None:
            db2 = sqlite3.connect(db)
            db2.execute("INSERT INTO meta (key, value) VALUES ('schema_version', '1')")
            db2.commit()
            db2.close()


def test_open_refuses_a_damaged_database(tmp_path: Path) -> None:
    """A row the format forbids (a status outside the CHECK list, as a damaged page can yield) fails
    SQLite's quick_check; a page of garbage fails to read at all. Both are named, not guessed at."""
    folder = tmp_path / "run"
    with ResultsStore.create(folder, CAMPAIGN) as store:
        record(store, "a/0", result())
    db = sqlite3.connect(folder / DATABASE_FILE, isolation_level=None)
    db.execute("PRAGMA ignore_check_constraints = ON")
    db.execute("UPDATE trials SET status = 'weird'")
    db.close()
    path = folder / DATABASE_FILE
    with pytest.raises(ResultsStoreError) as err:
        ResultsStore.open(folder)
    assert str(err.value) == f"{path} is damaged (CHECK constraint failed in trials)"
    with pytest.raises(ResultsStoreError, match="is damaged"):
        ResultsStore.open(folder, readonly=True)

    garbage = tmp_path / "garbage"
    with ResultsStore.create(garbage, CAMPAIGN) as store:
        for i in range(40):
            record(store, f"a/{i}", result(reason="x" * 400))
    data = bytearray((garbage / DATABASE_FILE).read_bytes())
    data[-4096:-3996] = b"\xff" * 100  # the last page's header
    (garbage / DATABASE_FILE).write_bytes(bytes(data))
    with pytest.raises(ResultsStoreError, match=r"results.sqlite: database disk image is malformed$"):
        ResultsStore.open(garbage)

    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / CAMPAIGN_FILE).write_text(json.dumps(CAMPAIGN))
    (junk / DATABASE_FILE).write_bytes(b"not a database at all " * 200)
    with pytest.raises(ResultsStoreError, match=r"is not a results database: file is not a database$"):
        ResultsStore.open(junk)


def test_a_closed_store_says_so(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    store = ResultsStore.create(folder, CAMPAIGN)
    record(store, "a/0", result())
    assert (folder / "results.sqlite-wal").exists()  # the trial is in the WAL until close
    store.close()
    assert not (folder / "results.sqlite-wal").exists()
    store.close()
    for call in (store.rows, store.done_keys, store.ended_rows, store.export_csv, lambda: store.meta):
        with pytest.raises(ResultsStoreError, match=rf"^{folder}: the results store is closed$"):
            call()
    with pytest.raises(ResultsStoreError, match="closed"):
        record(store, "a/1", result())


def test_a_reader_leaves_a_finished_folder_as_it_was(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    with ResultsStore.create(folder, CAMPAIGN) as store:
        record(store, "a/0", result())
    before = sorted(p.name for p in folder.iterdir())
    with ResultsStore.open(folder, readonly=True) as store:
        assert [r["key"] for r in store.rows()] == ["a/0"]
        assert store.meta["schema_version"] == "1"
    assert sorted(p.name for p in folder.iterdir()) == before


def test_a_reader_sees_a_campaign_that_is_still_running(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    writer = ResultsStore.create(folder, CAMPAIGN)
    try:
        record(writer, "a/0", result())
        with ResultsStore.open(folder, readonly=True) as reader:
            assert [r["key"] for r in reader.rows()] == ["a/0"]
            record(writer, "a/1", result())  # the writer is not blocked by the reader
            assert len(reader.rows()) == 2
    finally:
        writer.close()


# -- claiming a results folder -------------------------------------------------------------------------


def test_claim_an_exact_folder(tmp_path: Path) -> None:
    made = claim_folder(tmp_path / "a" / "b", exact=True)
    assert made == tmp_path / "a" / "b" and made.is_dir()
    assert claim_folder(made, exact=True) == made  # empty: may be used
    (made / "x").write_text("")
    with pytest.raises(ResultsStoreError) as err:
        claim_folder(made, exact=True)
    assert str(err.value) == f"{made} exists and is not empty: pass --resume to continue it, or another --out"
    (tmp_path / "f").write_text("")
    with pytest.raises(ResultsStoreError) as err:
        claim_folder(tmp_path / "f", exact=True)
    assert str(err.value) == f"--out {tmp_path / 'f'}: is a file, not a folder"
    with pytest.raises(ResultsStoreError, match=r"^cannot make the results folder .*f/g: "):
        claim_folder(tmp_path / "f" / "g", exact=True)


def test_claim_a_default_folder_takes_the_next_free_name(tmp_path: Path) -> None:
    base = tmp_path / "runs" / "trial-1"
    assert claim_folder(base, exact=False) == base  # parents made
    assert claim_folder(base, exact=False) == tmp_path / "runs" / "trial-1-2"
    assert claim_folder(base, exact=False) == tmp_path / "runs" / "trial-1-3"
    (tmp_path / "runs" / "trial-1-5").mkdir()
    (tmp_path / "runs" / "trial-1-3").rmdir()
    assert claim_folder(base, exact=False) == tmp_path / "runs" / "trial-1-3"  # the first free one
    assert claim_folder(base, exact=False) == tmp_path / "runs" / "trial-1-4"
    assert claim_folder(base, exact=False) == tmp_path / "runs" / "trial-1-6"
    (tmp_path / "file").write_text("")
    with pytest.raises(ResultsStoreError, match=r"^cannot make the results folder .*file/x: "):
        claim_folder(tmp_path / "file" / "x", exact=False)


# -- a folder the reader cannot write (report on someone else's results, a read-only mount) -------------


def in_read_only(folder: Path, job: Callable[[], Any]) -> Any:
    """`job()` in a forked child that sees `folder` mounted read-only (its own mount namespace), so
    even root cannot write there; its answer (or its error) comes back as JSON. The child runs the
    same code as this process, so whatever this process runs, the child runs too."""
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never return into pytest
        try:
            os.close(read)
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.unshare(0x00020000) != 0:  # CLONE_NEWNS
                raise OSError(ctypes.get_errno(), "unshare(CLONE_NEWNS)")
            for cmd in (
                ["mount", "--make-rprivate", "/"],
                ["mount", "--bind", str(folder), str(folder)],
                ["mount", "-o", "remount,bind,ro", str(folder), str(folder)],
            ):
                subprocess.run(cmd, check=True, capture_output=True)
            payload = {"answer": job()}
        except BaseException as exc:
            payload = {"error": f"{type(exc).__name__}: {exc}"}
        os.write(write, json.dumps(payload).encode())
        os._exit(0)
    os.close(write)
    with os.fdopen(read, "rb") as fh:
        data = fh.read()
    os.waitpid(pid, 0)
    answer = json.loads(data)
    if "error" in answer and answer["error"].startswith(("OSError: [Errno 1]", "CalledProcessError")):
        pytest.skip(f"needs a private read-only mount: {answer['error']}")
    return answer


def test_a_folder_that_cannot_be_written_is_read_but_not_continued(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    with ResultsStore.create(folder, CAMPAIGN) as store:
        record(store, "a/0", result())
        record(store, "a/1", result("fault"))
    ResultsStore.open(folder, readonly=True).close()  # the same calls, where it can be written
    files = sorted(p.name for p in folder.iterdir())

    def read() -> Any:
        assert not os.access(folder, os.W_OK)
        with ResultsStore.open(folder, readonly=True) as store:
            return {
                "keys": [r["key"] for r in store.rows()],
                "done": sorted(store.done_keys()),
                "campaign": store.campaign,
                "version": store.meta["schema_version"],
            }

    assert in_read_only(folder, read) == {
        "answer": {"keys": ["a/0", "a/1"], "done": ["a/0", "a/1"], "campaign": CAMPAIGN, "version": "1"}
    }
    assert sorted(p.name for p in folder.iterdir()) == files  # nothing left behind

    def resume() -> Any:
        ResultsStore.open(folder)

    assert in_read_only(folder, resume) == {
        "error": f"ResultsStoreError: {folder}: cannot write there (permission denied), "
        "so it cannot be continued"
    }

    def newer() -> Any:
        ResultsStore.open(folder, readonly=True)

    _set_version(folder, "2")
    assert "has results schema version 2" in in_read_only(folder, newer)["error"]


def test_a_results_folder_is_not_claimed_where_it_cannot_be_written(tmp_path: Path) -> None:
    folder = tmp_path / "out"
    folder.mkdir()
    assert claim_folder(folder, exact=True) == folder  # writable: taken

    def claim() -> Any:
        claim_folder(folder, exact=True)

    assert in_read_only(folder, claim) == {
        "error": f"ResultsStoreError: {folder}: cannot write there (permission denied)"
    }


# -- more edges: time zones, threads, WAL, failures while making a folder -----------------------------


def test_times_are_utc_whatever_the_local_zone(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """In Tokyo (UTC+9) a naive 21:00 start is 12:00 UTC, and the recorded and created times are
    written in UTC too (+00:00), not in the local zone."""
    monkeypatch.setenv("TZ", "Asia/Tokyo")
    time.tzset()
    try:
        with ResultsStore.create(tmp_path / "run", CAMPAIGN) as store:
            row = record(store, "a/0", result(), started_at=datetime(2026, 3, 1, 21, 0, 0))
            meta = store.meta
    finally:
        monkeypatch.delenv("TZ")
        time.tzset()
    assert row["started_at"] == "2026-03-01T12:00:00.000+00:00"
    assert row["recorded_at"].endswith("+00:00") and meta["created_at"].endswith("+00:00")


def test_a_campaign_records_from_a_callback_thread(tmp_path: Path) -> None:
    """The campaign runner records from a future's callback thread: the connection is shared."""
    with ResultsStore.create(tmp_path / "run", CAMPAIGN) as store:
        errors: list[BaseException] = []

        def work() -> None:
            try:
                record(store, "a/0", result())
            except BaseException as exc:  # pragma: no cover - the failure is what is asserted
                errors.append(exc)

        worker = threading.Thread(target=work)
        worker.start()
        worker.join()
        assert errors == [] and store.done_keys() == {"a/0"}


def test_a_resumed_store_is_durable(tmp_path: Path) -> None:
    """synchronous = FULL in WAL mode, on the connection that continues a folder too."""
    folder = tmp_path / "run"
    ResultsStore.create(folder, CAMPAIGN).close()
    with ResultsStore.open(folder) as store:
        assert store.folder == folder
        assert store._db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        assert store._db.execute("PRAGMA foreign_keys").fetchone()[0] == 1  # configured, as create's is
        assert store._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_closing_checkpoints_the_wal_even_with_a_reader_open(tmp_path: Path) -> None:
    """With a report still reading, SQLite cannot delete the WAL at close; the writer's checkpoint
    still moves its trials into results.sqlite and empties the WAL (TRUNCATE)."""
    folder = tmp_path / "run"
    writer = ResultsStore.create(folder, CAMPAIGN)
    reader = ResultsStore.open(folder, readonly=True)
    try:
        record(writer, "a/0", result())
        assert (folder / "results.sqlite-wal").stat().st_size > 0
        writer.close()
        assert (folder / "results.sqlite-wal").stat().st_size == 0
        assert [r["key"] for r in reader.rows()] == ["a/0"]
    finally:
        reader.close()


def test_resume_without_retry_failed_keeps_a_faulted_trial(tmp_path: Path) -> None:
    with ResultsStore.create(tmp_path / "run", CAMPAIGN) as store:
        record(store, "a/0", result("fault"))
        with pytest.raises(ResultsStoreError, match="already recorded as fault"):
            store.record("a/0", "a", result(), started_at=STARTED, wall_s=1.0, rrd=None)


def test_device_provenance_with_nan_is_refused(tmp_path: Path) -> None:
    store = ResultsStore.create(tmp_path / "run", CAMPAIGN)
    with store, pytest.raises(ResultsStoreError, match="provenance is not JSON-serialisable"):
        record(store, "a/0", result(device={"uri": "x", "temperature_c": math.nan}))


def test_create_into_an_empty_folder_that_was_claimed(tmp_path: Path) -> None:
    folder = claim_folder(tmp_path / "out", exact=True)
    with ResultsStore.create(folder, CAMPAIGN) as store:
        assert store.folder == folder


def test_failures_while_making_a_folder_say_what_and_why(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("")
    with pytest.raises(ResultsStoreError) as err:
        ResultsStore.create(tmp_path / "file" / "run", CAMPAIGN)
    assert str(err.value) == f"cannot make the results folder {tmp_path / 'file' / 'run'}: Not a directory"
    folder = tmp_path / "run"
    (folder / (CAMPAIGN_FILE + ".tmp")).mkdir(parents=True)  # where campaign.json is written first
    with pytest.raises(ResultsStoreError) as err:
        ResultsStore.create(folder, CAMPAIGN)
    assert str(err.value) == f"cannot write {folder / CAMPAIGN_FILE}: Is a directory"
    with pytest.raises(ResultsStoreError) as err:
        claim_folder(tmp_path / "file" / "x", exact=True)
    assert str(err.value) == f"cannot make the results folder {tmp_path / 'file' / 'x'}: Not a directory"


def test_claim_a_default_folder_makes_its_parents_and_gives_up_after_10000(tmp_path: Path) -> None:
    base = tmp_path / "a" / "b" / "trial"
    assert claim_folder(base, exact=False) == base  # a and b made too
    for n in range(2, 10_000):
        (base.parent / f"trial-{n}").mkdir()
    with pytest.raises(ResultsStoreError) as err:  # trial, trial-2 … trial-9999 all taken
        claim_folder(base, exact=False)
    assert str(err.value) == f"{base}: 10,000 results folders of that name already exist"
