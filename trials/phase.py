"""The search for the best phase difference (find-phase): six trials spread evenly, then each
next one where it informs most about the minimum (`trials.phase_fit.next_phase`), as a stepper and
as a source of trials for the campaign engine.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from trials.phase_fit import PhaseFit, fit_response, next_phase
from trials.spec import TrialSpec
from trials.tasks import SourceError, Task, TrialSource

__all__ = ["PhaseSearch", "PhaseSource"]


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
