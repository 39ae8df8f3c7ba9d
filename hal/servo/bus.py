"""What a servo family fills in, and what every family shares to do it: `ServoBus` (one bus cycle:
write both goals in one packet or frame burst, read both feedbacks; enable, disable, e-stop), the
facts a bus reports when it opens (`BusFacts`) and each cycle's readings (`Feedback`); the rotation
→ slider mapping (`SliderMapping`); the virtual-only plant link of an emulator (`PlantLink`); and
the parsing of a family's URI options (`parse_query`, `floats`). `hal.servo.robot.ServoRobot` is the
robot interface over any `ServoBus`.
"""

from __future__ import annotations

import math
import tomllib
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

import firmware_protocol as fp
from hal.errors import DeviceUriError

__all__ = [
    "NO_WATCHDOG_WARNING",
    "BusFacts",
    "Feedback",
    "FloatArray",
    "PlantLink",
    "ServoBus",
    "SliderMapping",
    "Watchdog",
    "drop_waiting",
    "encoder_mapping",
    "encoder_mapping_query",
    "floats",
    "parse_query",
    "per_servo",
]

FloatArray = NDArray[np.float64]


# ------------------------------------------------------------------------------ URI options


def parse_query(text: str, kind: str, allowed: Mapping[str, str]) -> tuple[str, dict[str, str]]:
    """`kind:BASE?k=v&…` → (BASE, options); `config=FILE` (TOML, same keys) fills what the query
    leaves out. DeviceUriError naming an unknown key, listing the known ones."""
    from urllib.parse import parse_qsl

    prefix = f"{kind}:"
    if not text.startswith(prefix):
        raise DeviceUriError(f"device {text!r}: expected {kind}:…")
    base, _, query = text[len(prefix) :].partition("?")
    try:
        opts = dict(parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)))
    except ValueError as exc:
        raise DeviceUriError(f"device {text!r}: bad query {query!r}") from exc
    refuse_blank(opts, f"device {text!r}")
    if "config" in opts:
        path = Path(opts.pop("config"))
        try:
            table = tomllib.loads(path.read_text(encoding="utf-8-sig"))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise DeviceUriError(f"device {text!r}: config {path}: {exc}") from exc
        for key, value in table.items():
            if isinstance(value, list):
                value = ",".join(str(v) for v in value)
            opts.setdefault(str(key), str(value))
    unknown = sorted(set(opts) - set(allowed))
    if unknown:
        known = ", ".join(f"{k} ({v})" for k, v in allowed.items())
        raise DeviceUriError(f"device {text!r}: unknown option(s) {unknown}; known: {known}")
    return base, opts


def refuse_blank(opts: Mapping[str, str], where: str) -> None:
    """`ids=` with nothing after it is a mistake, not a request for the default: say so."""
    blank = sorted(k for k, v in opts.items() if not v.strip())
    if blank:
        raise DeviceUriError(f"{where}: {', '.join(f'{k}=' for k in blank)} has no value")


def two_ids(
    opts: Mapping[str, str], key: str, default: str, top: int, what: str, where: str
) -> tuple[int, int]:
    """`KEY=REAR,FRONT` (`default` when absent): two different bus addresses 0..`top` (`what`:
    "ids", "node ids"), for a family's host URI and its emulator's spec alike."""
    try:
        ids = tuple(int(x) for x in opts.get(key, default).split(","))
    except ValueError:
        raise DeviceUriError(f"{where}: {key} must be integers, e.g. {key}={default}") from None
    if len(ids) != 2 or len(set(ids)) != 2 or not all(0 <= i <= top for i in ids):
        raise DeviceUriError(f"{where}: {key} must be two different {what} 0..{top} (rear, front)")
    return ids[0], ids[1]


def floats(text: str, name: str, n: int, uri: str) -> tuple[float, ...]:
    """'1.5' or '1.5,-2' → n floats (one value is used for every servo)."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise DeviceUriError(f"device {uri!r}: {name}={text!r} is not a number (or a comma list)") from None
    if len(values) == 1:
        values = values * n
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise DeviceUriError(f"device {uri!r}: {name}={text!r}: expected 1 or {n} finite numbers")
    return values


@dataclass(frozen=True, slots=True)
class SliderMapping:
    """Servo rotation → slider millimetres: a rack and pinion or lead screw (mm per revolution),
    a direction (+1 or −1) and the rotation, in revolutions, where the slider is at its centre."""

    mm_per_rev: tuple[float, ...]
    direction: tuple[float, ...]
    zero_rev: tuple[float, ...]

    def __post_init__(self) -> None:
        if any(not m > 0 for m in self.mm_per_rev):
            raise DeviceUriError(f"mm_per_rev must be positive, not {self.mm_per_rev}")
        if any(d not in (1.0, -1.0) for d in self.direction):
            raise DeviceUriError(f"dir must be 1 or -1 per servo, not {self.direction}")

    def to_m(self, rev: FloatArray) -> FloatArray:
        return np.asarray(
            np.asarray(self.direction)
            * (np.asarray(rev, dtype=float) - np.asarray(self.zero_rev))
            * np.asarray(self.mm_per_rev)
            * 1e-3,
            dtype=float,
        )

    def to_rev(self, position_m: FloatArray) -> FloatArray:
        scale = np.asarray(self.direction) * np.asarray(self.mm_per_rev)
        return np.asarray(
            np.asarray(self.zero_rev) + np.asarray(position_m, dtype=float) * 1e3 / scale, dtype=float
        )


def encoder_mapping(
    opts: Mapping[str, str], text: str, *, counts_per_rev: int, centre: int, unit: str, mm_per_rev: float
) -> SliderMapping:
    """A servo with an absolute encoder of `counts_per_rev` counts a turn (DYNAMIXEL's pulses,
    Feetech's steps): `mm_per_rev` (default given), `dir`, and `zero` in counts (default `centre`,
    the middle of the range) from the URI's options."""
    zero = floats(opts.get("zero", str(centre)), "zero", 2, text)
    if not all(0 <= z < counts_per_rev for z in zero):  # a position the servo can report (one turn)
        raise DeviceUriError(f"{text}: zero={opts['zero']!r}: a position 0..{counts_per_rev - 1} in {unit}")
    return SliderMapping(
        floats(opts.get("mm_per_rev", f"{mm_per_rev:g}"), "mm_per_rev", 2, text),
        floats(opts.get("dir", "1"), "dir", 2, text),
        tuple(z / counts_per_rev for z in zero),
    )


def encoder_mapping_query(mapping: SliderMapping, *, counts_per_rev: int, centre: int) -> str:
    """The URI keys that say `mapping` (dir and zero only where they differ from the defaults)."""

    def join(values: tuple[float, ...]) -> str:
        return f"{values[0]:g}" if len(set(values)) == 1 else ",".join(f"{v:g}" for v in values)

    parts = [f"mm_per_rev={join(mapping.mm_per_rev)}"]
    if any(d != 1.0 for d in mapping.direction):
        parts.append(f"dir={join(mapping.direction)}")
    zero = tuple(z * counts_per_rev for z in mapping.zero_rev)
    if any(z != centre for z in zero):
        parts.append(f"zero={join(zero)}")
    return "&".join(parts)


# ----------------------------------------------------------------------------------- the bus


@dataclass(frozen=True, slots=True)
class Watchdog:
    """The servos' own guard against a silent host: they stop when no packet has come for a while.

    `period_s` is how long, where the host set it (a DYNAMIXEL's Bus Watchdog); None where it is set
    on the device by other means and the host cannot read it (an ODrive's `watchdog_timeout`, set
    with odrivetool): `note` then says how to check it is on."""

    period_s: float | None
    note: str = ""

    def describe(self) -> str:
        if self.period_s is not None:
            return f"the servos stop {self.period_s * 1e3:g} ms after the host falls silent"
        return f"set on the device, not by this host: {self.note or 'check that it is on'}"


NO_WATCHDOG_WARNING = (
    "these servos have no watchdog of their own: if this host stops while they move (a crash, a kill, "
    "a pulled USB cable), they stay powered, holding their last goal. Wire an emergency stop into the "
    "servos' supply (docs/servos.md, 'Servos without a watchdog')"
)


@dataclass(frozen=True, slots=True)
class BusFacts:
    """What the servos told us when we connected, in their own units."""

    firmware: str  # model and firmware, e.g. "XM430-W350 fw 52"
    position_range_rev: tuple[tuple[float, float], ...]  # per servo, the positions it accepts
    velocity_limit_rev_s: tuple[float, ...]  # the servo's own velocity limit (inf if none)
    current_limit_a: tuple[float, ...]  # its own current limit (inf if none)
    senses_current: bool  # False: the feedback's current is NaN (an XL430 reports load instead)
    # None: the servos have none (a Feetech STS), and every device command warns what that means
    # (NO_WATCHDOG_WARNING). A family that says nothing is taken to have none.
    watchdog: Watchdog | None = None


@dataclass(slots=True)
class Feedback:
    """One bus cycle's readings (docs/servos.md, "Writing a family").

    `faults`: what the servos reported this cycle, mapped from their own error bits; WATCHDOG,
    OVERCURRENT and INTERNAL put the robot in FAULT (the run ends, the servos are stopped), the
    others are recorded. `fresh` False: nothing new arrived this cycle (a polled bus's lost answer,
    CAN between two cyclic messages); the values are the last ones, and the robot counts the cycle
    in its `stale_cycles`."""

    position_rev: FloatArray  # the servos' own rotation; the SliderMapping turns it into mm
    current_a: FloatArray  # NaN where the servo does not measure current
    load_pct: FloatArray  # NaN where the servo reports current instead
    faults: fp.FaultFlags = field(default_factory=lambda: fp.FaultFlags(0))
    bus_voltage_v: float = math.nan
    fresh: bool = True


class ServoBus(ABC):
    """Two servos on one bus; every method is called from one thread at a time (the robot's lock)."""

    name: str = "servo bus"
    n_servos: int = 2
    period_s: float = 0.01  # device seconds between goals (the robot sets it from its rate and speed)
    lookahead_s: float | None = None  # how far ahead of the run's clock goals go (None: the robot's default)

    @abstractmethod
    def open(self) -> BusFacts:
        """Find both servos, check what they are, configure them (mode, profile, return delay, the
        watchdog). Nothing moves. DeviceUriError/LinkError naming what is wrong."""

    @abstractmethod
    def enable(self, hold_rev: FloatArray) -> None:
        """Hold where they are (goal = `hold_rev`), torque on / closed loop, watchdog armed."""

    @abstractmethod
    def cycle(
        self, goal_rev: FloatArray | None, now_rev: FloatArray | None = None, reach_s: float = 0.0
    ) -> Feedback:
        """One period: write both goals together (None: write nothing, the servos hold) and read both
        feedbacks. Each goal is to be reached `reach_s` device seconds from now, from `now_rev`
        (where the sliders should be now). LinkError if the bus failed."""

    @abstractmethod
    def disable(self) -> None:
        """Torque off / IDLE on both. Best effort: never raises (it runs on every exit path)."""

    def estop(self) -> None:
        """Immediate stop; by default the same as disable."""
        self.disable()

    def configure_limits(self, velocity_rev_s: FloatArray, current_a: FloatArray) -> None:  # noqa: B027
        """Give the servos the host's limits where they take them (an ODrive's Set_Limits)."""

    def clear_faults(self) -> bool:
        """After a fault (a watchdog trip): make the servos usable again. True if they are."""
        return True

    @abstractmethod
    def close(self) -> None: ...


# ----------------------------------------------------------------------------------- plant link


class PlantLink(ABC):
    """A virtual-only side channel to an emulator's plant: reset it, mark a run's start, and read the
    distance travelled (real servos have no odometry)."""

    @abstractmethod
    def reset(self, seed: int, stiffness_n_per_mm: float | None) -> None: ...

    @abstractmethod
    def mark(self) -> None:
        """A run starts now: distances from here, times from here (device seconds)."""

    @abstractmethod
    def distance_samples(self) -> tuple[FloatArray, FloatArray]:
        """(time_s since the mark, distance_m since the mark) so far."""

    @abstractmethod
    def close(self) -> None: ...


def drop_waiting(port: Any) -> int:
    """Drop what waits in a pyserial port's input; the bytes dropped. Call it before each question
    on a polled bus: an answer that came after the SDK gave up waiting stays in the buffer, and the
    vendors' SDKs take the first packet with a matching id for the answer to the next question."""
    waiting = int(port.in_waiting)
    if waiting:
        port.reset_input_buffer()
    return waiting


def per_servo(values: Sequence[float]) -> tuple[float, ...]:
    return tuple(float(v) for v in values)
