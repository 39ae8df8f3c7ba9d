"""The one campaign engine: whatever proposes the trials, this runs them.

A `TrialSource` (`trials.tasks`) proposes trials and is told how each ended. A fixed list
(`FixedList`: Table 3, a campaign file, a phase sweep, one trial) proposes everything at once; an
adaptive source (the phase search in `trials.phase`) proposes its next trial(s) from the results so
far. The engine does the rest, once, for every kind of campaign:

- in order on one open robot (hardware, or the sim with one worker), or in parallel through any
  `concurrent.futures.Executor` (local processes, or a Dask cluster's executor) with a picklable
  robot factory;
- commits every trial to the results store the moment it ends, and records its rerun recording;
- `--resume`: a proposed trial whose key the store holds as ended is not run again, its stored row
  is told to the source instead (so an adaptive source makes the same choices from the same data);
- fault recovery (`robot.recover`), or `CampaignStopped` when the robot cannot go on;
- Ctrl-C / SIGTERM: the robot stopped, the trials in hand recorded as aborted, KeyboardInterrupt
  re-raised; worker processes die with their parent;
- a progress bar from the first second.

`CampaignRun` wraps a campaign around it: checks every drive against the robot's limits, makes
(or continues) the results folder only then, runs, and exports the CSV.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from hal.robot import Robot
from hal.signals import check_stop, deferred_stops, stop_on_signals
from trials.campaign import (
    CampaignError,
    CampaignStopped,
    Recorder,
    aborted_result,
    keep_summary_only,
    preflight,
    run_task,
)
from trials.store import ResultsStore, ResultsStoreError, claim_folder
from trials.tasks import RobotFactory, Task, TaskOutcome, TrialSource
from trials.trial import TrialAborted, run_trial

__all__ = [
    "CampaignRun",
    "executor_for",
    "run_source",
]


# ------------------------------------------------------------------------------- workers


def _die_with_parent(parent_pid: int) -> None:
    """In a worker process: leave Ctrl-C to the parent (it cancels and records what was in hand),
    take SIGTERM's default, and exit as soon as the parent is gone, even after its kill -9."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGHUP, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            pr_set_pdeathsig = 1
            ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGKILL))

    def watch() -> None:  # everywhere, and in case the fork came from a thread that has since ended
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    if os.getppid() != parent_pid:
        os._exit(1)


@contextlib.contextmanager
def executor_for(workers: int, dask: str | None = None) -> Iterator[Executor | None]:
    """A process pool of `workers` (or a Dask cluster's executor at `dask`); None: run in order.
    ConnectionError if the Dask scheduler cannot be reached."""
    if dask:
        from distributed import Client

        # How long to keep trying a scheduler that does not answer: 10 s, unless Dask's own setting
        # for it is in the environment (the tests of an unreachable scheduler use 1 s).
        timeout = os.environ.get("DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT", "10s")
        try:
            client = Client(dask, timeout=timeout)  # type: ignore[no-untyped-call]
        except (OSError, ValueError, TypeError) as exc:
            raise ConnectionError(f"--dask {dask}: cannot reach the scheduler: {exc}") from exc
        try:
            yield client.get_executor()  # type: ignore[no-untyped-call]
        finally:
            client.close()  # type: ignore[no-untyped-call]
        return
    if workers <= 1:
        yield None
        return
    pool = ProcessPoolExecutor(max_workers=workers, initializer=_die_with_parent, initargs=(os.getpid(),))
    try:
        yield pool
    except BaseException:
        # Interrupted or failed: do not wait for the trials in the workers; they were recorded as aborted.
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in list((getattr(pool, "_processes", None) or {}).values()):  # no public API to end them
            proc.terminate()
        raise
    else:
        pool.shutdown(wait=True)


def _in_flight(executor: Executor) -> int:
    # Keep a few tasks in flight per worker; never the whole campaign (Ctrl-C cancels cheaply).
    n = getattr(executor, "_max_workers", None)
    return 2 * int(n) if n else 16


def _workers(executor: Executor) -> int:
    n = getattr(executor, "_max_workers", None)
    return int(n) if n else 8


# ------------------------------------------------------------------------------- running


def _progress(total: int, desc: str, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(
        total=total, desc=desc, unit="trial", file=sys.stderr, disable=not enabled, dynamic_ncols=True
    )


def _label(task: Task) -> str:
    return f"{task.case} rep {task.spec.repetition}"


def run_source(
    source: TrialSource,
    store: ResultsStore,
    *,
    robot: Robot | None = None,
    factory: RobotFactory | None = None,
    executor: Executor | None = None,
    recorder: Recorder | None = None,
    progress: bool = False,
    retry_failed: bool = False,
    on_outcome: Callable[[TaskOutcome], None] | None = None,
    bar: Any = None,
) -> list[TaskOutcome]:
    """Run what `source` proposes, skipping (and telling it) the trials `store` holds as ended.

    With `robot`, in order on that robot; with `executor` and `factory`, in parallel. Every ended
    trial is committed as it ends. Ctrl-C stops the robot, records the trials in hand as aborted
    (so `--resume` repeats them), keeps everything finished, and re-raises KeyboardInterrupt.
    `retry_failed`: trials that ended in a fault are run again (their row replaced, attempt + 1).
    """
    recorder = recorder or Recorder("off")
    if executor is None and robot is None:
        raise CampaignError("run_source needs a robot, or an executor and a factory")
    if executor is not None and factory is None:
        raise CampaignError("a parallel campaign needs a robot factory")
    ended = store.ended_rows(retry_failed=retry_failed)
    outcomes: list[TaskOutcome] = []
    own_bar = bar is None
    bar = (
        bar
        if bar is not None
        else _progress(source.total, str(store.campaign.get("name", "campaign")), progress)
    )
    running: dict[Future[TaskOutcome], Task] = {}

    def commit(o: TaskOutcome) -> None:
        row = store.record(
            o.task.key,
            o.task.case,
            o.result,
            started_at=o.started_at,
            wall_s=o.wall_s,
            rrd=o.rrd,
            replace_failed=retry_failed,
        )
        outcomes.append(o)
        bar.update(1)
        if on_outcome is not None:
            on_outcome(o)
        if o.result.status != "aborted":
            source.tell(o.task, row)

    def proposals(slots: int) -> list[Task]:
        """The next trials to run, telling the source at once about those already ended."""
        while True:
            batch = source.propose(slots)
            fresh = []
            for task in batch:
                if task.key in ended:
                    bar.update(1)
                    source.tell(task, ended[task.key])
                else:
                    fresh.append(task)
            if fresh or not batch:
                return fresh

    def run_there(task: Task) -> Future[TaskOutcome]:
        assert executor is not None and factory is not None
        return executor.submit(run_task, factory, task, recorder)

    def run_here(task: Task) -> None:
        assert robot is not None
        check_stop()  # between trials: a stop signal that arrived where it could not be raised
        bar.set_postfix_str(_label(task))
        started, t0 = datetime.now(UTC), time.monotonic()
        try:
            result = run_trial(robot, task.spec)
        except TrialAborted as stop:
            commit(TaskOutcome(task, stop.result, started, time.monotonic() - t0, None))
            raise
        rrd = recorder.record(result, task.key, task.case)
        keep_summary_only(result)  # recorded, and stored next: as a worker does
        commit(TaskOutcome(task, result, started, time.monotonic() - t0, rrd))
        if result.status == "fault" and not robot.recover(result.reason):
            raise CampaignStopped(f"{_label(task)}: {result.reason}")

    try:
        if executor is None:
            while batch := proposals(1):
                for task in batch:
                    run_here(task)
        else:
            limit = _in_flight(executor)
            try:
                while True:
                    if len(running) < limit:
                        for task in proposals(limit - len(running)):
                            running[run_there(task)] = task
                    if not running:
                        break
                    finished, _ = wait(running, timeout=0.2, return_when=FIRST_COMPLETED)
                    check_stop()
                    for fut in [f for f in running if f in finished]:  # in submission order
                        task = running.pop(fut)
                        commit(fut.result())
                    bar.set_postfix_str(", ".join(_label(t) for t in running.values()))
            except KeyboardInterrupt:
                started = datetime.now(UTC)
                for fut, task in running.items():
                    fut.cancel()
                    commit(
                        TaskOutcome(
                            task, aborted_result(task.spec, "interrupted (Ctrl-C)"), started, 0.0, None
                        )
                    )
                running.clear()
                raise
    finally:
        if own_bar:
            bar.close()
        if recorder.mode != "off" and recorder.folder is not None:  # one view of all its trials
            from trials.overview import record_campaign_overview

            record_campaign_overview(recorder.folder, store.rows(), store.campaign)
    return outcomes


PAPER_KEYS = ("paper_time_s", "paper_improvement_pct")  # what a case says of the paper, not of its trials


def _decides(key: str, campaign: dict[str, Any]) -> Any:
    """`campaign[key]` as far as it decides the trials: the cases without the paper's figures, which
    only the report reads (so correcting one does not stop a --resume)."""
    value = campaign.get(key)
    if key != "cases" or not isinstance(value, list):
        return value
    return [{k: v for k, v in c.items() if k not in PAPER_KEYS} if isinstance(c, dict) else c for c in value]


@dataclass(slots=True)
class CampaignRun:
    """One campaign into one results folder: limits checked, the folder made (or continued), the
    trials run by the engine, the CSV exported. `folder` and `store` say what exists so far, so that
    a caller's error message names a results folder only when there is one."""

    campaign_doc: dict[str, Any]
    source: TrialSource
    factory: RobotFactory
    out: Path | None = None  # None: a new folder beside `default_out` (never one that exists)
    default_out: Path = Path("runs") / "campaign"
    resume: bool = False
    retry_failed: bool = False
    workers: int = 1  # > 1: in parallel (only where the factory's robots may run side by side)
    dask: str | None = None
    recorder_mode: str = "save"
    live_uri: str | None = None
    progress: bool = False
    folder: Path | None = None
    store: ResultsStore | None = None

    def _open_store(self) -> ResultsStore:
        if self.resume:
            if self.out is None:
                raise ResultsStoreError("--resume needs --out DIR (the folder to continue)")
            store = ResultsStore.open(self.out)
            old, new = store.campaign, self.campaign_doc
            same = (
                "cases",
                "reps",
                "base_seed",
                "trial_defaults",
                "device",
                "sim_params",
                "phases_deg",
                "search",
            )
            # a folder from before the search was kept in campaign.json: its search was the default one
            differs = [
                k
                for k in same
                if _decides(k, old) != _decides(k, new) and not (k == "search" and k not in old)
            ]
            if differs:
                store.close()
                raise ResultsStoreError(
                    f"{self.out}: --resume needs the same campaign as the one started there "
                    f"(it differs in {', '.join(differs)})"
                )
            if old.get("cases") != new.get("cases"):  # only the paper's figures: a typo corrected
                try:
                    store.replace_campaign({**old, "cases": new.get("cases")})
                except ResultsStoreError:
                    store.close()
                    raise
                print(f"crawler: {self.out}: the paper's figures in campaign.json updated", file=sys.stderr)
            self.folder = self.out
            return store
        folder = claim_folder(
            self.out if self.out is not None else self.default_out, exact=self.out is not None
        )
        self.folder = folder
        return ResultsStore.create(folder, self.campaign_doc)

    def run(self) -> ResultsStore:
        """Run the campaign; the open store (the caller closes it). On any error the store is
        closed with its CSV exported, and the error re-raised."""
        bar = _progress(self.source.total, str(self.campaign_doc.get("name", "campaign")), self.progress)
        try:
            workers = min(self.workers, max(1, self.source.total))  # no idle processes to start
            with stop_on_signals(), executor_for(workers, self.dask) as executor:
                if executor is not None:
                    with self.factory() as probe:
                        preflight(probe, self.source.planned())
                    with deferred_stops():  # a folder is made whole or not at all
                        self.store = self._open_store()
                    run_source(
                        self.source,
                        self.store,
                        factory=self.factory,
                        executor=executor,
                        recorder=Recorder(self.recorder_mode, self.folder, self.live_uri),
                        retry_failed=self.retry_failed,
                        bar=bar,
                    )
                else:
                    with self.factory() as robot:
                        preflight(robot, self.source.planned())  # before the folder is made or anything moves
                        with deferred_stops():  # a folder is made whole or not at all
                            self.store = self._open_store()
                        run_source(
                            self.source,
                            self.store,
                            robot=robot,
                            recorder=Recorder(self.recorder_mode, self.folder, self.live_uri),
                            retry_failed=self.retry_failed,
                            bar=bar,
                        )
            self.store.export_csv()
        except BaseException:
            if self.store is not None:
                try:
                    with contextlib.suppress(OSError, ResultsStoreError):
                        self.store.export_csv()
                finally:
                    self.store.close()
            raise
        finally:
            bar.close()
        return self.store
