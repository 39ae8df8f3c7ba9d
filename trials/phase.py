"""The crawl time as a periodic function of the phase difference, and the search for its minimum.

The response is fitted with a low-order Fourier series by least squares,

    t(φ) ≈ c₀ + Σ_{k=1..K} a_k cos kφ + b_k sin kφ,

its minimum found on a fine grid, and the minimum's uncertainty taken from a residual bootstrap of
the fit (percentiles of the bootstrap minima, measured as angles around the best estimate). The
search chooses each next phase where it informs most about the minimum: the candidate whose
predicted time varies most across the bootstrap fits, weighted by how often it is the minimum.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["PhaseFit", "PhaseSearch", "fit_response", "next_phase"]

FloatArray = NDArray[np.float64]
GRID_DEG = np.arange(0.0, 360.0, 1.0)


def _design(phase_deg: FloatArray, order: int) -> FloatArray:
    phi = np.radians(np.asarray(phase_deg, dtype=float))
    cols = [np.ones_like(phi)]
    for k in range(1, order + 1):
        cols += [np.cos(k * phi), np.sin(k * phi)]
    return np.column_stack(cols)


def _wrap(deg: FloatArray | float) -> FloatArray:
    return np.asarray((np.asarray(deg) + 180.0) % 360.0 - 180.0, dtype=float)


@dataclass(frozen=True, slots=True)
class PhaseFit:
    """A fitted periodic response and its minimum with a bootstrap interval."""

    order: int
    coefficients: FloatArray
    best_phase_deg: float
    ci_deg: tuple[float, float]  # may run past 360 or below 0: it is an arc around the best
    best_time_s: float
    residual_sd_s: float
    boot_coefficients: FloatArray  # (B, 2K + 1)
    boot_minima_deg: FloatArray  # (B,)

    def predict(self, phase_deg: FloatArray | Sequence[float]) -> FloatArray:
        return np.asarray(_design(np.asarray(phase_deg, dtype=float), self.order) @ self.coefficients)

    def band(
        self, phase_deg: FloatArray | Sequence[float], level: float = 0.95
    ) -> tuple[FloatArray, FloatArray]:
        """Pointwise bootstrap interval of the fitted curve."""
        curves = _design(np.asarray(phase_deg, dtype=float), self.order) @ self.boot_coefficients.T
        q = (1 - level) / 2
        return np.quantile(curves, q, axis=1), np.quantile(curves, 1 - q, axis=1)


def fit_response(
    phase_deg: Sequence[float] | FloatArray,
    time_s: Sequence[float] | FloatArray,
    *,
    order: int = 2,
    n_boot: int = 400,
    seed: int = 0,
) -> PhaseFit:
    """Least-squares Fourier fit of `time_s` against `phase_deg`, with a residual bootstrap."""
    x = np.asarray(phase_deg, dtype=float)
    y = np.asarray(time_s, dtype=float)
    ok = np.isfinite(y)
    x, y = x[ok], y[ok]
    order = min(order, (len(x) - 1) // 2)
    if order < 1:
        raise ValueError(f"a periodic fit needs at least 3 finished trials, got {len(x)}")
    design = _design(x, order)
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    fitted = design @ coef
    dof = max(1, len(x) - design.shape[1])
    resid = y - fitted
    sd = float(np.sqrt(np.sum(resid**2) / dof))
    # Residuals rescaled for the parameters the fit used up (leverage-free approximation).
    scaled = resid * math.sqrt(len(x) / dof)
    rng = np.random.default_rng(seed)
    grid_design = _design(GRID_DEG, order)
    boot = np.empty((n_boot, design.shape[1]))
    for b in range(n_boot):
        y_b = fitted + rng.choice(scaled, size=len(x), replace=True)
        boot[b], *_ = np.linalg.lstsq(design, y_b, rcond=None)
    curve = grid_design @ coef
    best = float(GRID_DEG[int(np.argmin(curve))])
    minima = GRID_DEG[np.argmin(grid_design @ boot.T, axis=0)]
    dev = _wrap(minima - best)
    lo, hi = np.quantile(dev, [0.025, 0.975])
    return PhaseFit(
        order, coef, best, (best + float(lo), best + float(hi)), float(curve.min()), sd, boot, minima
    )


def next_phase(fit: PhaseFit, tried_deg: Sequence[float], step_deg: float = 5.0) -> float:
    """The phase that would tell most about where the minimum is."""
    cand = np.arange(0.0, 360.0, step_deg)
    curves = _design(cand, fit.order) @ fit.boot_coefficients.T
    spread = curves.std(axis=1)
    nearest = (np.round(fit.boot_minima_deg / step_deg) * step_deg) % 360.0
    weight = np.array([np.mean(nearest == c) for c in cand]) + 1e-3
    score = spread * weight
    tried = np.asarray(tried_deg, dtype=float)
    if len(tried):
        gap = np.min(np.abs(_wrap(cand[:, None] - tried[None, :])), axis=1)
        score = np.where(gap < step_deg / 2, score * 0.25, score)  # prefer new phases a little
    return float(cand[int(np.argmax(score))])


@dataclass(slots=True)
class PhaseSearch:
    """find-phase: a few evenly spread trials, then each next one where it informs most."""

    budget: int = 12
    initial: int = 6
    order: int = 2
    seed: int = 0

    def run(self, measure: Callable[[float, int], float]) -> tuple[PhaseFit, list[tuple[float, float]]]:
        """`measure(phase_deg, trial_index) -> crawl time (NaN if the trial failed)`."""
        if self.budget < self.initial or self.initial < 2 * self.order + 1:
            raise ValueError(
                f"budget {self.budget} and initial {self.initial} are too small for order {self.order}"
            )
        points: list[tuple[float, float]] = []
        for i, phase in enumerate(np.linspace(0.0, 360.0, self.initial, endpoint=False)):
            points.append((float(phase), measure(float(phase), i)))
        fit = fit_response(*zip(*points, strict=True), order=self.order, seed=self.seed)
        while len(points) < self.budget:
            phase = next_phase(fit, [p for p, _ in points])
            points.append((phase, measure(phase, len(points))))
            fit = fit_response(*zip(*points, strict=True), order=self.order, seed=self.seed + len(points))
        return fit, points
