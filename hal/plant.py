"""The `Plant` shape: what `hal`'s sim backend and the virtual firmware drive.

`hal` never imports `sim`; any object with this shape will do (the pymunk crawler in `sim` is one).
Units are SI throughout: metres, seconds, newtons, amperes. Slider positions are measured along each
body's slide from its centre, positive forward.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

__all__ = ["Plant", "PlantBlock", "PlantState"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class PlantState:
    """One instant of the plant (arrays of shape (n_servos,) are indexed 0 = rear, 1 = front)."""

    time_s: float
    position_m: FloatArray  # measured slider positions
    current_a: FloatArray  # motor currents
    distance_m: float  # distance travelled by the robot since the last reset (its rear body)
    spring_deflection_m: float  # spine extension from rest (0 for a rigid spine)
    foot_slip_m: FloatArray  # cumulative backward travel of each foot on the ground since reset


@dataclass(frozen=True, slots=True)
class PlantBlock:
    """A block of N steps, one row per step (state after that step)."""

    time_s: FloatArray  # (N,)
    setpoint_m: FloatArray  # (N, n_servos) commanded slider positions
    position_m: FloatArray  # (N, n_servos)
    current_a: FloatArray  # (N, n_servos)
    force_n: FloatArray  # (N, n_servos) servo force on each slider
    body_x_m: FloatArray  # (N, 2) rear and front body positions along the track, from reset
    distance_m: FloatArray  # (N,)
    spring_deflection_m: FloatArray  # (N,)
    foot_slip_m: FloatArray  # (N, n_servos) cumulative


@runtime_checkable
class Plant(Protocol):
    """A crawler that can be reset, commanded and stepped; deterministic for a given seed."""

    @property
    def n_servos(self) -> int: ...

    @property
    def dt_s(self) -> float:
        """The fixed physics time step."""
        ...

    def reset(self, seed: int | None = None) -> None:
        """Place the robot at the start, at rest; `seed` selects the repetition's scatter."""
        ...

    def set_setpoints(self, position_m: FloatArray) -> None:
        """Command every slider's position (held until changed)."""
        ...

    def step(self, n: int = 1) -> None:
        """Advance `n` time steps holding the current setpoints."""
        ...

    def step_block(self, setpoint_m: FloatArray) -> PlantBlock:
        """Advance one step per row of `setpoint_m` (shape (N, n_servos)), recording every step."""
        ...

    def state(self) -> PlantState:
        """The plant now."""
        ...
