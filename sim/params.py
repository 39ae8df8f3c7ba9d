"""Every parameter of the pymunk crawler in one typed, documented set, loadable from TOML.

Each field carries its unit, a valid range and a one-line justification in its metadata; `docs/sim.md`
is generated from the same table, so the documentation cannot drift from the code. SI units inside.
Overrides come from the command line as ``--set sim.KEY=VALUE`` (strings) or from TOML (typed).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["PARAM_PREFIX", "SimParamError", "SimParams", "load_params", "param_table"]

PARAM_PREFIX = "sim."


class SimParamError(ValueError):
    """A parameter key that does not exist, or a value of the wrong type or out of its range."""


def _p(default: float | int, unit: str, lo: float, hi: float, why: str) -> Any:
    return field(default=default, metadata={"unit": unit, "range": (lo, hi), "why": why})


@dataclass(frozen=True, slots=True, kw_only=True)
class SimParams:
    """The crawler's physical and numerical parameters (SI units; see `param_table` for each one's why)."""

    # --- numerics
    dt_s: float = _p(
        0.001,
        "s",
        1e-5,
        0.01,
        "1 ms resolves the spring's ringing (19 Hz at 16.42 N/mm) "
        "with > 50 steps a period; halving it changes crawl time < 0.1 %",
    )
    solver_iterations: int = _p(
        20,
        "1",
        1,
        1000,
        "Gauss–Seidel passes per step: enough for the "
        "foot–servo–spine chain to converge (time-step test < 1 %)",
    )
    # --- bodies
    rear_mass_kg: float = _p(
        1.59,
        "kg",
        0.01,
        100.0,
        "rear half: chassis, servo, wheels; same order as the paper's 1 kg half-body (Table 2)",
    )
    front_mass_kg: float = _p(
        3.55,
        "kg",
        0.01,
        100.0,
        "front half also carries the controller and the battery pack, so it is about twice the rear",
    )
    slider_mass_kg: float = _p(
        0.048,
        "kg",
        1e-4,
        10.0,
        "slider carriage and wedge foot (a small aluminium part), included in each half's mass",
    )
    body_spacing_m: float = _p(
        0.12,
        "m",
        0.01,
        2.0,
        "centre-to-centre spine length: twice the paper's 60 mm half-body length (Table 2)",
    )
    # --- spine
    spine_damping_n_s_per_m: float = _p(
        5.8,
        "N·s/m",
        0.0,
        1e4,
        "light damping of a steel coil spring on a linear guide (guide friction, air); ζ ≈ 0.02–0.05",
    )
    spine_travel_m: float = _p(
        0.025,
        "m",
        1e-4,
        1.0,
        "end stops of the spring's guide: ±25 mm, "
        "beyond the 10.7 mm the softest tested spring (0.3 N/mm) reaches",
    )
    # --- feet (the wedges)
    foot_preload_n: float = _p(
        9.3,
        "N",
        0.0,
        1000.0,
        "normal force of each wedge foot on the ground, "
        "set by its preload spring (nominal, constant over the stroke)",
    )
    mu_forward: float = _p(
        0.0485,
        "1",
        0.0,
        5.0,
        "wedge sliding forward: the bristles/edge lie down, polymer-on-floor friction ≈ 0.05",
    )
    mu_backward: float = _p(
        0.90,
        "1",
        0.0,
        5.0,
        "wedge dragged backward: the edge digs in; high "
        "friction, below the 1.0 that would mean gouging the floor",
    )
    # --- wheels
    rolling_resistance: float = _p(
        0.0052,
        "1",
        0.0,
        1.0,
        "rolling-resistance coefficient of small ball-bearing wheels with hard tyres on a hard floor",
    )
    gravity_m_per_s2: float = _p(
        9.81, "m/s²", 0.0, 100.0, "standard gravity: loads the wheels (weight minus the feet's preload)"
    )
    # --- servos (DC motor at constant supply voltage, geared to the slide)
    servo_stall_force_n: float = _p(
        40.0,
        "N",
        0.01,
        1e4,
        "stall force on the slider at the supply voltage (a standard hobby servo through a small pinion)",
    )
    servo_no_load_speed_m_per_s: float = _p(
        0.27,
        "m/s",
        1e-3,
        100.0,
        "slider speed with no load at the supply voltage (about 60°/0.1 s on that pinion)",
    )
    servo_stall_current_a: float = _p(
        1.5,
        "A",
        1e-3,
        100.0,
        "motor current at stall (supply voltage over winding resistance) of a standard servo",
    )
    servo_supply_voltage_v: float = _p(
        6.0, "V", 0.1, 100.0, "the constant supply the paper holds: 6 V, the usual servo rail"
    )
    servo_time_constant_s: float = _p(
        0.005,
        "s",
        1e-5,
        1.0,
        "position-loop time constant of the servo below its limits (a stiff digital servo: 5 ms)",
    )
    slide_travel_m: float = _p(
        0.015,
        "m",
        1e-4,
        1.0,
        "slide end stops: setpoints are clipped to ±15 mm (the default stroke amplitude is 11 mm)",
    )
    # --- seeded repeat-to-repeat scatter (seed=None means none)
    scatter_friction_rel: float = _p(
        0.02,
        "1",
        0.0,
        0.5,
        "1-σ relative variation of both wedge friction coefficients between repetitions (floor patch, wear)",
    )
    scatter_preload_rel: float = _p(
        0.02,
        "1",
        0.0,
        0.5,
        "1-σ relative variation of the feet's "
        "preload (the foot reseats differently when the robot is placed)",
    )
    scatter_rolling_rel: float = _p(
        0.10, "1", 0.0, 0.5, "1-σ relative variation of rolling resistance (dust on the wheels, bearing drag)"
    )

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            lo, hi = f.metadata["range"]
            want = int if f.type in ("int", int) else float
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise SimParamError(f"sim.{f.name}: expected a number, got {value!r}")
            if want is int and not isinstance(value, int):
                raise SimParamError(f"sim.{f.name}: expected an integer, got {value!r}")
            if not (math.isfinite(value) and lo <= value <= hi):
                raise SimParamError(f"sim.{f.name}={value!r} is outside [{lo}, {hi}] {f.metadata['unit']}")

    def replace(self, **changes: Any) -> SimParams:
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)

    def with_overrides(self, overrides: Mapping[str, Any]) -> SimParams:
        """A copy with ``{"sim.KEY" or "KEY": value}`` applied; string values are parsed (CLI ``--set``)."""
        names = {f.name: f for f in dataclasses.fields(self)}
        changes: dict[str, Any] = {}
        for raw_key, raw_value in overrides.items():
            key = raw_key.removeprefix(PARAM_PREFIX)
            if key not in names:
                close = difflib.get_close_matches(key, names, n=3)
                hint = f" (did you mean {', '.join('sim.' + c for c in close)}?)" if close else ""
                raise SimParamError(f"unknown sim parameter {raw_key!r}{hint}")
            changes[key] = _coerce(key, names[key].type, raw_value)
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, float | int]:
        """The parameters as a flat ``{name: value}`` dict (for results and TOML)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def _coerce(key: str, type_name: object, value: Any) -> float | int:
    is_int = type_name in ("int", int)
    if isinstance(value, str):
        text = value.strip()
        try:
            return int(text) if is_int else float(text)
        except ValueError:
            kind = "an integer" if is_int else "a number"
            raise SimParamError(f"sim.{key}: expected {kind}, got {value!r}") from None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SimParamError(f"sim.{key}: expected a number, got {value!r}")
    if is_int:
        if isinstance(value, float) and not value.is_integer():
            raise SimParamError(f"sim.{key}: expected an integer, got {value!r}")
        return int(value)
    return float(value)


def load_params(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> SimParams:
    """Defaults, then a TOML file (top-level keys or a ``[sim]`` table), then key-by-key overrides."""
    params = SimParams()
    if path is not None:
        try:
            with open(path, "rb") as fh:
                doc = tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise SimParamError(f"{path}: {exc}") from exc
        table = doc.get("sim", doc)
        if not isinstance(table, dict):
            raise SimParamError(f"{path}: [sim] must be a table")
        params = params.with_overrides(table)
    if overrides:
        params = params.with_overrides(overrides)
    return params


def param_table() -> list[tuple[str, float | int, str, str]]:
    """(name, default, unit, justification) for every parameter, in declaration order."""
    defaults = SimParams()
    return [
        (f.name, getattr(defaults, f.name), f.metadata["unit"], f.metadata["why"])
        for f in dataclasses.fields(SimParams)
    ]
