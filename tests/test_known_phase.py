"""Known answers for find-phase (trials/phase_fit.py, trials/phase.py): the local quadratic's vertex,
the Fourier fit, the bootstrap intervals, where the search puts its next trial, and the search as a
trial source.

Synthetic responses with a known optimum (150° and 210°, so a sign slip shows as 130° or 190°);
intervals are checked against normal theory (OLS covariance and the delta method, computed here
with numpy's polyfit and inverse), which the residual bootstrap must approximate.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from trials.phase import PhaseSearch, PhaseSource
from trials.phase_fit import SPREAD_DEG, WINDOW_DEG, PhaseFit, _vertex, _wrap, fit_response, next_phase
from trials.spec import TrialSpec
from trials.tasks import SourceError, Task


def parabola(phase_deg: float, best_deg: float = 150.0) -> float:
    """16 s at the best phase, + 1 ms per degree² of wrapped distance from it."""
    d = (phase_deg - best_deg + 180.0) % 360.0 - 180.0
    return 16.0 + 1e-3 * d * d


def cosine(phase_deg: np.ndarray, best_deg: float = 210.0) -> np.ndarray:
    """17 − cos(φ − best): 16 s at best; = 17 + 0.866025·cos φ + 0.5·sin φ for best = 210°."""
    return np.asarray(17.0 - np.cos(np.radians(phase_deg - best_deg)))


# -- the vertex ------------------------------------------------------------------------------------


def test_vertex_is_minus_b_over_2c() -> None:
    # y = 1 − 2u + 0.1u²: dy/du = −2 + 0.2u = 0 at u = +10 (a sign slip gives −10)
    assert _vertex(np.array([1.0, -2.0, 0.1])) == pytest.approx(10.0)
    # y = 1 + 3u + 0.5u²: u = −3/(2·0.5) = −3 (a curvature below 1 still counts as opening upward)
    assert _vertex(np.array([1.0, 3.0, 0.5])) == pytest.approx(-3.0)
    assert _vertex(np.array([0.0, -1e-3, 1e-4])) == pytest.approx(5.0)  # small numbers: 1e-3/2e-4


def test_vertex_is_kept_inside_the_window() -> None:
    # u = 20/(2·0.1) = 100° is outside ±45°: the window's edge on the vertex's side
    assert _vertex(np.array([0.0, -20.0, 0.1])) == WINDOW_DEG == 45.0
    assert _vertex(np.array([0.0, 20.0, 0.1])) == -45.0
    assert _vertex(np.array([0.0, -9.0, 0.1])) == pytest.approx(45.0)  # exactly at the edge
    assert _vertex(np.array([0.0, 8.9, 0.1])) == pytest.approx(-44.5)  # just inside


def test_vertex_of_a_line_or_a_cap_is_the_downhill_edge() -> None:
    # no minimum inside: go to the edge the response falls towards
    assert _vertex(np.array([0.0, 1.0, 0.0])) == -45.0  # rising: the low side is u < 0
    assert _vertex(np.array([0.0, -1.0, 0.0])) == 45.0
    assert _vertex(np.array([0.0, 1.0, -0.1])) == -45.0  # opens downward
    assert _vertex(np.array([0.0, -1.0, -0.1])) == 45.0
    assert _vertex(np.array([0.0, 0.0, 0.0])) == 45.0  # flat: the upper edge, by convention
    assert _vertex(np.array([0.0, 1.0, 1e-13])) == -45.0  # curvature below 1e-12 counts as none


# -- fit_response ------------------------------------------------------------------------------------


def test_fit_finds_the_minimum_of_a_parabola_at_150() -> None:
    """Trials every 20°: 140° and 160° tie as fastest (16.1 s); the first, 140°, is the centre, and
    the window 100…180° holds five trials on the exact parabola: vertex u = +10 → 150°."""
    phases = np.arange(0.0, 360.0, 20.0)
    fit = fit_response(phases, [parabola(p) for p in phases])
    assert fit.center_deg == 140.0
    assert fit.local is not None
    # the local quadratic in u = φ − 140: 16 + 1e-3(u − 10)² = 16.1 − 0.02u + 0.001u²
    assert fit.local == pytest.approx([16.1, -0.02, 1e-3], abs=1e-9)
    assert fit.best_phase_deg == pytest.approx(150.0, abs=1e-6)
    assert fit.best_time_s == pytest.approx(16.0, abs=1e-9)
    assert fit.ci_deg == pytest.approx((150.0, 150.0), abs=1e-6)  # no residuals, no spread


@pytest.mark.parametrize(
    ("offset_deg", "center_deg"),
    [(5.0, 205.0), (15.0, 215.0)],  # the fastest trial 5° below the minimum, then 5° above it
)
def test_fit_finds_the_minimum_of_a_cosine_at_210(offset_deg: float, center_deg: float) -> None:
    phases = np.arange(offset_deg, 360.0, 20.0)
    fit = fit_response(phases, cosine(phases))
    assert fit.center_deg == center_deg
    # a quadratic over ±45° is cos's Taylor expansion to within 0.2° of the vertex
    assert fit.best_phase_deg == pytest.approx(210.0, abs=0.2)
    assert fit.best_time_s == pytest.approx(16.0, abs=2e-3)
    lo, hi = fit.ci_deg
    assert lo < fit.best_phase_deg < hi and hi - lo < 1.0
    # the Fourier series of 17 − cos(φ − 210°) = 17 + cos 30°·cos φ + sin 30°·sin φ, exactly
    assert fit.order == 2
    assert fit.coefficients == pytest.approx([17.0, math.cos(math.radians(30)), 0.5, 0.0, 0.0], abs=1e-9)
    assert fit.residual_sd_s == pytest.approx(0.0, abs=1e-9)
    assert fit.predict([210.0, 30.0, 120.0]) == pytest.approx([16.0, 18.0, 17.0], abs=1e-9)


def test_fit_falls_back_to_the_fourier_minimum_with_few_trials_near_the_fastest() -> None:
    """The search's opening spread, 0°, 60°, … 300°: 180° and 240° tie as fastest (17 − cos 30°),
    and nothing else is within 45° of 180°, so the minimum is the Fourier curve's on the 1° grid."""
    phases = np.arange(0.0, 360.0, 60.0)
    fit = fit_response(phases, cosine(phases))
    assert fit.center_deg == 180.0
    assert fit.local is None and fit.boot_local is None
    assert fit.best_phase_deg == 210.0
    assert fit.best_time_s == pytest.approx(16.0, abs=1e-9)
    assert fit.ci_deg == (210.0, 210.0)
    assert fit.boot_minima_deg == pytest.approx(np.full(400, 210.0))


def test_fourier_fallback_across_zero() -> None:
    """Minimum at 350°: the grid's minimum is 350, its arc interval wraps, not 350 ± 340."""
    phases = np.arange(0.0, 360.0, 60.0)
    rng = np.random.default_rng(5)
    times = cosine(phases, 350.0) + rng.normal(0.0, 0.01, phases.size)
    fit = fit_response(phases, times)
    assert fit.local is None
    assert fit.best_phase_deg == pytest.approx(350.0, abs=3.0)
    lo, hi = fit.ci_deg
    assert lo <= fit.best_phase_deg <= hi and hi - lo < 30.0


def test_fit_ignores_failed_trials_and_reads_phases_modulo_360() -> None:
    phases = np.arange(0.0, 360.0, 20.0)
    times = np.array([parabola(p) for p in phases])
    clean = fit_response(phases, times)
    with_nan = fit_response(np.append(phases, 150.0), np.append(times, math.nan))
    assert with_nan.best_phase_deg == clean.best_phase_deg
    assert with_nan.coefficients == pytest.approx(clean.coefficients)
    shifted = fit_response(phases + 360.0, times)
    assert shifted.center_deg == 140.0 and shifted.best_phase_deg == pytest.approx(150.0)


def test_fit_order_is_cut_to_what_the_trials_determine() -> None:
    """K harmonics need 2K + 1 trials: 4 trials give K = 1 (3 coefficients), 5 give K = 2."""
    four = np.array([0.0, 90.0, 180.0, 270.0])
    fit = fit_response(four, cosine(four))
    assert fit.order == 1
    assert fit.coefficients == pytest.approx([17.0, math.cos(math.radians(30)), 0.5], abs=1e-9)
    five = np.arange(0.0, 360.0, 72.0)
    assert fit_response(five, cosine(five)).order == 2
    assert fit_response(five, cosine(five), order=1).order == 1
    with pytest.raises(ValueError, match="at least 3 finished trials, got 2"):
        fit_response([0.0, 90.0, 180.0], [16.0, math.nan, 17.0])


def _noisy() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(3)
    phases = np.arange(0.0, 360.0, 10.0)
    return phases, np.array([parabola(p, 152.0) for p in phases]) + rng.normal(0.0, 0.05, phases.size)


def test_vertex_interval_matches_the_delta_method() -> None:
    """The residual bootstrap's 95 % interval of the vertex ≈ vertex ± 1.96·se, se from the delta
    method on the OLS fit of the window's trials: v = −b/2c, ∇v = (0, −1/2c, b/2c²)."""
    phases, times = _noisy()
    fit = fit_response(phases, times)
    u = _wrap(phases - fit.center_deg)
    near = np.abs(u) <= 45.0
    c, b, a = np.polyfit(u[near], times[near], 2)
    n = int(near.sum())
    resid = times[near] - np.polyval([c, b, a], u[near])
    q = np.column_stack([np.ones(n), u[near], u[near] ** 2])
    cov = resid @ resid / (n - 3) * np.linalg.inv(q.T @ q)
    grad = np.array([0.0, -1.0 / (2 * c), b / (2 * c * c)])
    se = math.sqrt(grad @ cov @ grad)
    vertex = fit.center_deg - b / (2 * c)
    assert fit.local == pytest.approx([a, b, c], rel=1e-9)
    assert fit.best_phase_deg == pytest.approx(vertex, abs=1e-3)
    assert fit.best_time_s == pytest.approx(a - b * b / (4 * c), abs=1e-9)
    lo, hi = fit.ci_deg
    assert vertex - lo == pytest.approx(1.96 * se, rel=0.15)
    assert hi - vertex == pytest.approx(1.96 * se, rel=0.15)
    assert np.std(fit.boot_minima_deg) == pytest.approx(se, rel=0.15)
    assert fit.boot_local is not None and fit.boot_local.shape == (400, 3)
    # the bootstrap fits scatter about the fit, as OLS says they should
    assert np.std(fit.boot_local, axis=0) == pytest.approx(np.sqrt(np.diag(cov)), rel=0.15)
    assert np.mean(fit.boot_local, axis=0) == pytest.approx([a, b, c], rel=0.05)


def test_fourier_bootstrap_and_band_match_ols() -> None:
    """Each bootstrap Fourier fit ≈ OLS draw: its sd per coefficient ≈ σ̂·√diag((XᵀX)⁻¹), σ̂ with
    n − 2K − 1 dof; the band at 95 % ≈ curve ± 1.96·se of the prediction."""
    phases, times = _noisy()
    fit = fit_response(phases, times, n_boot=800)
    phi = np.radians(phases)
    x = np.column_stack([np.ones_like(phi), np.cos(phi), np.sin(phi), np.cos(2 * phi), np.sin(2 * phi)])
    beta = np.linalg.solve(x.T @ x, x.T @ times)
    resid = times - x @ beta
    sigma2 = resid @ resid / (len(times) - 5)
    cov = sigma2 * np.linalg.inv(x.T @ x)
    assert fit.coefficients == pytest.approx(beta, rel=1e-9)
    assert fit.residual_sd_s == pytest.approx(math.sqrt(sigma2), rel=1e-9)
    assert fit.boot_coefficients.shape == (800, 5)
    assert np.std(fit.boot_coefficients, axis=0) == pytest.approx(np.sqrt(np.diag(cov)), rel=0.15)
    grid = np.array([0.0, 90.0, 150.0, 300.0])
    g = np.radians(grid)
    xg = np.column_stack([np.ones_like(g), np.cos(g), np.sin(g), np.cos(2 * g), np.sin(2 * g)])
    se = np.sqrt(np.einsum("ij,jk,ik->i", xg, cov, xg))
    lo, hi = fit.band(grid)
    assert fit.predict(grid) - lo == pytest.approx(1.96 * se, rel=0.2)
    assert hi - fit.predict(grid) == pytest.approx(1.96 * se, rel=0.2)
    lo50, hi50 = fit.band(grid, level=0.5)  # the inner half: ± 0.674·se
    assert (hi50 - lo50) / 2 == pytest.approx(0.674 * se, rel=0.2)


def test_the_bootstrap_seed_is_what_repeats_it() -> None:
    phases, times = _noisy()
    a, b = fit_response(phases, times, seed=7), fit_response(phases, times, seed=7)
    assert a.ci_deg == b.ci_deg and np.array_equal(a.boot_coefficients, b.boot_coefficients)
    c = fit_response(phases, times, seed=8)
    assert not np.array_equal(a.boot_coefficients, c.boot_coefficients)
    assert fit_response(phases, times, n_boot=50).boot_minima_deg.shape == (50,)


# -- next_phase ----------------------------------------------------------------------------------------


def _fit(center_deg: float, best_deg: float, boot_b: np.ndarray | None) -> PhaseFit:
    """A fit whose bootstrap local fits differ only in slope b: their predictions at u spread by
    |u|·sd(b), so the candidate farthest from the centre disagrees most."""
    boot_local = (
        None
        if boot_b is None
        else np.column_stack([np.full_like(boot_b, 16.0), boot_b, np.full_like(boot_b, 1e-3)])
    )
    return PhaseFit(
        order=2,
        coefficients=np.zeros(5),
        best_phase_deg=best_deg,
        ci_deg=(best_deg, best_deg),
        best_time_s=16.0,
        residual_sd_s=0.0,
        boot_coefficients=np.zeros((4, 5)),
        boot_minima_deg=np.zeros(4),
        center_deg=center_deg,
        local=None if boot_b is None else np.array([16.0, 0.0, 1e-3]),
        boot_local=boot_local,
    )


SLOPES = np.array([-1.0, 1.0, -1.0, 1.0])  # sd 1: the spread at u is |u|


def test_next_phase_goes_where_the_bootstrap_disagrees_most() -> None:
    """Centre 180°, best 190° (u = 10): candidates u = −10, 10, 30 (190 ± 20°) with spreads 10, 10,
    30: the flank at 210°."""
    assert SPREAD_DEG == 20.0
    assert next_phase(_fit(180.0, 190.0, SLOPES), tried_deg=[180.0]) == 210.0


def test_next_phase_discounts_phases_tried_already() -> None:
    fit = _fit(180.0, 190.0, SLOPES)
    # 210° tried once: 30/2 = 15 still beats 10/1
    assert next_phase(fit, [210.0]) == 210.0
    # 190° once, 210° three times: 170° has 10/1, 190° 10/2, 210° 30/4 = 7.5 → 170°
    assert next_phase(fit, [190.0, 210.0, 210.0, 210.0]) == 170.0
    # "tried" means within half a step (2.5°) of it: 212° counts for 210°, 213° does not
    assert next_phase(fit, [190.0, 212.0, 212.0, 212.0]) == 170.0
    assert next_phase(fit, [190.0, 213.0, 213.0, 213.0]) == 210.0


def test_next_phase_candidates_are_clipped_to_the_window_and_rounded_to_the_step() -> None:
    # best u = 40: flanks 20 and 60 → 45 (the window's edge): spreads 20, 40, 45 → 180 + 45
    assert next_phase(_fit(180.0, 220.0, SLOPES), [180.0]) == 225.0
    # best u = −40: the low flank is clipped to −45 → 135°
    assert next_phase(_fit(180.0, 140.0, SLOPES), [180.0]) == 135.0
    # best u = 12: candidates −8, 12, 32 round to −10, 10, 30 (5° steps) → 210°
    assert next_phase(_fit(180.0, 192.0, SLOPES), [180.0]) == 210.0
    # 2° steps keep 32 → 212°
    assert next_phase(_fit(180.0, 192.0, SLOPES), [180.0], step_deg=2.0) == 212.0


def test_next_phase_wraps_around_zero() -> None:
    # centre 350°, best 355° (u = 5): candidates 335°, 355°, 15° (not 375°): spread 25 at 15°
    assert next_phase(_fit(350.0, 355.0, SLOPES), [350.0]) == 15.0
    # best 345° (u = −5): −25 → 325°; 15 → 5°; the far flank −25 wins
    assert next_phase(_fit(350.0, 345.0, SLOPES), [350.0]) == 325.0
    # tried phases are compared around the circle: −15° and 705° are both 345°
    fit = _fit(10.0, 5.0, SLOPES)  # u = −5: candidates −25, −5, 15 → 345°, 5°, 25° (spreads 25, 5, 15)
    assert next_phase(fit, [10.0]) == 345.0
    assert next_phase(fit, [10.0, 345.0, -15.0, 705.0]) == 25.0  # 345° counted 3 times: 25/4 < 15


def test_next_phase_without_a_local_fit_fills_the_window_far_from_the_tried() -> None:
    """The opening spread 0, 60, … 300 with the fastest at 180: candidates 135…225 in 5° steps;
    the farthest from any trial are 150° and 210° (30° from 120/180/240): the first, 150°."""
    fit = _fit(180.0, 210.0, None)
    spread = [0.0, 60.0, 120.0, 180.0, 240.0, 300.0]
    assert next_phase(fit, spread) == 150.0
    assert next_phase(fit, [*spread, 150.0]) == 210.0
    # around zero: centre 0, tried 0 and 300 (= −60): the farthest is +45
    assert next_phase(_fit(0.0, 0.0, None), [0.0, 300.0]) == 45.0
    assert next_phase(_fit(0.0, 0.0, None), [0.0, 60.0]) == 315.0  # −45 is farthest from 0 and 60
    # with 45° tried too, the farthest on the 5° grid is −30 (30 from 0 and 300); a 10° grid
    # (−45, −35, …) has no −30: −35 (25 from 300) comes first of the 25s
    assert next_phase(_fit(0.0, 0.0, None), [0.0, 300.0, 45.0]) == 330.0
    assert next_phase(_fit(0.0, 0.0, None), [0.0, 300.0, 45.0], step_deg=10.0) == 325.0


# -- PhaseSearch --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("best_deg", "spread_fastest_deg"), [(150.0, 120.0), (210.0, 180.0), (152.5, 180.0), (208.5, 180.0)]
)
def test_search_finds_the_minimum(best_deg: float, spread_fastest_deg: float) -> None:
    """Twelve trials on an exact parabola: the local fit is exact once four distinct trials lie
    within 45° of the fastest, so the answer is the minimum itself. Off the 5° grid (152.5°, 208.5°)
    the fastest trial is 2.5° or 1.5° from it, so a sign slip in the vertex would answer 147.5° or
    211.5°; on it (150°, 210°) the search also lands on the minimum."""
    search = PhaseSearch(budget=12)
    fit, points = search.run(lambda phase, i: parabola(phase, best_deg))
    assert fit.best_phase_deg == pytest.approx(best_deg, abs=1e-6)
    assert fit.ci_deg == pytest.approx((best_deg, best_deg), abs=1e-6)
    assert len(points) == 12 and search.finished
    phases = [p for p, _ in points]
    assert phases[:6] == [0.0, 60.0, 120.0, 180.0, 240.0, 300.0]
    # the spread's fastest (for 150° a tie of 120° and 180° goes to the lower; 152.5° is nearer 180°);
    # no local fit yet, so the window's point farthest from the tried, first of ±30°: 30° below it
    assert (
        fit.center_deg == pytest.approx(round(best_deg / 5.0) * 5.0) or abs(fit.center_deg - best_deg) <= 2.5
    )
    assert phases[6] == spread_fastest_deg - 30.0
    assert all(abs(float(_wrap(p - best_deg))) <= 60.0 for p in phases[6:])


def test_search_spread_and_slots() -> None:
    search = PhaseSearch(budget=8, initial=6)
    assert search.propose(2) == [0.0, 60.0]
    assert search.propose(3) == [120.0, 180.0, 240.0]
    assert search.propose() == [300.0]  # the rest of the spread
    assert search.propose() == []  # results awaited
    for i, p in enumerate(search.phases):
        if i != 4:
            search.tell(i, parabola(p))
    assert search.propose() == [] and not search.finished
    search.tell(4, math.nan)  # a failed trial is told as NaN
    assert math.isnan(search.times[4]) and search.points[4][0] == 240.0 and math.isnan(search.points[4][1])
    assert [p for p, _ in search.points] == [0.0, 60.0, 120.0, 180.0, 240.0, 300.0]
    assert search.propose(0) == []
    (seventh,) = search.propose(5)  # sequential after the spread: one at a time
    assert seventh == 90.0  # fastest of the finite ones is 120°; 90° is 30° from 120° and 60°
    assert search.propose() == []
    search.tell(6, parabola(seventh))
    assert len(search.propose(5)) == 1
    search.tell(7, parabola(search.phases[7]))
    assert search.finished and search.propose() == []  # budget 8 spent
    assert len(search.phases) == 8


def test_search_with_batches_proposes_several_as_if_the_earlier_were_tried() -> None:
    search = PhaseSearch(budget=9, batch=3)
    for i, p in enumerate(search.propose()):
        search.tell(i, parabola(p))
    batch = search.propose()
    # fastest 120° (tie with 180°, first), no local fit: 90° (30° from 60°/120°), then with 90°
    # tried, 150° (30° from 120°/180°), then the window's farthest from all of those: 75° (15°)
    assert batch == [90.0, 150.0, 75.0]
    fit = search.fit()
    assert batch[2] == next_phase(fit, [*search.phases[:6], 90.0, 150.0])
    assert search.propose() == []
    assert PhaseSearch(budget=9, batch=5).propose(2) == [0.0, 60.0]  # slots cap the spread too


def test_search_fit_is_cached_per_result_count_and_seeded_as_documented() -> None:
    search = PhaseSearch(budget=8, seed=4)
    for i, p in enumerate(search.propose()):
        search.tell(i, parabola(p, 152.0) + 0.01 * math.sin(7 * i))
    fit6 = search.fit()
    assert search.fit() is fit6  # the same results: the same fit
    same = fit_response(*zip(*search.points, strict=True), order=2, seed=4)  # seed after the spread
    assert np.array_equal(fit6.boot_coefficients, same.boot_coefficients)
    (p,) = search.propose()
    search.tell(6, parabola(p, 152.0))
    fit7 = search.fit()
    assert fit7 is not fit6
    seven = fit_response(*zip(*search.points, strict=True), order=2, seed=4 + 7)  # seed + n after n
    assert np.array_equal(fit7.boot_coefficients, seven.boot_coefficients)


def test_search_refuses_budgets_too_small_for_its_order() -> None:
    PhaseSearch(budget=6, initial=6)  # the budget may be the spread alone
    PhaseSearch(budget=5, initial=5, order=2)  # 2K + 1 = 5 trials fit order 2
    with pytest.raises(ValueError, match="budget 5 and initial 6 are too small for order 2"):
        PhaseSearch(budget=5, initial=6)
    with pytest.raises(ValueError, match="budget 12 and initial 4 are too small for order 2"):
        PhaseSearch(budget=12, initial=4)
    PhaseSearch(budget=12, initial=3, order=1)
    PhaseSearch(batch=1)
    with pytest.raises(ValueError, match="batch 0: at least 1"):
        PhaseSearch(batch=0)


# -- PhaseSource ----------------------------------------------------------------------------------------


def test_phase_source_keys_seeds_and_results() -> None:
    base = TrialSpec(spine="spring", stiffness_n_per_mm=7.54, seed=10)
    source = PhaseSource(base, PhaseSearch(budget=7))
    assert source.total == 7
    (plan,) = source.planned()
    assert plan == Task("trial00@0", "find-phase", base.replace(phase_deg=0.0, seed=10))
    first = source.propose(2)
    assert [t.key for t in first] == ["trial00@0", "trial01@60"]
    assert [t.case for t in first] == ["find-phase", "find-phase"]
    assert [(t.spec.phase_deg, t.spec.repetition, t.spec.seed) for t in first] == [
        (0.0, 0, 10),
        (60.0, 1, 11),
    ]
    rest = source.propose(10)
    assert [t.key for t in rest] == ["trial02@120", "trial03@180", "trial04@240", "trial05@300"]
    assert rest[-1].spec.seed == 15 and rest[-1].spec.stiffness_n_per_mm == 7.54
    tasks = first + rest
    for t in tasks[:4]:
        source.tell(t, {"status": "completed", "time_s": parabola(t.spec.phase_deg)})
    source.tell(tasks[4], {"status": "timeout", "time_s": 60.0})  # not completed: NaN
    source.tell(tasks[5], {"status": "completed", "time_s": None})  # no time: NaN
    times = source.search.times
    assert times[0] == parabola(0.0) and times[3] == parabola(180.0)
    assert math.isnan(times[4]) and math.isnan(times[5])
    (seventh,) = source.propose(3)
    assert seventh.key == f"trial06@{seventh.spec.phase_deg:g}" and seventh.spec.seed == 16
    assert PhaseSource(base, PhaseSearch(), case="fp").propose(1)[0].case == "fp"


def test_phase_source_says_when_too_few_trials_finished() -> None:
    source = PhaseSource(TrialSpec(spine="rigid"), PhaseSearch(budget=8))
    tasks = source.propose(6)
    for t in tasks[:4]:
        source.tell(t, {"status": "fault", "time_s": None})
    for t in tasks[4:]:
        source.tell(t, {"status": "completed", "time_s": 17.0})
    with pytest.raises(
        SourceError, match=r"^find-phase: a periodic fit needs at least 3 finished trials, got 2$"
    ):
        source.propose(1)


# -- the edges: more known answers ------------------------------------------------------------------


def test_vertex_at_the_curvature_threshold_is_no_curvature() -> None:
    assert _vertex(np.array([0.0, 0.0, 1e-12])) == 45.0  # c ≤ 1e-12: flat → the upper edge
    assert _vertex(np.array([0.0, 0.0, 2e-12])) == 0.0  # just above: −0/(2c) = 0


def test_four_trials_spanning_exactly_the_window_make_a_local_fit() -> None:
    """Fastest 150°; 105° and 195° are exactly 45° from it and count; with 135° that is 4 distinct
    trials, enough for the quadratic: its vertex is the parabola's 152.5° (the Fourier fallback's
    1° grid could not say 152.5)."""
    phases = np.array([0.0, 60.0, 105.0, 135.0, 150.0, 195.0, 270.0])
    fit = fit_response(phases, [parabola(p, 152.5) for p in phases])
    assert fit.center_deg == 150.0 and fit.local is not None
    assert fit.best_phase_deg == pytest.approx(152.5, abs=1e-6)


def test_the_minimum_across_zero_is_reported_in_0_to_360() -> None:
    """Fastest trial at 350°, parabola minimum at 5°: 350 + 15 = 365 → 5° (and the bootstrap minima
    too, every one in [0, 360))."""
    phases = np.arange(0.0, 360.0, 20.0) + 10.0  # 10, 30, … 350
    rng = np.random.default_rng(9)
    times = np.array([parabola(p, 2.0) for p in phases]) + rng.normal(0.0, 0.002, phases.size)
    fit = fit_response(phases, times)
    assert fit.center_deg == 10.0
    clean = fit_response(phases - 10.0, [parabola(p, 355.0) for p in phases - 10.0])
    assert clean.center_deg == 0.0 and clean.best_phase_deg == pytest.approx(355.0, abs=1e-6)
    assert np.all((fit.boot_minima_deg >= 0.0) & (fit.boot_minima_deg < 360.0))
    noisy = rng.normal(0.0, 0.05, 18)
    straddle = fit_response(
        phases - 10.0, [parabola(p, 359.8) + e for p, e in zip(phases - 10.0, noisy, strict=True)]
    )
    m = straddle.boot_minima_deg
    assert np.all((m >= 0.0) & (m < 360.0)) and (m < 10.0).any() and (m > 350.0).any()
    wrapped = _wrap(m - straddle.best_phase_deg)
    assert np.abs(wrapped).max() < 10.0
    # no trials between 350° and 30°: the fastest is 350° (18° from the minimum at 8°), the window
    # 305…35° holds 320, 335, 350 and 30: the vertex u = +18 → 368° → 8°
    gap = np.array([320.0, 335.0, 350.0, 30.0, *np.arange(60.0, 330.0, 30.0)])
    shifted = fit_response(gap, [parabola(p, 8.0) for p in gap])
    assert shifted.center_deg == 350.0 and shifted.best_phase_deg == pytest.approx(8.0, abs=1e-6)


def _skewed() -> tuple[np.ndarray, np.ndarray]:
    """Every 10°, a parabola at 152° with small noise and one slow trial (+0.3 s) at 170°: the
    residuals are skewed to the slow side, in the local window and in the whole-circle fit."""
    phases = np.arange(0.0, 360.0, 10.0)
    rng = np.random.default_rng(11)
    times = np.array([parabola(p, 152.0) for p in phases]) + rng.normal(0.0, 0.02, phases.size)
    times[phases == 170.0] += 0.3
    return phases, times


def test_bootstrap_adds_resampled_residuals_to_the_fit() -> None:
    """y* = ŷ + r*: the mean of the fitted values over the trials moves by mean(r*) (the design has
    a constant column), so it is skewed as the residuals are; ŷ − r* would mirror it."""
    phases, times = _skewed()
    fit = fit_response(phases, times)
    # the whole-circle fit: 36 equally spaced trials, so c₀* − c₀ = mean(r*)
    d0 = fit.boot_coefficients[:, 0] - fit.coefficients[0]
    assert np.mean(d0**3) > 0
    # the local window's trials: mean fitted value = mean(ŷ) + mean(r*)
    assert fit.local is not None and fit.boot_local is not None
    u = _wrap(phases - fit.center_deg)
    q = np.column_stack([np.ones(int((np.abs(u) <= 45).sum())), u[np.abs(u) <= 45], u[np.abs(u) <= 45] ** 2])
    shift = (q @ fit.boot_local.T).mean(axis=0) - (q @ fit.local).mean()
    assert np.mean(shift**3) > 0


def test_interval_is_the_bootstraps_own_quantiles_and_rounded_to_a_thousandth() -> None:
    phases, times = _skewed()
    fit = fit_response(phases, times)
    lo, hi = np.quantile(fit.boot_minima_deg, [0.025, 0.975])
    assert fit.ci_deg == pytest.approx((lo, hi), abs=1e-3)
    assert np.median(fit.boot_minima_deg) == pytest.approx(fit.best_phase_deg, abs=0.2)
    assert fit.local is not None
    c, b = fit.local[2], fit.local[1]
    vertex = fit.center_deg - b / (2 * c)
    assert fit.best_phase_deg == round(vertex, 3) != vertex
    assert fit.ci_deg == (round(fit.ci_deg[0], 3), round(fit.ci_deg[1], 3))
    assert (
        fit_response(phases, times).ci_deg == fit_response(phases, times, seed=0).ci_deg
    )  # seed 0 by default


def test_bootstrap_scale_with_one_degree_of_freedom_left() -> None:
    """Six trials for five Fourier coefficients: one dof, residuals rescaled by √(6/1); the spread
    of the bootstrap c₀ (= the mean of 6 resampled residuals) is √(RSS/1/6). Four trials in the
    window for three quadratic coefficients: likewise √(RSS_local/1/4) for the window's mean."""
    phases = np.arange(0.0, 360.0, 60.0)
    rng = np.random.default_rng(2)
    times = cosine(phases) + rng.normal(0.0, 0.05, 6)
    fit = fit_response(phases, times, n_boot=2000)
    rss = float(np.sum((times - fit.predict(phases)) ** 2))
    assert fit.residual_sd_s == pytest.approx(math.sqrt(rss / 1))  # √(RSS/dof), dof = 6 − 5 = 1
    assert np.std(fit.boot_coefficients[:, 0]) == pytest.approx(math.sqrt(rss / 6), rel=0.1)
    window = np.array([0.0, 60.0, 120.0, 135.0, 150.0, 165.0, 240.0, 300.0])
    times = np.array([parabola(p, 152.0) for p in window]) + rng.normal(0.0, 0.05, window.size)
    times[window == 150.0] = 15.0  # the fastest by far: window 105…195 holds 120, 135, 150, 165
    fit = fit_response(window, times, n_boot=2000)
    assert fit.center_deg == 150.0 and fit.local is not None and fit.boot_local is not None
    u = _wrap(window - 150.0)
    near = np.abs(u) <= 45
    assert near.sum() == 4
    q = np.column_stack([np.ones(4), u[near], u[near] ** 2])
    rss_local = float(np.sum((times[near] - q @ fit.local) ** 2))
    means = (q @ fit.boot_local.T).mean(axis=0)
    assert np.std(means) == pytest.approx(math.sqrt(rss_local / 1 / 4), rel=0.1)


def test_next_phase_ties_go_to_the_lower_flank_and_the_middle_is_the_best() -> None:
    # best = centre (u = 0): flanks −20 and +20 spread equally (20): the lower, 160°, first
    assert next_phase(_fit(180.0, 180.0, SLOPES), [180.0]) == 160.0
    # bootstrap fits that differ only in their constant: every candidate spreads alike, so the
    # least tried wins; the flanks tried, the middle candidate is the best phase itself (190°)
    fit = _fit(180.0, 192.0, SLOPES)
    flat = np.column_stack([16.0 + SLOPES, np.zeros(4), np.full(4, 1e-3)])
    fit = PhaseFit(**{**{f: getattr(fit, f) for f in PhaseFit.__slots__}, "boot_local": flat})
    assert next_phase(fit, [170.0, 210.0]) == 190.0  # 192 rounded to the 5° step
    # exactly half a step away is not "tried": 212.5° does not count for 210°
    assert next_phase(_fit(180.0, 190.0, SLOPES), [190.0, 212.5, 212.5, 212.5]) == 210.0


def test_next_phase_fills_only_the_window_whatever_the_step() -> None:
    # centre 0, tried 0 and 300: with 0.5° steps the farthest inside ±45° is +45°, not 45.5 or 46
    assert next_phase(_fit(0.0, 0.0, None), [0.0, 300.0], step_deg=0.5) == 45.0


def test_search_of_order_1_fits_order_1() -> None:
    search = PhaseSearch(budget=5, initial=3, order=1)
    fit, _ = search.run(lambda p, i: float(cosine(np.array([p]))[0]))
    assert fit.order == 1 and fit.coefficients.shape == (3,)


def test_search_with_batches_never_proposes_past_the_budget() -> None:
    search = PhaseSearch(budget=8, batch=3)
    for i, p in enumerate(search.propose(10)):
        search.tell(i, parabola(p))
    assert len(search.propose(5)) == 2  # the budget's last two, not a batch of three
    assert search.propose(5) == []


def test_a_spent_budget_proposes_nothing_even_when_nothing_can_be_fitted() -> None:
    search = PhaseSearch(budget=6)
    for i, _ in enumerate(search.propose()):
        search.tell(i, 16.0 if i < 2 else math.nan)  # only two finished: no fit is possible
    assert search.finished and search.propose() == [] and search.propose(3) == []


def test_search_run_passes_each_trial_its_index() -> None:
    seen: list[int] = []

    def measure(phase: float, index: int) -> float:
        seen.append(index)
        return parabola(phase)

    PhaseSearch(budget=8).run(measure)
    assert seen == list(range(8))
