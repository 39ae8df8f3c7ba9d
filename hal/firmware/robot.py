"""`DeviceRobot`: the robot interface over our firmware protocol — a device on a serial or CAN link
(the real robot, the reference firmware, or the virtual firmware), in real time on the device clock,
through a `DeviceSession`: staging and the synchronized start, oscillator or direct setpoints,
the finish line (a sensor or the operator's Enter), soft stop, e-stop and recovery."""

from __future__ import annotations

import math
import select
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

import firmware_protocol as fp
from hal.direct import SetpointStreamer
from hal.errors import CommandRefused, HalError, LinkError, TelemetryTimeout
from hal.firmware.session import DeviceSession, TelemetryFrames
from hal.robot import Robot, RobotInfo, ServoLimits, Spine, TelemetryBlock, WaveformCommand

__all__ = ["DeviceRobot"]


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
        s.keep_watchdog_ahead()  # a host too busy to keep its heartbeat's period: a longer watchdog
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
