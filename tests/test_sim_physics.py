"""Physical sense away from the tuned point: symmetry, limits, convergence, the servo's voltage limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

import sim
from sim import CrawlerSim, SimParams, run_crawl

SHORT_M = 0.6  # a quarter of the course: enough strokes to be past the soft start, cheap to run


def _distance_after(params: SimParams, seconds: float, **kw: float | str | None) -> float:
    res = run_crawl(params, distance_m=math.inf, timeout_s=seconds, **kw)  # type: ignore[arg-type]
    return res.distance_m


def test_no_wedge_anisotropy_gives_no_net_crawl() -> None:
    normal = _distance_after(SimParams(), 5.0)
    p = SimParams()
    for mu in (p.mu_forward, p.mu_backward, 0.3):
        iso = SimParams(mu_forward=mu, mu_backward=mu)
        for spine, k in (("rigid", None), ("spring", 7.54)):
            d = _distance_after(iso, 5.0, spine=spine, stiffness_n_per_mm=k)
            assert abs(d) < 0.02 * normal, (mu, spine, d, normal)


def test_zero_amplitude_gives_no_crawl() -> None:
    res = run_crawl(
        amplitude_m=0.0, distance_m=math.inf, timeout_s=3.0, spine="spring", stiffness_n_per_mm=7.54
    )
    assert res.distance_m == 0.0
    assert np.all(res.block.force_n == 0.0)


@pytest.mark.parametrize("spine,k", [("rigid", None), ("spring", 7.54)])
def test_reversed_wedge_crawls_backward(spine: sim.Spine, k: float | None) -> None:
    p = SimParams()
    forward = _distance_after(p, 5.0, spine=spine, stiffness_n_per_mm=k)
    rev = SimParams(mu_forward=p.mu_backward, mu_backward=p.mu_forward)
    backward = _distance_after(rev, 5.0, spine=spine, stiffness_n_per_mm=k)
    assert forward > 0.3
    # the mirror image of the robot: about the same speed, the other way
    assert -1.1 * forward < backward < -0.9 * forward


@pytest.mark.parametrize("spine,k", [("rigid", None), ("spring", 7.54), ("spring", 0.51)])
def test_time_step_convergence(spine: sim.Spine, k: float | None) -> None:
    t1 = run_crawl(SimParams(), spine=spine, stiffness_n_per_mm=k).time_s
    t_half = run_crawl(SimParams(dt_s=0.0005), spine=spine, stiffness_n_per_mm=k).time_s
    assert abs(t_half - t1) / t1 < 0.01, (t1, t_half)


def test_very_stiff_spring_matches_rigid() -> None:
    rigid = run_crawl(spine="rigid").time_s
    stiff = run_crawl(spine="spring", stiffness_n_per_mm=1000.0).time_s
    assert abs(stiff - rigid) / rigid < 0.01, (rigid, stiff)
    softest = run_crawl(spine="spring", stiffness_n_per_mm=0.1, timeout_s=90.0)
    assert softest.completed  # 0.1 N/mm is still a working (slow) robot, not a numerical failure


def test_solver_iterations_are_converged() -> None:
    base = run_crawl(spine="spring", stiffness_n_per_mm=7.54).time_s
    more = run_crawl(SimParams(solver_iterations=60), spine="spring", stiffness_n_per_mm=7.54).time_s
    assert abs(more - base) / base < 0.01


# ------------------------------------------------------------------ servo: constant-voltage limits
def test_servo_limits_do_not_bind_at_the_defaults() -> None:
    res = run_crawl(spine="spring", stiffness_n_per_mm=7.54)
    p = SimParams()
    assert res.saturated_fraction == 0.0
    assert np.max(res.peak_force_n) < 0.5 * p.servo_stall_force_n


def test_servo_follows_the_torque_speed_line_when_it_binds() -> None:
    # a weak servo: stall 4 N, no-load 0.2 m/s, so pushing the robot needs most of its force
    weak = SimParams(servo_stall_force_n=4.0, servo_no_load_speed_m_per_s=0.2)
    res = run_crawl(weak, spine="rigid", distance_m=SHORT_M, timeout_s=60.0)
    blk = res.block
    v = np.gradient(blk.position_m, weak.dt_s, axis=0)
    f = blk.force_n
    c = weak.servo_stall_force_n / weak.servo_no_load_speed_m_per_s
    # never outside the line F_s − c·v (pushing) ...
    pushing = f * v > 0
    assert np.all(np.abs(f[pushing]) <= weak.servo_stall_force_n - c * np.abs(v[pushing]) + 0.05)
    assert np.max(np.abs(v)) <= weak.servo_no_load_speed_m_per_s + 1e-3
    # ... and on it for a good share of the time, which slows the crawl
    assert res.saturated_fraction > 0.05
    normal = run_crawl(spine="rigid", distance_m=SHORT_M)
    assert res.time_s > 1.05 * normal.time_s


def test_current_comes_from_force_through_the_motor_constant() -> None:
    p = SimParams()
    res = run_crawl(p, spine="rigid", distance_m=SHORT_M)
    k_n_per_a = p.servo_stall_force_n / p.servo_stall_current_a
    np.testing.assert_allclose(res.block.current_a, res.block.force_n / k_n_per_a)
    assert np.all(res.mean_abs_current_a > 0.0)


def test_measured_phase_is_the_commanded_one() -> None:
    for phase in (90.0, 180.0, 270.0):
        res = run_crawl(phase_deg=phase, distance_m=SHORT_M)
        assert abs((res.measured_phase_deg - phase + 180.0) % 360.0 - 180.0) < 3.0


def test_setpoints_are_clipped_to_the_slide() -> None:
    model = CrawlerSim()
    blk = model.step_block(np.tile([0.1, -0.1], (800, 1)))
    travel = SimParams().slide_travel_m
    assert np.max(np.abs(blk.position_m)) <= travel + 1e-4
