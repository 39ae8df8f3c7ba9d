"""Campaigns: cases × repetitions (× phases, for a sweep) of crawl trials, validated whole before
the first trial, and the pieces the engine (`trials.engine`) runs them with: a task, running one
task in a worker, a trial's recording, the limits check.

Nothing here knows the sim: a worker is handed a picklable factory that opens a robot.
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
import tomllib
import unicodedata
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from hal.errors import LimitError
from hal.operator import stdin_at_end
from hal.robot import Robot, TelemetryBlock
from trials.spec import TrialSpec, TrialSpecError
from trials.tasks import RobotFactory, Task, TaskOutcome
from trials.trial import TrialResult, run_trial, waveforms_for

__all__ = [
    "MAX_PHASES",
    "MAX_REPS",
    "MAX_TRIALS",
    "Campaign",
    "CampaignError",
    "CampaignStopped",
    "Case",
    "Recorder",
    "aborted_result",
    "builtin_campaign",
    "keep_summary_only",
    "preflight",
    "run_task",
    "summary_points",
]

KINDS = ("table3", "campaign", "sweep-phase", "find-phase", "trial")
# The same caps for a campaign file and for the options: a campaign past them is a typo, and its
# task list alone would take seconds and hundreds of MB before the first trial.
MAX_REPS = 1000
MAX_PHASES = 3600  # a sweep's grid: 0.1° steps over the whole circle
MAX_TRIALS = 100_000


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


MAX_FIT_ORDER = 4  # a Fourier series of order k needs 2k + 1 phases: 4 already wants nine
MAX_SLUG_BYTES = 120  # a case's file names carry its slug, a phase and a repetition: under 255 bytes


def _slug(text: str) -> str:
    """The case name as it keys trials and names their files: letters and digits of any script
    (NFC, so one "é" is one however it was typed), `.`, `=`, `+`, `-`; anything else one `_`."""
    return re.sub(r"[^\w.=+-]+", "_", unicodedata.normalize("NFC", text)).strip("_")


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


@dataclass(frozen=True, slots=True)
class Campaign:
    name: str
    kind: str
    reps: int
    cases: tuple[Case, ...]
    trial_defaults: dict[str, Any] = field(default_factory=dict)
    base_seed: int = 1
    extra: dict[str, Any] = field(default_factory=dict)
    phases_deg: tuple[float, ...] | None = None  # a sweep: every case at each of these phases

    @classmethod
    def from_dict(cls, doc: dict[str, Any], *, source: str = "campaign") -> Campaign:
        known = {"name", "kind", "reps", "base_seed", "trial", "case", "description", "fit_order"}
        unknown = sorted(set(doc) - known)
        if unknown:
            raise CampaignError(f"{source}: unknown key(s) {unknown}; expected {sorted(known)}")
        raw_cases = doc.get("case")
        if not isinstance(raw_cases, list) or not raw_cases:
            raise CampaignError(f"{source}: needs at least one [[case]] table")
        reps = doc.get("reps", 3)
        if not isinstance(reps, int) or isinstance(reps, bool) or not 1 <= reps <= MAX_REPS:
            raise CampaignError(f"{source}: reps must be an integer from 1 to {MAX_REPS}, not {reps!r}")
        base_seed = doc.get("base_seed", 1)
        if (
            not isinstance(base_seed, int)
            or isinstance(base_seed, bool)
            or not 0 <= base_seed <= 2**32 - 1 - reps
        ):
            raise CampaignError(
                f"{source}: base_seed must be an integer from 0 to {2**32 - 1 - reps}, not {base_seed!r}"
            )
        defaults = doc.get("trial", {})
        if not isinstance(defaults, dict):
            raise CampaignError(f"{source}: [trial] must be a table")
        cases = []
        slugs: dict[str, str] = {}
        for i, c in enumerate(raw_cases):
            if not isinstance(c, dict) or "name" not in c:
                raise CampaignError(f"{source}: case {i + 1} needs a name")
            c = dict(c)
            name = str(c.pop("name"))
            paper_t = c.pop("paper_time_s", None)
            paper_i = c.pop("paper_improvement_pct", None)
            for key, value in (("paper_time_s", paper_t), ("paper_improvement_pct", paper_i)):
                if value is not None and not _number(value):
                    raise CampaignError(f"{source}: case {name!r}: {key} must be a number, not {value!r}")
            if paper_t is not None and paper_t <= 0:
                raise CampaignError(
                    f"{source}: case {name!r}: paper_time_s must be positive, not {paper_t!r}"
                )
            # The results folder keys trials (and names recordings) by the case name's slug: two names
            # with one slug would overwrite each other's recordings and never let --resume finish.
            slug = _slug(name)
            if not slug:
                raise CampaignError(f"{source}: case name {name!r} needs a letter or digit")
            if len(slug.encode()) > MAX_SLUG_BYTES:
                raise CampaignError(
                    f"{source}: case name {name[:40]!r}…: {len(slug.encode())} bytes in UTF-8, at most "
                    f"{MAX_SLUG_BYTES} (it names the case's files); shorten it"
                )
            if slug in slugs:
                raise CampaignError(
                    f"{source}: case names {slugs[slug]!r} and {name!r} are too alike (both become "
                    f"{slug!r} in the results folder); rename one"
                )
            slugs[slug] = name
            case = Case(name, c, paper_t, paper_i)
            try:  # validate now, before anything moves
                TrialSpec.from_dict({**defaults, **case.trial})
            except TrialSpecError as exc:
                raise CampaignError(f"{source}: case {name!r}: {exc}") from exc
            cases.append(case)
        if reps * len(cases) > MAX_TRIALS:
            raise CampaignError(
                f"{source}: {reps} repetitions × {len(cases)} cases is more than {MAX_TRIALS:,} trials"
            )
        kind = str(doc.get("kind", "campaign"))
        if kind not in KINDS:
            raise CampaignError(f"{source}: kind {kind!r} is not one of {', '.join(KINDS)}")
        extra: dict[str, Any] = {}
        if "fit_order" in doc:  # the report's phase-response fit (trials.phase_fit): its Fourier order
            order = doc["fit_order"]
            if not isinstance(order, int) or isinstance(order, bool) or not 1 <= order <= MAX_FIT_ORDER:
                raise CampaignError(
                    f"{source}: fit_order must be an integer from 1 to {MAX_FIT_ORDER}, not {order!r}"
                )
            extra["fit_order"] = order
        return cls(
            name=str(doc.get("name", "campaign")),
            kind=kind,
            reps=reps,
            cases=tuple(cases),
            trial_defaults=dict(defaults),
            base_seed=base_seed,
            extra=extra,
        )

    @classmethod
    def from_toml(cls, path: Path) -> Campaign:
        try:
            with open(path, "rb") as f:  # utf-8-sig: a byte-order mark (Windows editors) is not TOML
                doc = tomllib.loads(f.read().decode("utf-8-sig"))
        except OSError as exc:
            raise CampaignError(f"{path}: {exc.strerror or exc}") from exc
        except UnicodeDecodeError as exc:
            raise CampaignError(f"{path}: not UTF-8 text (byte {exc.start}): TOML files are UTF-8") from exc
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

    def with_reps(self, reps: int) -> Campaign:
        """The campaign with `reps` repetitions per case (--reps), within the same caps as a file."""
        if not 1 <= reps <= MAX_REPS:
            raise CampaignError(f"--reps {reps}: must be from 1 to {MAX_REPS}")
        campaign = dataclasses.replace(self, reps=reps)
        campaign._check_size()
        return campaign

    def with_phases(self, phases_deg: Iterable[float]) -> Campaign:
        """A sweep: every case at each of these phases (the phase is no longer a case's field)."""
        phases = tuple(float(p) for p in phases_deg)
        if not phases:
            raise CampaignError("a phase sweep needs at least one phase")
        if len(phases) > MAX_PHASES:
            raise CampaignError(f"{len(phases)} phases is more than {MAX_PHASES} (0.1° steps)")
        campaign = dataclasses.replace(self, phases_deg=phases)
        campaign._check_size()
        return campaign

    def _check_size(self) -> None:
        n = self.reps * len(self.cases) * len(self.phases_deg or (0.0,))
        if n > MAX_TRIALS:
            raise CampaignError(f"{n:,} trials is more than {MAX_TRIALS:,}: use fewer repetitions or phases")

    def tasks(self) -> list[Task]:
        """Every trial, repetition-major (rep 0 of every case, then rep 1, …) so that an interrupted
        campaign has every case at the same depth; repetition r of each case uses seed base_seed + r.
        A sweep runs each case at every phase within a repetition."""
        self._check_size()
        out = []
        phases: tuple[float | None, ...] = self.phases_deg or (None,)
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
                for phase in phases:
                    if phase is None:
                        out.append(Task(f"{_slug(case.name)}#rep{rep}", case.name, spec))
                        continue
                    try:
                        at = spec.replace(phase_deg=phase)
                    except TrialSpecError as exc:
                        raise CampaignError(f"phase {phase:g}: {exc}") from exc
                    out.append(Task(f"{_slug(case.name)}@{phase:g}#rep{rep}", case.name, at))
        if len({t.key for t in out}) != len(out):
            raise CampaignError("two trials of the campaign have one key (phases closer than 0.001°?)")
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
            **({"phases_deg": list(self.phases_deg)} if self.phases_deg is not None else {}),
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


def run_task(factory: RobotFactory, task: Task, recorder: Recorder) -> TaskOutcome:
    """Open a robot, run one trial, record it: what a worker process does (picklable arguments)."""
    started, t0 = datetime.now(UTC), time.monotonic()
    with factory() as robot:
        result = run_trial(robot, task.spec)
    rrd = recorder.record(result, task.key, task.case)
    keep_summary_only(result)  # the parent stores the summary; the telemetry stays here, recorded
    return TaskOutcome(task, result, started, time.monotonic() - t0, rrd)


def keep_summary_only(result: TrialResult) -> None:
    """Drop a recorded trial's telemetry (about 2 MB a trial): the store keeps its summary, the
    recording its traces, and a campaign that held every trial's would grow without bound."""
    n_servos = result.telemetry.position_m.shape[1] if len(result.telemetry) else 2
    result.telemetry = TelemetryBlock.empty(n_servos)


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
    and that each finish can be told (CampaignError), before anything is created or moves."""
    if robot.needs_operator_finish and stdin_at_end():
        raise CampaignError(
            f"{robot.info.uri} has neither odometry nor a finish-line sensor, so the operator's Enter "
            "marks each finish, and stdin is at its end: nobody could press it, and each trial would "
            "wait its whole timeout. Run from a terminal, feed stdin a line per finish, or give the "
            "robot a finish-line sensor (docs/hardware.md; servos: finish=PORT in the URI, docs/servos.md)"
        )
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
