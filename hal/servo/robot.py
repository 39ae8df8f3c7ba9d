"""The host half shared by every off-the-shelf servo family: the oscillator and the synchronized start
run here, and one bus thread streams both goal positions and reads both feedbacks every period.

A family fills in `hal.servo.bus.ServoBus` (one bus cycle: write both goals in one packet or frame burst, read
both feedbacks; enable, disable, e-stop). `ServoRobot` is the `Robot` trials use over any of them.

Safety, on every exit path: `close()` (and so leaving the `with` block, Ctrl-C and exceptions
included) disables the servos (torque off / IDLE); a dead host is caught by the servos' own
watchdog, which the bus arms when it enables them. Limits are checked before anything moves: the
lower of what the user asked and what the servos report (position range, velocity limit, current
limit) through the rotation → slider mapping.
"""

from __future__ import annotations

import math
import select
import sys
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import firmware_protocol as fp
from firmware_protocol.waveform import Oscillator, ServoWave
from hal.direct import JitterStats
from hal.errors import DeviceUriError, HalError, LinkError, LinkLost, TelemetryTimeout
from hal.pacing import realtime_priority
from hal.robot import Robot, RobotInfo, ServoLimits, Spine, TelemetryBlock, WaveformCommand
from hal.servo.bus import (
    NO_WATCHDOG_WARNING,
    BusFacts,
    Feedback,
    FloatArray,
    PlantLink,
    ServoBus,
    SliderMapping,
)

__all__ = ["ServoRobot", "StreamStats", "connect"]


@dataclass(frozen=True, slots=True)
class StreamStats:
    """How the stream went: the schedule's jitter (as `SetpointStreamer` keeps), slots missed because
    a bus cycle overran, and the bus cycle time itself."""

    jitter: JitterStats
    missed: int
    cycle_median_us: float
    cycle_p99_us: float
    failed_cycles: int
    realtime: bool = False

    def as_dict(self) -> dict[str, Any]:
        return {
            "realtime": self.realtime,
            **self.jitter.as_dict(),
            "missed": self.missed,
            "cycle_median_us": self.cycle_median_us,
            "cycle_p99_us": self.cycle_p99_us,
            "failed_cycles": self.failed_cycles,
        }


@dataclass(slots=True)
class _Samples:
    """Everything the bus thread read, on the device clock (host seconds × speed since open)."""

    time_s: list[float] = field(default_factory=list)
    position_m: list[FloatArray] = field(default_factory=list)
    command_m: list[FloatArray] = field(default_factory=list)
    current_a: list[FloatArray] = field(default_factory=list)


class _Loss:
    """For `crawler info` and trial results: what was lost on the way."""

    def __init__(self, robot: ServoRobot) -> None:
        self._robot = robot

    @property
    def telemetry_received(self) -> list[int]:
        return [self._robot.samples_taken] * self._robot.n_servos

    def as_dict(self) -> dict[str, Any]:
        """The bus's counters (a trial keeps their growth over it: trials.trial._loss_since) and its
        cycle time over the session so far: the share of the stream's period one bus cycle takes."""
        r = self._robot
        cyc = r.cycle_s[-4096:]  # the latest cycles: a long session's median without its whole history
        out: dict[str, Any] = {"cycles": r.samples_taken, "failed_cycles": r.failed_cycles}
        out["stale_cycles"] = r.stale_cycles  # feedback not fresh (Feedback.fresh, docs/servos.md)
        out["missed_slots"], out["rate_hz"] = r.missed, r.rate_hz
        out["cycle_median_us"] = round(float(np.median(cyc)) * 1e6, 1) if cyc else None
        out["cycle_p99_us"] = round(float(np.percentile(cyc, 99)) * 1e6, 1) if cyc else None
        out["realtime"] = bool(r.realtime)
        return out


class _Clock:
    def __init__(self, robot: ServoRobot) -> None:
        self._robot = robot

    @property
    def drift(self) -> float:
        return self._robot.speed

    drift_bounds = (math.nan, math.nan)  # a servo bus has no device clock: the drift is a declared speed

    @property
    def best_rtt_s(self) -> float:
        c = self._robot.cycle_s
        return min(c) if c else math.nan


@dataclass(frozen=True, slots=True)
class _Config:
    telemetry_rate_hz: float
    link_timeout_s: float = 1.0


@dataclass(frozen=True, slots=True)
class _Frames:
    time_s: FloatArray
    position_m: FloatArray
    command_m: FloatArray
    current_a: FloatArray


class ServoSession:
    """What `crawler info` and `monitor` read from a device's session, for a servo bus: its state,
    faults, voltage, the stream's timing as its clock, the cycles lost, and the newest samples."""

    def __init__(self, robot: ServoRobot) -> None:
        self._robot = robot
        self.clock = _Clock(robot)
        self.loss = _Loss(robot)
        self.config = _Config(robot.rate_hz)
        self.state_at_connect = fp.DeviceState.IDLE
        self.faults_at_connect = fp.FaultFlags(0)
        self._taken = 0

    @property
    def state(self) -> fp.DeviceState:
        return self._robot.state

    @property
    def faults(self) -> fp.FaultFlags:
        return self._robot.faults

    @property
    def bus_voltage_v(self) -> float:
        return self._robot.bus_voltage_v

    def take_telemetry(self, until_complete: bool = True) -> _Frames:
        r = self._robot
        with r._data_lock:
            s = r._samples
            i = self._taken
            self._taken = len(s.time_s)
            n = r.n_servos
            if i >= len(s.time_s):
                z = np.zeros((0, n))
                return _Frames(np.zeros(0), z, z, z)
            return _Frames(
                np.array(s.time_s[i:]),
                np.array(s.position_m[i:]),
                np.array(s.command_m[i:]),
                np.array(s.current_a[i:]),
            )


class _FinishLine:
    """The finish, where the servos have no odometry: the operator's Enter on stdin, or a finish-line
    device on a serial port (a light gate that sends any byte when the robot crosses it)."""

    def __init__(self, now_s: Callable[[], float], port: str | None) -> None:
        self._now_s = now_s
        self.at_s: float | None = None
        self._stop = threading.Event()
        self._ser: Any = None
        if port:
            import serial

            try:
                self._ser = serial.serial_for_url(port, timeout=0.1)
            except (serial.SerialException, ValueError, OSError) as exc:
                raise LinkError(f"finish-line device {port}: {exc}") from exc
            self._ser.reset_input_buffer()
        else:
            print("Press Enter when the robot crosses the finish line.", file=sys.stderr, flush=True)
        self._thread = threading.Thread(target=self._wait, name="finish-line", daemon=True)
        self._thread.start()

    def _wait(self) -> None:
        while not self._stop.is_set():
            if self._ser is not None:
                try:
                    got = self._ser.read(1)
                except Exception:  # the device went away: the operator must stop the trial
                    return
                if got:
                    self.at_s = self._now_s()
                    return
                continue
            try:
                ready, _, _ = select.select([sys.stdin], [], [], 0.1)
            except (OSError, ValueError):
                return
            if ready:
                if sys.stdin.readline() == "":
                    return
                self.at_s = self._now_s()
                return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        if self._ser is not None:
            self._ser.close()


DEFAULT_RATE_HZ = 100.0
OSC_STEP_S = 0.001  # the oscillator's integration step, as in the sim
LOOKAHEAD_PERIODS = 2.5  # goals lead the run's clock by this many stream periods …
# … and at least this long: a longer lead rides out longer host stalls but cuts the corners (40 ms
# made a 400 mm trial 1.2 % slower in the sim)
LOOKAHEAD_MIN_S = 0.03


class ServoRobot(Robot):
    """Two off-the-shelf servos driven from the host: `ServoBus` for the wire, the reference
    oscillator here, one bus thread streaming at `rate_hz` (on the host's clock; device time is
    host time × `speed`, which only an emulator in scaled time sets)."""

    def __init__(
        self,
        bus: ServoBus,
        uri: str,
        mapping: SliderMapping,
        limits: tuple[ServoLimits, ...] | None = None,
        *,
        operator: Callable[[str], None] | None = None,
        plant: PlantLink | None = None,
        speed: float = 1.0,
        rate_hz: float = DEFAULT_RATE_HZ,
        finish_port: str | None = None,
    ) -> None:
        if not (rate_hz >= 1 and math.isfinite(rate_hz)):
            raise DeviceUriError(f"{uri}: rate={rate_hz:g} Hz: expected at least 1 Hz")
        self.bus = bus
        self.mapping = mapping
        self.n_servos = bus.n_servos
        self.speed = speed
        self.rate_hz = rate_hz
        self.plant = plant
        self._operator = operator
        self._finish_port = finish_port
        self._finish: _FinishLine | None = None
        self._bus_lock = threading.Lock()
        self._data_lock = threading.Lock()
        self._osc_lock = threading.Lock()
        self.osc = Oscillator(self.n_servos)
        self._pending: tuple[ServoWave, ...] | None = None
        self._running = False
        self.run_t0_s: float | None = None  # device time of the run's first goal
        self._cursor = 0.0
        self._samples = _Samples()
        self._given = 0  # samples handed out by advance()
        self.samples_taken = 0
        self.failed_cycles = 0
        self.stale_cycles = 0  # cycles whose feedback held no new reading (the last ones, repeated)
        self.missed = 0
        self.cycle_s: list[float] = []
        self._late: list[float] = []
        self._sent_at: list[float] = []
        self.state = fp.DeviceState.IDLE
        self.faults = fp.FaultFlags(0)
        self.bus_voltage_v = math.nan
        self.failure: HalError | None = None
        self.load_pct = np.full(self.n_servos, math.nan)
        self._stop = threading.Event()
        self._t_open = time.perf_counter()
        self.realtime = False  # the bus thread got a real-time priority
        self._disabled = False

        facts = bus.open()
        self.facts = facts
        if facts.watchdog is None:
            warnings.warn(f"{uri}: {NO_WATCHDOG_WARNING}", RuntimeWarning, stacklevel=2)
        self.device_limits = tuple(self._device_limit(i, facts) for i in range(self.n_servos))
        requested = limits or tuple(ServoLimits() for _ in range(self.n_servos))
        self.limits = tuple(
            ServoLimits(
                min(r.travel_mm, d.travel_mm), min(r.current_a, d.current_a), min(r.speed_mm_s, d.speed_mm_s)
            )
            for r, d in zip(requested, self.device_limits, strict=False)
        )
        caps = fp.Capability.DIRECT_SETPOINT
        if facts.senses_current:
            caps |= fp.Capability.CURRENT_SENSE
        if plant is not None:
            caps |= fp.Capability.VIRTUAL | fp.Capability.PLANT_RESET | fp.Capability.ODOMETRY
        self.info = RobotInfo(
            uri, plant is not None, plant is not None, self.n_servos, facts.firmware, 0, 0, int(caps)
        )
        self._travel_m = np.array([lim.travel_mm * 1e-3 for lim in self.limits])
        # Their own velocity limit a margin above ours, so the controller never clips the wave.
        bus.configure_limits(
            np.array(
                [1.5 * lim.speed_mm_s / mm for lim, mm in zip(self.limits, mapping.mm_per_rev, strict=True)]
            ),
            np.array([lim.current_a for lim in self.limits]),
        )
        bus.period_s = self.speed / self.rate_hz
        self.lookahead_s = (
            bus.lookahead_s
            if bus.lookahead_s is not None
            else max(LOOKAHEAD_PERIODS * bus.period_s, LOOKAHEAD_MIN_S)
        )
        # the reference from the last step at or before now to one lookahead ahead, 1 ms apart
        self._hist_t = np.zeros(0)
        self._hist_x = np.zeros((0, self.n_servos))
        first = self._first_feedback()
        self._last_pos_m = self.mapping.to_m(first.position_rev)
        self._last_cmd_m = self._last_pos_m.copy()
        self.enabled = False  # torque on (and the watchdog armed) only from the first place()
        self.session = ServoSession(self)
        self._thread = threading.Thread(target=self._loop, name=f"servo-bus {bus.name}", daemon=True)
        self._thread.start()

    def _first_feedback(self) -> Feedback:
        """Where the sliders are before anything moves (a lost answer is asked for again)."""
        for attempt in range(3):
            try:
                return self.bus.cycle(None)
            except LinkError:
                if attempt == 2:
                    raise
        raise AssertionError("unreachable")

    # ------------------------------------------------------------------ limits
    def _device_limit(self, i: int, facts: BusFacts) -> ServoLimits:
        """The servo's own limits through the mapping: travel within its position range either side
        of the zero, speed from its velocity limit."""
        lo, hi = facts.position_range_rev[i]
        zero, mm = self.mapping.zero_rev[i], self.mapping.mm_per_rev[i]
        travel = max(0.0, min(zero - lo, hi - zero)) * mm
        speed = facts.velocity_limit_rev_s[i] * mm
        # A limit the servo does not report is infinite: it never binds, and `info` says "not reported".
        return ServoLimits(
            travel_mm=travel if math.isfinite(travel) else math.inf,
            current_a=facts.current_limit_a[i] if math.isfinite(facts.current_limit_a[i]) else math.inf,
            speed_mm_s=speed if math.isfinite(speed) else math.inf,
        )

    # ------------------------------------------------------------------ the bus thread
    def device_now_s(self) -> float:
        return (time.perf_counter() - self._t_open) * self.speed

    def _loop(self) -> None:
        self.realtime = realtime_priority()
        try:
            self._stream()
        except Exception as exc:  # a bug or a library's surprise: the run must end, not hang
            self.failure = HalError(f"the bus thread failed: {type(exc).__name__}: {exc}")
            self.state = fp.DeviceState.FAULT
            raise
        finally:
            if self._stop.is_set():
                # Torque off / IDLE from this thread, at its priority, the moment the stream ends:
                # a caller at normal priority may be late by more than the servos' watchdog.
                with self._bus_lock:
                    self.bus.disable()
                self._disabled = True

    def _stream(self) -> None:
        period = 1.0 / self.rate_hz
        start = time.perf_counter()
        last = start
        k = 0
        while not self._stop.is_set():
            k += 1
            due = start + k * period
            wait = due - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            now = time.perf_counter()
            if now - due > period:  # a cycle overran: skip the slots it missed, keep real time
                skipped = int((now - due) / period)
                self.missed += skipped
                k += skipped
                due = start + k * period
            self._late.append(now - due)
            self._sent_at.append(now)
            dt_dev = (now - last) * self.speed
            last = now
            planned = self._next_goal(dt_dev, now)
            goal, expected, speed_from = (None, None, None) if planned is None else planned
            try:
                with self._bus_lock:
                    t0 = time.perf_counter()
                    if goal is None or speed_from is None:
                        fb = self.bus.cycle(None)
                    else:
                        fb = self.bus.cycle(
                            self.mapping.to_rev(goal), self.mapping.to_rev(speed_from), self.lookahead_s
                        )
                    self.cycle_s.append(time.perf_counter() - t0)
            except LinkError as exc:
                self.failed_cycles += 1
                self.failure = exc
                self.state = fp.DeviceState.FAULT
                self.faults |= fp.FaultFlags.COMM
                return  # the servos' own watchdog stops them now; close() tries torque off too
            self._record(now, expected, fb)

    def _advance_osc(self, t_dev: float, dt_s: float) -> FloatArray:
        """The oscillator `dt_s` further, in steps of at most 1 ms as the sim takes them, from device
        time `t_dev` (where it stands now): every step joins the history; the last one is returned."""
        k = max(1, math.ceil(dt_s / OSC_STEP_S - 1e-9))
        x = np.clip(self.osc.run(k, dt_s / k), -self._travel_m, self._travel_m)
        self._hist_t = np.concatenate([self._hist_t, t_dev + dt_s * np.arange(1, k + 1) / k])
        self._hist_x = np.concatenate([self._hist_x, x])
        return np.asarray(x[-1], dtype=float)

    def _next_goal(self, dt_dev: float, now: float) -> tuple[FloatArray, FloatArray, FloatArray] | None:
        """(goal, where the slider should be now, where the goal's speed is measured from), or None
        while nothing runs. The oscillator runs `lookahead_s` ahead of the run's clock: each goal is
        the position one lookahead from now, so the servos keep moving through a late period.

        The speed each servo is given is the reference's over the next period, not over the whole
        lookahead: a speed averaged over 2.5 periods is a moving average of the gait's velocity that
        cuts its amplitude by 1 − sinc(ωL/2) (3 % at 2.18 Hz and 40 Hz, and the crawl 3–4 % slower at
        DYNAMIXEL's factory 57,600 baud); over one period it cuts 0.5 %. The bus interface takes a
        goal, a point and a time (`ServoBus.cycle`: speed = |goal − point| / reach_s), so the third
        value is the point one lookahead behind the goal at that speed."""
        t_dev = (now - self._t_open) * self.speed
        look = self.lookahead_s
        with self._osc_lock:
            if self._pending is not None:
                if self.plant is not None:
                    self.plant.mark()
                self.osc = Oscillator(self.n_servos)
                self.osc.start(self._pending, self._last_pos_m)
                self._pending = None
                self._running = True
                self.run_t0_s = t_dev
                self.state = fp.DeviceState.DIRECT
                here = np.clip(self._last_pos_m, -self._travel_m, self._travel_m)
                self._hist_t, self._hist_x = np.array([t_dev]), here[None, :]
                ahead = self._advance_osc(t_dev, look)
            elif not self._running:
                return None
            else:
                ahead = self._advance_osc(float(self._hist_t[-1]), dt_dev)
        keep = max(0, int(np.searchsorted(self._hist_t, t_dev, side="right")) - 1)
        self._hist_t, self._hist_x = self._hist_t[keep:], self._hist_x[keep:]
        here = self._reference_at(t_dev)
        period = min(self.bus.period_s, look)
        step = self._reference_at(t_dev + period) - here
        return ahead, here, ahead - step * (look / period)

    def _reference_at(self, t_dev: float) -> FloatArray:
        """The reference at device time `t_dev`, from the oscillator's own steps (1 ms apart). An
        interpolation between the goals sent instead (a period apart, a query half-way between two)
        would cut the gait's amplitude by cos(ωT/2): 6 % at 2.18 Hz and 20 goals a second."""
        t, x = self._hist_t, self._hist_x
        return np.array([np.interp(t_dev, t, x[:, i]) for i in range(x.shape[1])])

    def _record(self, now: float, goal: FloatArray | None, fb: Feedback) -> None:
        if not fb.fresh:
            self.stale_cycles += 1
        pos = self.mapping.to_m(fb.position_rev)
        if goal is not None:
            self._last_cmd_m = goal
        self._last_pos_m = pos
        if fb.faults:
            self.faults |= fb.faults
            if fb.faults & (fp.FaultFlags.WATCHDOG | fp.FaultFlags.OVERCURRENT | fp.FaultFlags.INTERNAL):
                self.state = fp.DeviceState.FAULT
        self.bus_voltage_v = fb.bus_voltage_v
        self.load_pct = fb.load_pct
        with self._data_lock:
            s = self._samples
            s.time_s.append((now - self._t_open) * self.speed)
            s.position_m.append(pos)
            s.command_m.append(self._last_cmd_m.copy())
            s.current_a.append(np.asarray(fb.current_a, dtype=float))
            self.samples_taken += 1

    def check(self) -> None:
        if self.failure is not None:
            raise LinkLost(f"{self.info.uri}: {self.failure}") from self.failure
        if self.state == fp.DeviceState.FAULT and self.faults & fp.FaultFlags.WATCHDOG:
            from hal.errors import DeviceFault

            raise DeviceFault(f"{self.info.uri}: the servos' watchdog stopped them")

    # ------------------------------------------------------------------ Robot
    def _enable(self) -> None:
        """Torque on / closed loop, holding where the sliders are, the servos' watchdog armed."""
        if self.enabled:
            return
        with self._bus_lock:
            rev = self.mapping.to_rev(self._last_pos_m)
            self.bus.enable(rev)
        self.enabled = True

    def place(self, spine: Spine, seed: int | None) -> None:
        self.check()
        self._enable()
        if self.plant is not None:
            self.plant.reset((seed or 0) % (1 << 32), spine.stiffness_n_per_mm)
            time.sleep(3.0 / self.rate_hz)  # the next feedback is of the robot placed anew
        elif self._operator is not None:
            self._operator(f"Fit the {spine.describe()}, put the robot at the start line, then press Enter")
        else:
            raise HalError("this robot must be placed by an operator, and no operator prompt was given")

    def start(self, cmd: WaveformCommand) -> None:
        self.check()
        self._enable()
        with self._data_lock:
            self._given = len(self._samples.time_s)
        self.run_t0_s = None
        self._cursor = 0.0
        with self._osc_lock:
            self._pending = cmd.waves
        deadline = time.monotonic() + 2.0
        while self.run_t0_s is None and time.monotonic() < deadline and self.failure is None:
            time.sleep(0.001)
        self.check()
        if self.plant is None:
            self._finish = _FinishLine(
                lambda: self.device_now_s() - (self.run_t0_s or 0.0), self._finish_port
            )

    def retarget(self, cmd: WaveformCommand) -> None:
        with self._osc_lock:
            self.osc.retarget(cmd.waves)

    def _newest_s(self) -> float:
        with self._data_lock:
            return self._samples.time_s[-1] if self._samples.time_s else -math.inf

    def advance(self, duration_s: float) -> TelemetryBlock:
        if self.run_t0_s is None:
            raise HalError("start the robot first")
        target = self.run_t0_s + self._cursor + duration_s
        wall = duration_s / self.speed + 2.0
        deadline = time.monotonic() + wall
        while self._newest_s() < target and time.monotonic() < deadline:
            self.check()
            time.sleep(min(0.01, max(0.001, (target - self._newest_s()) / self.speed)))
        self.check()
        if self._newest_s() < target:
            raise TelemetryTimeout(f"no feedback from the servos for {wall:.1f} s")
        if self.plant is not None:  # the distance must cover the stretch too
            while time.monotonic() < deadline:
                t, _ = self.plant.distance_samples()
                if len(t) and t[-1] >= self._cursor + duration_s:
                    break
                time.sleep(0.002)
        self._cursor += duration_s
        return self._block(until_s=target)

    def _block(self, until_s: float = math.inf) -> TelemetryBlock:
        assert self.run_t0_s is not None
        with self._data_lock:
            s = self._samples
            j = self._given
            while j < len(s.time_s) and s.time_s[j] <= until_s + 1e-12:
                j += 1
            rows = slice(self._given, j)
            self._given = j
            t = np.array(s.time_s[rows]) - self.run_t0_s
            pos = np.array(s.position_m[rows]).reshape(-1, self.n_servos)
            cmd = np.array(s.command_m[rows]).reshape(-1, self.n_servos)
            cur = np.array(s.current_a[rows]).reshape(-1, self.n_servos)
        keep = t >= -1e-9  # what was read before the run's first goal is not this run's
        t, pos, cmd, cur = t[keep], pos[keep], cmd[keep], cur[keep]
        n = len(t)
        if self.plant is not None and n:
            pt, pd = self.plant.distance_samples()
            dist = np.interp(t, pt, pd, left=0.0) if len(pt) else np.full(n, math.nan)
        else:
            dist = np.full(n, math.nan)
        return TelemetryBlock(
            time_s=t,
            position_m=pos,
            command_m=cmd,
            current_a=cur,
            distance_m=dist,
            foot_slip_m=np.full((n, self.n_servos), math.nan),
            spring_deflection_m=np.full(n, math.nan),
            body_x_m=np.full((n, 2), math.nan),
        )

    @property
    def needs_operator_finish(self) -> bool:
        return self.plant is None and not self._finish_port  # (an emulator's plant gives the distance)

    def finish_time_s(self) -> float | None:
        return None if self._finish is None else self._finish.at_s

    def _end_finish(self) -> None:
        if self._finish is not None:
            self._finish.close()
            self._finish = None

    def stop(self, timeout_s: float = 5.0) -> TelemetryBlock:
        self._end_finish()
        with self._osc_lock:
            self._pending = None
            if self._running:
                self.osc.stop()
        deadline = time.monotonic() + timeout_s
        while self._running and time.monotonic() < deadline:
            self.check()
            with self._osc_lock:
                if self.osc.settled:
                    self._running = False
                    break
            time.sleep(0.01)
        if self._running:
            raise HalError(f"the sliders did not come to rest within {timeout_s:g} s")
        if self.state == fp.DeviceState.DIRECT:
            self.state = fp.DeviceState.IDLE
        self.check()
        return self._block() if self.run_t0_s is not None else TelemetryBlock.empty(self.n_servos)

    def estop(self) -> None:
        self._end_finish()
        with self._osc_lock:
            self._pending = None
            self._running = False
        with self._bus_lock:
            self.bus.estop()
        self.state = fp.DeviceState.ESTOP
        self.faults |= fp.FaultFlags.ESTOP

    def recover(self, reason: str) -> bool:
        """After a faulted trial: a lost bus ends the campaign; a watchdog trip is cleared (on real
        servos only once the operator has looked) and the servos are enabled again."""
        if self.failure is not None:
            return False
        if not self.info.virtual:
            if self._operator is None:
                return False
            self._operator(f"The trial faulted ({reason}). Check the robot, then press Enter to go on")
        with self._bus_lock:
            if not self.bus.clear_faults():
                return False
            fb = self.bus.cycle(None)
            self.bus.enable(fb.position_rev)
            self.enabled = True
        self.faults = fp.FaultFlags(0)
        self.state = fp.DeviceState.IDLE
        return True

    def stream_stats(self) -> StreamStats:
        late = np.array(self._late) * 1e6
        iv = np.diff(np.array(self._sent_at)) * 1e6
        cyc = np.array(self.cycle_s) * 1e6
        nan = float("nan")
        jitter = (
            JitterStats(
                self.rate_hz,
                len(late),
                float(np.median(late)),
                float(np.percentile(late, 99)),
                float(late.max()),
                float(iv.std()) if len(iv) > 1 else nan,
            )
            if len(late)
            else JitterStats(self.rate_hz, 0, nan, nan, nan, nan)
        )
        return StreamStats(
            jitter,
            self.missed,
            float(np.median(cyc)) if len(cyc) else nan,
            float(np.percentile(cyc, 99)) if len(cyc) else nan,
            self.failed_cycles,
            self.realtime,
        )

    def close(self) -> None:
        """Stop streaming, torque off / IDLE, release the bus (idempotent; never raises)."""
        if self._stop.is_set():
            return
        self._end_finish()
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(2.0)
        with self._bus_lock:
            if not self._disabled:
                self.bus.disable()
            self.bus.close()
        if self.plant is not None:
            self.plant.close()


def connect(
    bus: ServoBus,
    uri: str,
    mapping: SliderMapping,
    limits: tuple[ServoLimits, ...] | None = None,
    *,
    plant: str | None = None,
    speed: float = 1.0,
    rate_hz: float = DEFAULT_RATE_HZ,
    finish: str | None = None,
    operator: Callable[[str], None] | None = None,
) -> ServoRobot:
    """A family's `open_robot` in one call: a `ServoRobot` over `bus`, which opens the bus itself
    (`bus.open()`: find the servos, check and configure them; nothing moves). `plant` is an
    emulator's plant channel `HOST:PORT` (the URI's `plant=`, virtual only) and `speed` its time
    scale (`speed=`); `finish` a finish-line device's serial port. If anything fails on the way
    (the bus, the channel, a limit), the servos are disabled, the bus and the channel closed, and the
    error raised: nothing is left open or torqued."""
    from hal.servo.plant_channel import PlantChannelClient

    channel = PlantChannelClient(plant) if plant else None
    try:
        return ServoRobot(
            bus,
            uri,
            mapping,
            limits,
            operator=operator,
            plant=channel,
            speed=speed,
            rate_hz=rate_hz,
            finish_port=finish,
        )
    except BaseException:
        bus.disable()  # a bus that never opened ignores it
        bus.close()
        if channel is not None:
            channel.close()
        raise
