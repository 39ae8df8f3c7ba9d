"""Statistics of repeated trials: mean, sd, a 95 % t interval, and improvement over a reference.

Improvement over rigid is I = (t̄_rigid − t̄) / t̄_rigid. Its interval comes from the delta method,
var(I) ≈ var(t̄)/t̄_r² + t̄²·var(t̄_r)/t̄_r⁴, with Welch–Satterthwaite degrees of freedom, so that a
three-repetition campaign reports honestly how little three repetitions can tell.

Between two campaigns whose trials are matched by repetition (`crawler compare`), the difference of
their improvements I_B − I_A is paired the same way: the delta method on the matched pairs of the
case and, independently, on the matched pairs of its reference (see paired_improvement_difference).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["CaseStats", "Improvement", "case_stats", "improvement", "paired_improvement_difference", "t975"]


def t975(dof: float) -> float:
    """Student's t 97.5 % quantile (real degrees of freedom: Welch's are not whole). scipy.special's
    `stdtrit` is the same function scipy.stats.t.ppf calls, without the second that importing
    scipy.stats adds to every command that prints a table."""
    from scipy.special import stdtrit

    return float(stdtrit(dof, 0.975))


@dataclass(frozen=True, slots=True)
class CaseStats:
    n: int
    mean_s: float
    sd_s: float
    ci_s: tuple[float, float]  # 95 % t interval of the mean

    @property
    def sem_s(self) -> float:
        return self.sd_s / math.sqrt(self.n) if self.n > 0 else math.nan


@dataclass(frozen=True, slots=True)
class Improvement:
    pct: float
    ci_pct: tuple[float, float]


def case_stats(times_s: Sequence[float]) -> CaseStats:
    """Mean, sd and 95 % interval of the finite times (NaN when there are none)."""
    t = np.asarray([x for x in times_s if x is not None and math.isfinite(x)], dtype=float)
    n = len(t)
    if n == 0:
        return CaseStats(0, math.nan, math.nan, (math.nan, math.nan))
    mean = float(t.mean())
    if n == 1:
        return CaseStats(1, mean, math.nan, (math.nan, math.nan))
    sd = float(t.std(ddof=1))
    half = t975(n - 1) * sd / math.sqrt(n)
    return CaseStats(n, mean, sd, (mean - half, mean + half))


def improvement(case: CaseStats, reference: CaseStats) -> Improvement:
    """Improvement of `case` over `reference` in percent, with a 95 % interval."""
    if not (case.n and reference.n) or reference.mean_s <= 0:
        return Improvement(math.nan, (math.nan, math.nan))
    tr, tc = reference.mean_s, case.mean_s
    pct = 100.0 * (tr - tc) / tr
    if case.n < 2 or reference.n < 2:
        return Improvement(pct, (math.nan, math.nan))
    va, vb = case.sem_s**2, reference.sem_s**2
    var = va / tr**2 + (tc**2) * vb / tr**4
    if var == 0:
        return Improvement(pct, (pct, pct))
    # Welch–Satterthwaite for the two contributions
    ga, gb = va / tr**2, (tc**2) * vb / tr**4
    dof = (ga + gb) ** 2 / (ga**2 / (case.n - 1) + gb**2 / (reference.n - 1))
    half = 100.0 * t975(dof) * math.sqrt(var)
    return Improvement(pct, (pct - half, pct + half))


def paired_improvement_difference(
    case_a: Sequence[float], case_b: Sequence[float], ref_a: Sequence[float], ref_b: Sequence[float]
) -> Improvement:
    """I_B − I_A in percentage points with a paired 95 % interval, from matched crawl times:
    `case_a[k]` and `case_b[k]` are one repetition of the case on A and on B, `ref_a[j]` and `ref_b[j]`
    one of its reference. With x̄, r̄ the means, D = 100·(x̄_A/r̄_A − x̄_B/r̄_B); the delta method
    linearises it per pair, g_k = 100·(x_A,k/r̄_A − x_B,k/r̄_B) over the case's pairs and
    h_j = 100·(x̄_B·r_B,j/r̄_B² − x̄_A·r_A,j/r̄_A²) over the reference's, so var(D) ≈ s²_g/n + s²_h/m
    (case and reference are different trials), with Welch–Satterthwaite degrees of freedom. A device
    compared with itself gives exactly 0 (0 to 0). NaN where there are no pairs; the interval NaN
    where either side has fewer than two."""
    xa, xb = np.asarray(case_a, dtype=float), np.asarray(case_b, dtype=float)
    ra, rb = np.asarray(ref_a, dtype=float), np.asarray(ref_b, dtype=float)
    if len(xa) != len(xb) or len(ra) != len(rb):
        raise ValueError("paired times: A and B must have as many of each")
    if not (len(xa) and len(ra)) or ra.mean() <= 0 or rb.mean() <= 0:
        return Improvement(math.nan, (math.nan, math.nan))
    mra, mrb, mxa, mxb = ra.mean(), rb.mean(), xa.mean(), xb.mean()
    diff = 100.0 * (mxa / mra - mxb / mrb)
    n, m = len(xa), len(ra)
    if n < 2 or m < 2:
        return Improvement(diff, (math.nan, math.nan))
    g = 100.0 * (xa / mra - xb / mrb)
    h = 100.0 * (mxb * rb / mrb**2 - mxa * ra / mra**2)
    vg, vh = float(g.var(ddof=1)) / n, float(h.var(ddof=1)) / m
    if vg + vh == 0:
        return Improvement(diff, (diff, diff))
    dof = (vg + vh) ** 2 / ((vg**2 / (n - 1) if vg else 0.0) + (vh**2 / (m - 1) if vh else 0.0))
    half = t975(dof) * math.sqrt(vg + vh)
    return Improvement(diff, (diff - half, diff + half))
