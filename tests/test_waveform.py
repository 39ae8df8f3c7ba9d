"""The reference oscillator: phase locking, soft start and stop, duty factor, block = step by step."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_protocol import LocalProtocolError
from firmware_protocol.waveform import Oscillator, ServoWave, duty_angle

DT = 0.001


def pair(phase_front_deg: float = 180.0, **kw: float) -> list[ServoWave | None]:
    return [
        ServoWave(amplitude_m=0.01, frequency_hz=2.5, phase_deg=0.0, **kw),
        ServoWave(amplitude_m=0.01, frequency_hz=2.5, phase_deg=phase_front_deg, **kw),
    ]


def phase_difference_deg(osc: Oscillator) -> float:
    return math.degrees(osc.phase_rad[1] - osc.phase_rad[0]) % 360.0


def test_start_gives_the_exact_phase_difference_from_the_first_step() -> None:
    osc = Oscillator(2)
    osc.start(pair(180.0), [0.0, 0.0])
    x = osc.run(4000, DT)
    assert phase_difference_deg(osc) == pytest.approx(180.0, abs=1e-9)
    # Once the soft start is over the sliders are in antiphase.
    assert np.allclose(x[-1000:, 0], -x[-1000:, 1], atol=1e-6)


def test_coupling_pulls_a_wrong_phase_to_the_commanded_one_exponentially() -> None:
    k = 4.0
    osc = Oscillator(2)
    osc.start(pair(180.0, coupling_per_s=k), [0.0, 0.0])
    osc.run(100, DT)
    osc.retarget(pair(90.0, coupling_per_s=k))
    errors = []
    for _ in range(6):
        osc.run(250, DT)
        errors.append(abs(phase_difference_deg(osc) - 90.0))
    assert errors[-1] < 0.5
    # Near lock, e' = −(k12 + k21) sin e: the error shrinks by about e^(−2k·0.25 s) per 250 ms.
    ratio = errors[-1] / errors[-2]
    assert ratio == pytest.approx(math.exp(-2 * k * 0.25), rel=0.05)


def test_soft_start_follows_first_order_amplitude_dynamics() -> None:
    alpha = 3.0
    osc = Oscillator(2)
    osc.start(pair(alpha_per_s=alpha), [0.0, 0.0])
    for t in (0.1, 0.5, 1.0):
        osc_t = Oscillator(2)
        osc_t.start(pair(alpha_per_s=alpha), [0.0, 0.0])
        osc_t.run(round(t / DT), DT)
        assert osc_t.amplitude_m[0] == pytest.approx(0.01 * (1 - math.exp(-alpha * t)), rel=1e-9)
    x = osc.run(1, DT)
    assert abs(x[0, 0]) < 1e-4  # no jump at the start


def test_offset_moves_smoothly_from_where_the_servo_was() -> None:
    osc = Oscillator(2)
    osc.start(pair(offset_m=0.005), [0.002, -0.003])
    x = osc.run(3000, DT)
    assert np.max(np.abs(np.diff(x, axis=0))) < 0.01 * 2 * math.pi * 2.5 * DT * 1.5
    assert osc.offset_m == pytest.approx([0.005, 0.005], abs=1e-6)


def test_soft_stop_decays_and_settles() -> None:
    osc = Oscillator(2)
    osc.start(pair(alpha_per_s=5.0), [0.0, 0.0])
    osc.run(3000, DT)
    osc.stop()
    assert not osc.settled
    x = osc.run(4000, DT)
    assert osc.settled
    assert np.max(np.abs(x[-100:])) < 1e-6
    assert np.max(np.abs(np.diff(x, axis=0))) < 0.01 * 2 * math.pi * 2.5 * DT * 1.01


@pytest.mark.parametrize("duty", [0.3, 0.5, 0.7])
def test_duty_factor_is_the_fraction_of_the_period_spent_moving_down(duty: float) -> None:
    phi = np.linspace(0, 2 * np.pi, 200_001)
    x = np.cos(duty_angle(phi, duty))
    falling = np.diff(x) < 0
    assert falling.mean() == pytest.approx(duty, abs=1e-3)
    assert np.max(np.abs(np.diff(x))) < 1e-3  # continuous, including at φ = 2πD


def test_the_printed_formula_would_jump_at_2pi_d() -> None:
    d = 0.3
    phi = 2 * np.pi * d + 1e-9
    printed = (phi + 2 * np.pi * (1 - 2 * d)) / (2 * (1 - 2 * d))
    assert abs(math.cos(printed) - math.cos(math.pi)) > 0.1
    assert float(np.cos(duty_angle(phi, d))) == pytest.approx(-1.0, abs=1e-6)


def test_half_duty_is_a_pure_cosine() -> None:
    phi = np.linspace(0, 4 * np.pi, 1001)
    assert np.allclose(np.cos(duty_angle(phi, 0.5)), np.cos(phi))


def test_a_block_matches_stepping_one_period_at_a_time() -> None:
    for waves in (pair(180.0), pair(180.0, duty=0.3)):
        a, b = Oscillator(2), Oscillator(2)
        a.start(waves, [0.0, 0.001])
        b.start(waves, [0.0, 0.001])
        block = a.run(2000, DT)
        steps = np.stack([b.step(DT) for _ in range(2000)])
        assert np.max(np.abs(block - steps)) < 1e-12
    # Unlocked (phases being pulled together) the block path steps too, and agrees.
    a, b = Oscillator(2), Oscillator(2)
    for o in (a, b):
        o.start(pair(180.0), [0.0, 0.0])
        o.retarget(pair(60.0))
    assert np.max(np.abs(a.run(500, DT) - np.stack([b.step(DT) for _ in range(500)]))) < 1e-12


def test_frequency_change_while_running_keeps_the_position_continuous() -> None:
    osc = Oscillator(2)
    osc.start(pair(), [0.0, 0.0])
    x1 = osc.run(3000, DT)
    osc.retarget([ServoWave(amplitude_m=0.01, frequency_hz=4.0, phase_deg=p) for p in (0.0, 180.0)])
    x2 = osc.run(10, DT)
    assert abs(x2[0, 0] - x1[-1, 0]) < 0.01 * 2 * math.pi * 4.0 * DT * 1.01


def test_bad_waves_are_refused() -> None:
    with pytest.raises(LocalProtocolError, match="duty"):
        ServoWave(amplitude_m=0.01, frequency_hz=1.0, duty=1.0)
    with pytest.raises(LocalProtocolError, match="amplitude_m"):
        ServoWave(amplitude_m=-0.01, frequency_hz=1.0)
    with pytest.raises(LocalProtocolError, match="3 waves given for 2 servos"):
        Oscillator(2).start([None, None, None], [0.0, 0.0, 0.0])
