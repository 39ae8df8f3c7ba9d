"""Plain records that satisfy hal.plant's PlantState and PlantBlock protocols, for the scripted
plants of the known-answer tests (their values are set by the test, not simulated)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class State:
    time_s: float
    position_m: np.ndarray
    current_a: np.ndarray
    distance_m: float
    spring_deflection_m: float = 0.0
    foot_slip_m: np.ndarray = field(default_factory=lambda: np.zeros(2))


@dataclass
class Block:
    time_s: np.ndarray
    setpoint_m: np.ndarray
    position_m: np.ndarray
    current_a: np.ndarray
    force_n: np.ndarray
    body_x_m: np.ndarray
    distance_m: np.ndarray
    spring_deflection_m: np.ndarray
    foot_slip_m: np.ndarray
