"""Known answers for one crawl trial (trials/trial.py): the measured phase of the sliders, the crawl
time interpolated at the finish line, distance, speed, currents, energy, cost of transport, slip,
the loss counters' share of a trial, and how a timeout, a fault and Ctrl-C end it.

The robot is the real in-process `SimRobot` driving a scripted `Plant` whose telemetry is known in
closed form (distance v·t, square-wave currents, sinusoidal sliders at a chosen phase), so every
figure can be worked out by hand; the arithmetic is in the comments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from hal.errors import CommandRefused
from hal.firmware.session import LossCounters
from hal.robot import Spine, TelemetryBlock
from hal.sim_robot import SimRobot
from tests.plant_records import Block, State
from trials.spec import TrialSpec
from trials.trial import (
    SUPPLY_VOLTAGE_V,
    TrialAborted,
    TrialResult,
    _crossing,
    _loss_since,
    _summarise,
    crossing_phase_deg,
    measured_phase_deg,
    run_trial,
    waveforms_for,
)

DT_S = 0.007  # the scripted plant's step: 3.0 s is not a multiple of it, so the finish is between samples
G = 9.81


# -- synthetic slider traces -------------------------------------------------------------------------


def traces(
    phase_deg: float,
    *,
    frequency_hz: float = 2.0,
    dt_s: float = 0.005,
    duration_s: float = 4.0,
    rear_lag_deg: float = 0.0,
    front_lag_deg: float = 0.0,
    amplitude_m: float = 0.01,
    offset_m: float = 0.0,
    alpha_per_s: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Rear a·cos(ωt − lag_r) + O and front a·cos(ωt + phase − lag_f) + O (a soft start's
    a(t) = A(1 − e^{−αt}) when alpha is given), sampled every dt from 0."""
    t = np.arange(0.0, duration_s - dt_s / 2, dt_s)
    w = 2 * math.pi * frequency_hz
    a = amplitude_m * (1 - np.exp(-alpha_per_s * t)) if alpha_per_s else np.full_like(t, amplitude_m)
    rear = a * np.cos(w * t - math.radians(rear_lag_deg)) + offset_m
    front = a * np.cos(w * t + math.radians(phase_deg - front_lag_deg)) + offset_m
    return t, np.column_stack([rear, front])


@pytest.mark.parametrize("phase_deg", [30.0, 90.0, 180.0, 270.0])
def test_measured_phase_is_front_minus_rear(phase_deg: float) -> None:
    """800 samples at 5 ms, 2 Hz: from 1 s on, 600 samples = 6 whole cycles, where the projection on
    e^{−iωt} is exactly (N·a/2)·e^{ip} per slider; so the answer is exact."""
    t, x = traces(phase_deg)
    assert measured_phase_deg(t, x, 2.0) == pytest.approx(phase_deg, abs=1e-9)
    # front and rear the other way round: the rear leads, 360 − phase (30 → 330, 90 → 270)
    assert measured_phase_deg(t, x[:, ::-1], 2.0) == pytest.approx((360.0 - phase_deg) % 360.0, abs=1e-9)


@pytest.mark.parametrize("phase_deg", [30.0, 90.0, 180.0, 270.0])
def test_crossing_phase_is_front_minus_rear(phase_deg: float) -> None:
    """Upward crossings: rear where ωt = 270°, front where ωt + p = 270°: rear − front = p/ω s."""
    t, x = traces(phase_deg, dt_s=0.0031)  # a step incommensurate with the period: real interpolation
    assert crossing_phase_deg(t, x, 2.0) == pytest.approx(phase_deg, abs=0.05)
    assert crossing_phase_deg(t, x[:, ::-1], 2.0) == pytest.approx((360.0 - phase_deg) % 360.0, abs=0.05)


def test_unequal_servo_lags_show_in_the_measured_phase() -> None:
    """Commanded 90°, the rear slider lagging its command by 10° and the front by 25°: the sliders
    are 90 − 25 − (0 − 10) = 75° apart, and that is what both measures must say."""
    t, x = traces(90.0, rear_lag_deg=10.0, front_lag_deg=25.0)
    assert measured_phase_deg(t, x, 2.0) == pytest.approx(75.0, abs=1e-9)
    t2, x2 = traces(90.0, rear_lag_deg=10.0, front_lag_deg=25.0, dt_s=0.0031)
    assert crossing_phase_deg(t2, x2, 2.0) == pytest.approx(75.0, abs=0.05)
    # the front lagging more than the rear leads: 270 + 5 − 40 = 235°
    t, x = traces(270.0, rear_lag_deg=-5.0, front_lag_deg=40.0)
    assert measured_phase_deg(t, x, 2.0) == pytest.approx(225.0, abs=1e-9)


def test_measured_phase_ignores_the_offset_and_the_soft_start() -> None:
    # a 5 mm offset over a window that is not whole cycles (1 … 3.7 s at 2.3 Hz): centring removes
    # it exactly (the answer is what it is without the offset: 118.4°, the window's own leakage)
    t, x = traces(120.0, frequency_hz=2.3, duration_s=3.7, offset_m=0.005)
    _, x0 = traces(120.0, frequency_hz=2.3, duration_s=3.7)
    assert measured_phase_deg(t, x, 2.3) == pytest.approx(measured_phase_deg(t, x0, 2.3), abs=1e-9)
    assert measured_phase_deg(t, x, 2.3) == pytest.approx(120.0, abs=2.0)
    # the soft start's first second is skipped by default: a trace whose first second is at
    # another phase (0°) reads 120° (6 whole cycles after 1 s), but mixes both from 0 s
    t, x = traces(120.0)
    early = t < 1.0
    x[early, 1] = x[early, 0]
    assert measured_phase_deg(t, x, 2.0) == pytest.approx(120.0, abs=1e-9)
    assert measured_phase_deg(t, x, 2.0, after_s=0.0) < 110.0
    assert measured_phase_deg(t, x, 2.0, after_s=2.0) == pytest.approx(120.0, abs=1e-9)  # 4 cycles
    # a run shorter than 2 s uses its second half: samples to 0.995 s → from 0.4975 s, 0.5 … 0.995 s
    # being 100 samples, one whole cycle
    t, x = traces(60.0, duration_s=1.0)
    x[t < 0.49, 1] = x[t < 0.49, 0]
    assert measured_phase_deg(t, x, 2.0) == pytest.approx(60.0, abs=1e-9)
    # crossings hold from the first cycle of a soft start (the crossing does not depend on a(t))
    t, x = traces(150.0, dt_s=0.0031, duration_s=1.6, alpha_per_s=5.0, offset_m=0.002)
    assert crossing_phase_deg(t, x, 2.0, offset_m=0.002) == pytest.approx(150.0, abs=0.05)


def test_a_crossing_exactly_on_a_sample_counts() -> None:
    """Period 4 s sampled each second: rear −1, 0, 1, 0, … crosses upward on the samples at 1, 5,
    9 s; the front, one sample ahead (90° at 0.25 Hz), at 4 and 8 s: rear − nearest front = 1 s → 90°."""
    t = np.arange(12.0)
    rear = np.array([-1.0, 0.0, 1.0, 0.0] * 3)
    front = np.roll(rear, -1)
    assert crossing_phase_deg(t, np.column_stack([rear, front]), 0.25) == pytest.approx(90.0, abs=1e-9)


def test_crossing_phase_pairs_each_rear_crossing_with_the_nearest_front_one() -> None:
    """Sliders really at 2.02 Hz, read at a nominal 2 Hz over 16 cycles: paired with the nearest
    front crossing the lag is 90° · 2/2.02 = 89.11°; paired with the first one, k cycles away, it
    would be off by 360° · k · (1 − 2/2.02) = 3.56° · k."""
    t, x = traces(90.0, frequency_hz=2.02, dt_s=0.0031, duration_s=8.0)
    assert crossing_phase_deg(t, x, 2.0) == pytest.approx(90.0 * 2 / 2.02, abs=0.1)


def test_measured_phase_skips_missing_samples_and_needs_ten() -> None:
    t, x = traces(30.0)
    x[300:310, 0] = np.nan  # one servo's telemetry lost for 10 samples (2 whole... 0.05 s)
    keep = np.ones(len(t), bool)
    keep[300:310] = False
    assert measured_phase_deg(t, x, 2.0) == pytest.approx(
        measured_phase_deg(t[keep], x[keep], 2.0), abs=1e-12
    )
    assert math.isnan(measured_phase_deg(t[:9], x[:9], 2.0))  # fewer than 10 samples
    t10, x10 = traces(30.0, dt_s=0.1, duration_s=2.0)  # 20 samples, 10 of them from 1 s
    assert math.isfinite(measured_phase_deg(t10, x10, 2.3))
    assert math.isfinite(measured_phase_deg(t10[:10], x10[:10], 2.3, after_s=0.0))  # ten: enough
    x10[-1, 1] = np.nan  # now 9 usable from 1 s
    assert math.isnan(measured_phase_deg(t10, x10, 2.3))
    still = np.zeros_like(x)
    still[:, 1] = x[:, 1]
    assert math.isnan(measured_phase_deg(t, still, 2.0))  # the rear never moved: no phase
    assert math.isnan(measured_phase_deg(t, still[:, ::-1], 2.0))  # nor the front
    assert math.isnan(crossing_phase_deg(t, still, 2.0))
    assert math.isnan(crossing_phase_deg(t, still[:, ::-1], 2.0))


# -- a scripted plant: telemetry in closed form ----------------------------------------------------------


@dataclass
class ScriptedPlant:
    """Moves at 0.1 m/s × seed; rear current 0.3 A on odd steps and 0.7 A on even ones, front ±0.25 A
    alternating; sliders 10 mm at `frequency_hz`, front leading by `phase_deg`; feet slip back
    1 mm/s (rear) and 0.5 mm/s (front). Step k ends at k·dt."""

    spine: Spine
    phase_deg: float = 90.0
    frequency_hz: float = 2.0
    overcurrent_after_s: float | None = None  # 6 A on the front for 0.1 s from then
    refuse_after_s: float | None = None  # a HalError (CommandRefused) from the first step past then
    speed_m_s: float | None = None  # instead of 0.1 m/s × seed
    accel_m_s2: float = 0.0  # distance = v·t + a·t²/2
    loss: LossCounters | None = None  # drops it counts while stepping
    n_servos: int = 2
    dt_s: float = DT_S
    steps: int = 0
    seed: int | None = None
    setpoints: list[np.ndarray] = field(default_factory=list)

    def reset(self, seed: int | None = None) -> None:
        self.seed, self.steps = seed, 0

    def set_setpoints(self, position_m: np.ndarray) -> None:
        self.setpoints.append(np.asarray(position_m))

    def step(self, n: int = 1) -> None:
        self.step_block(np.zeros((n, 2)))

    def _at(self, k: np.ndarray) -> dict[str, np.ndarray]:
        t = k * self.dt_s
        w = 2 * math.pi * self.frequency_hz
        pos = 0.01 * np.column_stack([np.cos(w * t), np.cos(w * t + math.radians(self.phase_deg))])
        cur = np.column_stack([np.where(k % 2 == 1, 0.3, 0.7), np.where(k % 2 == 1, 0.25, -0.25)])
        if self.overcurrent_after_s is not None:
            hot = (t >= self.overcurrent_after_s) & (t < self.overcurrent_after_s + 0.1)
            cur[hot, 1] = 6.0
        v = (
            self.speed_m_s
            if self.speed_m_s is not None
            else 0.1 * (self.seed if self.seed is not None else 1)
        )
        return {
            "time_s": t,
            "position_m": pos,
            "current_a": cur,
            "distance_m": v * t + 0.5 * self.accel_m_s2 * t * t,
            "foot_slip_m": np.column_stack([1e-3 * t, 0.5e-3 * t]),
        }

    def step_block(self, setpoint_m: np.ndarray) -> Block:
        n = len(setpoint_m)
        k = np.arange(self.steps + 1, self.steps + n + 1)
        if self.refuse_after_s is not None and k[-1] * self.dt_s > self.refuse_after_s:
            raise CommandRefused("SetWaveform refused: BAD_STATE")
        self.steps += n
        if self.loss is not None:  # two rear samples and one front lost per block, one Status
            self.loss.telemetry_lost[0] += 2
            self.loss.telemetry_lost[1] += 1
            self.loss.telemetry_received[0] += n - 2
            self.loss.telemetry_received[1] += n - 1
            self.loss.status_lost += 1
        s = self._at(k)
        return Block(
            time_s=s["time_s"],
            setpoint_m=np.asarray(setpoint_m),
            position_m=s["position_m"],
            current_a=s["current_a"],
            force_n=np.zeros((n, 2)),
            body_x_m=np.column_stack([s["distance_m"], s["distance_m"]]),
            distance_m=s["distance_m"],
            spring_deflection_m=np.zeros(n),
            foot_slip_m=s["foot_slip_m"],
        )

    def state(self) -> State:
        s = self._at(np.array([self.steps]))
        return State(
            float(s["time_s"][0]),
            s["position_m"][0],
            s["current_a"][0],
            float(s["distance_m"][0]),
            0.0,
            s["foot_slip_m"][0],
        )


class Bench:
    """A SimRobot over a ScriptedPlant, keeping the plant it made."""

    def __init__(self, robot_cls: type[SimRobot] = SimRobot, **plant: Any) -> None:
        self.plants: list[ScriptedPlant] = []

        def make(spine: Spine) -> ScriptedPlant:
            self.plants.append(ScriptedPlant(spine, **plant))
            return self.plants[-1]

        self.robot = robot_cls(make)

    @property
    def plant(self) -> ScriptedPlant:
        return self.plants[-1]


def spec(**kw: Any) -> TrialSpec:
    base: dict[str, Any] = {"spine": "rigid", "distance_mm": 300.0, "frequency_hz": 2.0, "seed": 1}
    return TrialSpec(**(base | kw))


# -- the figures of a completed trial ---------------------------------------------------------------------


def test_crawl_time_is_interpolated_at_the_finish_line() -> None:
    """0.1 m/s over 300 mm: the line is crossed at 3.000 s, between samples 428 (2.996 s, 299.6 mm)
    and 429 (3.003 s, 300.3 mm); linear interpolation: 2.996 + (0.3 − 0.2996)/0.0007 · 0.007 = 3.0."""
    bench = Bench()
    res = run_trial(bench.robot, spec())
    assert (res.status, res.reason) == ("completed", "")
    assert res.time_s == pytest.approx(3.0, abs=1e-9)
    assert res.distance_mm == pytest.approx(300.0, abs=1e-9)
    assert res.mean_speed_mm_s == pytest.approx(100.0, abs=1e-9)  # 300 mm / 3.0 s
    # the telemetry is kept up to the first sample past the line: 429 samples, the last at 3.003 s
    assert len(res.telemetry) == 429
    assert res.telemetry.time_s[-1] == pytest.approx(3.003, abs=1e-12)
    assert bench.plant.seed == 1 and bench.plant.spine == Spine("rigid")


@pytest.mark.parametrize(("course_mm", "steps"), [(300.0, 286 + 157), (210.0, 286 + 22), (600.0, 3 * 286)])
def test_the_sim_runs_aimed_chunks_and_holds_at_the_finish(course_mm: float, steps: int) -> None:
    """In process, chunks of at most 2 s aimed at the finish: 1.05 × the time left at the last
    chunk's speed, + 0.05 s. A first chunk of 286 steps (2.002 s, 200.2 mm; 100.1 mm/s), then:
    300 mm: 1.05 · 99.8/100.1 + 0.05 = 1.096853 s → 157 steps (to 3.101 s, past the line);
    210 mm: 1.05 · 9.8/100.1 + 0.05 = 0.152797 s → 22 steps (to 2.156 s);
    600 mm: 4.24 s → 2 s (286 steps, to 400.4 mm), then speed (400.4 − 200.2)/2.0 s, 1.05 · 199.6/100.1
    + 0.05 = 2.14 s → 2 s again: 286 more, to 600.6 mm.
    Then an e-stop holds the sliders where they are: no soft-stop steps."""
    bench = Bench()
    res = run_trial(bench.robot, spec(distance_mm=course_mm))
    assert res.status == "completed"
    assert bench.plant.steps == steps
    assert len(bench.plant.setpoints) == 1  # the e-stop's hold, at the positions then


def test_finish_in_the_first_sample_of_a_block_interpolates_from_the_block_before() -> None:
    """Course 200.5 mm: block 1 ends at 2.002 s (200.2 mm), block 2 starts at 2.009 s (200.9 mm);
    2.002 + (200.5 − 200.2)/(200.9 − 200.2) · 0.007 = 2.005 s, keeping 286 + 1 samples."""
    res = run_trial(Bench().robot, spec(distance_mm=200.5))
    assert res.time_s == pytest.approx(2.005, abs=1e-9)
    assert len(res.telemetry) == 287


def test_finish_in_the_first_sample_of_a_third_block_interpolates_from_the_second() -> None:
    """Accelerating (d = 0.1t + 0.005t²), 2 s chunks: block 2 ends at step 572 (4.004 s), block 3
    starts at step 573 (4.011 s); a line halfway between their distances is crossed at 4.0075 s,
    which only the second block's last sample gives (the first block's would not: the motion is
    not linear). Block 3 is aimed at the 0.49 mm left: 1.05 · 0.49/130.2 + 0.05 s → 8 steps."""

    def d(t: float) -> float:
        return 0.1 * t + 0.005 * t * t

    course_m = (d(572 * DT_S) + d(573 * DT_S)) / 2
    bench = Bench(accel_m_s2=0.01)
    res = run_trial(bench.robot, spec(distance_mm=course_m * 1e3))
    assert bench.plant.steps == 2 * 286 + 8
    assert res.time_s == pytest.approx(4.0075, abs=1e-9)
    assert len(res.telemetry) == 573


def test_a_trial_of_two_samples_has_all_its_figures() -> None:
    """A 1 mm course: sample 1 (7 ms, 0.7 mm), sample 2 (14 ms, 1.4 mm): crossed at
    7 + (1.0 − 0.7)/0.7 · 7 = 10 ms, speed 1 mm / 0.01 s = 100 mm/s; energy over the one interval:
    6 V · (0.7 + 0.25) A · 0.007 s = 0.0399 J; mean rear current (0.3 + 0.7)/2 = 0.5 A."""
    res = run_trial(Bench().robot, spec(distance_mm=1.0))
    assert res.time_s == pytest.approx(0.01, abs=1e-12) and len(res.telemetry) == 2
    assert res.mean_speed_mm_s == pytest.approx(100.0, abs=1e-9)
    assert res.energy_j == pytest.approx(6.0 * 0.95 * 0.007, abs=1e-12)
    assert res.mean_current_a == pytest.approx([0.5, 0.25])
    assert res.cost_of_transport == pytest.approx(0.0399 / (5.2 * G * 0.001))


def test_a_robot_that_does_not_move_times_out_without_dividing_by_zero() -> None:
    res = run_trial(Bench(speed_m_s=0.0).robot, spec(timeout_s=2.5))
    assert res.status == "timeout" and res.distance_mm == 0.0 and res.mean_speed_mm_s == 0.0
    assert math.isnan(res.cost_of_transport)  # no distance: no cost per distance
    assert res.energy_j > 0


def test_a_robot_that_went_backwards_has_no_cost_of_transport() -> None:
    res = run_trial(Bench(speed_m_s=-0.01).robot, spec(timeout_s=1.0))
    assert res.status == "timeout"
    assert res.distance_mm == pytest.approx(-10.01, abs=1e-9)  # 143 steps to 1.001 s at −10 mm/s
    assert res.mean_speed_mm_s == pytest.approx(-10.0, abs=1e-9)
    assert math.isnan(res.cost_of_transport)


def test_the_timeout_counts_the_robots_time() -> None:
    """Timeout 2.5 s: a 2 s chunk, then only the 0.5 s left (71 steps, to 2.499 s and 249.9 mm),
    although the finish would need 1.1 s more: timed out, not run on to the line."""
    bench = Bench()
    res = run_trial(bench.robot, spec(timeout_s=2.5))
    assert (res.status, res.reason) == ("timeout", "did not cover 300 mm within 2.5 s")
    assert bench.plant.steps == 286 + 71
    assert res.distance_mm == pytest.approx(249.9, abs=1e-9)


def test_the_seed_and_spine_reach_the_plant() -> None:
    """Seed 2: the scripted plant goes 0.2 m/s, so 300 mm takes 1.5 s."""
    bench = Bench()
    res = run_trial(bench.robot, spec(seed=2, spine="spring", stiffness_n_per_mm=7.54))
    assert bench.plant.seed == 2 and bench.plant.spine == Spine("spring", 7.54)
    assert res.time_s == pytest.approx(1.5, abs=1e-9)


def test_currents_energy_and_cost_of_transport() -> None:
    """429 samples k = 1 … 429. Rear: 215 odd samples at 0.3 A, 214 even at 0.7 A:
    mean = (64.5 + 149.8)/429 = 0.4995338 A, rms = √((19.35 + 104.86)/429) = 0.5380835 A.
    Front: ±0.25 A: mean |I| = rms = 0.25 A (a signed mean would be ≈ 0).
    Energy = V·Σ_k (|I_r| + |I_f|)·Δt_k, Δt_1 = 0 (the first sample has no interval before it):
    Σ_{k=2..429} |I_r| = 214.3 − 0.3 = 214.0, Σ |I_f| = 428 · 0.25 = 107.0, so
    E = 6 V · 321.0 A · 0.007 s = 13.482 J; cost of transport = E/(m·g·d) = 13.482/(5.2·9.81·0.3)."""
    res = run_trial(Bench().robot, spec())
    assert res.mean_current_a == pytest.approx([214.3 / 429, 0.25], abs=1e-12)
    assert res.rms_current_a == pytest.approx([math.sqrt(124.21 / 429), 0.25], abs=1e-12)
    assert res.mean_current_a[0] == pytest.approx(0.4995338, abs=1e-7)
    assert res.rms_current_a[0] == pytest.approx(0.5380835, abs=1e-7)
    assert SUPPLY_VOLTAGE_V == 6.0
    assert res.energy_j == pytest.approx(6.0 * 321.0 * 0.007, abs=1e-9)
    assert res.energy_j == pytest.approx(13.482, abs=1e-9)
    assert res.cost_of_transport == pytest.approx(13.482 / (5.2 * G * 0.3), abs=1e-12)
    assert res.cost_of_transport == pytest.approx(0.880969, abs=1e-6)
    light = run_trial(Bench().robot, spec(), robot_mass_kg=2.0)
    assert light.cost_of_transport == pytest.approx(13.482 / (2.0 * G * 0.3), abs=1e-12)


def test_slip_is_each_foots_backward_travel_at_the_end_in_mm() -> None:
    """The last kept sample is at 3.003 s: rear 1 mm/s → 3.003 mm, front 0.5 mm/s → 1.5015 mm."""
    res = run_trial(Bench().robot, spec())
    assert res.slip_mm == pytest.approx([3.003, 1.5015], abs=1e-9)


def test_measured_phase_comes_from_the_telemetry_not_the_command() -> None:
    """Commanded 180°, the scripted sliders run 90° apart at 2 Hz. From 1 s to 3.003 s is 4.006
    cycles: the leakage of the 2ω term is at most 1/(N·sin ωΔt) of the fundamental ≈ 0.03 rad, so 90 ± 2°."""
    res = run_trial(Bench(phase_deg=90.0).robot, spec(phase_deg=180.0))
    assert res.measured_phase_deg == pytest.approx(90.0, abs=2.0)
    res = run_trial(Bench(phase_deg=270.0).robot, spec(phase_deg=180.0))
    assert res.measured_phase_deg == pytest.approx(270.0, abs=2.0)


def test_waveforms_carry_every_field_of_the_spec() -> None:
    robot = Bench().robot
    s = spec(
        amplitude_mm=8.0, frequency_hz=1.5, phase_deg=90.0, duty=0.4, coupling_per_s=12.0, alpha_per_s=3.0
    )
    rear, front = waveforms_for(robot, s).waves
    assert (rear.amplitude_m, front.amplitude_m) == pytest.approx((0.008, 0.008))
    assert (rear.frequency_hz, rear.phase_deg, front.phase_deg) == (1.5, 0.0, 90.0)
    assert (rear.duty, front.duty, rear.coupling_per_s, rear.alpha_per_s) == (0.4, 0.4, 12.0, 3.0)


# -- how trials end otherwise ---------------------------------------------------------------------------


def test_a_timeout_reports_what_was_covered() -> None:
    """Timeout 1 s: one chunk of 143 steps, to 1.001 s and 100.1 mm; speed = 100.1 mm / 1.001 s
    (distance and time both counted from the start). Energy: k = 1 … 143, 72 odd at 0.3 A and 71
    even at 0.7 A, less the first sample's 0.3 A (no interval before it), + 142 · 0.25 A."""
    res = run_trial(Bench().robot, spec(timeout_s=1.0))
    assert (res.status, res.reason) == ("timeout", "did not cover 300 mm within 1 s")
    assert math.isnan(res.time_s)
    assert res.distance_mm == pytest.approx(100.1, abs=1e-9)
    assert res.mean_speed_mm_s == pytest.approx(100.0, abs=1e-9)
    assert len(res.telemetry) == 143
    assert res.energy_j == pytest.approx(6.0 * 0.007 * (72 * 0.3 + 71 * 0.7 - 0.3 + 142 * 0.25), abs=1e-9)
    assert res.cost_of_transport == pytest.approx(res.energy_j / (5.2 * G * 0.1001), abs=1e-12)


def test_a_fault_stops_the_robot_and_keeps_the_telemetry_before_it() -> None:
    """6 A on the front from 2.5 s (limit 5 A): the second block faults; the first (286 samples, to
    2.002 s and 200.2 mm) is what the trial measured. The sliders were stopped softly."""
    bench = Bench(overcurrent_after_s=2.5)
    res = run_trial(bench.robot, spec())
    assert res.status == "fault"
    assert res.reason == "DeviceFault: servo 1: current 6.00 A above the limit 5 A (soft stop)"
    assert math.isnan(res.time_s)
    assert len(res.telemetry) == 286
    assert res.distance_mm == pytest.approx(200.2, abs=1e-9)
    assert res.mean_speed_mm_s == pytest.approx(100.0, abs=1e-9)  # 200.2 mm / 2.002 s


def test_a_fault_in_the_first_block_leaves_nothing_measured() -> None:
    res = run_trial(Bench(overcurrent_after_s=0.5).robot, spec())
    assert res.status == "fault" and res.reason.startswith("DeviceFault: servo 1: current 6.00 A")
    assert len(res.telemetry) == 0
    for x in (res.time_s, res.distance_mm, res.mean_speed_mm_s, res.energy_j, res.cost_of_transport):
        assert math.isnan(x)
    assert all(math.isnan(x) for x in (*res.mean_current_a, *res.rms_current_a, *res.slip_mm))
    assert len(res.mean_current_a) == len(res.slip_mm) == 2


def test_any_other_robot_error_ends_the_trial_as_a_fault() -> None:
    """A HalError that is not a fault or a lost link (here the device refusing a command) still
    stops the robot and records the trial as faulted, keeping what was measured before it."""
    res = run_trial(Bench(refuse_after_s=2.5).robot, spec())
    assert (res.status, res.reason) == ("fault", "CommandRefused: SetWaveform refused: BAD_STATE")
    assert len(res.telemetry) == 286 and res.distance_mm == pytest.approx(200.2)


def test_ctrl_c_stops_the_robot_and_records_an_aborted_trial() -> None:
    seen: list[tuple[float, float]] = []

    def interrupt(time_s: float, distance_m: float) -> None:
        seen.append((time_s, distance_m))
        raise KeyboardInterrupt

    with pytest.raises(TrialAborted) as err:
        run_trial(Bench().robot, spec(), on_progress=interrupt)
    assert len(seen) == 1 and seen[0] == pytest.approx((2.002, 0.2002))
    res = err.value.result
    assert (res.status, res.reason) == ("aborted", "interrupted (Ctrl-C); soft stop")
    assert isinstance(err.value, KeyboardInterrupt)
    assert math.isnan(res.time_s) and len(res.telemetry) == 286
    assert res.distance_mm == pytest.approx(200.2, abs=1e-9)

    def terminate(time_s: float, distance_m: float) -> None:
        raise KeyboardInterrupt("signal SIGTERM")

    with pytest.raises(TrialAborted, match="signal SIGTERM") as err:
        run_trial(Bench().robot, spec(), on_progress=terminate)
    assert err.value.result.reason == "interrupted (signal SIGTERM); soft stop"


class FinishLineRobot(SimRobot):
    """A finish-line sensor that reports 1.5 s once the run has passed it."""

    finish_s = 1.5

    def finish_time_s(self) -> float | None:
        plant = self.plant
        return self.finish_s if plant is not None and plant.state().time_s >= self.finish_s else None


class OnASampleRobot(FinishLineRobot):
    finish_s = float(np.arange(1, 300)[214] * DT_S)  # step 215's own time, as the plant makes it


def test_a_finish_line_sensor_ends_the_trial_at_its_time() -> None:
    """The sensor's 1.5 s is the crawl time; the telemetry is kept up to it: k·0.007 ≤ 1.5 → 214."""
    res = run_trial(Bench(FinishLineRobot).robot, spec())
    assert (res.status, res.time_s) == ("completed", 1.5)
    assert len(res.telemetry) == 214 and res.telemetry.time_s[-1] <= 1.5
    assert res.distance_mm == pytest.approx(300.0)  # the course, as the sensor says it was covered
    assert res.mean_speed_mm_s == pytest.approx(200.0)
    # a sensor time that is a sample's own time keeps that sample (k ≤ 215)
    on = run_trial(Bench(OnASampleRobot).robot, spec())
    assert on.time_s == OnASampleRobot.finish_s and len(on.telemetry) == 215


def test_as_dict_rounds_and_turns_nan_into_null() -> None:
    res = run_trial(Bench().robot, spec(timeout_s=1.0))
    d = res.as_dict()
    assert d["status"] == "timeout" and d["time_s"] is None
    assert d["distance_mm"] == 100.1 and d["mean_speed_mm_s"] == 100.0
    assert d["mean_current_a"] == [round(res.mean_current_a[0], 6), 0.25]
    assert d["rms_current_a"] == [round(res.rms_current_a[0], 6), 0.25]
    assert d["slip_mm"] == [1.001, 0.5005]
    assert d["energy_j"] == round(res.energy_j, 6) and d["cost_of_transport"] == round(
        res.cost_of_transport, 6
    )
    assert d["measured_phase_deg"] == round(res.measured_phase_deg, 6)
    assert d["spec"] == spec(timeout_s=1.0).as_dict() and d["rrd"] is None
    assert d["reason"] == "did not cover 300 mm within 1 s"
    assert d["device"]["uri"] == "sim" and d["loss"] == {}
    done = run_trial(Bench().robot, spec()).as_dict()
    assert done["time_s"] == 3.0 and done["distance_mm"] == 300.0 and done["status"] == "completed"


# -- _crossing and the loss counters ----------------------------------------------------------------------


def block(time_s: list[float], distance_m: list[float]) -> TelemetryBlock:
    n = len(time_s)
    z = np.zeros((n, 2))
    return TelemetryBlock(np.array(time_s), z, z, z, np.array(distance_m), z, np.zeros(n), z)


def test_crossing_interpolates_between_samples() -> None:
    blk = block([1.0, 2.0, 3.0, 4.0], [0.0, 0.1, 0.2, 0.3])
    assert _crossing(blk, 0.25) == pytest.approx((3.5, 4))  # halfway from 3 s to 4 s; keep all 4
    assert _crossing(blk, 0.2) == pytest.approx((3.0, 3))  # exactly on a sample
    assert _crossing(blk, 0.125) == pytest.approx((2.25, 3))
    assert _crossing(blk, 0.31) is None
    # a NaN distance (a lost sample) is not a crossing; the next finite one is, at its own time
    # (no interpolation from an unknown distance: d1 > NaN is false)
    nan = block([1.0, 2.0, 3.0], [0.0, math.nan, 0.3])
    assert _crossing(nan, 0.15) == (3.0, 3)


def test_crossing_in_a_blocks_first_sample_uses_the_previous_block() -> None:
    blk = block([2.0, 3.0], [0.2, 0.3])
    assert _crossing(blk, 0.15, before=(1.0, 0.1)) == pytest.approx((1.5, 1))
    assert _crossing(blk, 0.15, before=(1.0, 0.14)) == pytest.approx((1.0 + 0.01 / 0.06, 1))
    assert _crossing(blk, 0.15) == (2.0, 1)  # nothing before: the first sample
    assert _crossing(blk, 0.15, before=(1.0, math.nan)) == (2.0, 1)
    # the previous block already at or past the line without crossing it (d1 ≤ d0): the sample's time
    assert _crossing(blk, 0.15, before=(1.0, 0.2)) == (2.0, 1)
    flat = block([1.0, 2.0, 3.0], [0.1, 0.2, 0.2])
    assert _crossing(flat, 0.2) == pytest.approx((2.0, 2))
    stuck = block([1.0, 2.0], [0.2, 0.2])
    assert _crossing(stuck, 0.2, before=(0.5, 0.2)) == (1.0, 1)


def test_loss_since_is_each_counters_growth() -> None:
    before = {"telemetry_lost": [3, 1], "telemetry_received": [100, 102], "status_lost": 2, "bad_frames": 0}
    now = {
        "telemetry_lost": [5, 6],
        "telemetry_received": [150, 160],
        "status_lost": 3,
        "bad_frames": 4,
        "ack_retries": 1,  # not counted before: as it is now
        "note": "x",
    }
    assert _loss_since(before, now) == {
        "telemetry_lost": [2, 5],
        "telemetry_received": [50, 58],
        "status_lost": 1,
        "bad_frames": 4,
        "ack_retries": 1,
        "note": "x",
    }
    # lists of another length (a robot of three servos later) cannot be subtracted: kept as they are
    assert _loss_since({"telemetry_lost": [1, 1]}, {"telemetry_lost": [4, 4, 4]}) == {
        "telemetry_lost": [4, 4, 4]
    }
    assert _loss_since({}, {"status_lost": 7}) == {"status_lost": 7}
    assert _loss_since({"status_lost": 2}, {"status_lost": [1, 2]}) == {"status_lost": [1, 2]}


class CountingRobot(SimRobot):
    """A robot with a session whose loss counters count for its whole life, as a device's do."""

    session: Any


def test_a_trials_loss_is_its_own_share_of_the_sessions_counters() -> None:
    """The session had lost 7 rear, 3 front samples and 4 Status before; the trial's two blocks
    (286 + 157 steps) lose 2 + 1 samples and 1 Status each: its share is 4 rear, 2 front, 2 Status."""
    counters = LossCounters(
        telemetry_lost=[7, 3], telemetry_received=[1000, 1000], status_lost=4, bad_frames=9
    )

    def make(spine: Spine) -> ScriptedPlant:
        return ScriptedPlant(spine, loss=counters)

    robot = CountingRobot(make)
    robot.session = type("Session", (), {"loss": counters})()
    res = run_trial(robot, spec())
    assert res.loss == {
        "telemetry_lost": [4, 2],
        "telemetry_received": [443 - 4, 443 - 2],
        "status_lost": 2,
        "bad_frames": 0,
        "ack_retries": 0,
    }
    assert counters.telemetry_lost == [11, 5]  # the session's own counts are left as they are
    again = run_trial(robot, spec())
    assert again.loss["telemetry_lost"] == [4, 2] and again.loss["status_lost"] == 2

    def interrupt(time_s: float, distance_m: float) -> None:
        raise KeyboardInterrupt

    lost_before, status_before = list(counters.telemetry_lost), counters.status_lost
    with pytest.raises(TrialAborted) as err:  # aborted: its share (the block and the soft stop's)
        run_trial(robot, spec(), on_progress=interrupt)
    share = err.value.result.loss
    assert share["telemetry_lost"] == [
        n - o for n, o in zip(counters.telemetry_lost, lost_before, strict=True)
    ]
    assert share["status_lost"] == counters.status_lost - status_before > 0
    assert share["telemetry_lost"][0] < counters.telemetry_lost[0]  # not the session's whole count


def test_result_type() -> None:
    res = run_trial(Bench().robot, spec())
    assert isinstance(res, TrialResult) and res.rrd is None and res.spec == spec()


def test_the_summary_has_one_figure_per_servo_the_telemetry_has() -> None:
    """Three servos, two samples 0.1 s apart: currents (1, −2, 3) A then (3, −2, 1) A → mean |I|
    2, 2, 2 A; rms √5, 2, √5 A; energy 6 V · (3 + 2 + 1) A · 0.1 s = 3.6 J (the first sample has no
    interval before it); slips the last row, in mm."""
    n = 2
    z3 = np.zeros((n, 3))
    tel = TelemetryBlock(
        np.array([0.1, 0.2]),
        z3,
        z3,
        np.array([[1.0, -2.0, 3.0], [3.0, -2.0, 1.0]]),
        np.array([0.01, 0.02]),
        np.array([[0.0, 0.0, 0.0], [1e-3, 2e-3, 3e-3]]),
        np.zeros(n),
        np.zeros((n, 2)),
    )
    res = _summarise(Bench().robot, spec(), "timeout", "why", math.nan, tel, 2.0)
    assert res.mean_current_a == pytest.approx([2.0, 2.0, 2.0])
    assert res.rms_current_a == pytest.approx([math.sqrt(5), 2.0, math.sqrt(5)])
    assert res.energy_j == pytest.approx(3.6)
    assert res.slip_mm == pytest.approx([1.0, 2.0, 3.0])
    assert res.distance_mm == pytest.approx(20.0) and res.mean_speed_mm_s == pytest.approx(100.0)
    empty = _summarise(Bench().robot, spec(), "fault", "why", math.nan, TelemetryBlock.empty(3), 2.0)
    assert len(empty.mean_current_a) == len(empty.slip_mm) == 3


def test_a_device_trial_advances_in_quarter_seconds_and_counts_its_own_losses() -> None:
    """The scripted plant behind the virtual firmware on a real pty (device end on a thread, 10×
    device speed): a device's time passes in real time, so the trial advances 0.25 s at a time
    (the progress prompt, Ctrl-C and the finish stay responsive), soft-stops at the end, and its
    loss counters are the session's growth over the trial."""
    from crawler.wiring import open_robot
    from hal.firmware.device_ports import PtyPort
    from hal.firmware.robot import DeviceRobot
    from hal.firmware.virtual_firmware import VirtualFirmware

    port = PtyPort()
    fw = VirtualFirmware(port, lambda spine: ScriptedPlant(spine, dt_s=0.001), speed=10.0)  # type: ignore[arg-type]
    fw.start()
    try:
        with open_robot(port.describe()) as robot:
            assert isinstance(robot, DeviceRobot)
            seen: list[float] = []
            before = robot.session.loss.as_dict()
            res = run_trial(robot, spec(), on_progress=lambda t, d: seen.append(t))
            after = robot.session.loss.as_dict()
    finally:
        fw.stop()
        port.close()
    assert res.status == "completed"
    assert res.time_s == pytest.approx(3.0, abs=0.01)  # 300 mm at 0.1 m/s
    gaps = np.diff([0.0, *seen])
    # quarter-second steps, not the sim's 2 s chunks (the median: a loaded machine may delay one)
    assert len(seen) >= 8 and float(np.median(gaps)) < 0.5
    # telemetry keeps coming between the trial's end and this line: the share is at most the
    # growth seen here, and far more than nothing (3 s of samples), not the session's whole count
    now_rx: list[int] = after["telemetry_received"]  # type: ignore[assignment]
    then_rx: list[int] = before["telemetry_received"]  # type: ignore[assignment]
    grown = [a - b for a, b in zip(now_rx, then_rx, strict=True)]
    share = res.loss["telemetry_received"]
    assert all(0 < s <= g for s, g in zip(share, grown, strict=True))
    assert share[0] > 0.9 * grown[0]
