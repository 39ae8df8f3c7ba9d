"""What a crawl trial is: its spec, every field validated with a clear error before the robot moves.

Units at this edge are the paper's: mm, N/mm, degrees, Hz. The defaults are the built-in sim's
tuned operating point (docs/sim.md), so `crawler trial --spine rigid` on the sim is the paper's
rigid case; a bench robot's campaign file sets its own.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Literal

__all__ = ["TrialSpec", "TrialSpecError"]

DEFAULT_FREQUENCY_HZ = 2.18
DEFAULT_AMPLITUDE_MM = 11.0
DEFAULT_DISTANCE_MM = 2300.0


class TrialSpecError(ValueError):
    """A trial field that is missing, of the wrong type, or out of range."""


def _f(default: Any, unit: str, lo: float, hi: float, doc: str) -> Any:
    return field(default=default, metadata={"unit": unit, "range": (lo, hi), "doc": doc})


@dataclass(frozen=True, slots=True, kw_only=True)
class TrialSpec:
    """One crawl: spine, drive waveform, course, and repetition."""

    spine: Literal["rigid", "spring"]
    stiffness_n_per_mm: float | None = None
    phase_deg: float = _f(180.0, "°", 0.0, 360.0, "front minus rear slider phase")
    frequency_hz: float = _f(DEFAULT_FREQUENCY_HZ, "Hz", 0.05, 20.0, "drive frequency")
    # above 0: a still slider never crawls (the trial would only run to its timeout)
    amplitude_mm: float = _f(DEFAULT_AMPLITUDE_MM, "mm", 0.1, 100.0, "slider stroke amplitude")
    duty: float = _f(0.5, "", 0.1, 0.9, "duty factor D of the oscillator")
    distance_mm: float = _f(DEFAULT_DISTANCE_MM, "mm", 1.0, 1e6, "course length, from where the trial starts")
    timeout_s: float = _f(60.0, "s", 0.1, 3600.0, "give up after this long")
    coupling_per_s: float = _f(10.0, "1/s", 0.0, 200.0, "oscillator coupling gain")
    alpha_per_s: float = _f(5.0, "1/s", 0.2, 50.0, "soft start/stop rate α")
    repetition: int = _f(0, "", 0, 1e6, "repetition index within its case")
    seed: int = _f(1, "", 0, 2**32 - 1, "seed of the repetition's scatter (sim and virtual firmware)")

    def __post_init__(self) -> None:
        if self.spine not in ("rigid", "spring"):
            raise TrialSpecError(f"spine: expected 'rigid' or 'spring', got {self.spine!r}")
        if self.spine == "spring":
            k = self.stiffness_n_per_mm
            if isinstance(k, bool) or not isinstance(k, int | float) or not (0.1 <= k <= 1000.0):
                raise TrialSpecError(f"stiffness_n_per_mm: a spring spine needs 0.1 to 1000 N/mm, got {k!r}")
        elif self.stiffness_n_per_mm is not None:
            raise TrialSpecError("stiffness_n_per_mm: a rigid spine takes no stiffness")
        for f in dataclasses.fields(self):
            if "range" not in f.metadata:
                continue
            value = getattr(self, f.name)
            lo, hi = f.metadata["range"]
            integer = f.type in ("int", int)
            if (
                isinstance(value, bool)
                or not isinstance(value, int | float)
                or (integer and not isinstance(value, int))
            ):
                raise TrialSpecError(
                    f"{f.name}: expected {'an integer' if integer else 'a number'}, got {value!r}"
                )
            if not (math.isfinite(value) and lo <= value <= hi):
                raise TrialSpecError(
                    f"{f.name} = {value!r} is outside {lo:g}..{hi:g} {f.metadata['unit']}".rstrip()
                )

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> TrialSpec:
        """From TOML or JSON values, naming unknown keys (with a close match) as errors."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            import difflib

            hints = [
                f"{k} (did you mean {m[0]}?)" if (m := difflib.get_close_matches(k, known, 1)) else k
                for k in unknown
            ]
            raise TrialSpecError(f"unknown trial field(s): {', '.join(hints)}")
        if "spine" not in values:
            raise TrialSpecError("spine: required ('rigid' or 'spring')")
        coerced: dict[str, Any] = {
            k: float(v)
            if isinstance(v, int) and not isinstance(v, bool) and k not in ("repetition", "seed")
            else v
            for k, v in values.items()
        }
        return cls(**coerced)

    def replace(self, **changes: Any) -> TrialSpec:
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def case_name(self) -> str:
        return "rigid" if self.spine == "rigid" else f"spring {self.stiffness_n_per_mm:g} N/mm"
