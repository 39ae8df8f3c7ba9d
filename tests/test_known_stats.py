"""Known answers for the statistics a campaign reports: the mean, sd and t interval of a case, and
the improvement over rigid with its delta-method interval (paper, Table 3; trials/stats.py).

Every expected number is worked out by hand in a comment or computed by scipy.stats, which
trials/stats.py does not call (it uses scipy.special.stdtrit), so a slip in the formula shows.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as sps

from trials.stats import CaseStats, Improvement, case_stats, improvement, paired_improvement_difference

# A spring case and the rigid reference, three repetitions each (seconds).
CASE_S = [16.0, 16.2, 16.4]  # mean 16.2; deviations −0.2, 0, +0.2 → sd = √(0.08/2) = 0.2
RIGID_S = [17.0, 17.5, 18.0]  # mean 17.5; deviations −0.5, 0, +0.5 → sd = √(0.5/2) = 0.5


def test_case_mean_sd_and_t_interval_match_scipy_t_interval() -> None:
    s = case_stats(CASE_S)
    assert s.n == 3
    assert s.mean_s == pytest.approx(16.2, abs=1e-12)
    assert s.sd_s == pytest.approx(0.2, abs=1e-12)  # ddof = 1, not the population sd 0.1633
    assert s.sem_s == pytest.approx(0.2 / math.sqrt(3), abs=1e-12)
    lo, hi = sps.t.interval(0.95, 3 - 1, loc=16.2, scale=0.2 / math.sqrt(3))
    assert s.ci_s == pytest.approx((lo, hi), abs=1e-9)
    # by hand: t(0.975, 2) = 4.302653; half width 4.302653 · 0.2 / √3 = 0.496828
    assert s.ci_s == pytest.approx((16.2 - 0.496828, 16.2 + 0.496828), abs=1e-6)


def test_t_interval_uses_n_minus_1_degrees_of_freedom() -> None:
    """With n dof (t(0.975, 3) = 3.182) the interval would be 26 % too narrow: half 0.3675 s."""
    s = case_stats(CASE_S)
    half = (s.ci_s[1] - s.ci_s[0]) / 2
    assert half == pytest.approx(4.302653 * 0.2 / math.sqrt(3), rel=1e-6)
    assert half != pytest.approx(3.182446 * 0.2 / math.sqrt(3), rel=1e-3)


def test_t_interval_of_two_and_of_ten_repetitions_match_scipy() -> None:
    for times in ([10.0, 11.0], [float(x) for x in (3, 1, 4, 1, 5, 9, 2, 6, 5, 3)]):
        s = case_stats(times)
        n = len(times)
        mean = sum(times) / n
        sd = math.sqrt(sum((x - mean) ** 2 for x in times) / (n - 1))
        assert (s.n, s.mean_s, s.sd_s) == pytest.approx((n, mean, sd))
        assert s.ci_s == pytest.approx(sps.t.interval(0.95, n - 1, loc=mean, scale=sd / math.sqrt(n)))
    # two trials 10 and 11 s: sd = √(0.5) = 0.7071, t(0.975, 1) = 12.706; half = 12.706 · 0.5 = 6.353
    assert case_stats([10.0, 11.0]).ci_s == pytest.approx((10.5 - 6.353102, 10.5 + 6.353102), abs=1e-6)


def test_failed_trials_are_left_out_of_the_case() -> None:
    """NaN (a timeout's time), None and ±inf are not times: the case is the finite ones."""
    s = case_stats([16.0, math.nan, None, 16.4, math.inf, -math.inf])  # type: ignore[list-item]
    assert (s.n, s.mean_s) == pytest.approx((2, 16.2))
    assert s.sd_s == pytest.approx(math.sqrt(0.08))  # deviations ±0.2: √(0.08/1)


def test_a_case_of_one_or_no_trials_has_no_spread() -> None:
    one = case_stats([16.5])
    assert (one.n, one.mean_s) == (1, 16.5)
    assert math.isnan(one.sd_s) and all(math.isnan(x) for x in one.ci_s)
    none = case_stats([math.nan])
    assert none.n == 0
    assert all(math.isnan(x) for x in (none.mean_s, none.sd_s, none.sem_s, *none.ci_s))
    # the standard error is sd/√n, defined for any n ≥ 1 (a single trial with a known sd too)
    assert CaseStats(1, 16.5, 0.3, (math.nan, math.nan)).sem_s == pytest.approx(0.3)
    assert CaseStats(4, 16.5, 0.3, (math.nan, math.nan)).sem_s == pytest.approx(0.15)


def test_improvement_over_rigid_is_relative_to_the_rigid_time() -> None:
    """I = (t̄_rigid − t̄)/t̄_rigid = (17.5 − 16.2)/17.5 = 7.428571 %, not (17.5 − 16.2)/16.2 = 8.02 %."""
    imp = improvement(case_stats(CASE_S), case_stats(RIGID_S))
    assert imp.pct == pytest.approx(100 * 1.3 / 17.5, abs=1e-9)
    assert imp.pct == pytest.approx(7.428571, abs=1e-6)
    # the paper's Table 3 row 1: rigid 17.52 s, normal spring 16.11 s → 8.05 %
    paper = improvement(case_stats([16.11, 16.11]), case_stats([17.52, 17.52]))
    assert paper.pct == pytest.approx(8.048, abs=1e-3)
    # slower than rigid is a negative improvement (row 5: 17.84 s → −1.83 %)
    assert improvement(case_stats([17.84] * 2), case_stats([17.52] * 2)).pct == pytest.approx(
        -1.826, abs=1e-3
    )


def test_improvement_interval_by_the_delta_method_with_welch_dof() -> None:
    """By hand, t̄ = 16.2, t̄_r = 17.5, sem² = 0.04/3 and 0.25/3:
    g_a = (0.04/3)/17.5²           = 0.0133333/306.25          = 4.353741e-5
    g_b = 16.2²·(0.25/3)/17.5⁴     = 262.44·0.0833333/93789.06 = 2.331828e-4
    var(I) = g_a + g_b = 2.767203e-4, sd(I) = 0.01663491
    dof = var²/(g_a²/2 + g_b²/2) = 7.657410e-8/2.813487e-8 = 2.721679 (Welch–Satterthwaite)
    t(0.975, 2.721679) = 3.374715 (scipy.stats.t.ppf) → half width 100·3.374715·0.01663491 = 5.613809 pp
    """
    imp = improvement(case_stats(CASE_S), case_stats(RIGID_S))
    ga = (0.04 / 3) / 17.5**2
    gb = 16.2**2 * (0.25 / 3) / 17.5**4
    assert (ga, gb) == pytest.approx((4.353741e-5, 2.331828e-4), rel=1e-6)
    dof = (ga + gb) ** 2 / (ga**2 / 2 + gb**2 / 2)
    assert dof == pytest.approx(2.721679, rel=1e-6)
    half = 100 * sps.t.ppf(0.975, dof) * math.sqrt(ga + gb)
    assert half == pytest.approx(5.613809, rel=1e-6)
    assert imp.ci_pct == pytest.approx((7.428571 - 5.613809, 7.428571 + 5.613809), abs=1e-5)


def test_improvement_interval_with_unequal_repetitions() -> None:
    """n = 2 against n = 4: each term's dof is its own n − 1 (1 and 3). By hand,
    case [16, 16.4]: t̄ 16.2, sd² 0.08, sem² 0.04; rigid [17, 17.4, 17.6, 18]: t̄ 17.5,
    sd² = (0.25 + 0.01 + 0.01 + 0.25)/3 = 0.173333, sem² 0.0433333.
    g_a = 0.04/306.25 = 1.306122e-4; g_b = 262.44·0.0433333/93789.06 = 1.212551e-4
    dof = (2.518673e-4)²/(g_a²/1 + g_b²/3) = 6.343715e-8/(1.705956e-8 + 4.900931e-9) = 2.888695
    """
    imp = improvement(case_stats([16.0, 16.4]), case_stats([17.0, 17.4, 17.6, 18.0]))
    ga, gb = 0.04 / 17.5**2, 16.2**2 * (0.52 / 3 / 4) / 17.5**4
    assert (ga, gb) == pytest.approx((1.306122e-4, 1.212551e-4), rel=1e-6)
    dof = (ga + gb) ** 2 / (ga**2 / 1 + gb**2 / 3)
    assert dof == pytest.approx(2.888695, rel=1e-5)
    half = 100 * sps.t.ppf(0.975, dof) * math.sqrt(ga + gb)
    assert imp.pct == pytest.approx(100 * 1.3 / 17.5)
    assert imp.ci_pct == pytest.approx((imp.pct - half, imp.pct + half), abs=1e-9)


def test_improvement_without_enough_trials_is_nan_where_it_cannot_be_known() -> None:
    rigid = case_stats(RIGID_S)
    nothing = case_stats([])
    for imp in (improvement(nothing, rigid), improvement(case_stats(CASE_S), nothing)):
        assert math.isnan(imp.pct) and all(math.isnan(x) for x in imp.ci_pct)
    # a reference time of zero (or below) has no relative improvement
    zero = improvement(case_stats(CASE_S), case_stats([0.0, 0.0]))
    assert math.isnan(zero.pct) and all(math.isnan(x) for x in zero.ci_pct)
    # one repetition on either side: the improvement is known, its interval is not
    for case, ref in ((case_stats([16.2]), rigid), (case_stats(CASE_S), case_stats([17.5]))):
        one = improvement(case, ref)
        assert one.pct == pytest.approx(100 * 1.3 / 17.5)
        assert all(math.isnan(x) for x in one.ci_pct)


def test_improvement_of_identical_repetitions_has_a_zero_width_interval() -> None:
    imp = improvement(case_stats([16.2, 16.2, 16.2]), case_stats([17.5, 17.5]))
    assert imp == Improvement(pytest.approx(100 * 1.3 / 17.5), (imp.pct, imp.pct))  # type: ignore[arg-type]
    assert imp.ci_pct[0] == imp.ci_pct[1] == imp.pct


def test_improvement_interval_when_only_the_reference_scatters() -> None:
    """The case's variance is zero: var(I) = g_b alone, and Welch's dof is then the reference's
    n − 1 = 2 exactly: g_b²/(g_b²/2). Half width 100·t(0.975, 2)·√g_b = 100·4.302653·0.01527033."""
    imp = improvement(case_stats([16.2, 16.2, 16.2]), case_stats(RIGID_S))
    gb = 16.2**2 * (0.25 / 3) / 17.5**4
    assert math.sqrt(gb) == pytest.approx(0.01527033, rel=1e-6)
    half = 100 * sps.t.ppf(0.975, 2) * math.sqrt(gb)
    assert imp.ci_pct == pytest.approx((imp.pct - half, imp.pct + half), abs=1e-9)
    assert half == pytest.approx(6.570291, rel=1e-6)


def test_improvement_on_a_short_course_of_under_a_second() -> None:
    """Any positive reference time counts: 0.8 s rigid, 0.5 s spring → (0.8 − 0.5)/0.8 = 37.5 %."""
    imp = improvement(case_stats([0.5, 0.5]), case_stats([0.8, 0.8]))
    assert imp.pct == pytest.approx(37.5)
    assert imp.ci_pct == pytest.approx((37.5, 37.5))


# ------------------------------------------------------------------ two campaigns, paired (compare)


def test_a_campaign_compared_with_itself_differs_by_exactly_zero() -> None:
    d = paired_improvement_difference(CASE_S, CASE_S, RIGID_S, RIGID_S)
    assert d.pct == 0.0 and d.ci_pct == (0.0, 0.0)  # unpaired, this would be ±(two intervals)


def test_paired_difference_when_b_is_a_shifted_by_a_constant() -> None:
    """B's case runs 0.3 s slower in every repetition, its rigid reference the same as A's.
    D = 100·(x̄_A − x̄_B)/r̄ = 100·(−0.3)/17.5 = −1.714286 pp. The case's pair terms g_k are all
    −100·0.3/17.5 (no spread); the reference's h_j = 100·0.3·r_j/17.5² spread with sd
    100·0.3·0.5/306.25 = 0.0489796, so the half width is t(0.975, 2)·0.0489796/√3 = 0.121672."""
    d = paired_improvement_difference(CASE_S, [t + 0.3 for t in CASE_S], RIGID_S, RIGID_S)
    assert d.pct == pytest.approx(-1.714286, abs=1e-6)
    half = sps.t.ppf(0.975, 2) * (100 * 0.3 * 0.5 / 17.5**2) / math.sqrt(3)
    assert half == pytest.approx(0.121672, abs=1e-6)
    assert d.ci_pct == pytest.approx((d.pct - half, d.pct + half), abs=1e-9)


def test_the_difference_is_the_difference_of_the_two_improvements() -> None:
    case_b, rigid_b = [15.1, 15.6, 15.2], [17.4, 17.2, 17.9]
    d = paired_improvement_difference(CASE_S, case_b, RIGID_S, rigid_b)
    ia = improvement(case_stats(CASE_S), case_stats(RIGID_S))
    ib = improvement(case_stats(case_b), case_stats(rigid_b))
    assert d.pct == pytest.approx(ib.pct - ia.pct, abs=1e-12)
    lo, hi = d.ci_pct
    assert lo < d.pct < hi


def test_paired_interval_covers_the_true_difference_95_times_in_100() -> None:
    """Two devices measure the same trials with a shared trial-to-trial scatter (the pairing) and
    a small device noise of their own; B is 4 % faster on the spring case. Over 4000 campaigns of 8
    repetitions, the interval covers the true difference 93–97 % of the time, and is narrower than
    the unpaired one (the two intervals' half-widths in quadrature) by far."""
    rng = np.random.default_rng(7)
    true_a, true_b = 100 * (1 - 16.2 / 17.5), 100 * (1 - 0.96 * 16.2 / 17.5)
    covered, paired_w, unpaired_w = 0, [], []
    for _ in range(4000):
        shared_x, shared_r = rng.normal(0, 0.4, 8), rng.normal(0, 0.4, 8)
        xa = 16.2 + shared_x + rng.normal(0, 0.05, 8)
        xb = 0.96 * 16.2 + shared_x + rng.normal(0, 0.05, 8)
        ra = 17.5 + shared_r + rng.normal(0, 0.05, 8)
        rb = 17.5 + shared_r + rng.normal(0, 0.05, 8)
        d = paired_improvement_difference(xa, xb, ra, rb)
        covered += d.ci_pct[0] <= true_b - true_a <= d.ci_pct[1]
        paired_w.append(d.ci_pct[1] - d.ci_pct[0])
        ia = improvement(case_stats(xa), case_stats(ra))
        ib = improvement(case_stats(xb), case_stats(rb))
        unpaired_w.append(2 * math.hypot(ia.ci_pct[1] - ia.pct, ib.ci_pct[1] - ib.pct))
    assert 0.93 <= covered / 4000 <= 0.97, covered / 4000
    assert np.median(paired_w) < 0.3 * np.median(unpaired_w)


def test_paired_difference_needs_two_pairs_of_each_for_an_interval() -> None:
    d = paired_improvement_difference([16.0], [15.0], RIGID_S, RIGID_S)
    assert math.isfinite(d.pct) and all(math.isnan(x) for x in d.ci_pct)
    d = paired_improvement_difference([], [], RIGID_S, RIGID_S)
    assert math.isnan(d.pct)
    with pytest.raises(ValueError, match="as many"):
        paired_improvement_difference([16.0, 16.1], [15.0], RIGID_S, RIGID_S)
