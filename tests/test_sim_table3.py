"""The paper's Table 3 with the default parameters, its robustness to drive frequency, the phase sweep, slip.

Every figure here is also printed (with the finer sweeps) by ``bench/sim_plots.py`` and quoted in
``docs/sim.md``. Cases 1 and 2 sit within the model's resolution of each other; the tests ask of them
only what the paper's numbers and that resolution allow.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim import DEFAULT_FREQUENCY_HZ, CrawlResult, run_crawl

# (stiffness N/mm or None for rigid, paper time s, paper improvement %), in the paper's case order
PAPER = [
    (7.54, 16.11, 8.05),
    (16.42, 16.46, 6.05),
    (3.60, 17.31, 1.20),
    (None, 17.52, 0.00),
    (0.51, 17.84, -1.83),
]
REPS = (1, 2, 3)  # three repetitions, as in the paper


def _trial(k: float | None, **kw: float | int | None) -> CrawlResult:
    return run_crawl(spine="rigid" if k is None else "spring", stiffness_n_per_mm=k, **kw)  # type: ignore[arg-type]


def _time(k: float | None, **kw: float | int | None) -> float:
    t = _trial(k, **kw).time_s
    return math.inf if math.isnan(t) else t


@pytest.fixture(scope="module")
def table3() -> dict[float | None, float]:
    return {k: float(np.mean([_time(k, seed=s) for s in REPS])) for k, _, _ in PAPER}


def test_table3_order_and_improvements(table3: dict[float | None, float]) -> None:
    times = [table3[k] for k, _, _ in PAPER]
    assert times == sorted(times), times  # the paper's order of crawl time
    rigid = table3[None]
    assert 15.0 < rigid < 20.0  # the paper's 17.52 s, over our chosen course
    for k, _, paper_pct in PAPER:
        pct = 100.0 * (rigid - table3[k]) / rigid
        assert abs(pct - paper_pct) <= 2.5, (k, pct, paper_pct)


@pytest.mark.parametrize("factor", [0.9, 0.95, 1.0, 1.05, 1.1])
def test_frequency_robustness(factor: float) -> None:
    f = DEFAULT_FREQUENCY_HZ * factor
    t = {k: _time(k, frequency_hz=f) for k, _, _ in PAPER}
    rigid = t[None]
    assert max(t[7.54], t[16.42], t[3.60]) < rigid  # every spring from 3.6 to 16.42 N/mm beats rigid
    assert t[3.60] > max(t[7.54], t[16.42])  # 3.6 N/mm is the slowest of the three
    assert t[0.51] > rigid  # the very soft spring is worse than rigid


@pytest.mark.parametrize("k", [None, 7.54])
def test_phase_sweep_best_at_180(k: float | None) -> None:
    # Every 30°: the best must be 180° itself (150° and 210° are outside the ±15°); the 15° sweep
    # is bench/sim_plots.py's.
    phases = np.arange(0.0, 360.0, 30.0)
    times = np.array([_time(k, phase_deg=float(ph), timeout_s=40.0) for ph in phases])
    best = float(phases[int(np.argmin(times))])
    assert abs(best - 180.0) <= 15.0, dict(zip(phases.tolist(), times.tolist(), strict=True))
    assert times[0] > 1.1 * times.min()  # in-phase driving is clearly worse


def test_best_spring_slips_less_than_rigid() -> None:
    for seed in (None, *REPS):
        rigid = _trial(None, seed=seed).slip_m.sum()
        spring = _trial(7.54, seed=seed).slip_m.sum()
        assert spring < rigid, (seed, spring, rigid)
