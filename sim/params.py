"""Every parameter of the pymunk crawler in one typed, documented set, loadable from TOML.

Each field carries its unit, a valid range and a one-line justification in its metadata; `docs/sim.md`
is generated from the same table, so the documentation cannot drift from the code. SI units inside.
Overrides come from the command line as ``--set sim.KEY=VALUE`` (strings) or from TOML (typed).
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "PARAM_PREFIX",
    "SimModel",
    "SimParamError",
    "SimParams",
    "check_2d",
    "load_params",
    "param_table",
]

PARAM_PREFIX = "sim."


class SimParamError(ValueError):
    """A parameter key that does not exist, or a value of the wrong type or out of its range."""


class SimModel(enum.IntEnum):
    """Which model of the crawler a plant is: the 1-D line reduction or the 2D scene with contacts.

    An integer enum so that every parameter stays a number (results, TOML and the parameter table
    treat them alike); it parses from and prints as its label (``line``, ``2d``).
    """

    LINE = 1
    TWO_D = 2

    @property
    def label(self) -> str:
        return _MODEL_LABELS[self]

    def __str__(self) -> str:
        return self.label

    @classmethod
    def parse(cls, value: object) -> SimModel:
        """A model from its label (``line``/``2d``, any case) or its number; SimParamError otherwise."""
        if isinstance(value, SimModel):
            return value
        if isinstance(value, str):
            for model, label in _MODEL_LABELS.items():
                if value.strip().lower() == label:
                    return model
        elif isinstance(value, int) and not isinstance(value, bool) and value in cls._value2member_map_:
            return cls(value)
        choices = " or ".join(_MODEL_LABELS.values())
        raise SimParamError(f"sim.model: expected {choices}, got {value!r}")


_MODEL_LABELS = {SimModel.LINE: "line", SimModel.TWO_D: "2d"}
_CHOICES: dict[str, type[SimModel]] = {"model": SimModel}  # fields that hold a named choice
# terrain fields: only the 2D model has a floor to shape, so the line model refuses them
_TERRAIN = frozenset(
    {"slope_deg", "step_height_m", "step_x_m", "step_count", "step_pitch_m"}
    | {"bump_height_m", "bump_length_m", "bump_x_m", "bump_count", "bump_pitch_m"}
)


def _p(default: float | int, unit: str, lo: float, hi: float, why: str) -> Any:
    return field(default=default, metadata={"unit": unit, "range": (lo, hi), "why": why})


@dataclass(frozen=True, slots=True, kw_only=True)
class SimParams:
    """The crawler's physical and numerical parameters (SI units; see `param_table` for each one's why)."""

    # --- which model
    model: SimModel = _p(  # noqa: RUF009 - a field() with metadata, like every other parameter
        SimModel.LINE,
        "choice",
        1,
        2,
        "line (default): the fast 1-D reduction tuned to Table 3; 2d: wheel and foot bodies on contacts, "
        "pitch and terrain (docs/sim.md, 'The 2D model')",
    )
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

    # --- the 2D model only (sim.model=2d); the line model ignores these
    solver_iterations_2d: int = _p(
        60,
        "1",
        1,
        1000,
        "Gauss–Seidel passes per step of the 2D scene (wheels, feet, slides on contacts): at 20 its "
        "Table 3 improvements sat up to 1.1 pp from the converged ones and cases 1 and 2 swapped; at "
        "60 they agree with the line model within 0.2 pp in the paper's order (docs/sim.md)",
    )
    wheel_radius_m: float = _p(
        0.010, "m", 0.001, 0.2, "small passive wheels, as in the pre-project sketch (DESIGN.md: r 10 mm)"
    )
    wheel_mass_kg: float = _p(
        0.008,
        "kg",
        1e-4,
        1.0,
        "a 20 mm nylon wheel with its bearing; two per half, included in each half's mass",
    )
    wheel_base_m: float = _p(
        0.05,
        "m",
        0.005,
        1.0,
        "axle to axle within one half: inside the paper's 60 mm half-body length (Table 2)",
    )
    wheel_friction: float = _p(
        0.8,
        "1",
        0.05,
        5.0,
        "tyre-on-floor friction: hard rubber on a laminate floor, so the wheels roll and do not skid",
    )
    chassis_length_m: float = _p(
        0.06, "m", 0.005, 1.0, "length of each half's chassis box (its moment of inertia): Table 2's 60 mm"
    )
    chassis_height_m: float = _p(
        0.025, "m", 0.002, 0.5, "height of the chassis box (moment of inertia; the drawing uses the same)"
    )
    com_height_m: float = _p(
        0.025,
        "m",
        0.002,
        0.5,
        "height of each half's centre of mass above the floor: "
        "a low chassis, its 25 mm box just above the 10 mm axles",
    )
    slide_height_m: float = _p(
        0.02,
        "m",
        0.001,
        0.5,
        "height of the slide (the servo's line of thrust) above the floor; its moment about the "
        "wheels' contacts is what transfers load between the wheels and pitches the body",
    )
    foot_mass_kg: float = _p(
        0.012,
        "kg",
        1e-4,
        1.0,
        "the wedge and its guide pin, riding the slider on the preload spring (part of slider_mass_kg)",
    )
    foot_spring_n_per_mm: float = _p(
        0.5,
        "N/mm",
        0.01,
        100.0,
        "stiffness of the feet's preload spring: a soft coil compressed about 18 mm, so the load "
        "moves little with bounce (±0.1 mm is ±0.05 N)",
    )
    foot_spring_damping_n_s_per_m: float = _p(
        2.0,
        "N·s/m",
        0.0,
        1e3,
        "damping of the foot on its guide pin (guide friction); ζ ≈ 0.4 for the 12 g foot on 0.5 N/mm",
    )
    foot_travel_m: float = _p(
        0.01,
        "m",
        0.001,
        0.2,
        "how far the foot may move up or down on its guide from its flat-floor position "
        "(steps and bumps within this are followed; beyond it the foot leaves or jams the ground)",
    )
    contact_slop_m: float = _p(
        1e-4,
        "m",
        0.0,
        0.01,
        "contact overlap Chipmunk allows before correcting it "
        "(pymunk's 0.1 default is in scene units: 100 mm here)",
    )
    rolling_update_s: float = _p(
        0.005,
        "s",
        1e-4,
        1.0,
        "how often the wheels' rolling-resistance caps are re-read from each wheel's load (its axle's "
        "push plus its weight: what its contact carries); a 5 ms hold is 1/90 of a 2.2 Hz stroke",
    )
    # --- terrain (2D model): a slope, then steps or bumps along it (from parameters or a file)
    slope_deg: float = _p(
        0.0,
        "°",
        -45.0,
        45.0,
        "incline of the floor, positive uphill along the direction of travel (gravity is tilted)",
    )
    step_height_m: float = _p(
        0.0,
        "m",
        -0.05,
        0.05,
        "height of each step of a staircase course, up positive (0: no steps)",
    )
    step_x_m: float = _p(
        0.5, "m", 0.0, 100.0, "where the first step stands, ahead of the rear body's start position"
    )
    step_count: int = _p(
        1, "1", 1, 1000, "number of steps in the staircase (each step_pitch_m after the last)"
    )
    step_pitch_m: float = _p(
        0.3, "m", 0.01, 100.0, "distance from one step to the next (the robot is 0.18 m long)"
    )
    bump_height_m: float = _p(
        0.0, "m", -0.05, 0.05, "height of each bump, a raised cosine (negative: a dip); 0: no bumps"
    )
    bump_length_m: float = _p(
        0.05, "m", 0.002, 10.0, "length of each bump along the floor, foot to foot of its cosine"
    )
    bump_x_m: float = _p(0.5, "m", 0.0, 100.0, "where the first bump starts, ahead of the rear body's start")
    bump_count: int = _p(1, "1", 1, 1000, "number of bumps in the row (each bump_pitch_m after the last)")
    bump_pitch_m: float = _p(0.3, "m", 0.01, 100.0, "distance from one bump's start to the next's")

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name in _CHOICES:
                _CHOICES[f.name].parse(value)  # raises SimParamError naming the choices
                if not isinstance(value, SimModel):
                    object.__setattr__(self, f.name, _CHOICES[f.name].parse(value))
                continue
            lo, hi = f.metadata["range"]
            want = int if f.type in ("int", int) else float
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise SimParamError(f"sim.{f.name}: expected a number, got {value!r}")
            if want is int and not isinstance(value, int):
                raise SimParamError(f"sim.{f.name}: expected an integer, got {value!r}")
            if not (math.isfinite(value) and lo <= value <= hi):
                raise SimParamError(f"sim.{f.name}={value!r} is outside [{lo}, {hi}] {f.metadata['unit']}")

        if self.model is SimModel.LINE:
            defaults = {f.name: f.default for f in dataclasses.fields(self) if f.name in _TERRAIN}
            changed = [k for k, v in defaults.items() if getattr(self, k) != v]
            if changed:
                raise SimParamError(
                    f"sim.{changed[0]}={getattr(self, changed[0])!r} needs sim.model=2d "
                    "(the line model's floor is flat)"
                )

        if self.model is SimModel.TWO_D:
            check_2d(self)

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
            if key in _CHOICES:
                changes[key] = _CHOICES[key].parse(raw_value)
                continue
            changes[key] = _coerce(key, names[key].type, raw_value)
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, float | int | str]:
        """The parameters as a flat ``{name: value}`` dict (for results and TOML; choices by label)."""
        out: dict[str, float | int | str] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = value.label if isinstance(value, SimModel) else value
        return out


def check_2d(p: SimParams) -> None:
    """The 2D model's consistency checks: parts that fit in their halves, a foot the time step resolves."""
    if p.slider_mass_kg <= p.foot_mass_kg:
        raise SimParamError(
            "sim.foot_mass_kg must be below sim.slider_mass_kg (the foot rides on the slider)"
        )
    if min(p.rear_mass_kg, p.front_mass_kg) <= p.slider_mass_kg + 2 * p.wheel_mass_kg:
        raise SimParamError("each half's mass must exceed its slider's and two wheels' masses")
    if p.slide_height_m >= p.com_height_m + p.chassis_height_m / 2:
        raise SimParamError("sim.slide_height_m must lie below the top of the chassis")
    # Chipmunk's damped springs are explicit: the foot on its preload spring must be resolved by dt
    # (a 0.5 g foot, ω·dt = 1 and c·dt/m = 4, gave a rigid crawl 10 % too fast)
    omega_dt = math.sqrt(p.foot_spring_n_per_mm * 1000.0 / p.foot_mass_kg) * p.dt_s
    damp_dt = p.foot_spring_damping_n_s_per_m * p.dt_s / p.foot_mass_kg
    if omega_dt > 0.5 or damp_dt > 0.5:
        raise SimParamError(
            f"the foot on its preload spring is not resolved by sim.dt_s={p.dt_s:g} "
            f"(ω·dt = {omega_dt:.2f}, c·dt/m = {damp_dt:.2f}; both must be ≤ 0.5): raise sim.foot_mass_kg "
            "or lower sim.dt_s, sim.foot_spring_n_per_mm or sim.foot_spring_damping_n_s_per_m"
        )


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
            with open(path, "rb") as fh:  # utf-8-sig: a byte-order mark is no TOML error
                doc = tomllib.loads(fh.read().decode("utf-8-sig"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise SimParamError(f"{path}: {exc}") from exc
        # a [sim] table, or the top-level keys (a file of sim parameters only); the command line's
        # --config file also has [trial] and [limits] tables, which are not the sim's
        table = doc.get("sim", {k: v for k, v in doc.items() if k not in ("trial", "limits")})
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
