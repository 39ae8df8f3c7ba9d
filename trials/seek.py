"""The best phase in one run: extremum seeking of the phase difference while the robot crawls.

The seeker holds an estimate of the best phase (the centre) and dithers the commanded phase around
it in a square wave of three levels, centre, centre + a, centre − a. At each level it waits
`settle_cycles` drive cycles for the gait to follow the new phase (the oscillator's coupling moves
the phase without a jump), then measures the crawl speed over `hold_cycles` whole cycles from the
robot's own distance (odometry): the mean distance over the last cycle minus the mean over the
first, over the time between them, which a periodic gait leaves unbiased. From the three speeds
it takes the response's slope g and curvature h at the centre and steps the centre by Newton's
−g/h where the response bends down, uphill by a where it does not, never further than a (the
span it measured). The dither starts wide (`dither_deg`: a wide dither sees past the ripples of a
spring spine's response) and halves whenever a step is under half of it, down to
`dither_min_deg`. The run is at rest when `settled_iterations` iterations in a row at the
smallest dither step by less than half of it. Those levels decided to stop, so the answer does
not come from them: they say where to centre a fresh stretch (centre, ±a, ±a/2) and how many
levels it needs (Stein's two stages), and one quadratic fitted to that stretch alone gives the
settled phase (its vertex) and its 95 % interval (Fieller's). A stretch that cannot place the
top, or whose top lies off its centre, plans the next one (at most four: then the verdict is "too
noisy"); a budget that ends before an answer's stretch is whole leaves "not settled", not a phase.

Everything here but `run_seek` is arithmetic on measured speeds (no I/O): a resumed run replays
the levels its folder recorded through a new seeker and carries on from the same state.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

import firmware_protocol as fp
from hal.errors import HalError, TelemetryTimeout
from hal.robot import Robot, Spine, TelemetryBlock, WaveformCommand
from hal.signals import check_stop
from hal.sim_robot import SimRobot
from trials.seek_settings import SeekError, SeekSettings
from trials.spec import TrialSpec
from trials.stats import t975
from trials.trial import waveforms_for

__all__ = [
    "Iteration",
    "Level",
    "PhaseSeeker",
    "SeekError",
    "SeekOutcome",
    "SeekRun",
    "SeekSettings",
    "check_robot",
    "measures_distance",
    "run_seek",
]

Status = Literal["settled", "not settled", "too noisy", "fault"]
PATTERN = (0, 1, -1)  # the dither's levels, in units of its amplitude
WARMUP_S = 1.0  # the soft start (α = 5/s) before the first level's settling cycles
DEVICE_CHUNK_S = 0.25  # a device's robot time passes in real time: Ctrl-C and faults between chunks
RECORD_RATE_HZ = 200.0  # the telemetry kept for the recording: plenty for a 2 Hz gait
MIN_STRETCH = 8  # levels an answer is drawn from: five degrees of freedom for the scatter at least
MAX_STRETCH = 40  # … and at most (about 90 s of crawl on the default drive)
TARGET = 0.5  # the answer's stretch is sized to place the top within ± this much of the dither
MAX_ROUNDS = 4  # answer stretches at most, each planned by the one before
# a fitted top: its vertex (unwrapped °), Fieller's 95 % interval (None: open), the fit's figures
Fit = tuple[float, tuple[float, float] | None, dict[str, float]]


@dataclass(frozen=True, slots=True)
class Level:
    """One phase held: where, around which centre, and the speed measured there."""

    iteration: int
    phase_deg: float  # unwrapped: the centre plus the dither, not reduced to 0..360
    centre_deg: float
    dither_deg: float
    kind: Literal["seek", "survey"]
    start_s: float  # the hold window on the run's clock (the settling cycles come before it)
    end_s: float
    speed_mm_s: float

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True, slots=True)
class Iteration:
    """One round of the three levels and the step it led to."""

    index: int
    centre_deg: float
    dither_deg: float
    speeds_mm_s: tuple[float, float, float]  # at centre, centre + a, centre − a
    gradient: float  # mm/s per degree
    curvature: float  # mm/s per degree²
    step_deg: float
    end_s: float


@dataclass(frozen=True, slots=True)
class SeekOutcome:
    """The answer: the settled phase and its interval, or why there is none."""

    status: Status
    phase_deg: float  # the settled phase (0..360); where the centre was left when not settled
    ci_deg: tuple[float, float] | None  # an arc around it: may run below 0 or past 360
    speed_mm_s: float  # measured over the last stretch at the phase held nearest the centre
    reason: str = ""
    fit: dict[str, float] = field(default_factory=dict)


def _fit_top(levels: Sequence[Level]) -> Fit | None:
    """The vertex of a quadratic fitted to (phase, speed), and its 95 % interval by Fieller's
    method: the phases x where the fitted slope b1 + 2·b2·x is not told from zero, given the
    coefficients' covariance from the scatter about the fit. Unlike a standard error of −b1/2b2
    (the delta method), it widens, and opens (None), as the bend b2 fades into the scatter. None
    where no quadratic can be fitted (fewer than three phases, or no residual to judge by)."""
    phases = np.array([lv.phase_deg for lv in levels])
    speeds = np.array([lv.speed_mm_s for lv in levels])
    if len(set(np.round(phases, 9))) < 3 or len(levels) < 4:
        return None
    x0 = float(np.mean(phases))
    x = phases - x0
    design = np.column_stack([np.ones_like(x), x, x * x])
    coef, *_ = np.linalg.lstsq(design, speeds, rcond=None)
    dof = len(levels) - 3
    resid = speeds - design @ coef
    s2 = float(resid @ resid) / dof
    cov = s2 * np.linalg.inv(design.T @ design)
    _, b1, b2 = (float(c) for c in coef)
    if b2 == 0.0:
        return None
    t = t975(dof)
    v11, v12, v22 = float(cov[1, 1]), float(cov[1, 2]), float(cov[2, 2])
    # (b1 + 2 b2 x)² ≤ t² (v11 + 4 x v12 + 4 x² v22): a x² + b x + c ≤ 0
    a = 4.0 * (b2 * b2 - t * t * v22)
    b = 4.0 * (b1 * b2 - t * t * v12)
    c = b1 * b1 - t * t * v11
    disc = b * b - 4.0 * a * c
    interval = None
    if a > 0.0 and disc >= 0.0:
        root = math.sqrt(disc)
        interval = (x0 + (-b - root) / (2.0 * a), x0 + (-b + root) / (2.0 * a))
    grad = (-1.0 / (2.0 * b2), b1 / (2.0 * b2 * b2))  # of the vertex −b1/2b2, by b1 and b2
    var = grad[0] ** 2 * v11 + 2.0 * grad[0] * grad[1] * v12 + grad[1] ** 2 * v22
    info = {
        "curvature": b2,
        "curvature_se": math.sqrt(max(0.0, v22)),
        "vertex_se_deg": math.sqrt(max(0.0, var)),  # the delta method's: a guide to sizing only
        "residual_sd_mm_s": math.sqrt(s2),
        "dof": float(dof),
        "t": t,
    }
    return x0 - b1 / (2.0 * b2), interval, info


class PhaseSeeker:
    """The seeking loop's arithmetic: asks for a phase (`next_phase`), is told the speed measured
    there (`record`), and says when it has settled and where (`outcome`)."""

    def __init__(self, settings: SeekSettings) -> None:
        self.settings = settings
        self.centre = settings.start_deg
        self.dither = settings.dither_deg
        self.levels: list[Level] = []
        self.iterations: list[Iteration] = []
        self._round: list[Level] = []
        self._calm = 0
        self._survey: list[float] = []
        self._stretch_from = 0  # the first level of the last stretch (once calm)
        self.state: Literal["seeking", "surveying", "done"] = "seeking"
        self.settled_after_levels: int | None = None  # levels held until the calm iterations ended
        self.rounds = 0  # survey rounds the answer took (more where the speed scatters)

    def next_phase(self) -> float | None:
        """The next phase to hold (unwrapped degrees), or None when the run is done."""
        if self.state == "done":
            return None
        if self.state == "surveying":
            return self.centre + self._survey[0]
        return self.centre + PATTERN[len(self._round)] * self.dither

    def record(self, speed_mm_s: float, start_s: float, end_s: float) -> Level:
        """The speed held at `next_phase()` from `start_s` to `end_s`; moves the seeker on."""
        phase = self.next_phase()
        if phase is None:
            raise SeekError("the seek is done: nothing more to record")
        if not math.isfinite(speed_mm_s):
            raise SeekError(
                f"no speed measured at {phase % 360:.1f}° (the robot's distance was not measured)"
            )
        kind: Literal["seek", "survey"] = "survey" if self.state == "surveying" else "seek"
        level = Level(len(self.iterations), phase, self.centre, self.dither, kind, start_s, end_s, speed_mm_s)
        self.levels.append(level)
        if kind == "survey":
            self._survey.pop(0)
            if not self._survey:
                self._judge()
            return level
        self._round.append(level)
        if len(self._round) == len(PATTERN):
            self._step()
        return level

    def _step(self) -> None:
        a = self.dither
        v0, vp, vm = (lv.speed_mm_s for lv in self._round)
        g = (vp - vm) / (2.0 * a)
        h = (vp + vm - 2.0 * v0) / (a * a)
        step = -g / h if h < 0.0 else math.copysign(a, g)
        step = max(-a, min(a, step))
        self.iterations.append(
            Iteration(len(self.iterations), self.centre, a, (v0, vp, vm), g, h, step, self._round[-1].end_s)
        )
        self._round = []
        self.centre += step
        s = self.settings
        if abs(step) >= a and a < s.dither_deg:
            self.dither = min(s.dither_deg, 2.0 * a)  # pushing at the span's edge: look wider again
            self._calm = 0
        elif abs(step) < a / 2.0 and a > s.dither_min_deg:
            self.dither = max(s.dither_min_deg, a / 2.0)
            self._calm = 0
        elif a <= s.dither_min_deg and abs(step) < a / 2.0:
            self._calm += 1  # at rest, as far as one round can tell: the surveys judge the rest
        else:
            self._calm = 0
        if self._calm >= s.settled_iterations:
            # At rest: the calm iterations say where the top is; the answer comes from a fresh
            # stretch centred there, of a size fixed in advance, whose scatter never chose it.
            self.state = "surveying"
            self.settled_after_levels = len(self.levels)
            self._plan(self.levels[len(self.levels) - s.settled_iterations * len(PATTERN) :])

    def _plan(self, decision: Sequence[Level]) -> None:
        """Stein's two stages: from the levels just measured (`decision`), where to centre the
        answer's stretch and how many levels it needs to place the top within ±TARGET of the
        dither; the answer then comes from that fresh stretch alone, whatever it shows, so that its
        scatter never chose when to stop."""
        a = self.dither
        top = _fit_top(decision)
        if top is None or top[2]["curvature"] >= 0.0:
            n = MAX_STRETCH  # no bend seen: spend the most, wider if it may be
            self.dither = min(self.settings.dither_deg, 1.5 * a)
        else:
            vertex, _, info = top
            if abs(vertex - self.centre) <= a:
                self.centre = vertex
            need = len(decision) * (info["t"] * info["vertex_se_deg"] / (TARGET * a)) ** 2
            n = min(MAX_STRETCH, max(MIN_STRETCH, math.ceil(need)))
        a = self.dither
        self._stretch_from = len(self.levels)
        ring = (0.0, a, -a, a / 2.0, -a / 2.0)
        self._survey = [ring[i % len(ring)] for i in range(n)]

    def _judge(self) -> None:
        """After the answer's stretch: its verdict stands, unless its top lies off the centre (a
        quadratic fitted off the top is biased by the response's skew there) or it could not place
        the top (the stretch was sized on too little): then that stretch plans another, from
        which alone the answer comes, up to MAX_ROUNDS."""
        self.rounds += 1
        stretch = self.last_stretch()
        top = _fit_top(stretch)
        a = self.dither
        off_centre = top is not None and top[2]["curvature"] < 0.0 and abs(top[0] - self.centre) > a / 2.0
        unsure = self._verdict(top).status != "settled"  # sized on too little: this one sizes the next
        if (off_centre or unsure) and self.rounds < MAX_ROUNDS:
            self._plan(stretch)
            return
        self.state = "done"

    def last_stretch(self) -> list[Level]:
        """The levels since the centre came to rest (the calm iterations, the surveys): what the
        answer is fitted to."""
        return [] if self.state == "seeking" else self.levels[self._stretch_from :]

    def outcome(self) -> SeekOutcome:
        """The settled phase with its interval, or the verdict that there is none (yet)."""
        if self.state == "surveying":  # the budget ended inside the answer's stretch: no answer
            stretch = self.last_stretch()
            return SeekOutcome(
                "not settled",
                self.centre % 360.0,
                None,
                stretch[0].speed_mm_s if stretch else math.nan,
                f"the budget ended {len(stretch)} levels into the answer's stretch of "
                f"{len(stretch) + len(self._survey)}, around {self.centre % 360.0:.1f}°",
            )
        if self.state == "seeking":
            at = [lv.speed_mm_s for lv in self.levels if lv.kind == "seek" and lv.phase_deg == lv.centre_deg]
            return SeekOutcome(
                "not settled",
                self.centre % 360.0,
                None,
                at[-1] if at else math.nan,
                f"the budget ended after {len(self.iterations)} iterations, before the phase settled "
                f"(dither {self.dither:g}°); the centre was left at {self.centre % 360.0:.1f}°",
            )
        return self._verdict(_fit_top(self.last_stretch()))

    def _verdict(self, top: Fit | None) -> SeekOutcome:
        """The answer the last stretch gives, from its fit `top` (`_fit_top`)."""
        stretch = self.last_stretch()
        # the speed there: measured at the phase held nearest the centre, over the last stretch
        nearest = min((abs(lv.phase_deg - self.centre) for lv in stretch), default=math.inf)
        at_centre = [lv.speed_mm_s for lv in stretch if abs(lv.phase_deg - self.centre) <= nearest + 1e-9]
        speed = float(np.mean(at_centre)) if at_centre else math.nan
        span = self.dither
        if top is None:
            return SeekOutcome(
                "too noisy", self.centre % 360.0, None, speed, "the last stretch has no fit yet"
            )
        vertex, interval, info = top
        lo, hi = interval if interval is not None else (-math.inf, math.inf)
        half = max(vertex - lo, hi - vertex)
        fit = {**info, "levels": float(len(stretch)), "rounds": float(self.rounds)}
        shows_top = info["curvature"] < 0.0 and interval is not None
        if not shows_top or not (half <= span and abs(vertex - self.centre) <= span):
            return SeekOutcome(
                "too noisy",
                self.centre % 360.0,
                None,
                speed,
                f"the speed signal is too noisy to place the best phase: over the last stretch "
                f"({len(stretch)} levels around {self.centre % 360.0:.1f}°) the speed's curvature is "
                f"{info['curvature']:.2e} ± {info['t'] * info['curvature_se']:.2e} mm/s per deg² and the "
                f"top within ±{half:.1f}° against a ±{span:g}° dither (scatter "
                f"{info['residual_sd_mm_s']:.3g} mm/s); give it longer (--duration), hold more cycles "
                f"(--hold) or dither wider (--dither-min)",
                fit,
            )
        best = vertex % 360.0 if round(vertex % 360.0, 3) < 360.0 else 0.0
        return SeekOutcome("settled", best, (best - (vertex - lo), best + (hi - vertex)), speed, "", fit)


@dataclass(slots=True)
class SeekRun:
    """A whole seek: the seeker's record, the outcome, and the telemetry kept for the recording."""

    spec: TrialSpec
    settings: SeekSettings
    seeker: PhaseSeeker
    outcome: SeekOutcome
    telemetry: TelemetryBlock
    cycles: float  # drive cycles of this run's crawl (a resumed run's own)
    settled_after_cycles: float | None  # from the first start: the warm-up and every level before
    distance_mm: float
    duration_s: float
    device: dict[str, Any]
    resumed_levels: int = 0


def measures_distance(robot: Robot) -> bool:
    """Whether the robot reports the distance it has crawled (the sim, or a device with odometry)."""
    return isinstance(robot, SimRobot) or bool(robot.info.capabilities & fp.Capability.ODOMETRY)


def check_robot(robot: Robot, spec: TrialSpec, phase_deg: float) -> WaveformCommand:
    """What a seek asks of `robot` before anything moves: odometry (SeekError) and the drive within
    its limits (LimitError); the drive at `phase_deg`."""
    if not measures_distance(robot):
        raise SeekError(
            f"{robot.info.uri} reports no odometry: seek-phase steers by the distance the robot "
            "measures while it crawls; find-phase times whole trials instead"
        )
    return waveforms_for(robot, spec.replace(phase_deg=phase_deg % 360.0))


def _cycle_speed(tel: TelemetryBlock, start_s: float, period_s: float, cycles: int) -> float:
    """Speed over `cycles` whole drive cycles from `start_s`: the last cycle's mean distance minus
    the first's, over the cycles between them (mm/s). NaN where a cycle has no distance."""
    means = []
    d = tel.distance_m
    for k in (0, cycles - 1):
        lo, hi = start_s + k * period_s, start_s + (k + 1) * period_s
        sel = (tel.time_s >= lo) & (tel.time_s < hi) & np.isfinite(d)
        if not sel.any():
            return math.nan
        means.append(float(np.mean(d[sel])))
    return (means[1] - means[0]) / ((cycles - 1) * period_s) * 1e3


def run_seek(
    robot: Robot,
    spec: TrialSpec,
    settings: SeekSettings,
    *,
    duration_s: float,
    distance_mm: float = math.inf,
    replay: Sequence[dict[str, Any]] = (),
    on_level: Callable[[Level, PhaseSeeker], None] | None = None,
) -> SeekRun:
    """Seek the best phase on `robot` within `duration_s` of crawl and `distance_mm` of course.
    `replay`: the levels a folder recorded before an interruption, fed to the seeker first. The
    robot is stopped on every way out; a fault ends the run with status "fault", Ctrl-C re-raises
    after `on_level` has seen every finished level."""
    seeker = PhaseSeeker(settings)
    for i, row in enumerate(replay):
        want = seeker.next_phase()
        if want is None or not math.isclose(want, float(row["phase_deg"]), abs_tol=1e-6):
            raise SeekError(
                f"level {i} of the folder was held at {row['phase_deg']}°, where these settings ask for "
                f"{want}°: it was recorded with other settings"
            )
        seeker.record(float(row["speed_mm_s"]), float(row["start_s"]), float(row["end_s"]))
    first = seeker.next_phase()
    if first is None:
        raise SeekError("that run has already finished: its answer is in its folder's seek.json")
    start_cmd = check_robot(robot, spec, first)
    period = 1.0 / spec.frequency_hz
    spine = Spine("rigid") if spec.spine == "rigid" else Spine("spring", spec.stiffness_n_per_mm)
    in_process = isinstance(robot, SimRobot)
    kept: list[TelemetryBlock] = []
    status: Status | None = None
    reason = ""
    clock = [0.0]  # the run's clock: the end of the last telemetry received
    covered = [0.0]

    def advance(seconds: float) -> TelemetryBlock:
        blocks = []
        left = seconds
        while left > 1e-9:
            step = seconds if in_process else min(DEVICE_CHUNK_S, left)
            blk = robot.advance(step)
            check_stop()
            left -= step
            if len(blk):
                blocks.append(blk)
                clock[0] = float(blk.time_s[-1])
                if np.isfinite(blk.distance_m[-1]):
                    covered[0] = float(blk.distance_m[-1]) * 1e3
        tel = TelemetryBlock.concat(blocks)
        if len(tel) > 1:
            step_s = max(float(np.median(np.diff(tel.time_s))), 1e-6)
            kept.append(tel.take(slice(None, None, max(1, round(1.0 / (RECORD_RATE_HZ * step_s))))))
        elif len(tel):
            kept.append(tel)
        return tel

    def until(end_s: float) -> TelemetryBlock:
        """Advance until the telemetry reaches `end_s` on the run's clock: a device hands over what
        has arrived, which may stop short of the time asked, and a cycle measured in part is biased."""
        parts: list[TelemetryBlock] = []
        for _ in range(1000):
            if clock[0] >= end_s - 1e-3:
                return TelemetryBlock.concat(parts)
            parts.append(advance(max(end_s - clock[0], 0.01)))
        raise TelemetryTimeout(f"the robot's telemetry did not reach {end_s:.2f} s of the run")

    level_s = settings.level_cycles * period
    robot.place(spine, spec.seed)
    try:
        robot.start(start_cmd)
        advance(WARMUP_S)
        last_speed = covered[0] / clock[0] if clock[0] > 0 else 0.0  # mm/s, until a level measures it
        while (phase := seeker.next_phase()) is not None:
            spent = clock[0] + level_s
            projected = covered[0] + 1.1 * max(last_speed, 0.0) * level_s
            if spent > duration_s or projected > distance_mm:
                break
            robot.retarget(waveforms_for(robot, spec.replace(phase_deg=phase % 360.0)))
            settling = advance(settings.settle_cycles * period)
            start = clock[0]
            held = TelemetryBlock.concat([settling, until(start + settings.hold_cycles * period)])
            speed = _cycle_speed(held, start, period, settings.hold_cycles)
            if not math.isfinite(speed):
                raise TelemetryTimeout(f"no distance from the robot while it held {phase % 360:.1f}°")
            level = seeker.record(speed, start, clock[0])
            last_speed = speed
            if on_level is not None:
                on_level(level, seeker)
        if in_process:
            robot.estop()  # nothing to protect in process, and nobody reads the wind-down
        else:
            robot.stop()
    except HalError as exc:  # a fault, a lost link, telemetry that stopped: the run ends here
        status, reason = "fault", f"{type(exc).__name__}: {exc} ({robot.safe_stop()})"
    except BaseException:  # Ctrl-C, or anything else (a full disk under on_level): stop, then go on out
        robot.safe_stop()
        raise
    outcome = seeker.outcome()
    if status is not None:
        outcome = SeekOutcome(status, outcome.phase_deg, None, outcome.speed_mm_s, reason)
    settled = seeker.settled_after_levels
    return SeekRun(
        spec=spec,
        settings=settings,
        seeker=seeker,
        outcome=outcome,
        telemetry=TelemetryBlock.concat(kept),
        cycles=clock[0] / period,
        settled_after_cycles=None if settled is None else WARMUP_S / period + settled * settings.level_cycles,
        distance_mm=covered[0],
        duration_s=clock[0],
        device=robot.info.as_dict(),
        resumed_levels=len(replay),
    )
