"""The one robot interface trials use, whatever is on the other end: `Robot` and what crosses it
(`Spine`, `ServoLimits`, `RobotInfo`, `WaveformCommand`, `TelemetryBlock`). Its implementations
live with the way they reach a robot: `hal.sim_robot.SimRobot` (a `Plant` stepped in process, on
the sim clock), `hal.firmware.robot.DeviceRobot` (our firmware over a serial or CAN link, in real
time on the device clock) and `hal.servo.robot.ServoRobot` (off-the-shelf servo families).

Make, then send: `cmd = robot.make_waveforms(...)` checks the command against the configured limits
and raises `LimitError` before anything moves; `robot.start(cmd)` sends it.

Safety: a robot is a context manager. Leaving the block by an exception (Ctrl-C included) stops the
servos — softly where the link works, by e-stop otherwise — before the error propagates.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

import firmware_protocol as fp
from firmware_protocol.waveform import ServoWave
from hal.errors import HalError, LimitError
from hal.plant import Plant
from hal.signals import stop_on_signals

__all__ = [
    "PlantFactory",
    "Robot",
    "RobotInfo",
    "ServoLimits",
    "Spine",
    "TelemetryBlock",
    "WaveformCommand",
    "stop_on_signals",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Spine:
    """What joins the two bodies: a rigid plate, or a linear spring of `stiffness_n_per_mm`."""

    kind: Literal["rigid", "spring"]
    stiffness_n_per_mm: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("rigid", "spring"):
            raise ValueError(f"spine must be 'rigid' or 'spring', not {self.kind!r}")
        if self.kind == "spring":
            k = self.stiffness_n_per_mm
            if k is None or not (math.isfinite(k) and 0.1 <= k <= 1000.0):
                raise ValueError(f"a spring spine needs a stiffness of 0.1 to 1000 N/mm, not {k!r}")
        elif self.stiffness_n_per_mm is not None:
            raise ValueError("a rigid spine has no stiffness")

    def describe(self) -> str:
        return "rigid plate" if self.kind == "rigid" else f"{self.stiffness_n_per_mm:g} N/mm spring"


@dataclass(frozen=True, slots=True)
class ServoLimits:
    """One servo's configured limits; commands beyond them are refused before they are sent."""

    travel_mm: float = 15.0
    current_a: float = 5.0
    speed_mm_s: float = 400.0


@dataclass(frozen=True, slots=True)
class RobotInfo:
    """Who is on the other end."""

    uri: str
    virtual: bool
    can_reset: bool  # places itself at the start (sim, virtual firmware); otherwise an operator does
    servo_count: int
    firmware: str
    protocol_version: int
    schema_hash: int
    capabilities: int

    def as_dict(self) -> dict[str, Any]:
        return {
            "uri": self.uri,
            "virtual": self.virtual,
            "can_reset": self.can_reset,
            "servo_count": self.servo_count,
            "firmware": self.firmware,
            "protocol_version": self.protocol_version,
            "schema_hash": f"0x{self.schema_hash:04X}",
            "capabilities": [c.name for c in fp.Capability if c & self.capabilities],
        }


@dataclass(frozen=True, slots=True)
class WaveformCommand:
    """Both sliders' oscillator targets, checked against the limits (SI units)."""

    waves: tuple[ServoWave, ...]

    @property
    def phase_deg(self) -> float:
        """Front minus rear phase."""
        return (self.waves[1].phase_deg - self.waves[0].phase_deg) % 360.0


@dataclass(frozen=True, slots=True)
class TelemetryBlock:
    """Samples over a stretch of a run, on the robot's clock; NaN where a value is not measured."""

    time_s: FloatArray  # (N,) since the start of the run
    position_m: FloatArray  # (N, S) measured slider positions
    command_m: FloatArray  # (N, S) commanded slider positions
    current_a: FloatArray  # (N, S)
    distance_m: FloatArray  # (N,) distance travelled since the run started
    foot_slip_m: FloatArray  # (N, S) cumulative backward foot travel (sim only)
    spring_deflection_m: FloatArray  # (N,) (sim only)
    body_x_m: FloatArray  # (N, 2) rear and front body positions (sim only)
    # (N, 2, 2) each body's height (m) and pitch (rad), from a plant that reports them (the 2D sim)
    body_pose: FloatArray = None  # type: ignore[assignment]  # None: NaN-filled in __post_init__

    def __post_init__(self) -> None:
        if self.body_pose is None:
            object.__setattr__(self, "body_pose", np.full((len(self.time_s), 2, 2), math.nan))

    @staticmethod
    def empty(n_servos: int = 2) -> TelemetryBlock:
        z = np.zeros((0,))
        zz = np.zeros((0, n_servos))
        return TelemetryBlock(z, zz, zz, zz, z, zz, z, np.zeros((0, 2)))

    def __len__(self) -> int:
        return len(self.time_s)

    @staticmethod
    def concat(blocks: list[TelemetryBlock]) -> TelemetryBlock:
        if not blocks:
            return TelemetryBlock.empty()
        return TelemetryBlock(
            *(np.concatenate([getattr(b, n) for b in blocks]) for n in TelemetryBlock.__slots__)
        )

    def head(self, n: int) -> TelemetryBlock:
        return TelemetryBlock(*(getattr(self, name)[:n] for name in TelemetryBlock.__slots__))

    def take(self, rows: slice | np.ndarray) -> TelemetryBlock:
        """The samples `rows` selects (a slice, indices or a mask), every field alike."""
        return TelemetryBlock(*(getattr(self, name)[rows] for name in TelemetryBlock.__slots__))


class Robot(ABC):
    """A crawler that can be placed, started, advanced, stopped and e-stopped."""

    info: RobotInfo
    limits: tuple[ServoLimits, ...]
    device_limits: tuple[ServoLimits, ...] | None = None  # the device's own maxima, where it reports them

    def _limit_source(self, servo: int, name: str) -> str:
        """' (the device's maximum)' when the device's own limit is the one that binds."""
        dev = self.device_limits
        if dev is None or servo >= len(dev):
            return ""
        if getattr(dev[servo], name) <= getattr(self.limits[servo], name):
            return " (the device's maximum)"
        return ""

    def make_waveforms(
        self,
        *,
        amplitude_mm: float,
        frequency_hz: float,
        phase_deg: float,
        duty: float = 0.5,
        offset_mm: float = 0.0,
        coupling_per_s: float = 10.0,
        alpha_per_s: float = 5.0,
    ) -> WaveformCommand:
        """Both sliders' waves, rear at phase 0 and front at `phase_deg`; LimitError if any limit is
        exceeded (nothing is sent)."""
        for i, lim in enumerate(self.limits):
            reach = abs(offset_mm) + amplitude_mm
            if reach > lim.travel_mm:
                raise LimitError(
                    f"servo {i}: amplitude {amplitude_mm:g} mm + |offset| {abs(offset_mm):g} mm = "
                    f"{reach:g} mm exceeds the travel limit of {lim.travel_mm:g} mm"
                    f"{self._limit_source(i, 'travel_mm')}"
                )
            peak = (
                2 * math.pi * frequency_hz * amplitude_mm / (2 * min(duty, 1 - duty)) if 0 < duty < 1 else 0
            )
            if peak > lim.speed_mm_s:
                raise LimitError(
                    f"servo {i}: peak slider speed {peak:.0f} mm/s (2π·f·A / 2min(D, 1−D)) exceeds the "
                    f"speed limit of {lim.speed_mm_s:g} mm/s{self._limit_source(i, 'speed_mm_s')}"
                )
        try:
            rear = ServoWave(
                amplitude_m=amplitude_mm * 1e-3,
                frequency_hz=frequency_hz,
                phase_deg=0.0,
                offset_m=offset_mm * 1e-3,
                duty=duty,
                coupling_per_s=coupling_per_s,
                alpha_per_s=alpha_per_s,
            )
        except fp.LocalProtocolError as exc:
            raise LimitError(str(exc)) from exc
        front = replace(rear, phase_deg=phase_deg % 360.0)
        return WaveformCommand((rear, front))

    @abstractmethod
    def place(self, spine: Spine, seed: int | None) -> None:
        """Put the robot at the start, at rest, with this spine (reset, or ask the operator)."""

    @abstractmethod
    def start(self, cmd: WaveformCommand) -> None:
        """Start both sliders together, exactly at the commanded phase difference."""

    @abstractmethod
    def retarget(self, cmd: WaveformCommand) -> None:
        """Change phase, amplitude or frequency while running, through the oscillator's dynamics."""

    @abstractmethod
    def advance(self, duration_s: float) -> TelemetryBlock:
        """Let `duration_s` of robot time pass; the telemetry of that stretch. Raises the failure
        (DeviceFault, LinkLost, TelemetryTimeout) if the run must end."""

    @abstractmethod
    def stop(self, timeout_s: float = 5.0) -> TelemetryBlock:
        """Soft stop: amplitudes decay to zero, then the servos hold."""

    @abstractmethod
    def estop(self) -> None:
        """Immediate stop."""

    @abstractmethod
    def close(self) -> None: ...

    def recover(self, reason: str) -> bool:
        """After a faulted trial: can the campaign go on? (The sim always can.)"""
        return True

    @property
    def needs_operator_finish(self) -> bool:
        """Neither odometry nor a finish-line sensor: the operator's Enter marks each finish."""
        return False

    def finish_time_s(self) -> float | None:
        """When the run crossed the finish line by a finish-line sensor or the operator's Enter,
        on the run's clock; None when the robot's distance says it instead (or not yet)."""
        return None

    def safe_stop(self) -> str:
        """Stop by whatever still works: soft stop, else e-stop. Returns which."""
        try:
            self.stop(timeout_s=3.0)
            return "soft stop"
        except HalError:
            self.estop()
            return "e-stop"
        except BaseException:  # a second Ctrl-C during the soft stop: stop now, then go on out
            self.estop()
            raise

    def __enter__(self) -> Robot:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: object) -> None:
        try:
            if exc_type is not None:
                self.safe_stop()
        finally:
            self.close()


PlantFactory = Callable[[Spine], Plant]
