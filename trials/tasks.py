"""What a campaign is made of, below everything that runs one: a `Task` (one trial to run), its
`TaskOutcome`, and the `TrialSource` that proposes tasks and hears how each ended (`FixedList` for a
list known in advance; the phase search in `trials.phase` is an adaptive one). The engine
(`trials.engine`) runs any source; `trials.campaign` builds the tasks of a campaign.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from hal.robot import Robot
from trials.spec import TrialSpec
from trials.trial import TrialResult

__all__ = ["FixedList", "RobotFactory", "SourceError", "Task", "TaskOutcome", "TrialSource"]

RobotFactory = Callable[[], Robot]


@dataclass(frozen=True, slots=True)
class Task:
    """One trial to run: its unique key in the results store, its case, and its spec."""

    key: str
    case: str
    spec: TrialSpec


@dataclass(slots=True)
class TaskOutcome:
    task: Task
    result: TrialResult
    started_at: datetime
    wall_s: float
    rrd: str | None


class SourceError(RuntimeError):
    """An adaptive source cannot go on (e.g. too few trials finished to fit anything)."""


class TrialSource(ABC):
    """Proposes the trials of a campaign and hears how each one ended."""

    @abstractmethod
    def propose(self, slots: int) -> list[Task]:
        """Up to `slots` trials that may start now. [] means: wait for the trials in hand (or,
        with none in hand, the campaign is done)."""

    def tell(self, task: Task, row: Mapping[str, Any]) -> None:  # noqa: B027 (optional hook)
        """How `task` ended: its row as the results store holds it."""

    @abstractmethod
    def planned(self) -> list[Task]:
        """Every trial known before the first runs (checked against the robot's limits up front)."""

    @property
    @abstractmethod
    def total(self) -> int:
        """How many trials the campaign runs in all (for the progress bar)."""


class FixedList(TrialSource):
    """A list of trials known in advance, proposed in order."""

    def __init__(self, tasks: Sequence[Task]) -> None:
        self.tasks = list(tasks)
        self._next = 0

    def propose(self, slots: int) -> list[Task]:
        batch = self.tasks[self._next : self._next + slots]
        self._next += len(batch)
        return batch

    def planned(self) -> list[Task]:
        return list(self.tasks)

    @property
    def total(self) -> int:
        return len(self.tasks)
