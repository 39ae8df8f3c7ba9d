"""The crawl time as a periodic function of the phase difference, and its minimum: pure
mathematics, no I/O.

The whole response is fitted with a low-order Fourier series by least squares,

    t(φ) ≈ c₀ + Σ_{k=1..K} a_k cos kφ + b_k sin kφ,

which shows its shape (and is what the plots draw). A low order cannot follow a response with a
sharp peak and stick–slip ripples (the sim's is one), so the minimum itself comes from the
second-order Taylor expansion of the response about it: a quadratic in the wrapped angle, fitted to
the trials within ±45° of the fastest one. Its vertex is the best phase; a residual bootstrap of
that fit gives the interval (percentiles of the bootstrap vertices). `next_phase` says where a
search learns most about the minimum next: at the current best phase or 20° to either side of it
(where a quadratic's vertex is best determined), whichever the bootstrap fits disagree on most,
discounted by how often it was tried already.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["GRID_DEG", "SPREAD_DEG", "WINDOW_DEG", "PhaseFit", "fit_response", "next_phase"]

FloatArray = NDArray[np.float64]
GRID_DEG = np.arange(0.0, 360.0, 1.0)
WINDOW_DEG = 45.0
SPREAD_DEG = 20.0


def _design(phase_deg: FloatArray, order: int) -> FloatArray:
    phi = np.radians(np.asarray(phase_deg, dtype=float))
    cols = [np.ones_like(phi)]
    for k in range(1, order + 1):
        cols += [np.cos(k * phi), np.sin(k * phi)]
    return np.column_stack(cols)


def _wrap(deg: FloatArray | float) -> FloatArray:
    return np.asarray((np.asarray(deg) + 180.0) % 360.0 - 180.0, dtype=float)


def _quad(u: FloatArray) -> FloatArray:
    return np.column_stack([np.ones_like(u), u, u * u])


@dataclass(frozen=True, slots=True)
class PhaseFit:
    """A fitted periodic response, and its minimum with a bootstrap interval."""

    order: int
    coefficients: FloatArray  # the Fourier series
    best_phase_deg: float
    ci_deg: tuple[float, float]  # an arc around the best: may run below 0 or past 360
    best_time_s: float
    residual_sd_s: float
    boot_coefficients: FloatArray  # (B, 2K + 1) Fourier fits of the bootstrap samples
    boot_minima_deg: FloatArray  # (B,) bootstrap minima, in [0, 360)
    center_deg: float  # the local fit's centre (the fastest trial)
    local: FloatArray | None  # quadratic coefficients in u = wrap(φ − centre), or None
    boot_local: FloatArray | None  # (B, 3)

    def predict(self, phase_deg: FloatArray | Sequence[float]) -> FloatArray:
        """The Fourier curve."""
        return np.asarray(_design(np.asarray(phase_deg, dtype=float), self.order) @ self.coefficients)

    def band(
        self, phase_deg: FloatArray | Sequence[float], level: float = 0.95
    ) -> tuple[FloatArray, FloatArray]:
        """Pointwise bootstrap interval of the Fourier curve."""
        curves = _design(np.asarray(phase_deg, dtype=float), self.order) @ self.boot_coefficients.T
        q = (1 - level) / 2
        return np.quantile(curves, q, axis=1), np.quantile(curves, 1 - q, axis=1)


def _vertex(coef: FloatArray) -> float:
    """The local quadratic's minimum in u, kept inside the window (an edge if it opens downward)."""
    _, b, c = coef
    if c > 1e-12:
        return float(np.clip(-b / (2 * c), -WINDOW_DEG, WINDOW_DEG))
    return -WINDOW_DEG if b > 0 else WINDOW_DEG


def fit_response(
    phase_deg: Sequence[float] | FloatArray,
    time_s: Sequence[float] | FloatArray,
    *,
    order: int = 2,
    n_boot: int = 400,
    seed: int = 0,
) -> PhaseFit:
    """Fourier fit of `time_s` against `phase_deg`, and the minimum from the local quadratic."""
    x = np.asarray(phase_deg, dtype=float) % 360.0
    y = np.asarray(time_s, dtype=float)
    ok = np.isfinite(y)
    x, y = x[ok], y[ok]
    order = min(order, (len(x) - 1) // 2)
    if order < 1:
        raise ValueError(f"a periodic fit needs at least 3 finished trials, got {len(x)}")
    rng = np.random.default_rng(seed)
    design = _design(x, order)
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    fitted = design @ coef
    dof = max(1, len(x) - design.shape[1])
    resid = y - fitted
    sd = float(np.sqrt(np.sum(resid**2) / dof))
    scaled = resid * math.sqrt(len(x) / dof)  # residuals rescaled for the parameters used up
    boot = np.empty((n_boot, design.shape[1]))
    for b in range(n_boot):
        boot[b], *_ = np.linalg.lstsq(design, fitted + rng.choice(scaled, size=len(x)), rcond=None)
    grid_design = _design(GRID_DEG, order)

    center = float(x[int(np.argmin(y))])
    u = _wrap(x - center)
    near = np.abs(u) <= WINDOW_DEG
    local = boot_local = None
    if len(np.unique(np.round(u[near], 6))) >= 4:
        q = _quad(u[near])
        local, *_ = np.linalg.lstsq(q, y[near], rcond=None)
        q_fit = q @ local
        q_dof = max(1, int(near.sum()) - 3)
        q_res = (y[near] - q_fit) * math.sqrt(near.sum() / q_dof)
        boot_local = np.empty((n_boot, 3))
        for b in range(n_boot):
            boot_local[b], *_ = np.linalg.lstsq(q, q_fit + rng.choice(q_res, size=len(q_fit)), rcond=None)
        best_u = _vertex(local)
        dev = np.array([_vertex(c) for c in boot_local]) - best_u
        best = (center + best_u) % 360.0
        best_time = float((_quad(np.array([best_u])) @ local)[0])
        minima = (center + best_u + dev) % 360.0
    else:  # too few trials near the fastest one: the Fourier curve's minimum
        curve = grid_design @ coef
        best = float(GRID_DEG[int(np.argmin(curve))])
        best_time = float(curve.min())
        minima = GRID_DEG[np.argmin(grid_design @ boot.T, axis=0)]
        dev = _wrap(minima - best)
    lo, hi = np.quantile(dev, [0.025, 0.975])
    return PhaseFit(
        order,
        coef,
        round(best, 3),
        (round(best + float(lo), 3), round(best + float(hi), 3)),
        best_time,
        sd,
        boot,
        np.asarray(minima, dtype=float),
        center,
        local,
        boot_local,
    )


def next_phase(fit: PhaseFit, tried_deg: Sequence[float], step_deg: float = 5.0) -> float:
    """The phase that tells most about where the minimum is.

    For a quadratic the vertex is pinned down best by trials at it and on both of its flanks (the
    D-optimal design on an interval), so the candidates are the current best phase and ±SPREAD_DEG
    about it; of these, the one whose predicted time the bootstrap fits disagree on most.
    """
    tried = np.asarray(tried_deg, dtype=float)
    if fit.boot_local is None:
        # Not enough trials near the fastest one for the local fit: fill the window, far from the tried.
        u = np.arange(-WINDOW_DEG, WINDOW_DEG + 1e-9, step_deg)
        cand = (fit.center_deg + u) % 360.0
        gap = np.min(np.abs(_wrap(cand[:, None] - tried[None, :])), axis=1)
        return float(cand[int(np.argmax(gap))])
    best_u = float(_wrap(fit.best_phase_deg - fit.center_deg))
    u = np.clip(best_u + np.array([-SPREAD_DEG, 0.0, SPREAD_DEG]), -WINDOW_DEG, WINDOW_DEG)
    u = np.round(u / step_deg) * step_deg
    spread = (_quad(u) @ fit.boot_local.T).std(axis=1)
    cand = (fit.center_deg + u) % 360.0
    count = np.array([np.sum(np.abs(_wrap(tried - c)) < step_deg / 2) for c in cand])
    return float(cand[int(np.argmax(spread / (1.0 + count)))])
