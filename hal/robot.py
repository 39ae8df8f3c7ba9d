"""The one robot interface trials use, whatever is on the other end, and its two implementations:
`SimRobot` (a `Plant` stepped in process, on the sim clock, as fast as the CPU allows) and
`DeviceRobot` (a device over a serial or CAN link, in real time on the device clock).

Make, then send: `cmd = robot.make_waveforms(...)` checks the command against the configured limits
and raises `LimitError` before anything moves; `robot.start(cmd)` sends it.

Safety: a robot is a context manager. Leaving the block by an exception (Ctrl-C included) stops the
servos — softly where the link works, by e-stop otherwise — before the error propagates.
"""

from __future__ import annotations

import math
import select
import signal
import sys
import threading
import time
import types
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

import firmware_protocol as fp
from firmware_protocol.waveform import Oscillator, ServoWave
from hal.backends.session import DeviceSession, TelemetryFrames
from hal.direct import SetpointStreamer
from hal.errors import CommandRefused, DeviceFault, HalError, LimitError, LinkError, TelemetryTimeout
from hal.plant import Plant

__all__ = [
    "DeviceRobot",
    "PlantFactory",
    "Robot",
    "RobotInfo",
    "ServoLimits",
    "SimRobot",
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


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """While inside, SIGTERM (and SIGHUP) raise KeyboardInterrupt as Ctrl-C does, so every exit
    path runs the robot's stop. Only in the main thread; elsewhere it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: types.FrameType | None) -> None:
        raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")

    previous = {s: signal.signal(s, interrupt) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


# ---------------------------------------------------------------------------------------- sim


PlantFactory = Callable[[Spine], Plant]


class SimRobot(Robot):
    """A `Plant` driven in process: the reference oscillator over blocks of steps, on the sim clock."""

    def __init__(self, make_plant: PlantFactory, limits: tuple[ServoLimits, ...] | None = None) -> None:
        self._make_plant = make_plant
        self.limits = limits or (ServoLimits(), ServoLimits())
        self.plant: Plant | None = None
        self.osc = Oscillator(len(self.limits))
        caps = int(fp.Capability.VIRTUAL | fp.Capability.PLANT_RESET)
        self.info = RobotInfo(
            "sim", True, True, len(self.limits), "in-process sim", fp.PROTOCOL_VERSION, fp.SCHEMA_HASH, caps
        )
        self._t0 = 0.0
        self._d0 = 0.0
        self._travel_m = np.array([lim.travel_mm * 1e-3 for lim in self.limits])
        self._current_a = np.array([lim.current_a for lim in self.limits])

    def _plant(self) -> Plant:
        if self.plant is None:
            raise HalError("place the robot first")
        return self.plant

    def place(self, spine: Spine, seed: int | None) -> None:
        self.plant = self._make_plant(spine)
        self.plant.reset(seed)
        self.osc = Oscillator(len(self.limits))

    def start(self, cmd: WaveformCommand) -> None:
        state = self._plant().state()
        self._t0, self._d0 = state.time_s, state.distance_m
        self.osc.start(cmd.waves, state.position_m)

    def retarget(self, cmd: WaveformCommand) -> None:
        self.osc.retarget(cmd.waves)

    def advance(self, duration_s: float) -> TelemetryBlock:
        plant = self._plant()
        n = max(1, round(duration_s / plant.dt_s))
        command = np.clip(self.osc.run(n, plant.dt_s), -self._travel_m, self._travel_m)
        blk = plant.step_block(command)
        pose = getattr(blk, "body_pose", None)  # a Plant may report its bodies' poses too (2D sim)
        out = TelemetryBlock(
            time_s=blk.time_s - self._t0,
            position_m=blk.position_m,
            command_m=blk.setpoint_m,
            current_a=blk.current_a,
            distance_m=blk.distance_m - self._d0,
            foot_slip_m=blk.foot_slip_m,
            spring_deflection_m=blk.spring_deflection_m,
            body_x_m=blk.body_x_m,
            body_pose=pose if pose is not None else np.full((len(blk.time_s), 2, 2), math.nan),
        )
        over = np.abs(blk.current_a) > self._current_a
        if over.any():
            self.estop()
            row, servo = np.argwhere(over)[0]
            raise DeviceFault(
                f"servo {servo}: current {blk.current_a[row, servo]:.2f} A above the limit "
                f"{self.limits[servo].current_a:g} A"
            )
        return out

    def stop(self, timeout_s: float = 5.0) -> TelemetryBlock:
        if self.plant is None:
            return TelemetryBlock.empty(len(self.limits))
        self.osc.stop()
        blocks = []
        # Whole 0.1 s blocks, counted, not summed: 0.1 added fifty times is just under 5, which
        # ran one block past the timeout.
        for _ in range(math.ceil(timeout_s / 0.1 - 1e-9)):
            if self.osc.settled:
                break
            blocks.append(self.advance(0.1))
        return TelemetryBlock.concat(blocks)

    def estop(self) -> None:
        if self.plant is not None:
            self.osc = Oscillator(len(self.limits))  # nothing drives the sliders any more
            self.plant.set_setpoints(self.plant.state().position_m)

    def close(self) -> None:
        self.plant = None


# ------------------------------------------------------------------------------------- device


@dataclass(slots=True)
class _Run:
    """Bookkeeping of one started run on a device."""

    start_device_s: float  # when the oscillators were asked to start; corrected from telemetry
    cursor_s: float  # device time up to which the run has been advanced
    confirmed: bool = False  # the telemetry has shown the oscillators running
    blocks: list[TelemetryBlock] = field(default_factory=list)


class _FinishWatch:
    """Waits for the operator's Enter at the finish line and notes the device time it came."""

    def __init__(self, session: DeviceSession) -> None:
        self.session = session
        self.pressed_at: float | None = None
        self._stop = threading.Event()
        print("Press Enter when the robot crosses the finish line.", file=sys.stderr, flush=True)
        self._thread = threading.Thread(target=self._wait, name="finish-line-enter", daemon=True)
        self._thread.start()

    def _wait(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([sys.stdin], [], [], 0.1)
            except (OSError, ValueError):  # no usable stdin
                return
            if ready:
                line = sys.stdin.readline()
                if line == "":
                    return  # end of input: nobody will press Enter
                self.pressed_at = self.session.device_now_s()
                return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)


class DeviceRobot(Robot):
    """A device over a serial or CAN link (the real robot, or the virtual firmware)."""

    def __init__(
        self,
        session: DeviceSession,
        uri: str,
        limits: tuple[ServoLimits, ...] | None = None,
        *,
        operator: Callable[[str], None] | None = None,
        direct_rate_hz: float | None = None,
    ) -> None:
        self.session = session
        info = session.info
        if info is None:
            raise HalError("open the session first")
        caps = fp.Capability(info.capabilities)
        self.info = RobotInfo(
            uri,
            bool(caps & fp.Capability.VIRTUAL),
            bool(caps & fp.Capability.PLANT_RESET),
            info.servo_count,
            f"{info.firmware_major}.{info.firmware_minor}.{info.firmware_patch}",
            info.protocol_version,
            info.schema_hash,
            int(caps),
        )
        requested = limits or tuple(ServoLimits() for _ in range(info.servo_count))
        if len(session.device_limits) >= info.servo_count:
            self.device_limits = tuple(
                ServoLimits(d.travel_mm, d.current_a, d.speed_mm_s)
                for d in (session.device_limits[i] for i in range(info.servo_count))
            )
            # The lower of what the user asked and what the firmware allows: a device whose maxima
            # are below the host's defaults can still be used, within its own limits.
            self.limits = tuple(
                ServoLimits(
                    min(r.travel_mm, d.travel_mm),
                    min(r.current_a, d.current_a),
                    min(r.speed_mm_s, d.speed_mm_s),
                )
                for r, d in zip(requested, self.device_limits, strict=False)
            )
        else:
            self.limits = requested
        self._operator = operator
        self._run: _Run | None = None
        # Direct mode: asked for, or the only way to drive a firmware without an oscillator.
        if direct_rate_hz is None and not caps & fp.Capability.OSCILLATOR:
            direct_rate_hz = 250.0
        self.direct_rate_hz = direct_rate_hz
        self.streamer: SetpointStreamer | None = None
        self._finish_watch: _FinishWatch | None = None
        for i, lim in enumerate(self.limits):
            session.configure_limits(i, lim.travel_mm, lim.current_a, lim.speed_mm_s)

    def place(self, spine: Spine, seed: int | None) -> None:
        s = self.session
        s.check()
        if self.info.can_reset:
            stiffness = spine.stiffness_n_per_mm or 0.0
            s.command(fp.ResetPlant, seed=(seed or 0) % (1 << 32), stiffness_n_per_mm=stiffness)
        elif self._operator is not None:
            self._operator(f"Fit the {spine.describe()}, put the robot at the start line, then press Enter")
        else:
            raise HalError("this robot must be placed by an operator, and no operator prompt was given")
        self._run = None

    def _stage(self, cmd: WaveformCommand) -> None:
        for i, w in enumerate(cmd.waves):
            self.session.command(
                fp.StageWaveform,
                servo=i,
                amplitude_mm=w.amplitude_m * 1e3,
                frequency_hz=w.frequency_hz,
                phase_deg=w.phase_deg % 360.0,
            )
            self.session.command(
                fp.StageShape,
                servo=i,
                offset_mm=w.offset_m * 1e3,
                duty=w.duty,
                coupling_per_s=w.coupling_per_s,
                alpha_per_s=w.alpha_per_s,
            )

    def start(self, cmd: WaveformCommand) -> None:
        s = self.session
        s.check()
        if self.direct_rate_hz is not None:
            self._start_direct(cmd)
            return
        self._stage(cmd)
        s.take_telemetry(until_complete=False)  # what came before the start is not this run's
        # Commit both servos together a little ahead, so that the Start arrives before its time.
        lead_s = max(0.02 * s.clock.drift, 20 * s.clock.best_rtt_s * s.clock.drift)
        for attempt in range(3):
            at = s.device_now_s(fresh=True) + lead_s
            try:
                s.command(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=int(at * 1e6) % (1 << 32) or 1)
                break
            except CommandRefused as exc:
                # Lost and resent until its time had passed: ask again for a time ahead of now.
                if "TIME_PAST" not in str(exc) or attempt == 2:
                    raise
                lead_s *= 4
        self._run = _Run(start_device_s=at, cursor_s=at)
        if self.needs_operator_finish and self._operator is not None:
            self._finish_watch = _FinishWatch(self.session)

    def _start_direct(self, cmd: WaveformCommand) -> None:
        s = self.session
        assert self.direct_rate_hz is not None
        frames = s.take_telemetry(until_complete=False)
        here = frames.position_m[-1] if len(frames.time_s) else np.zeros(self.info.servo_count)
        self.streamer = SetpointStreamer(
            s.send,
            self.info.servo_count,
            rate_hz=self.direct_rate_hz,
            drift=s.clock.drift,
            travel_m=[lim.travel_mm * 1e-3 for lim in self.limits],
        )
        at = s.device_now_s()
        self.streamer.start(cmd.waves, np.nan_to_num(here))
        self._run = _Run(start_device_s=at, cursor_s=at, confirmed=True)

    def retarget(self, cmd: WaveformCommand) -> None:
        if self.streamer is not None:
            self.streamer.retarget(cmd.waves)
            return
        self._stage(cmd)
        self.session.command(fp.Start, servo_mask=fp.ALL_SERVOS, start_time_us=0)

    def advance(self, duration_s: float) -> TelemetryBlock:
        run = self._run
        if run is None:
            raise HalError("start the robot first")
        s = self.session
        target = run.cursor_s + duration_s
        wall = duration_s / max(s.clock.drift, 1e-3) + s.config.link_timeout_s + 1.0
        arrived = s.wait_for_sample(target, wall)
        s.check()
        if not arrived:
            # The gap as the device's clock saw it (the host's own wait includes its margins).
            newest = s.newest_sample_s()
            since = run.cursor_s if newest is None else max(newest, run.start_device_s)
            gap_s = s.device_now_s() - since
            raise TelemetryTimeout(
                f"no telemetry for {gap_s:.1f} s of device time while the robot ran "
                f"(the host waited {wall:.1f} s)"
            )
        block = self._to_block(s.take_telemetry(), run)
        run.cursor_s = target
        return block

    @property
    def needs_operator_finish(self) -> bool:
        """Neither odometry nor a finish-line sensor: the operator marks the finish."""
        caps = fp.Capability(self.info.capabilities)
        return not caps & (fp.Capability.ODOMETRY | fp.Capability.FINISH_LINE)

    def finish_time_s(self) -> float | None:
        run = self._run
        if run is None or not run.confirmed:
            return None
        for device_s, _, event in list(self.session.odometry):
            if event == fp.OdometryEvent.FINISH_LINE and device_s >= run.start_device_s:
                return device_s - run.start_device_s
        if self._finish_watch is not None and self._finish_watch.pressed_at is not None:
            return self._finish_watch.pressed_at - run.start_device_s
        return None

    def _confirm_start(self, frames: TelemetryFrames, run: _Run) -> None:
        """Find when the oscillators really started: the first sample flagged OSCILLATING on every
        servo. A Start that arrived in time commits at its time; one delayed (lost and resent) at
        the first tick after it arrived, which this bounds to one sample period."""
        flags = np.where(frames.flags < 0, 0, frames.flags)
        running = np.all(flags & int(fp.ServoFlags.OSCILLATING) != 0, axis=1) & np.isfinite(frames.time_s)
        if not running.any():
            return
        k = int(np.argmax(running))
        t1 = float(frames.time_s[k])
        t0 = float(frames.time_s[k - 1]) if k > 0 else -math.inf
        run.start_device_s = run.start_device_s if t0 < run.start_device_s <= t1 + 1e-9 else t1
        run.confirmed = True

    def _to_block(self, frames: TelemetryFrames, run: _Run) -> TelemetryBlock:
        if not run.confirmed and self.streamer is None:
            self._confirm_start(frames, run)
            if not run.confirmed:
                return TelemetryBlock.empty(self.info.servo_count)  # not moving yet
        keep = frames.time_s >= run.start_device_s - 1e-9
        t = frames.time_s[keep] - run.start_device_s
        n, s = len(t), frames.position_m.shape[1]
        # Distance: the device's odometry (distance since its Start), interpolated onto the samples.
        periodic = int(fp.OdometryEvent.PERIODIC)  # the line sensors' events are not a distance series
        odo = [o for o in list(self.session.odometry) if o[0] >= run.start_device_s and o[2] == periodic]
        if odo and n:
            ot = np.array([o[0] for o in odo]) - run.start_device_s
            od = np.array([o[1] for o in odo])
            dist = np.interp(t, ot, od, left=od[0], right=od[-1])
        else:
            dist = np.full(n, math.nan)
        return TelemetryBlock(
            time_s=t,
            position_m=frames.position_m[keep],
            command_m=frames.command_m[keep],
            current_a=frames.current_a[keep],
            distance_m=dist,
            foot_slip_m=np.full((n, s), math.nan),
            spring_deflection_m=np.full(n, math.nan),
            body_x_m=np.full((n, 2), math.nan),
        )

    def stop(self, timeout_s: float = 5.0) -> TelemetryBlock:
        s = self.session
        if self._finish_watch is not None:
            self._finish_watch.close()
            self._finish_watch = None
        if self.streamer is not None:
            self.streamer.soft_stop()
            deadline = time.monotonic() + timeout_s
            while not self.streamer.settled and time.monotonic() < deadline and s.failure is None:
                time.sleep(0.02)
            self.streamer.halt()
        seen = s.status_count
        s.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
        rest = {fp.DeviceState.IDLE, fp.DeviceState.FAULT, fp.DeviceState.ESTOP}
        deadline = time.monotonic() + timeout_s
        # The state is only believed from a Status sent after the Stop arrived: the second one
        # received from now on (the first may have been on its way already).
        while (
            s.status_count < seen + 2
            and time.monotonic() < deadline
            and s.link.failure is None
            and not isinstance(s.failure, LinkError)  # a lost link sends no Status: do not wait for one
        ):
            time.sleep(0.005)
        resend = time.monotonic() + 0.25
        while not (s.state in rest or isinstance(s.failure, LinkError)):
            now = time.monotonic()
            if now > deadline:
                raise HalError(f"the device did not come to rest within {timeout_s:g} s")
            if now > resend and s.state in (fp.DeviceState.RUNNING, fp.DeviceState.DIRECT):
                s.send(fp.Stop(servo_mask=fp.ALL_SERVOS))  # Stop is unacked: it may have been lost
                resend = now + 0.25
            if s.wait_for_state(rest, 0.05):
                time.sleep(0.005)  # woken by a failure while the Status still says it moves
        if isinstance(s.failure, LinkError):
            raise s.failure
        if self._run is not None:
            return self._to_block(s.take_telemetry(until_complete=False), self._run)
        return TelemetryBlock.empty(self.info.servo_count)

    def recover(self, reason: str) -> bool:
        """After a faulted trial: a lost link ends the campaign; a device fault is cleared (on a
        real robot only once the operator has looked at it) and the campaign goes on."""
        s = self.session
        if isinstance(s.failure, LinkError) or s.link.failure is not None:
            return False
        if not self.info.virtual:
            if self._operator is None:
                return False
            self._operator(
                f"The trial faulted ({reason}). Check the robot, then press Enter to clear the fault"
            )
        try:
            if not s.clear_faults():
                return False
            # A device that restarted lost its configuration: give it all again.
            s.configure()
            for i, lim in enumerate(self.limits):
                s.configure_limits(i, lim.travel_mm, lim.current_a, lim.speed_mm_s)
            return True
        except HalError:
            return False

    def estop(self) -> None:
        if self.streamer is not None:
            self.streamer.halt()
        self.session.estop()

    def close(self) -> None:
        if self.streamer is not None:
            self.streamer.halt()
        self.session.close()
