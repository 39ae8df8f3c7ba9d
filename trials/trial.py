"""Running one crawl trial on any `hal` robot, and what it measured.

place → synchronized start → crawl until the course is covered (or the timeout) → soft stop. The
crawl time is where the robot's distance crosses the course length, interpolated between samples.
Every figure is computed from telemetry, not echoed from the command.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from hal.errors import DeviceFault, HalError, LinkError, TelemetryTimeout
from hal.robot import Robot, Spine, TelemetryBlock, WaveformCommand
from hal.signals import check_stop
from hal.sim_robot import SimRobot
from trials.spec import TrialSpec

__all__ = [
    "TrialAborted",
    "TrialResult",
    "crossing_phase_deg",
    "measured_phase_deg",
    "run_trial",
    "waveforms_for",
]

Status = Literal["completed", "timeout", "fault", "aborted"]
CHUNK_S = 0.25
SIM_CHUNK_S = 2.0
SUPPLY_VOLTAGE_V = 6.0  # the paper holds the supply constant; the servo rail of the robot and the sim


@dataclass(slots=True)
class TrialResult:
    """What one trial measured. NaN where the robot does not measure a figure."""

    status: Status
    reason: str
    spec: TrialSpec
    time_s: float
    distance_mm: float
    mean_speed_mm_s: float
    measured_phase_deg: float
    mean_current_a: list[float]
    rms_current_a: list[float]
    energy_j: float
    cost_of_transport: float
    slip_mm: list[float]
    telemetry: TelemetryBlock = field(repr=False)
    loss: dict[str, Any] = field(default_factory=dict)
    device: dict[str, Any] = field(default_factory=dict)
    rrd: str | None = None

    def as_dict(self) -> dict[str, Any]:
        """The trial's JSON shape (DESIGN.md), with `spec` holding the values it actually ran with."""

        def num(x: float) -> float | None:
            return None if x is None or not math.isfinite(x) else round(float(x), 6)

        return {
            "status": self.status,
            "reason": self.reason,
            "time_s": num(self.time_s),
            "distance_mm": num(self.distance_mm),
            "mean_speed_mm_s": num(self.mean_speed_mm_s),
            "measured_phase_deg": num(self.measured_phase_deg),
            "mean_current_a": [num(x) for x in self.mean_current_a],
            "rms_current_a": [num(x) for x in self.rms_current_a],
            "energy_j": num(self.energy_j),
            "cost_of_transport": num(self.cost_of_transport),
            "slip_mm": [num(x) for x in self.slip_mm],
            "loss": self.loss,
            "device": self.device,
            "rrd": self.rrd,
            "spec": self.spec.as_dict(),
        }


class TrialAborted(KeyboardInterrupt):
    """Ctrl-C during a trial: the robot was stopped; `result` is the trial, marked aborted."""

    def __init__(self, result: TrialResult) -> None:
        super().__init__(result.reason)
        self.result = result


def measured_phase_deg(
    time_s: np.ndarray, position_m: np.ndarray, frequency_hz: float, *, after_s: float | None = None
) -> float:
    """Front minus rear phase of the sliders' fundamentals at `frequency_hz`, from `after_s` on
    (default: after the soft start's first second, or the second half of a shorter run)."""
    if len(time_s) < 10:
        return math.nan
    start = min(1.0, 0.5 * time_s[-1]) if after_s is None else after_s
    sel = (time_s >= start) & np.all(np.isfinite(position_m), axis=1)
    if sel.sum() < 10:
        return math.nan
    ph = np.exp(-2j * math.pi * frequency_hz * time_s[sel])
    kept = position_m[sel]
    centred = kept - kept.mean(axis=0)
    rear, front = complex(np.sum(centred[:, 0] * ph)), complex(np.sum(centred[:, 1] * ph))
    if abs(rear) == 0 or abs(front) == 0:
        return math.nan
    return math.degrees(np.angle(front / rear)) % 360.0


def crossing_phase_deg(
    time_s: np.ndarray, position_m: np.ndarray, frequency_hz: float, offset_m: float = 0.0
) -> float:
    """Front minus rear phase from each slider's upward crossings of `offset_m`.

    A soft-started wave a(t)·cos(ωt + p) + O crosses O where ωt + p = −π/2 mod 2π whatever a(t) is,
    so this holds from the first cycle, where a Fourier projection is biased by the rising amplitude.
    """
    crossings = []
    for i in range(2):
        x = position_m[:, i] - offset_m
        k = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))
        crossings.append(time_s[k] - x[k] * (time_s[k + 1] - time_s[k]) / (x[k + 1] - x[k]))
    rear, front = crossings
    if not len(rear) or not len(front):
        return math.nan
    # each rear crossing against the front crossing nearest before or after it
    lags = [(r - front[np.argmin(np.abs(front - r))]) * frequency_hz * 360.0 for r in rear]
    return float(np.degrees(np.angle(np.mean(np.exp(1j * np.radians(lags)))))) % 360.0


def _crossing(
    block: TelemetryBlock, distance_m: float, before: tuple[float, float] | None = None
) -> tuple[float, int] | None:
    """When the distance first reaches `distance_m` in `block`, interpolated between samples (the
    previous block's last sample `before` = (time, distance) when it is the first), and how many of
    the block's samples that keeps."""
    d = block.distance_m
    hit = np.flatnonzero(np.nan_to_num(d, nan=-np.inf) >= distance_m)
    if not hit.size:
        return None
    k = int(hit[0])
    if k == 0:
        if before is None or not np.isfinite(before[1]):
            return float(block.time_s[0]), 1
        t0, d0 = before
        d1, t1 = d[0], block.time_s[0]
        frac = (distance_m - d0) / (d1 - d0) if d1 > d0 else 1.0
        return float(t0 + frac * (t1 - t0)), 1
    d0, d1, t0, t1 = d[k - 1], d[k], block.time_s[k - 1], block.time_s[k]
    frac = (distance_m - d0) / (d1 - d0) if d1 > d0 else 1.0
    return float(t0 + frac * (t1 - t0)), k + 1


def waveforms_for(robot: Robot, spec: TrialSpec) -> WaveformCommand:
    """The spec's drive as the robot's waveform command (LimitError if it exceeds a limit)."""
    return robot.make_waveforms(
        amplitude_mm=spec.amplitude_mm,
        frequency_hz=spec.frequency_hz,
        phase_deg=spec.phase_deg,
        duty=spec.duty,
        coupling_per_s=spec.coupling_per_s,
        alpha_per_s=spec.alpha_per_s,
    )


def run_trial(
    robot: Robot,
    spec: TrialSpec,
    *,
    robot_mass_kg: float = 5.2,
    on_progress: Callable[[float, float], None] | None = None,
) -> TrialResult:
    """Run `spec` on `robot`. A fault or a lost link ends the trial with the robot stopped and the
    status saying why; Ctrl-C stops the robot, records the trial as aborted, and re-raises."""
    spine = Spine("rigid") if spec.spine == "rigid" else Spine("spring", spec.stiffness_n_per_mm)
    cmd = waveforms_for(robot, spec)  # LimitError here: nothing has moved
    distance_m = spec.distance_mm * 1e-3
    blocks: list[TelemetryBlock] = []
    status: Status = "timeout"
    reason = f"did not cover {spec.distance_mm:g} mm within {spec.timeout_s:g} s"
    crossed: tuple[float, int] | None = None
    robot.place(spine, spec.seed)
    loss_before = _loss(robot)  # the session counts for its whole life: this trial's share is the difference
    try:
        robot.start(cmd)
        elapsed = 0.0
        # A device's robot time passes in real time: short chunks keep the finish, Ctrl-C and the
        # progress prompt. The in-process sim has none of that, and each chunk costs a round of
        # Python around the physics: long ones, aimed at the finish so as not to run on past it.
        in_process = isinstance(robot, SimRobot)
        chunk_s = SIM_CHUNK_S if in_process else CHUNK_S
        covered = 0.0
        while elapsed < spec.timeout_s:
            step_s = min(chunk_s, spec.timeout_s - elapsed)
            blk = robot.advance(step_s)
            check_stop()  # a stop signal that arrived where it could not be raised
            elapsed += step_s if in_process else CHUNK_S
            blocks.append(blk)
            if in_process and len(blk):
                last = float(np.nan_to_num(blk.distance_m[-1]))
                speed = (last - covered) / step_s
                covered = last
                if speed > 0.0:
                    eta_s = 1.05 * (distance_m - last) / speed + 0.05
                    chunk_s = min(SIM_CHUNK_S, max(0.05, eta_s))
            if len(blk) and on_progress is not None:
                on_progress(float(blk.time_s[-1]), float(np.nan_to_num(blk.distance_m[-1])))
            before = next(
                ((float(b.time_s[-1]), float(b.distance_m[-1])) for b in reversed(blocks[:-1]) if len(b)),
                None,
            )
            if len(blk) and (crossed := _crossing(blk, distance_m, before)) is not None:
                status, reason = "completed", ""
                break
            finish = robot.finish_time_s()  # a finish-line sensor, or the operator's Enter
            if finish is not None and len(blk):
                crossed = (finish, int(np.searchsorted(blk.time_s, finish, side="right")))
                status, reason = "completed", ""
                break
        if isinstance(robot, SimRobot):
            # In process there is nothing to protect and nobody reads the wind-down (the next place()
            # builds a new plant): hold the sliders where they are, instead of simulating the ~1.9 s
            # soft stop the oscillator needs to settle below 1 µm (11 % of a trial's physics).
            robot.estop()
        else:
            robot.stop()
    except (DeviceFault, LinkError, TelemetryTimeout) as exc:
        status, reason = "fault", f"{type(exc).__name__}: {exc}"
        stopped = robot.safe_stop()
        reason += f" ({stopped})"
    except KeyboardInterrupt as exc:
        stopped = robot.safe_stop()
        tel = TelemetryBlock.concat(blocks)
        reason = f"interrupted ({str(exc) or 'Ctrl-C'}); {stopped}"  # an exception is truthy even when blank
        raise TrialAborted(
            _summarise(robot, spec, "aborted", reason, math.nan, tel, robot_mass_kg, loss_before)
        ) from None
    except HalError as exc:
        status, reason = "fault", f"{type(exc).__name__}: {exc}"
        robot.safe_stop()
    telemetry = TelemetryBlock.concat(blocks)
    time_s = math.nan
    if crossed is not None:
        # the crossing is inside the last block: keep the telemetry up to it
        time_s = crossed[0]
        telemetry = telemetry.head(len(telemetry) - len(blocks[-1]) + crossed[1])
    return _summarise(robot, spec, status, reason, time_s, telemetry, robot_mass_kg, loss_before)


def _loss(robot: Robot) -> dict[str, Any]:
    session = getattr(robot, "session", None)
    if session is None:
        return {}
    out = dict(session.loss.as_dict())
    heartbeat = getattr(session, "heartbeat", None)
    if heartbeat is not None:  # late ones are counted per trial; the largest gap is the session's so far
        out.update(heartbeat.as_dict())
    return out


def _loss_since(before: dict[str, Any], now: dict[str, Any]) -> dict[str, Any]:
    """The loss counters' growth from `before` to `now` (lists element by element)."""
    out: dict[str, Any] = {}
    for key, value in now.items():
        old = before.get(key)
        if isinstance(value, list) and isinstance(old, list) and len(old) == len(value):
            out[key] = [int(v) - int(o) for v, o in zip(value, old, strict=True)]
        elif isinstance(value, int) and isinstance(old, int) and not isinstance(value, bool):
            out[key] = value - old
        else:
            out[key] = value
    return out


def _current_and_energy(current_a: np.ndarray, dt: np.ndarray) -> tuple[list[float], list[float], float]:
    """Per servo the mean and RMS of |current| over the samples that carry one, and the electrical
    energy drawn from the constant supply, V·∫Σ|I| dt. A servo that reports no current (an XL430
    reports load, docs/servos.md) has NaN for all three, not 0: nothing was measured. Samples lost
    on the way (NaN) leave the means of the rest, and the energy counts them at each servo's mean."""
    cur = np.abs(np.asarray(current_a, dtype=float))
    finite = np.isfinite(cur)
    if finite.all():
        mean = [float(np.mean(cur[:, i])) for i in range(cur.shape[1])]
        rms = [float(np.sqrt(np.mean(cur[:, i] ** 2))) for i in range(cur.shape[1])]
        return mean, rms, float(SUPPLY_VOLTAGE_V * np.sum(cur.sum(axis=1) * dt))
    mean, rms, energy = [], [], 0.0
    total = float(np.sum(dt))
    for i in range(cur.shape[1]):
        ok = finite[:, i]
        if not ok.any():
            mean.append(math.nan)
            rms.append(math.nan)
            energy = math.nan
            continue
        mean.append(float(np.mean(cur[ok, i])))
        rms.append(float(np.sqrt(np.mean(cur[ok, i] ** 2))))
        covered = float(np.sum(dt[ok]))
        drawn = float(np.sum(cur[ok, i] * dt[ok]))
        energy += SUPPLY_VOLTAGE_V * (drawn + mean[-1] * (total - covered))
    return mean, rms, float(energy)


def _summarise(
    robot: Robot,
    spec: TrialSpec,
    status: Status,
    reason: str,
    time_s: float,
    tel: TelemetryBlock,
    robot_mass_kg: float,
    loss_before: dict[str, Any] | None = None,
) -> TrialResult:
    n_servos = tel.position_m.shape[1]  # (N, S), also when N = 0
    nan = [math.nan] * n_servos
    if len(tel) >= 2:
        dt = np.diff(tel.time_s, prepend=tel.time_s[0])
        # the run's clock starts at the start, as the distance does: speed = distance / time since then
        duration = float(tel.time_s[-1])
        mean_current, rms_current, energy = _current_and_energy(tel.current_a, dt)
        # the last distance measured; NaN (not 0) for a robot that measures none (no odometry)
        measured = tel.distance_m[np.isfinite(tel.distance_m)]
        covered = float(measured[-1]) if len(measured) else math.nan
        slip = [float(tel.foot_slip_m[-1, i] * 1e3) for i in range(n_servos)]
    else:
        duration, mean_current, rms_current, energy, covered, slip = 0.0, nan, nan, math.nan, math.nan, nan
    if status == "completed":
        covered = spec.distance_mm * 1e-3
        duration = time_s
    speed = covered / duration * 1e3 if duration > 0 else math.nan
    cot = energy / (robot_mass_kg * 9.81 * covered) if covered and covered > 0 else math.nan
    loss = _loss_since(loss_before or {}, _loss(robot))
    return TrialResult(
        status=status,
        reason=reason,
        spec=spec,
        time_s=time_s,
        distance_mm=covered * 1e3,
        mean_speed_mm_s=speed,
        measured_phase_deg=measured_phase_deg(tel.time_s, tel.position_m, spec.frequency_hz),
        mean_current_a=mean_current,
        rms_current_a=rms_current,
        energy_j=energy,
        cost_of_transport=cot,
        slip_mm=slip,
        telemetry=tel,
        loss=loss,
        device=robot.info.as_dict(),
    )
