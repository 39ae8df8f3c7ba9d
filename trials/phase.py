"""The crawl time as a periodic function of the phase difference, and the search for its minimum.

The whole response is fitted with a low-order Fourier series by least squares,

    t(φ) ≈ c₀ + Σ_{k=1..K} a_k cos kφ + b_k sin kφ,

which shows its shape (and is what the plots draw). A low order cannot follow a response with a
sharp peak and stick–slip ripples (the sim's is one), so the minimum itself comes from the
second-order Taylor expansion of the response about it: a quadratic in the wrapped angle, fitted to
the trials within ±45° of the fastest one. Its vertex is the best phase; a residual bootstrap of
that fit gives the interval (percentiles of the bootstrap vertices). The search spreads six trials
evenly, then puts each next one where it informs most about the minimum: at the current best
phase or 20° to either side of it (where a quadratic's vertex is best determined), whichever the
bootstrap fits disagree on most, discounted by how often it was tried already.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from trials.campaign import Task
from trials.engine import SourceError, TrialSource
from trials.spec import TrialSpec

__all__ = ["PhaseFit", "PhaseSearch", "PhaseSource", "fit_response", "next_phase"]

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


@dataclass(slots=True)
class PhaseSearch:
    """find-phase: six trials spread evenly, then each next one where it informs most.

    A stepper: `propose()` gives the phases of the next trials (trial index = their place in
    `phases`), `tell(index, time_s)` hands back a result (NaN if the trial failed). With `batch` > 1
    it proposes that many trials at a time after the spread (each next one chosen as if the ones
    before it in the batch had been tried), so parallel workers stay busy; with `batch` = 1 it is the
    sequential search. Either way it depends only on the results, never on their timing.
    """

    budget: int = 12
    initial: int = 6
    order: int = 2
    seed: int = 0
    batch: int = 1
    phases: list[float] = field(default_factory=list)
    times: dict[int, float] = field(default_factory=dict)
    _fit: PhaseFit | None = None
    _fit_n: int = -1

    def __post_init__(self) -> None:
        if self.budget < self.initial or self.initial < 2 * self.order + 1:
            raise ValueError(
                f"budget {self.budget} and initial {self.initial} are too small for order {self.order}"
            )
        if self.batch < 1:
            raise ValueError(f"batch {self.batch}: at least 1")

    @property
    def points(self) -> list[tuple[float, float]]:
        """(phase, time) of every trial told so far, in trial order."""
        return [(p, self.times[i]) for i, p in enumerate(self.phases) if i in self.times]

    @property
    def finished(self) -> bool:
        return len(self.phases) >= self.budget and len(self.times) == len(self.phases)

    def fit(self) -> PhaseFit:
        """The fit of every result so far (ValueError if too few trials finished). Its bootstrap
        seed is `seed` after the spread and `seed + n` after n trials, as the search has always used."""
        n = len(self.times)
        if self._fit is None or self._fit_n != n:
            pts = self.points
            seed = self.seed if n == self.initial else self.seed + n
            self._fit = fit_response(*zip(*pts, strict=True), order=self.order, seed=seed)
            self._fit_n = n
        return self._fit

    def propose(self, slots: int | None = None) -> list[float]:
        """Phases of the trials that may start now, up to `slots`; [] while results are awaited
        (or when the budget is spent)."""
        room = self.budget - len(self.phases) if slots is None else min(slots, self.budget - len(self.phases))
        if room <= 0:
            return []
        if len(self.phases) < self.initial:
            spread = np.linspace(0.0, 360.0, self.initial, endpoint=False)
            new = [float(p) for p in spread[len(self.phases) : len(self.phases) + room]]
        elif len(self.times) < len(self.phases):
            return []
        else:
            fit = self.fit()
            tried = list(self.phases)
            new = []
            for _ in range(min(self.batch, room)):
                new.append(next_phase(fit, tried))
                tried.append(new[-1])
        self.phases.extend(new)
        return new

    def tell(self, index: int, time_s: float) -> None:
        self.times[index] = float(time_s)

    def run(self, measure: Callable[[float, int], float]) -> tuple[PhaseFit, list[tuple[float, float]]]:
        """In order: `measure(phase_deg, trial_index) -> crawl time (NaN if the trial failed)`."""
        while phases := self.propose():
            start = len(self.phases) - len(phases)
            for i, phase in enumerate(phases, start):
                self.tell(i, measure(phase, i))
        return self.fit(), self.points


class PhaseSource(TrialSource):
    """The phase search as a source of trials for the campaign engine: trial i at phase p is
    `trial{i:02d}@{p:g}` of case "find-phase", seed `base.seed + i` (as the search always keyed them,
    so a folder started before the engine resumes too)."""

    def __init__(self, base: TrialSpec, search: PhaseSearch, case: str = "find-phase") -> None:
        self.base = base
        self.search = search
        self.case = case
        self._index: dict[str, int] = {}

    def _task(self, i: int, phase: float) -> Task:
        spec = self.base.replace(phase_deg=phase, repetition=i, seed=self.base.seed + i)
        task = Task(f"trial{i:02d}@{phase:g}", self.case, spec)
        self._index[task.key] = i
        return task

    def propose(self, slots: int) -> list[Task]:
        start = len(self.search.phases)
        try:
            phases = self.search.propose(slots)
        except ValueError as exc:  # too few trials finished to fit anything
            raise SourceError(f"find-phase: {exc}") from exc
        return [self._task(i, p) for i, p in enumerate(phases, start)]

    def tell(self, task: Task, row: Mapping[str, Any]) -> None:
        t = row.get("time_s")
        done = row.get("status") == "completed" and t is not None
        self.search.tell(self._index[task.key], float(t) if done and t is not None else math.nan)

    def planned(self) -> list[Task]:
        # The drive's limits do not depend on the phase: the spread's first trial stands for them all.
        return [Task("trial00@0", self.case, self.base.replace(phase_deg=0.0, seed=self.base.seed))]

    @property
    def total(self) -> int:
        return self.search.budget
