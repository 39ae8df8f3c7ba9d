"""How `ServoRobot` plans each period's goal and speed, and the limits and lookahead it works
within, judged on servos that do exactly what they are told (an in-memory bus: each servo moves
toward its goal at the speed it was given)."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from hal.robot import Spine
from hal.servo.bus import BusFacts, Feedback, FloatArray, ServoBus, SliderMapping, Watchdog
from hal.servo.robot import ServoRobot

RATE_HZ = 20.0  # a lookahead of 125 ms: the old rule's moving average is then 12 % short


class IdealServos(ServoBus):
    """Two servos with no dynamics of their own, on a bus that takes no time."""

    name = "ideal"

    def __init__(self) -> None:
        self.pos = np.zeros(2)
        self.goal = np.zeros(2)
        self.speed = np.zeros(2)
        # (host time, speed rev/s, goal rev) per cycle with goals
        self.sent: list[tuple[float, FloatArray, FloatArray]] = []
        self.last = time.perf_counter()

    def open(self) -> BusFacts:
        inf = (math.inf, math.inf)
        return BusFacts("ideal", ((-10.0, 10.0),) * 2, inf, inf, False, Watchdog(0.5))

    def enable(self, hold_rev: FloatArray) -> None:
        self.goal = np.array(hold_rev, dtype=float)

    def cycle(
        self, goal_rev: FloatArray | None, now_rev: FloatArray | None = None, reach_s: float = 0.0
    ) -> Feedback:
        now = time.perf_counter()
        step = self.speed * (now - self.last)
        self.pos = self.pos + np.clip(self.goal - self.pos, -step, step)
        self.last = now
        if goal_rev is not None and now_rev is not None:
            self.goal = np.array(goal_rev, dtype=float)
            self.speed = np.abs(self.goal - np.asarray(now_rev)) / reach_s
            self.sent.append((now, self.speed.copy(), self.goal.copy()))
        nan = np.full(2, math.nan)
        return Feedback(self.pos.copy(), nan, nan)

    def disable(self) -> None:
        self.speed = np.zeros(2)

    def close(self) -> None:
        pass


def test_each_goal_carries_the_references_speed_over_the_next_period() -> None:
    """Period by period, the distance the speed given would cover in its period equals the gait's own
    path over that period: a speed averaged over the 2.5-period lookahead instead would be a
    moving average of the gait's velocity, 8 % short at 2.18 Hz and 20 Hz."""
    bus = IdealServos()
    mm_per_rev = 250.0
    robot = ServoRobot(
        bus, "ideal:", SliderMapping((mm_per_rev,) * 2, (1.0, 1.0), (0.0, 0.0)), operator=lambda _: None,
        rate_hz=RATE_HZ,
    )  # fmt: skip
    try:
        robot.place(Spine("rigid"), 0)
        cmd = robot.make_waveforms(amplitude_mm=11.0, frequency_hz=2.18, phase_deg=180.0)
        robot.start(cmd)
        blocks = [robot.advance(0.25) for _ in range(12)]  # 3 s: 6.5 gait cycles
        robot.estop()  # (no soft stop to wait for: nothing here to protect)
    finally:
        robot.close()
    # Judged against the gait itself, on the bus's clock: the goal sent at host time t is the
    # reference at t + lookahead, and once its amplitude has settled the reference is a sinusoid at
    # the gait's frequency. Fitted to the goals (a least-squares fit, so a late or skipped period of
    # a busy host leaves a hole in the goals, not an error), it gives each period's true path. (This
    # test first judged by the reference the robot records, which shared the robot's own error below
    # and, interpolated across the holes a busy CI host left, read 1.058.)
    period = 1.0 / RATE_HZ
    sent_t = np.array([s[0] for s in bus.sent])
    sent_v = np.array([s[1] for s in bus.sent]) * mm_per_rev  # mm/s
    goal_mm = np.array([s[2] for s in bus.sent]) * mm_per_rev
    steady = sent_t > sent_t[0] + 1.5  # the oscillator's amplitude settled
    omega = 2 * math.pi * 2.18
    t_goal = sent_t[steady] + robot.lookahead_s
    basis = np.stack([np.ones_like(t_goal), np.sin(omega * t_goal), np.cos(omega * t_goal)], axis=1)
    coef, *_ = np.linalg.lstsq(basis, goal_mm[steady], rcond=None)
    residual = goal_mm[steady] - basis @ coef
    # (RMS: a goal stamped late by a pre-empted bus thread sits ~0.1 mm off the curve)
    assert np.sqrt(np.mean(residual**2)) < 0.01 * 11.0, "the goals are not yet the settled sinusoid"

    def gait(t: FloatArray) -> FloatArray:
        return np.stack([np.ones_like(t), np.sin(omega * t), np.cos(omega * t)], axis=1) @ coef

    path_mm = np.abs(gait(sent_t[steady] + period) - gait(sent_t[steady])).sum(axis=0)
    covered_mm = (sent_v[steady] * period).sum(axis=0)
    ratio = covered_mm / path_mm
    # 0.9998-1.0001, also with three processes keeping both cores busy. The lookahead's average speed
    # gives 0.916; a reference interpolated between the goals sent (a period apart, each query half-way
    # between two) gave 0.942, the cos(ωT/2) its chords cut from the gait's amplitude.
    assert np.all(np.abs(ratio - 1) < 0.02), ratio
    # and the reference the robot records (what the run's log shows as commanded) is that sinusoid
    assert robot.run_t0_s is not None
    t_rec = np.concatenate([b.time_s for b in blocks]) + robot.run_t0_s + robot._t_open
    ref_mm = np.concatenate([b.command_m for b in blocks]) * 1e3
    late = t_rec > t_goal[0]
    assert np.max(np.abs(ref_mm[late] - gait(t_rec[late]))) < 0.02 * 11.0


class LossyServos(IdealServos):
    """Every fifth answer lost: the bus returns the last readings, not fresh."""

    def __init__(self) -> None:
        super().__init__()
        self.n = 0
        self.stale = 0
        self.kept: Feedback | None = None

    def cycle(
        self, goal_rev: FloatArray | None, now_rev: FloatArray | None = None, reach_s: float = 0.0
    ) -> Feedback:
        fb = super().cycle(goal_rev, now_rev, reach_s)
        self.n += 1
        if self.n % 5 == 0 and self.kept is not None:
            self.stale += 1
            return Feedback(self.kept.position_rev, self.kept.current_a, self.kept.load_pct, fresh=False)
        self.kept = fb
        return fb


def test_cycles_with_no_new_reading_are_counted_and_said() -> None:
    from trials.report import loss_of

    bus = LossyServos()
    robot = ServoRobot(bus, "lossy:", SliderMapping((250.0,) * 2, (1.0, 1.0), (0.0, 0.0)), rate_hz=200.0)
    try:
        time.sleep(0.5)
        loss = robot.session.loss.as_dict()
    finally:
        robot.close()
    assert loss["stale_cycles"] == loss["cycles"] // 5 or loss["stale_cycles"] == (loss["cycles"] + 1) // 5, (
        loss
    )
    assert loss["failed_cycles"] == 0
    row = {"loss_json": json.dumps(loss)}
    summary = loss_of(row)["summary"]
    assert f"{loss['stale_cycles']} with no new reading" in summary and "none failed" in summary


class ReportingServos(IdealServos):
    """Servos that report limits of their own: positions −0.08..0.1 rev, 2 rev/s, 1.5 A."""

    def __init__(self) -> None:
        super().__init__()
        self.configured: tuple[FloatArray, FloatArray] | None = None

    def open(self) -> BusFacts:
        return BusFacts("reporting", ((-0.08, 0.1),) * 2, (2.0, 2.0), (1.5, 1.5), True, Watchdog(0.5))

    def configure_limits(self, velocity_rev_s: FloatArray, current_a: FloatArray) -> None:
        self.configured = (np.asarray(velocity_rev_s), np.asarray(current_a))


def test_the_limits_are_the_lower_of_those_asked_and_those_the_servos_report() -> None:
    """At 100 mm a turn: the servos allow 8 mm of travel (the nearer end, 0.08 rev from the zero),
    200 mm/s and 1.5 A; asked 15 mm, 400 mm/s and 1 A, the robot keeps 8 mm, 200 mm/s and 1 A, and
    gives the servos its speed limit 1.5× over (so their own controller never clips the wave) and
    its current limit."""
    from hal.robot import ServoLimits

    bus = ReportingServos()
    asked = (ServoLimits(15.0, 1.0, 400.0),) * 2
    robot = ServoRobot(bus, "reporting:", SliderMapping((100.0,) * 2, (1.0, 1.0), (0.0, 0.0)), asked)
    try:
        assert [(lim.travel_mm, lim.current_a, lim.speed_mm_s) for lim in robot.device_limits] == [
            pytest.approx((8.0, 1.5, 200.0))
        ] * 2
        assert [(lim.travel_mm, lim.current_a, lim.speed_mm_s) for lim in robot.limits] == [
            pytest.approx((8.0, 1.0, 200.0))
        ] * 2
        assert bus.configured is not None
        velocity, current = bus.configured
        assert velocity == pytest.approx([3.0, 3.0]) and current == pytest.approx([1.0, 1.0])  # rev/s, A
    finally:
        robot.close()


@pytest.mark.parametrize(("rate_hz", "lookahead_s"), [(20.0, 0.125), (50.0, 0.05), (400.0, 0.030)])
def test_goals_lead_by_two_and_a_half_periods_and_never_less_than_30_ms(
    rate_hz: float, lookahead_s: float
) -> None:
    """docs/servos.md: each goal is the oscillator a lookahead ahead, 2.5 periods and at least
    30 ms (at 400 Hz 2.5 periods would be 6.25 ms: a late period would leave the servo no goal)."""
    robot = ServoRobot(
        IdealServos(), "ideal:", SliderMapping((250.0,) * 2, (1.0, 1.0), (0.0, 0.0)), rate_hz=rate_hz
    )
    try:
        assert robot.lookahead_s == pytest.approx(lookahead_s)
    finally:
        robot.close()
