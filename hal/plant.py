"""The `Plant` shape: what `hal`'s sim backend and the virtual firmware drive.

`hal` never imports `sim`; any object with this shape will do (the pymunk crawler in `sim` is one).
Units are SI throughout: metres, seconds, newtons, amperes. Slider positions are measured along each
body's slide from its centre, positive forward.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

__all__ = ["Plant", "PlantBlock", "PlantState"]

FloatArray = NDArray[np.float64]


class PlantState(Protocol):
    """One instant of the plant (arrays of shape (n_servos,) are indexed 0 = rear, 1 = front)."""

    @property
    def time_s(self) -> float: ...
    @property
    def position_m(self) -> FloatArray:
        """Measured slider positions."""
        ...

    @property
    def current_a(self) -> FloatArray:
        """Motor currents."""
        ...

    @property
    def distance_m(self) -> float:
        """Distance travelled by the robot since the last reset (its rear body)."""
        ...

    @property
    def spring_deflection_m(self) -> float:
        """Spine extension from rest (0 for a rigid spine)."""
        ...

    @property
    def foot_slip_m(self) -> FloatArray:
        """Cumulative backward travel of each foot on the ground since reset."""
        ...


class PlantBlock(Protocol):
    """A block of N steps, one row per step (the state after that step)."""

    @property
    def time_s(self) -> FloatArray: ...  # (N,)
    @property
    def setpoint_m(self) -> FloatArray: ...  # (N, n_servos) commanded slider positions
    @property
    def position_m(self) -> FloatArray: ...  # (N, n_servos)
    @property
    def current_a(self) -> FloatArray: ...  # (N, n_servos)
    @property
    def force_n(self) -> FloatArray: ...  # (N, n_servos) servo force on each slider
    @property
    def body_x_m(self) -> FloatArray: ...  # (N, 2) rear and front body positions, from reset
    @property
    def distance_m(self) -> FloatArray: ...  # (N,)
    @property
    def spring_deflection_m(self) -> FloatArray: ...  # (N,)
    @property
    def foot_slip_m(self) -> FloatArray: ...  # (N, n_servos) cumulative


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
