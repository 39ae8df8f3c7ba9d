"""Campaigns: cases × repetitions of crawl trials, run in order on hardware or in parallel on the sim
through any `concurrent.futures.Executor` (local processes, or a Dask cluster's executor), each
trial committed to the results store as it ends.

The runner knows nothing of the sim: it is handed an open robot (run in order) or a picklable
factory that opens one in each worker.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
import time
import tomllib
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, Future, wait
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from hal.errors import LimitError
from hal.robot import Robot, TelemetryBlock
from trials.spec import TrialSpec, TrialSpecError
from trials.store import ResultsStore
from trials.trial import TrialAborted, TrialResult, run_trial, waveforms_for

__all__ = [
    "Campaign",
    "CampaignError",
    "CampaignStopped",
    "Case",
    "Recorder",
    "Task",
    "TaskOutcome",
    "builtin_campaign",
    "preflight",
    "run_campaign",
    "run_task",
]

RobotFactory = Callable[[], Robot]
KINDS = ("table3", "campaign", "sweep-phase", "find-phase", "trial")


class CampaignError(ValueError):
    """A campaign file or option that cannot be run."""


class CampaignStopped(RuntimeError):
    """A fault the robot cannot recover from ended the campaign (everything finished is kept)."""


@dataclass(frozen=True, slots=True)
class Case:
    """One case of a campaign: a name, its trial fields, and the paper's figures if it has them."""

    name: str
    trial: dict[str, Any]
    paper_time_s: float | None = None
    paper_improvement_pct: float | None = None


@dataclass(frozen=True, slots=True)
class Task:
    """One trial to run: its unique key in the results store, its case, and its spec."""

    key: str
    case: str
    spec: TrialSpec


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.=+-]+", "_", text).strip("_")


@dataclass(frozen=True, slots=True)
class Campaign:
    name: str
    kind: str
    reps: int
    cases: tuple[Case, ...]
    trial_defaults: dict[str, Any] = field(default_factory=dict)
    base_seed: int = 1
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, doc: dict[str, Any], *, source: str = "campaign") -> Campaign:
        known = {"name", "kind", "reps", "base_seed", "trial", "case", "description"}
        unknown = sorted(set(doc) - known)
        if unknown:
            raise CampaignError(f"{source}: unknown key(s) {unknown}; expected {sorted(known)}")
        raw_cases = doc.get("case")
        if not isinstance(raw_cases, list) or not raw_cases:
            raise CampaignError(f"{source}: needs at least one [[case]] table")
        reps = doc.get("reps", 3)
        if not isinstance(reps, int) or isinstance(reps, bool) or not 1 <= reps <= 1000:
            raise CampaignError(f"{source}: reps must be an integer from 1 to 1000, not {reps!r}")
        defaults = doc.get("trial", {})
        if not isinstance(defaults, dict):
            raise CampaignError(f"{source}: [trial] must be a table")
        cases = []
        for i, c in enumerate(raw_cases):
            if not isinstance(c, dict) or "name" not in c:
                raise CampaignError(f"{source}: case {i + 1} needs a name")
            c = dict(c)
            name = str(c.pop("name"))
            paper_t = c.pop("paper_time_s", None)
            paper_i = c.pop("paper_improvement_pct", None)
            case = Case(name, c, paper_t, paper_i)
            try:  # validate now, before anything moves
                TrialSpec.from_dict({**defaults, **case.trial})
            except TrialSpecError as exc:
                raise CampaignError(f"{source}: case {name!r}: {exc}") from exc
            cases.append(case)
        if len({c.name for c in cases}) != len(cases):
            raise CampaignError(f"{source}: case names must be unique")
        kind = str(doc.get("kind", "campaign"))
        if kind not in KINDS:
            raise CampaignError(f"{source}: kind {kind!r} is not one of {', '.join(KINDS)}")
        return cls(
            name=str(doc.get("name", "campaign")),
            kind=kind,
            reps=reps,
            cases=tuple(cases),
            trial_defaults=dict(defaults),
            base_seed=int(doc.get("base_seed", 1)),
        )

    @classmethod
    def from_toml(cls, path: Path) -> Campaign:
        try:
            with open(path, "rb") as f:
                doc = tomllib.load(f)
        except OSError as exc:
            raise CampaignError(f"{path}: {exc.strerror or exc}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise CampaignError(f"{path}: {exc}") from exc
        return cls.from_dict(doc, source=str(path))

    def with_trial_overrides(self, overrides: dict[str, Any]) -> Campaign:
        """Every case's trial fields overridden (a --config [trial] table, --set trial.KEY=VALUE)."""
        campaign = dataclasses.replace(self, trial_defaults={**self.trial_defaults, **overrides})
        cases = tuple(
            dataclasses.replace(c, trial={k: v for k, v in c.trial.items() if k not in overrides})
            for c in campaign.cases
        )
        campaign = dataclasses.replace(campaign, cases=cases)
        campaign.tasks()  # validates every case's spec now (CampaignError naming the case)
        return campaign

    def tasks(self) -> list[Task]:
        """Every trial, repetition-major (rep 0 of every case, then rep 1, …) so that an interrupted
        campaign has every case at the same depth; repetition r of each case uses seed base_seed + r."""
        out = []
        for rep in range(self.reps):
            for case in self.cases:
                values = {
                    **self.trial_defaults,
                    **case.trial,
                    "repetition": rep,
                    "seed": self.base_seed + rep,
                }
                try:
                    spec = TrialSpec.from_dict(values)
                except TrialSpecError as exc:
                    raise CampaignError(f"case {case.name!r}: {exc}") from exc
                out.append(Task(f"{_slug(case.name)}#rep{rep}", case.name, spec))
        return out

    def as_dict(self, device: str) -> dict[str, Any]:
        """The campaign as the results store keeps it (campaign.json)."""
        cases = []
        for c in self.cases:
            spec = TrialSpec.from_dict({**self.trial_defaults, **c.trial})
            cases.append(
                {
                    "name": c.name,
                    "spine": spec.spine,
                    "stiffness_n_per_mm": spec.stiffness_n_per_mm,
                    "paper_time_s": c.paper_time_s,
                    "paper_improvement_pct": c.paper_improvement_pct,
                    "trial": spec.as_dict(),
                }
            )
        return {
            "name": self.name,
            "kind": self.kind,
            "device": device,
            "reps": self.reps,
            "base_seed": self.base_seed,
            "trial_defaults": self.trial_defaults,
            "cases": cases,
            **self.extra,
        }


def builtin_campaign(name: str = "table3") -> Campaign:
    """A campaign shipped in the package (`table3`)."""
    text = resources.files("trials").joinpath(f"{name}.toml").read_text(encoding="utf-8")
    return Campaign.from_dict(tomllib.loads(text), source=f"{name}.toml (built in)")


# ------------------------------------------------------------------------------- running


@dataclass(frozen=True, slots=True)
class Recorder:
    """Where each trial's rerun recording goes: off, a file per trial, and/or a live viewer."""

    mode: str = "save"  # off | save | live
    folder: Path | None = None
    live_uri: str | None = None

    def record(self, result: TrialResult, key: str, case: str | None = None) -> str | None:
        if self.mode == "off":
            return None
        from trials.recording import record_trial

        path = self.folder / "rrd" / f"{_slug(key)}.rrd" if self.folder is not None else None
        live = self.live_uri if self.mode == "live" else None
        written = record_trial(result, path, live_uri=live, case_name=case)
        if written is None or self.folder is None:
            return None
        return str(Path(written).relative_to(self.folder))


@dataclass(slots=True)
class TaskOutcome:
    task: Task
    result: TrialResult
    started_at: datetime
    wall_s: float
    rrd: str | None


def run_task(factory: RobotFactory, task: Task, recorder: Recorder) -> TaskOutcome:
    """Open a robot, run one trial, record it: what a worker process does (picklable arguments)."""
    started, t0 = datetime.now(UTC), time.monotonic()
    with factory() as robot:
        result = run_trial(robot, task.spec)
    rrd = recorder.record(result, task.key, task.case)
    return TaskOutcome(task, result, started, time.monotonic() - t0, rrd)


def aborted_result(spec: TrialSpec, reason: str) -> TrialResult:
    nan2 = [math.nan, math.nan]
    return TrialResult(
        status="aborted",
        reason=reason,
        spec=spec,
        time_s=math.nan,
        distance_mm=math.nan,
        mean_speed_mm_s=math.nan,
        measured_phase_deg=math.nan,
        mean_current_a=nan2,
        rms_current_a=nan2,
        energy_j=math.nan,
        cost_of_transport=math.nan,
        slip_mm=nan2,
        telemetry=TelemetryBlock.empty(),
    )


def preflight(robot: Robot, tasks: Iterable[Task]) -> None:
    """Check every task's drive against the robot's limits (LimitError naming the first that fails),
    before anything is created or moves."""
    seen = set()
    for task in tasks:
        s = task.spec
        key = (s.amplitude_mm, s.frequency_hz, s.phase_deg, s.duty, s.coupling_per_s, s.alpha_per_s)
        if key in seen:
            continue
        seen.add(key)
        try:
            waveforms_for(robot, task.spec)
        except LimitError as exc:
            raise LimitError(f"case {task.case!r}: {exc}") from None


def _progress(total: int, desc: str, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(
        total=total, desc=desc, unit="trial", file=sys.stderr, disable=not enabled, dynamic_ncols=True
    )


def run_campaign(
    tasks: Sequence[Task],
    store: ResultsStore,
    *,
    robot: Robot | None = None,
    factory: RobotFactory | None = None,
    executor: Executor | None = None,
    recorder: Recorder | None = None,
    progress: bool = False,
    on_outcome: Callable[[TaskOutcome], None] | None = None,
) -> list[TaskOutcome]:
    """Run the tasks not yet done in `store`; every ended trial is committed as it ends.

    With `robot`, in order on that robot (hardware, and the sim with one worker); with `executor`
    and `factory`, in parallel. Ctrl-C stops the robot, records the trial in hand as aborted (so
    `--resume` repeats it), keeps everything finished, and re-raises KeyboardInterrupt.
    """
    recorder = recorder or Recorder("off")
    done = store.done_keys()
    pending = [t for t in tasks if t.key not in done]
    outcomes: list[TaskOutcome] = []
    bar = _progress(len(tasks), store.campaign.get("name", "campaign"), progress)
    bar.update(len(tasks) - len(pending))

    def commit(o: TaskOutcome) -> None:
        store.record(o.task.key, o.task.case, o.result, started_at=o.started_at, wall_s=o.wall_s, rrd=o.rrd)
        outcomes.append(o)
        bar.update(1)
        if on_outcome is not None:
            on_outcome(o)

    try:
        if executor is None:
            if robot is None:
                raise CampaignError("run_campaign needs a robot, or an executor and a factory")
            for task in pending:
                bar.set_postfix_str(f"{task.case} rep {task.spec.repetition}")
                started, t0 = datetime.now(UTC), time.monotonic()
                try:
                    result = run_trial(robot, task.spec)
                except TrialAborted as stop:
                    commit(TaskOutcome(task, stop.result, started, time.monotonic() - t0, None))
                    raise
                rrd = recorder.record(result, task.key, task.case)
                commit(TaskOutcome(task, result, started, time.monotonic() - t0, rrd))
                if result.status == "fault" and not robot.recover(result.reason):
                    raise CampaignStopped(f"{task.case} rep {task.spec.repetition}: {result.reason}")
        else:
            if factory is None:
                raise CampaignError("a parallel campaign needs a robot factory")
            running: dict[Future[TaskOutcome], Task] = {}
            queue = list(pending)
            try:
                while queue or running:
                    while queue and len(running) < _max_workers(executor):
                        task = queue.pop(0)
                        running[executor.submit(run_task, factory, task, recorder)] = task
                    finished, _ = wait(running, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        task = running.pop(fut)
                        commit(fut.result())
                    bar.set_postfix_str(
                        ", ".join(f"{t.case} rep {t.spec.repetition}" for t in running.values())
                    )
            except KeyboardInterrupt:
                started = datetime.now(UTC)
                for fut, task in running.items():
                    fut.cancel()
                    commit(
                        TaskOutcome(
                            task, aborted_result(task.spec, "interrupted (Ctrl-C)"), started, 0.0, None
                        )
                    )
                raise
    finally:
        bar.close()
        if recorder.mode != "off" and recorder.folder is not None:  # one view of all its trials
            from trials.recording import record_campaign_overview

            record_campaign_overview(recorder.folder, store.rows(), store.campaign)
    return outcomes


def _max_workers(executor: Executor) -> int:
    # Keep a few tasks in flight per worker; never the whole campaign (Ctrl-C cancels cheaply).
    n = getattr(executor, "_max_workers", None)
    return 2 * int(n) if n else 16


def summary_points(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """Phase sweep points: per phase, the completed trials' times and their mean."""
    by_phase: dict[float, list[float]] = {}
    for r in rows:
        if r["status"] == "completed" and r.get("time_s") is not None:
            by_phase.setdefault(round(float(r["phase_deg"]), 6), []).append(float(r["time_s"]))
    return [
        {"phase_deg": p, "times_s": ts, "mean_time_s": float(np.mean(ts))}
        for p, ts in sorted(by_phase.items())
    ]
