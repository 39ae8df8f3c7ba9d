"""The results folder: a campaign's spec, every trial it ran, and their provenance, in a versioned format.

    DIR/campaign.json     the campaign as given, written once
    DIR/results.sqlite    one row per trial in `trials`, the format version in `meta`

Each trial is committed in its own transaction the moment it ends, so killing the process loses at
most the trial in progress, and `--resume` repeats exactly the trials that did not end. The format
is specified in docs/results.md; a test holds the two together.

Durability: WAL journal with synchronous=FULL. Once `record()` returns, the trial is in the WAL and
fsynced, so it survives kill -9 and a power cut alike, for one fsync per trial (milliseconds, against
seconds of crawling). WAL also lets `crawler report` read a campaign that is still running without
blocking its writer. `close()` checkpoints the WAL back into results.sqlite, so a finished folder is
self-contained; after a crash the -wal file beside it holds the last trials and SQLite replays it
on the next open (copy the whole folder, not the .sqlite alone).
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import sqlite3
import threading
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from types import TracebackType
from typing import Any, Final

from trials.trial import TrialResult

__all__ = [
    "CAMPAIGN_FILE",
    "CSV_COLUMNS",
    "DATABASE_FILE",
    "DONE_STATUSES",
    "RESULTS_SCHEMA_VERSION",
    "TRIAL_COLUMNS",
    "ResultsStore",
    "ResultsStoreError",
    "claim_folder",
    "software_version",
]

RESULTS_SCHEMA_VERSION: Final = 1
CAMPAIGN_FILE: Final = "campaign.json"
DATABASE_FILE: Final = "results.sqlite"
CSV_FILE: Final = "results.csv"
KINDS: Final = ("table3", "campaign", "sweep-phase", "find-phase", "trial")
# A trial with one of these statuses has ended and is not repeated by --resume; "aborted" has not.
DONE_STATUSES: Final = ("completed", "timeout", "fault")

# (column, SQLite declaration). The order is the table's and the CSV's; docs/results.md lists each.
_COLUMNS: Final[tuple[tuple[str, str], ...]] = (
    ("id", "INTEGER PRIMARY KEY AUTOINCREMENT"),
    ("key", "TEXT NOT NULL UNIQUE"),
    ("case_name", "TEXT NOT NULL"),
    ("repetition", "INTEGER NOT NULL"),
    ("attempt", "INTEGER NOT NULL"),
    ("status", "TEXT NOT NULL CHECK (status IN ('completed', 'timeout', 'fault', 'aborted'))"),
    ("reason", "TEXT NOT NULL"),
    ("spine", "TEXT NOT NULL CHECK (spine IN ('rigid', 'spring'))"),
    ("stiffness_n_per_mm", "REAL"),
    ("phase_deg", "REAL NOT NULL"),
    ("frequency_hz", "REAL NOT NULL"),
    ("amplitude_mm", "REAL NOT NULL"),
    ("duty", "REAL NOT NULL"),
    ("course_mm", "REAL NOT NULL"),
    ("timeout_s", "REAL NOT NULL"),
    ("coupling_per_s", "REAL NOT NULL"),
    ("alpha_per_s", "REAL NOT NULL"),
    ("seed", "INTEGER NOT NULL"),
    ("time_s", "REAL"),
    ("distance_mm", "REAL"),
    ("mean_speed_mm_s", "REAL"),
    ("measured_phase_deg", "REAL"),
    ("mean_current_rear_a", "REAL"),
    ("mean_current_front_a", "REAL"),
    ("rms_current_rear_a", "REAL"),
    ("rms_current_front_a", "REAL"),
    ("energy_j", "REAL"),
    ("cost_of_transport", "REAL"),
    ("slip_rear_mm", "REAL"),
    ("slip_front_mm", "REAL"),
    ("telemetry_lost_rear", "INTEGER"),
    ("telemetry_lost_front", "INTEGER"),
    ("telemetry_received_rear", "INTEGER"),
    ("telemetry_received_front", "INTEGER"),
    ("status_lost", "INTEGER"),
    ("bad_frames", "INTEGER"),
    ("ack_retries", "INTEGER"),
    ("started_at", "TEXT NOT NULL"),
    ("recorded_at", "TEXT NOT NULL"),
    ("wall_s", "REAL NOT NULL"),
    ("rrd", "TEXT"),
    ("software_version", "TEXT NOT NULL"),
    ("device_uri", "TEXT"),
    ("device_virtual", "INTEGER"),
    ("firmware", "TEXT"),
    ("protocol_version", "INTEGER"),
    ("schema_hash", "TEXT"),
    ("spec_json", "TEXT NOT NULL"),
    ("device_json", "TEXT NOT NULL"),
    ("loss_json", "TEXT NOT NULL"),
)
TRIAL_COLUMNS: Final[tuple[str, ...]] = tuple(name for name, _ in _COLUMNS)
# The CSV holds the scalars: not the row id, not the nested JSON (that stays in the database).
CSV_COLUMNS: Final[tuple[str, ...]] = tuple(c for c in TRIAL_COLUMNS if c != "id" and not c.endswith("_json"))

_SCHEMA: Final = (
    "CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
    "CREATE TABLE trials (\n    " + ",\n    ".join(f"{n} {d}" for n, d in _COLUMNS) + "\n)",
    "CREATE INDEX trials_case ON trials (case_name)",
)


class ResultsStoreError(ValueError):
    """A folder that is not a results folder, one from a newer format, or a trial that cannot go in."""


def software_version() -> str:
    """The installed crawler's version (trials may not import crawler, so ask the package metadata)."""
    try:
        return version("crawler")
    except PackageNotFoundError:
        return "0+unknown"


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _at(values: list[Any], i: int) -> Any:
    return values[i] if i < len(values) else None


def _iso_utc(when: datetime) -> str:
    # A naive datetime is taken as local time, the way datetime.now() gives it.
    return when.astimezone(UTC).isoformat(timespec="milliseconds")


def _connect(path: Path, *, readonly: bool = False, immutable: bool = False) -> sqlite3.Connection:
    # autocommit off by isolation_level=None: transactions are ours (BEGIN IMMEDIATE … COMMIT).
    if readonly:
        uri = path.resolve().as_uri() + ("?immutable=1" if immutable else "?mode=ro")
        conn = sqlite3.connect(uri, uri=True, isolation_level=None, check_same_thread=False, timeout=30.0)
    else:
        conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False, timeout=30.0)
    conn.row_factory = sqlite3.Row
    return conn


def _why(exc: OSError) -> str:
    return exc.strerror or str(exc)


def _lock_writer(db: Path) -> int | None:
    """Make this process the folder's one writer: an exclusive `flock` on results.sqlite (apart
    from SQLite's own locks, and released by the kernel when the process ends, even by kill -9).
    Returns the descriptor that holds it; ResultsStoreError if another process writes the folder."""
    try:
        import fcntl
    except ImportError:  # not a POSIX system: one writer at a time is the user's to keep
        return None
    fd = os.open(db, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise ResultsStoreError(
            f"{db.parent} is being written by another crawler (a campaign, or a --resume of it): "
            "wait for it to end, or choose another --out"
        ) from None
    return fd


def _write_atomically(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        raise ResultsStoreError(f"cannot write {path}: {_why(exc)}") from exc


def _unlock(fd: int | None) -> None:
    if fd is not None:
        with contextlib.suppress(OSError):
            os.close(fd)  # closing the descriptor releases the flock


def claim_folder(folder: Path, *, exact: bool) -> Path:
    """Make the results folder a campaign writes into, and only then (so nothing exists before the
    first check passed). `exact`: `folder` itself, which may exist if it is empty; otherwise the first
    of FOLDER, FOLDER-2, FOLDER-3, … that does not exist yet, taken atomically (mkdir), so default
    folders of commands run in the same second, or side by side, never collide."""
    folder = Path(folder)
    try:
        if exact:
            if folder.exists() and not folder.is_dir():
                raise ResultsStoreError(f"--out {folder}: is a file, not a folder")
            if folder.is_dir() and any(folder.iterdir()):
                raise ResultsStoreError(
                    f"{folder} exists and is not empty: pass --resume to continue it, or another --out"
                )
            folder.mkdir(parents=True, exist_ok=True)
            if not os.access(folder, os.W_OK | os.X_OK):
                raise ResultsStoreError(f"{folder}: cannot write there (permission denied)")
            return folder
        folder.parent.mkdir(parents=True, exist_ok=True)
        for n in range(1, 10_000):
            candidate = folder if n == 1 else folder.with_name(f"{folder.name}-{n}")
            try:
                candidate.mkdir()
            except FileExistsError:
                continue
            return candidate
    except OSError as exc:
        raise ResultsStoreError(f"cannot make the results folder {folder}: {_why(exc)}") from exc
    raise ResultsStoreError(f"{folder}: 10,000 results folders of that name already exist")


class ResultsStore:
    """One results folder, open for recording trials and reading them back."""

    def __init__(self, folder: Path, conn: sqlite3.Connection, campaign: dict[str, Any]) -> None:
        """Use `create` or `open`."""
        self.folder = folder
        self._conn: sqlite3.Connection | None = conn
        self._campaign = campaign
        self._lock = threading.Lock()  # the campaign runner may record from a future's callback thread
        self._software_version = software_version()
        self._readonly = False
        self._writer_fd: int | None = None  # this process's flock on the database: the one writer

    # -- opening -----------------------------------------------------------------------------------

    @classmethod
    def create(cls, folder: Path, campaign: dict[str, Any]) -> ResultsStore:
        """Make a new results folder for `campaign` (refusing one that already holds results)."""
        folder = Path(folder)
        if (folder / DATABASE_FILE).exists() or (folder / CAMPAIGN_FILE).exists():
            raise ResultsStoreError(
                f"{folder} already holds results; open it to resume, or choose another --out"
            )
        if campaign.get("kind") not in KINDS:
            raise ResultsStoreError(
                f"campaign kind: expected one of {', '.join(KINDS)}, got {campaign.get('kind')!r}"
            )
        try:
            text = json.dumps(campaign, indent=2, allow_nan=False) + "\n"
        except (TypeError, ValueError) as exc:
            raise ResultsStoreError(f"campaign is not JSON-serialisable: {exc}") from exc
        try:
            folder.mkdir(parents=True, exist_ok=True)
            conn = _connect(folder / DATABASE_FILE)
        except (OSError, sqlite3.Error) as exc:
            why = _why(exc) if isinstance(exc, OSError) else str(exc)
            raise ResultsStoreError(f"cannot make the results folder {folder}: {why}") from exc
        try:
            writer = _lock_writer(folder / DATABASE_FILE)
        except BaseException:
            conn.close()
            raise
        try:
            cls._configure(conn)
            conn.execute("BEGIN IMMEDIATE")
            for statement in _SCHEMA:
                conn.execute(statement)
            meta = {
                "schema_version": str(RESULTS_SCHEMA_VERSION),
                "created_at": _iso_utc(datetime.now(UTC)),
                "software_version": software_version(),
            }
            conn.executemany("INSERT INTO meta (key, value) VALUES (?, ?)", meta.items())
            conn.execute("COMMIT")
        except sqlite3.Error as exc:
            conn.close()
            _unlock(writer)
            raise ResultsStoreError(f"cannot make the results folder {folder}: {exc}") from exc
        except BaseException:
            conn.close()
            _unlock(writer)
            raise
        # campaign.json last and atomically: a folder with it is a complete, openable results folder.
        try:
            _write_atomically(folder / CAMPAIGN_FILE, text)
        except ResultsStoreError:
            conn.close()
            _unlock(writer)
            raise
        store = cls(folder, conn, json.loads(text))
        store._writer_fd = writer
        return store

    @classmethod
    def open(cls, folder: Path, *, readonly: bool = False) -> ResultsStore:
        """Open an existing results folder: to continue it (--resume), or `readonly` to read it
        (report), which needs no write access to the folder or the database."""
        folder = Path(folder)
        db, spec = folder / DATABASE_FILE, folder / CAMPAIGN_FILE
        if not folder.is_dir():
            raise ResultsStoreError(f"{folder}: no such results folder")
        missing = [p.name for p in (db, spec) if not p.is_file()]
        if missing:
            raise ResultsStoreError(f"{folder} is not a results folder (no {' or '.join(missing)})")
        try:
            campaign = json.loads(spec.read_text(encoding="utf-8"))
        except OSError as exc:
            raise ResultsStoreError(f"{spec}: cannot read it: {_why(exc)}") from exc
        except ValueError as exc:
            raise ResultsStoreError(f"{spec}: unreadable campaign: {exc}") from exc
        if not isinstance(campaign, dict):
            raise ResultsStoreError(f"{spec}: expected a JSON object")
        if not readonly and not os.access(folder, os.W_OK | os.X_OK):
            raise ResultsStoreError(
                f"{folder}: cannot write there (permission denied), so it cannot be continued"
            )
        writer = None if readonly else _lock_writer(db)  # before anything is read: one writer
        try:
            conn = cls._connect_to(db, readonly)
        except BaseException:
            _unlock(writer)
            raise
        try:
            try:
                found = conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
            except sqlite3.DatabaseError as exc:
                raise ResultsStoreError(f"{db} is not a results database: {exc}") from exc
            if found is None or not str(found[0]).isdigit():
                raise ResultsStoreError(f"{db} is not a results database (no schema_version in meta)")
            # A damaged page can still yield rows (with NULLs where data was): check the whole file.
            check = conn.execute("PRAGMA quick_check").fetchone()
            if check is None or check[0] != "ok":
                raise ResultsStoreError(f"{db} is damaged ({check[0] if check else 'no answer'})")
            found_version = int(found[0])
            if found_version > RESULTS_SCHEMA_VERSION:
                raise ResultsStoreError(
                    f"{db} has results schema version {found_version}; this crawler "
                    f"({software_version()}) reads up to version {RESULTS_SCHEMA_VERSION}: upgrade crawler"
                )
            if not readonly:
                cls._configure(conn)
        except sqlite3.Error as exc:
            conn.close()
            _unlock(writer)
            raise ResultsStoreError(f"{db}: {exc}") from exc
        except BaseException:
            conn.close()
            _unlock(writer)
            raise
        store = cls(folder, conn, campaign)
        store._readonly = readonly
        store._writer_fd = writer
        return store

    @staticmethod
    def _connect_to(db: Path, readonly: bool) -> sqlite3.Connection:
        try:
            if not readonly or (os.access(db.parent, os.W_OK | os.X_OK) and os.access(db, os.W_OK)):
                # A connection that may write but does not: the last one to close removes the -wal
                # and -shm files, so reading a finished folder leaves it as it was.
                return _connect(db)
            conn = _connect(db, readonly=True)
            try:
                conn.execute("SELECT 1 FROM meta LIMIT 1").fetchone()
                return conn
            except sqlite3.OperationalError:
                # A WAL database in a folder we cannot write (no -shm to share): read it as it is.
                # Nothing can be writing to it, since no writer could make its -shm either.
                conn.close()
                return _connect(db, readonly=True, immutable=True)
        except sqlite3.Error as exc:
            raise ResultsStoreError(f"{db}: cannot open it: {exc}") from exc

    @staticmethod
    def _configure(conn: sqlite3.Connection) -> None:
        mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
        if str(mode).lower() != "wal":  # e.g. a filesystem without shared memory: a rollback journal
            conn.execute("PRAGMA journal_mode = DELETE")
        conn.execute("PRAGMA synchronous = FULL")
        conn.execute("PRAGMA foreign_keys = ON")

    def replace_campaign(self, campaign: dict[str, Any]) -> None:
        """Write a corrected campaign.json (atomically: the old one stays until the new is whole).
        For what does not decide a trial (the paper's figures); the caller checks that."""
        if self._readonly:
            raise ResultsStoreError(f"{self.folder}: opened to read only")
        try:
            text = json.dumps(campaign, indent=2, allow_nan=False) + "\n"
        except (TypeError, ValueError) as exc:
            raise ResultsStoreError(f"campaign is not JSON-serialisable: {exc}") from exc
        _write_atomically(self.folder / CAMPAIGN_FILE, text)
        self._campaign = json.loads(text)

    # -- reading and writing -----------------------------------------------------------------------

    @property
    def campaign(self) -> dict[str, Any]:
        """The campaign spec as given to `create` (as read back from campaign.json)."""
        return self._campaign

    @property
    def meta(self) -> dict[str, str]:
        """The `meta` table: schema_version, created_at, software_version."""
        with self._lock:
            return {r["key"]: r["value"] for r in self._db.execute("SELECT key, value FROM meta")}

    @property
    def _db(self) -> sqlite3.Connection:
        if self._conn is None:
            raise ResultsStoreError(f"{self.folder}: the results store is closed")
        return self._conn

    def record(
        self,
        key: str,
        case: str,
        result: TrialResult,
        *,
        started_at: datetime,
        wall_s: float,
        rrd: str | None,
        replace_failed: bool = False,
    ) -> dict[str, Any]:
        """Commit one ended trial; returns its row as stored. An aborted trial recorded earlier under
        `key` is replaced (its `attempt` counts on), and so is a faulted one with `replace_failed`
        (`--retry-failed`); a trial under a key that is already done is an error."""
        row = self._row(key, case, result, started_at=started_at, wall_s=wall_s, rrd=rrd)
        names = ", ".join(row)
        marks = ", ".join("?" for _ in row)
        with self._lock:
            db = self._db
            db.execute("BEGIN IMMEDIATE")
            try:
                old = db.execute("SELECT status, attempt FROM trials WHERE key = ?", (key,)).fetchone()
                if old is not None:
                    redo = old["status"] == "aborted" or (replace_failed and old["status"] == "fault")
                    if not redo:
                        raise ResultsStoreError(f"trial {key!r} is already recorded as {old['status']}")
                    row["attempt"] = old["attempt"] + 1
                    db.execute("DELETE FROM trials WHERE key = ?", (key,))
                db.execute(f"INSERT INTO trials ({names}) VALUES ({marks})", tuple(row.values()))
                db.execute("COMMIT")
            except BaseException:
                # A Ctrl-C may land after COMMIT returned: then there is nothing to roll back, and the
                # interrupt (not a "no transaction is active" error) is what must reach the caller.
                if db.in_transaction:
                    db.execute("ROLLBACK")
                raise
        return row

    def _row(
        self,
        key: str,
        case: str,
        result: TrialResult,
        *,
        started_at: datetime,
        wall_s: float,
        rrd: str | None,
    ) -> dict[str, Any]:
        spec, loss, device = result.spec, result.loss, result.device
        lost = list(loss.get("telemetry_lost", []))
        received = list(loss.get("telemetry_received", []))
        if rrd is not None:  # inside the folder: relative, so the folder can be moved or copied whole
            try:
                rrd = Path(rrd).resolve().relative_to(self.folder.resolve()).as_posix()
            except ValueError:
                pass
        try:
            spec_json = json.dumps(spec.as_dict(), allow_nan=False)
            device_json = json.dumps(device, allow_nan=False)
            loss_json = json.dumps(loss, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ResultsStoreError(f"trial {key!r}: provenance is not JSON-serialisable: {exc}") from exc
        virtual = device.get("virtual")
        return {
            "key": key,
            "case_name": case,
            "repetition": spec.repetition,
            "attempt": 1,
            "status": result.status,
            "reason": result.reason,
            "spine": spec.spine,
            "stiffness_n_per_mm": spec.stiffness_n_per_mm,
            "phase_deg": spec.phase_deg,
            "frequency_hz": spec.frequency_hz,
            "amplitude_mm": spec.amplitude_mm,
            "duty": spec.duty,
            "course_mm": spec.distance_mm,
            "timeout_s": spec.timeout_s,
            "coupling_per_s": spec.coupling_per_s,
            "alpha_per_s": spec.alpha_per_s,
            "seed": spec.seed,
            "time_s": _num(result.time_s),
            "distance_mm": _num(result.distance_mm),
            "mean_speed_mm_s": _num(result.mean_speed_mm_s),
            "measured_phase_deg": _num(result.measured_phase_deg),
            "mean_current_rear_a": _num(_at(result.mean_current_a, 0)),
            "mean_current_front_a": _num(_at(result.mean_current_a, 1)),
            "rms_current_rear_a": _num(_at(result.rms_current_a, 0)),
            "rms_current_front_a": _num(_at(result.rms_current_a, 1)),
            "energy_j": _num(result.energy_j),
            "cost_of_transport": _num(result.cost_of_transport),
            "slip_rear_mm": _num(_at(result.slip_mm, 0)),
            "slip_front_mm": _num(_at(result.slip_mm, 1)),
            "telemetry_lost_rear": _at(lost, 0),
            "telemetry_lost_front": _at(lost, 1),
            "telemetry_received_rear": _at(received, 0),
            "telemetry_received_front": _at(received, 1),
            "status_lost": loss.get("status_lost"),
            "bad_frames": loss.get("bad_frames"),
            "ack_retries": loss.get("ack_retries"),
            "started_at": _iso_utc(started_at),
            "recorded_at": _iso_utc(datetime.now(UTC)),
            "wall_s": float(wall_s),
            "rrd": rrd,
            "software_version": self._software_version,
            "device_uri": device.get("uri"),
            "device_virtual": None if virtual is None else int(bool(virtual)),
            "firmware": device.get("firmware"),
            "protocol_version": device.get("protocol_version"),
            "schema_hash": device.get("schema_hash"),
            "spec_json": spec_json,
            "device_json": device_json,
            "loss_json": loss_json,
        }

    def done_keys(self) -> set[str]:
        """Keys of trials that ended (completed, timeout or fault): --resume skips these."""
        marks = ", ".join("?" for _ in DONE_STATUSES)
        with self._lock:
            cur = self._db.execute(f"SELECT key FROM trials WHERE status IN ({marks})", DONE_STATUSES)
            return {r[0] for r in cur}

    def ended_rows(self, *, retry_failed: bool = False) -> dict[str, dict[str, Any]]:
        """The rows of trials that ended, by key (--resume skips these and tells their results to
        the campaign's source); with `retry_failed`, not those that ended in a fault."""
        statuses = tuple(s for s in DONE_STATUSES if not (retry_failed and s == "fault"))
        marks = ", ".join("?" for _ in statuses)
        with self._lock:
            cur = self._db.execute(f"SELECT * FROM trials WHERE status IN ({marks}) ORDER BY id", statuses)
            return {r["key"]: dict(r) for r in cur}

    def rows(self) -> list[dict[str, Any]]:
        """Every trial row as stored (JSON columns as text, NULL as None), oldest first."""
        with self._lock:
            try:
                return [dict(r) for r in self._db.execute("SELECT * FROM trials ORDER BY id")]
            except sqlite3.DatabaseError as exc:  # a damaged file: say so, do not guess
                raise ResultsStoreError(
                    f"{self.folder / DATABASE_FILE}: cannot read the trials: {exc}"
                ) from exc

    def export_csv(self, path: Path | None = None) -> Path:
        """Write the scalar columns of every trial to a CSV (default: results.csv in the folder)."""
        path = Path(path) if path is not None else self.folder / CSV_FILE
        cols = ", ".join(CSV_COLUMNS)
        with self._lock:
            table = self._db.execute(f"SELECT {cols} FROM trials ORDER BY id").fetchall()
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            out = csv.writer(fh)
            out.writerow(CSV_COLUMNS)
            for r in table:
                out.writerow(["" if v is None else v for v in r])
        os.replace(tmp, path)
        return path

    # -- closing -----------------------------------------------------------------------------------

    def close(self) -> None:
        """Checkpoint the WAL into results.sqlite and close. Safe to call twice."""
        with self._lock:
            if self._conn is None:
                return
            try:
                if not self._readonly:
                    self._conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            except sqlite3.DatabaseError:
                pass  # a reader still holds the WAL: SQLite checkpoints it later
            self._conn.close()
            self._conn = None
            _unlock(self._writer_fd)
            self._writer_fd = None

    def __enter__(self) -> ResultsStore:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"ResultsStore({str(self.folder)!r}, kind={self._campaign.get('kind')!r})"
