"""The seeker's settings and its refusal, apart from its arithmetic (`trials.seek`): the command line
reads their defaults for its help at every start, which must not import numpy."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

__all__ = ["SeekError", "SeekSettings"]


class SeekError(ValueError):
    """A seek that cannot start as asked (its settings, or a robot without odometry)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class SeekSettings:
    """How the seeker dithers, waits and averages (docs/seek.md measures the trade-offs)."""

    start_deg: float = 180.0
    dither_deg: float = 40.0
    dither_min_deg: float = 10.0
    settle_cycles: int = 2
    hold_cycles: int = 3
    settled_iterations: int = 2

    def __post_init__(self) -> None:
        checks = [
            (
                math.isfinite(self.start_deg) and 0.0 <= self.start_deg < 360.0,
                "start_deg",
                "0 ≤ start < 360°",
            ),
            (math.isfinite(self.dither_deg) and 1.0 <= self.dither_deg <= 90.0, "dither_deg", "1 to 90°"),
            (
                math.isfinite(self.dither_min_deg) and 1.0 <= self.dither_min_deg <= self.dither_deg,
                "dither_min_deg",
                f"1° to the dither ({self.dither_deg:g}°)",
            ),
            (1 <= self.settle_cycles <= 50, "settle_cycles", "1 to 50 cycles"),
            (2 <= self.hold_cycles <= 100, "hold_cycles", "2 to 100 cycles (speed is a difference of two)"),
            (1 <= self.settled_iterations <= 20, "settled_iterations", "1 to 20"),
        ]
        for ok, name, allowed in checks:
            if not ok:
                raise SeekError(f"{name} = {getattr(self, name)!r}: expected {allowed}")

    @property
    def level_cycles(self) -> int:
        return self.settle_cycles + self.hold_cycles

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)
