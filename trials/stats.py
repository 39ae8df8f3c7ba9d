"""Statistics of repeated trials: mean, sd, a 95 % t interval, and improvement over a reference.

Improvement over rigid is I = (t̄_rigid − t̄) / t̄_rigid. Its interval comes from the delta method,
var(I) ≈ var(t̄)/t̄_r² + t̄²·var(t̄_r)/t̄_r⁴, with Welch–Satterthwaite degrees of freedom, so that a
three-repetition campaign reports honestly how little three repetitions can tell.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["CaseStats", "Improvement", "case_stats", "improvement"]


def _t975(dof: float) -> float:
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
    half = _t975(n - 1) * sd / math.sqrt(n)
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
    half = 100.0 * _t975(dof) * math.sqrt(var)
    return Improvement(pct, (pct - half, pct + half))
