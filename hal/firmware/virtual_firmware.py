"""The virtual firmware: the device end of the protocol driving a `Plant`, in real or scaled time.

It does what docs/protocol.md asks of a firmware — state machine, acked commands, staged waveforms
committed at a device time, the reference oscillator, direct setpoints, limits, watchdog, telemetry
on a sample clock, status, time sync, odometry — and reports itself as VIRTUAL with PLANT_RESET.

Device time is the plant's clock, paced against wall time by the loop every emulated device shares
(`hal.pacing.PacedDevice`: `speed` times faster than wall time, as fast as it can when `speed` is
inf). Every notable event goes to an optional JSON-lines log, so tests can check from the device side.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import IO, Any

import numpy as np

import firmware_protocol as fp
from firmware_protocol.waveform import Oscillator, ServoWave
from hal.firmware.device_ports import DevicePort
from hal.pacing import PacedDevice, PlantFactory

__all__ = ["DEFAULT_MAXIMA", "FIRMWARE_VERSION", "VirtualFirmware"]

FIRMWARE_VERSION = (0, 1, 0)
N_SERVOS = 2
CAPABILITIES = (
    fp.Capability.OSCILLATOR
    | fp.Capability.DIRECT_SETPOINT
    | fp.Capability.CURRENT_SENSE
    | fp.Capability.ODOMETRY
    | fp.Capability.VIRTUAL
    | fp.Capability.PLANT_RESET
)
# The firmware's own maxima (ConfigureLimits may lower them, not raise them).
MAX_TRAVEL_MM = 15.0
MAX_CURRENT_A = 10.0
MAX_SPEED_MM_S = 1000.0
DEFAULT_MAXIMA = (MAX_TRAVEL_MM, MAX_CURRENT_A, MAX_SPEED_MM_S)
BUS_VOLTAGE_V = 6.0
ODOMETRY_PERIOD_S = 0.01
SAMPLE_CLOCK_PERIOD_S = 1.0
SAMPLE_CLOCK_EVERY = 128  # samples: the 8-bit seq is re-anchored well before it can alias
S = fp.DeviceState
ARMED = (S.RUNNING, S.STOPPING, S.DIRECT)  # the states in which the watchdog runs


@dataclass(slots=True)
class _Staged:
    wave: fp.StageWaveform | None = None
    shape: fp.StageShape | None = None


@dataclass(slots=True)
class _Config:
    """What a reset loses."""

    watchdog_s: float = 0.5
    telemetry_hz: int = 0
    telemetry_mask: int = fp.ALL_SERVOS
    status_hz: int = 10
    travel_mm: list[float] = field(default_factory=list)
    current_a: list[float] = field(default_factory=list)
    speed_mm_s: list[float] = field(default_factory=list)


class VirtualFirmware(PacedDevice):
    """Run with `run(stop_event)` (blocks) or `start()`/`stop()` on a thread of its own."""

    thread_name = "virtual-firmware"

    def __init__(
        self,
        port: DevicePort,
        make_plant: PlantFactory,
        *,
        speed: float = 1.0,
        events: IO[str] | None = None,
        on_die: Callable[[], None] | None = None,
        schema_hash: int = fp.SCHEMA_HASH,
        protocol_version: int = fp.PROTOCOL_VERSION,
        odometry: bool = True,
        finish_line_mm: float | None = None,
        maxima: tuple[float, float, float] = DEFAULT_MAXIMA,
    ) -> None:
        super().__init__(make_plant, speed=speed, events=events)
        self.port = port
        # What it claims to be built against and to speak (tests of a mismatch).
        self.schema_hash = schema_hash
        self.protocol_version = protocol_version
        # A robot that measures its distance sends Odometry; one with a finish-line sensor says when
        # it crosses the line (this far from where the run started); one with neither needs an operator.
        self.odometry = odometry
        self.finish_line_mm = finish_line_mm
        self.capabilities = CAPABILITIES & ~(fp.Capability(0) if odometry else fp.Capability.ODOMETRY)
        if finish_line_mm is not None:
            self.capabilities |= fp.Capability.FINISH_LINE
        self._finished = False
        # The firmware's own maxima per servo (travel mm, current A, speed mm/s): the limits at boot,
        # reported in DeviceLimits, rounded toward zero to their fields' resolution (so that what is
        # reported is what is allowed, and a ConfigureLimits of it is accepted); ConfigureLimits may
        # lower them, not raise them.
        self.maxima = [_reported_maxima(maxima)] * N_SERVOS
        self.dt_us = round(self.dt * 1e6)  # the watchdog counts whole µs: no float edge at its timeout
        self._on_die = on_die
        self.first_start_s: float | None = None
        self._fault_done: set[str] = set()
        self._bad_seen = 0  # bad frames already reported by the COMM bit
        self._odometry_rng = random.Random(port.faults.seed + 1)  # apart from the link faults' draws
        self._boot()

    # ------------------------------------------------------------------ state
    def _boot(self) -> None:
        self.state = S.IDLE
        self.faults = fp.FaultFlags.RESET
        self.cfg = _Config(
            travel_mm=[m[0] for m in self.maxima],
            current_a=[m[1] for m in self.maxima],
            speed_mm_s=[m[2] for m in self.maxima],
        )
        self.osc = Oscillator(N_SERVOS)
        self.staged = [_Staged() for _ in range(N_SERVOS)]
        self.pending_start: tuple[float, int] | None = None  # device time, servo mask
        self.hold = self.plant.state().position_m.copy()  # where the servos are held when not moving
        self.direct = self.hold.copy()
        self.command = self.hold.copy()  # the last tick's command, after the limits (m)
        self.current_a = np.zeros(N_SERVOS)  # the last tick's motor currents
        self._restart_watchdog()  # power-on
        self.status_seq = 0
        self.heartbeat_seq = 0
        self.sample_k = 0
        self.next_sample_tick: int | None = None
        self.next_sample_clock_tick: float = math.inf  # the tick of the next SampleClock
        self.next_status_tick = self.tick + 1.0  # the first after the first tick, then on a grid of ticks
        self.next_odometry_s = self.now_s
        self.distance_origin_m = self.plant.state().distance_m
        self.last_command: tuple[fp.Message, fp.Message] | None = None  # and its answer, for retries
        self._pending_out: list[fp.Message] = []
        self._send(fp.Fault(code=fp.FaultCode.RESET, servo=0xFF, value=0))

    def _now_us(self) -> int:
        return round(self.now_s * 1e6) % (1 << 32)

    def _send(self, msg: fp.Message) -> None:
        self._pending_out.append(msg)

    def _flush(self) -> None:
        if self._pending_out:
            self.port.write(self._pending_out)
            self._pending_out = []
        self.port.flush_delayed()

    # ------------------------------------------------------------------ running (hal.pacing)
    def block(self, n: int) -> bool:
        if self._inject_faults():
            return True
        self._advance(n)
        self._flush()
        return False

    def service(self, wait_s: float) -> None:
        """Read and answer what the host sent within `wait_s` (one pass of the main loop's I/O)."""
        for msg in self.port.read(wait_s):
            self._handle(msg)
        for nack in self.port.take_refusals():  # unknown ids, bad commands: as the spec says
            self._send(nack)
            self.last_command = None  # the command answered last is that one: no earlier one is a retry
            self.log("refused", command_id=nack.command_id, error=nack.error.name)
        if self.port.framing_errors > self._bad_seen:  # new framing errors (informational)
            self._bad_seen = self.port.framing_errors
            if not self.faults & fp.FaultFlags.COMM:  # one Fault COMM as the bit is set, not one per frame
                self._send(fp.Fault(code=fp.FaultCode.COMM, servo=0xFF, value=self.port.framing_errors))
            self.faults |= fp.FaultFlags.COMM
        self._flush()

    # ------------------------------------------------------------------ watchdog
    def _restart_watchdog(self) -> None:
        """Restart the watchdog window now (power-on, Heartbeat, accepted ClearFault and
        ConfigureWatchdog, entering RUNNING or DIRECT: docs/protocol.md lists them)."""
        self.watchdog_tick = self.tick

    @property
    def last_heartbeat_s(self) -> float:
        """Device time of the last watchdog restart."""
        return self.watchdog_tick * self.dt

    def _watchdog_quiet_us(self) -> int:
        return (self.tick - self.watchdog_tick) * self.dt_us

    def _watchdog_trip_tick(self) -> int:
        """The first tick at which more than the timeout has passed since the window restarted."""
        timeout_us = round(self.cfg.watchdog_s * 1e6)
        return self.watchdog_tick + timeout_us // self.dt_us + 1

    # ------------------------------------------------------------------ faults (injected)
    def _inject_faults(self) -> bool:
        plan = self.port.faults
        if self.first_start_s is None:
            return False
        t_us = round((self.now_s - self.first_start_s) * 1e6)  # whole µs: no float edge at a fault's time

        def due(name: str, at: float | None) -> bool:
            if at is not None and t_us >= round(at * 1e6) and name not in self._fault_done:
                self._fault_done.add(name)
                return True
            return False

        if plan.stall_at_s is not None:
            stalled = round(plan.stall_at_s * 1e6) <= t_us < round((plan.stall_at_s + plan.stall_for_s) * 1e6)
            if stalled != self.port.stalled:
                self.port.stalled = stalled
                self.log("stall_begin" if stalled else "stall_end")
        if due("die", plan.die_at_s):
            self.log("die")
            self.port.close()
            if self._on_die is not None:
                self._on_die()
            return True
        if due("reset", plan.reset_at_s):
            self.log("reset")
            self._boot()  # the oscillator is gone: the servos hold where they are
            self.log("servos_stopped")
        if due("overcurrent", plan.overcurrent_at_s):
            self._fault(
                fp.FaultCode.OVERCURRENT, fp.FaultFlags.OVERCURRENT, 0, int(self.cfg.current_a[0] * 1500)
            )
        return False

    def _fault(self, code: fp.FaultCode, flag: fp.FaultFlags, servo: int, value: int) -> None:
        """Latch a fault: stop moving at once and hold where the servos are."""
        self.faults |= flag
        self.state = S.FAULT
        self._hold_here()
        self._send(fp.Fault(code=code, servo=servo, value=value))
        self.log("fault", code=code.name, servo=servo, value=value)

    def _latched_code(self) -> int:
        """The FaultCode that latched FAULT or ESTOP (Nack FAULT_LATCHED's detail), 0 if several."""
        stopping = self.faults & ~(fp.FaultFlags.RESET | fp.FaultFlags.COMM)
        codes = [_FLAG_CODES[f] for f in fp.FaultFlags if f & stopping and f in _FLAG_CODES]
        return int(codes[0]) if len(codes) == 1 else 0

    def _hold_here(self) -> None:
        # (the oscillator is left as it is: it drives nothing until a Start from IDLE makes a new one)
        self.pending_start = None
        self.hold = self.plant.state().position_m.copy()
        self.log("servos_stopped")

    # ------------------------------------------------------------------ the control loop
    def _advance(self, n: int) -> None:
        """Run `n` control periods. A block is split at a deferred Start (committed at its tick) and
        at the watchdog's deadline (checked at the very tick it passes, whatever the block size)."""
        end = self.tick + n
        while self.tick < end:
            stop_at = end
            if self.pending_start is not None:
                at_tick = math.ceil(self.pending_start[0] / self.dt - 1e-9)
                if at_tick <= self.tick:
                    self._commit_start()
                    continue
                stop_at = min(stop_at, at_tick)
            if self.state in ARMED:
                stop_at = min(stop_at, max(self._watchdog_trip_tick(), self.tick + 1))
            self._step(stop_at - self.tick)

    def _step(self, n: int) -> None:
        if self.state in (S.RUNNING, S.STOPPING):
            command = self.osc.run(n, self.dt)
        else:  # one position held for the block (a new array: the limits write into it)
            command = np.empty((n, N_SERVOS))
            command[:] = self.direct if self.state == S.DIRECT else self.hold
        command, limited = self._limit(command)
        blk = self.plant.step_block(command)
        start_tick = self.tick
        self.tick += n
        self._telemetry(start_tick, blk, command, limited)
        self._housekeeping(blk)

    def _limit(self, command: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`command` (n ticks × servos, m) clipped to ±travel, then to the speed limit from the last
        tick's command, tick by tick; and where either clipped it (Telemetry's LIMITED)."""
        travel = np.array(self.cfg.travel_mm) * 1e-3
        limited = np.abs(command) > travel
        command = np.minimum(np.maximum(command, -travel), travel)  # np.clip's result, without its cost
        step = np.array(self.cfg.speed_mm_s) * 1e-3 * self.dt
        bound = step * (1 + 1e-9)
        if (
            (np.abs(command[0] - self.command) > bound).any()
            or (  # a step, not a waveform inside its limits
                len(command) > 1 and (np.abs(command[1:] - command[:-1]) > bound).any()
            )
        ):
            prev = self.command
            for k in range(len(command)):
                want = command[k].copy()
                command[k] = prev = np.clip(want, prev - step, prev + step)
                limited[k] |= command[k] != want
        self.command = command[-1].copy()
        return command, limited

    def _telemetry(self, start_tick: int, blk: Any, command: np.ndarray, limited: np.ndarray) -> None:
        if not self.cfg.telemetry_hz or self.next_sample_tick is None:
            return
        every = round(1.0 / (self.cfg.telemetry_hz * self.dt))
        end_tick = start_tick + len(blk.time_s)
        if self.next_sample_tick > end_tick:
            return
        servos = [s for s in range(N_SERVOS) if self.cfg.telemetry_mask & (1 << s)]
        flags = self._state_flags()
        # the block's values as Python floats once (a numpy scalar per field costs more than the sample)
        position_mm = (blk.position_m * 1e3).tolist()
        command_mm = (command * 1e3).tolist()
        current_a = np.asarray(blk.current_a, dtype=float).tolist()
        while self.next_sample_tick <= end_tick:
            row = self.next_sample_tick - start_tick - 1  # state after tick next_sample_tick
            if row >= 0:
                # by the sample's own tick (not the block's end): exactly every 128 samples, or 1 s
                if self.sample_k == 0 or self.next_sample_tick >= self.next_sample_clock_tick:
                    self._send(
                        fp.SampleClock(
                            sample_index=self.sample_k,
                            device_time_us=round(self.next_sample_tick * self.dt * 1e6) % (1 << 32),
                        )
                    )
                    period_s = min(SAMPLE_CLOCK_PERIOD_S, SAMPLE_CLOCK_EVERY / self.cfg.telemetry_hz)
                    self.next_sample_clock_tick = self.next_sample_tick + round(period_s / self.dt)
                for s in servos:
                    self._send(self._sample(s, row, flags, position_mm, command_mm, current_a, limited))
                self.sample_k += 1
            self.next_sample_tick += every

    def _state_flags(self) -> fp.ServoFlags:
        """The flags every servo's sample carries in the present state."""
        flags = fp.ServoFlags(0)
        if self.state != S.ESTOP:
            flags |= fp.ServoFlags.ENABLED
        if self.state in (S.RUNNING, S.STOPPING):
            flags |= fp.ServoFlags.OSCILLATING
        if self.state == S.DIRECT:
            flags |= fp.ServoFlags.DIRECT
        if self.state == S.FAULT:
            flags |= fp.ServoFlags.FAULT
        return flags

    def _sample(
        self,
        s: int,
        row: int,
        flags: fp.ServoFlags,
        position_mm: list[list[float]],
        command_mm: list[list[float]],
        current_a: list[list[float]],
        limited: np.ndarray,
    ) -> fp.Telemetry:
        """Servo `s`'s sample from row `row` of its block (positions and currents as plain floats)."""
        current = current_a[row][s]
        if limited[row, s]:
            flags |= fp.ServoFlags.LIMITED
        if abs(current) > self.cfg.current_a[s]:
            flags |= fp.ServoFlags.OVERCURRENT
        return fp.Telemetry(
            seq=self.sample_k % 256,
            servo=s,
            flags=flags,
            position_mm=_clip_i16(position_mm[row][s], 0.01),
            command_mm=_clip_i16(command_mm[row][s], 0.01),
            current_a=_clip_i16(current, 0.001),
        )

    def _housekeeping(self, blk: Any) -> None:
        now = self.now_s
        # over-current: a real fault, from the plant's own current
        peak = np.max(np.abs(blk.current_a), axis=0)
        self.current_a = np.asarray(blk.current_a[-1], dtype=float).copy()
        for s in range(N_SERVOS):
            if peak[s] > self.cfg.current_a[s] and self.state not in (S.FAULT, S.ESTOP):
                self._fault(fp.FaultCode.OVERCURRENT, fp.FaultFlags.OVERCURRENT, s, int(peak[s] * 1000))
        # watchdog: only while something moves or could
        if self.state in ARMED and self._watchdog_quiet_us() > round(self.cfg.watchdog_s * 1e6):
            quiet_ms = self._watchdog_quiet_us() // 1000
            self.log("watchdog_trip", last_heartbeat=round(self.last_heartbeat_s, 6), quiet_ms=quiet_ms)
            self._fault(fp.FaultCode.WATCHDOG, fp.FaultFlags.WATCHDOG, 0xFF, quiet_ms)
        if self.state == S.STOPPING and self.osc.settled:
            self.state = S.IDLE
            self.hold = self.command.copy()  # the end of a soft stop: the last command
            self.log("servos_stopped")
        if self.tick >= self.next_status_tick - 1e-9:
            # on a fixed grid of ticks, not `now` plus a period in float seconds: that rounded up to
            # the next block at some clock values (22 ms for 20), and Status ran at 46.8 Hz for 50
            period = 1.0 / (self.cfg.status_hz * self.dt)
            self.next_status_tick = max(self.next_status_tick + period, self.tick + period - len(blk.time_s))
            self.status_seq = (self.status_seq + 1) % 256
            self._send(
                fp.Status(
                    state=self.state,
                    faults=self.faults,
                    bus_voltage_v=BUS_VOLTAGE_V,
                    schema_hash=self.schema_hash,
                    heartbeat_seq=self.heartbeat_seq,
                    seq=self.status_seq,
                )
            )
        if self.finish_line_mm is not None and not self._finished and self.state in (S.RUNNING, S.STOPPING):
            travelled_mm = (blk.distance_m - self.distance_origin_m) * 1e3
            crossed = np.flatnonzero(travelled_mm >= self.finish_line_mm)
            if crossed.size:
                self._finished = True
                at_tick = self.tick - len(blk.distance_m) + int(crossed[0]) + 1
                self._send(
                    fp.Odometry(
                        device_time_us=round(at_tick * self.dt * 1e6) % (1 << 32),
                        distance_mm=round(self.finish_line_mm, 1),
                        event=fp.OdometryEvent.FINISH_LINE,
                    )
                )
                self.log("finish_line", at=round(at_tick * self.dt, 6))
        if self.odometry and now >= self.next_odometry_s - 1e-9:
            # on a fixed grid (now + period drifted to ~86 Hz with 2 ms blocks); skip ahead after a gap
            self.next_odometry_s = max(self.next_odometry_s + ODOMETRY_PERIOD_S, now)
            distance_mm = (float(blk.distance_m[-1]) - self.distance_origin_m) * 1e3
            if self.port.faults.odometry_noise_mm > 0.0:  # an odometer that scatters (--faults)
                distance_mm += self._odometry_rng.gauss(0.0, self.port.faults.odometry_noise_mm)
            self._send(
                fp.Odometry(
                    device_time_us=self._now_us(),
                    distance_mm=max(-838860.0, min(838860.0, distance_mm)),
                    event=fp.OdometryEvent.PERIODIC,
                )
            )

    def _commit_start(self) -> None:
        assert self.pending_start is not None
        _, mask = self.pending_start
        self.pending_start = None
        waves: list[ServoWave | None] = []
        for s in range(N_SERVOS):
            st = self.staged[s]
            if not mask & (1 << s) or st.wave is None or st.shape is None:
                waves.append(None)
                continue
            waves.append(
                ServoWave(
                    amplitude_m=st.wave.amplitude_mm * 1e-3,
                    frequency_hz=st.wave.frequency_hz,
                    phase_deg=st.wave.phase_deg,
                    offset_m=st.shape.offset_mm * 1e-3,
                    duty=st.shape.duty,
                    coupling_per_s=st.shape.coupling_per_s,
                    alpha_per_s=st.shape.alpha_per_s,
                )
            )
        if self.state in (S.RUNNING, S.STOPPING):
            self.osc.retarget(waves)
        else:
            self.osc = Oscillator(N_SERVOS)
            self.osc.start(waves, self.plant.state().position_m)
            self.distance_origin_m = self.plant.state().distance_m
            self._finished = False
            self._restart_watchdog()  # a commit from IDLE: entering RUNNING from rest
        self.state = S.RUNNING
        if self.first_start_s is None:
            self.first_start_s = self.now_s
        self.log("start", phases=[w.phase_deg if w else None for w in waves])

    # ------------------------------------------------------------------ messages
    def _handle(self, msg: fp.Message) -> None:
        handler = _HANDLERS.get(type(msg))
        if handler is None:
            return
        if msg.ACKED:
            seq = msg.seq  # type: ignore[attr-defined]
            if self.last_command is not None and self.last_command[0] == msg:
                self._send(self.last_command[1])  # a retry of the last command: answer again, act once
                return
            if self.state in (S.FAULT, S.ESTOP) and type(msg) not in (fp.ClearFault,):
                reply: fp.Message = fp.Nack(
                    command_id=msg.ID, seq=seq, error=fp.NackCode.FAULT_LATCHED, detail=self._latched_code()
                )
            else:
                refusal = handler(self, msg)
                reply = (
                    fp.Ack(command_id=msg.ID, seq=seq)
                    if refusal is None
                    else fp.Nack(command_id=msg.ID, seq=seq, error=refusal[0], detail=refusal[1])
                )
            self.last_command = (msg, reply)
            self._send(reply)
        else:
            handler(self, msg)

    def _on_get_info(self, msg: fp.GetInfo) -> None:
        major, minor, patch = FIRMWARE_VERSION
        self._send(
            fp.DeviceInfo(
                firmware_major=major,
                firmware_minor=minor,
                firmware_patch=patch,
                protocol_version=self.protocol_version,
                schema_hash=self.schema_hash,
                servo_count=N_SERVOS,
                capabilities=self.capabilities,
            )
        )
        self._send(fp.DeviceTiming(control_period_us=self.dt_us))
        for servo, (travel, current, speed) in enumerate(self.maxima):
            self._send(fp.DeviceLimits(servo=servo, travel_mm=travel, current_a=current, speed_mm_s=speed))

    def _on_heartbeat(self, msg: fp.Heartbeat) -> None:
        self._restart_watchdog()
        self.heartbeat_seq = msg.seq

    def _on_time_sync(self, msg: fp.TimeSyncRequest) -> None:
        self._send(fp.TimeSyncResponse(host_time_us=msg.host_time_us, device_time_us=self._now_us()))

    def _on_estop(self, msg: fp.EStop) -> None:
        if self.state != S.ESTOP:
            self._send(fp.Fault(code=fp.FaultCode.ESTOP, servo=0xFF, value=0))
            self.faults |= fp.FaultFlags.ESTOP
            self.state = S.ESTOP
            self._hold_here()
            self.command = self.hold.copy()  # unpowered: the command stays where it was measured
        self.log("estop")

    def _on_stop(self, msg: fp.Stop) -> None:
        if self.state == S.RUNNING:
            self.osc.stop()
            self.state = S.STOPPING
            self.log("stop")
        elif self.state == S.DIRECT:
            self.state = S.IDLE
            self.hold = self.command.copy()  # the last command, after the limits: a clipped move ends here
            self.log("servos_stopped")
        self.pending_start = None  # in every state

    def _on_clear_fault(self, msg: fp.ClearFault) -> Refusal:
        # a cause that persists: a current still above its limit (in FAULT: in ESTOP the motors are
        # unpowered and draw nothing)
        if self.state == S.FAULT and np.any(np.abs(self.current_a) > np.array(self.cfg.current_a)):
            return fp.NackCode.FAULT_LATCHED, int(fp.FaultCode.OVERCURRENT)
        self.faults = fp.FaultFlags(0)
        if self.state in (S.FAULT, S.ESTOP):
            if self.state == S.ESTOP:  # powered again where the sliders are now: no move back
                self.command = self.plant.state().position_m.copy()
            self.state = S.IDLE
            self.hold = self.plant.state().position_m.copy()  # where they are now (measured)
        self._restart_watchdog()
        return None

    def _on_watchdog(self, msg: fp.ConfigureWatchdog) -> Refusal:
        self.cfg.watchdog_s = msg.timeout_ms / 1000
        self._restart_watchdog()
        return None

    def _on_telemetry_cfg(self, msg: fp.ConfigureTelemetry) -> Refusal:
        if msg.rate_hz and not msg.servo_mask & ((1 << N_SERVOS) - 1):
            return fp.NackCode.BAD_SERVO, 0xFF  # a stream of no servo
        if msg.rate_hz and abs(1.0 / (msg.rate_hz * self.dt) - round(1.0 / (msg.rate_hz * self.dt))) > 1e-9:
            return fp.NackCode.BAD_VALUE, 1  # the rate must divide the control rate
        self.cfg.telemetry_hz = msg.rate_hz
        self.cfg.telemetry_mask = msg.servo_mask
        self.cfg.status_hz = msg.status_rate_hz
        self.sample_k = 0
        self.next_sample_tick = self.tick + 1 if msg.rate_hz else None
        return None

    def _on_limits(self, msg: fp.ConfigureLimits) -> Refusal:
        if msg.servo >= N_SERVOS:
            return fp.NackCode.BAD_SERVO, msg.servo
        travel, current, speed = self.maxima[msg.servo]
        if msg.travel_mm > travel or msg.current_a > current or msg.speed_mm_s > speed:
            return fp.NackCode.LIMIT, msg.servo
        self.cfg.travel_mm[msg.servo] = msg.travel_mm
        self.cfg.current_a[msg.servo] = msg.current_a
        self.cfg.speed_mm_s[msg.servo] = msg.speed_mm_s
        return None

    def _on_stage_wave(self, msg: fp.StageWaveform) -> Refusal:
        if msg.servo >= N_SERVOS:
            return fp.NackCode.BAD_SERVO, msg.servo
        self.staged[msg.servo].wave = msg
        return None

    def _on_stage_shape(self, msg: fp.StageShape) -> Refusal:
        if msg.servo >= N_SERVOS:
            return fp.NackCode.BAD_SERVO, msg.servo
        self.staged[msg.servo].shape = msg
        return None

    def _on_start(self, msg: fp.Start) -> Refusal:
        # in the spec's order: the servos, the state, what is staged, the limits, the time
        selected = [s for s in range(N_SERVOS) if msg.servo_mask & (1 << s)]
        if not selected:
            return fp.NackCode.BAD_SERVO, 0xFF
        if self.state == S.DIRECT:
            return fp.NackCode.BAD_STATE, int(self.state)
        for s in selected:
            if self.staged[s].wave is None or self.staged[s].shape is None:
                return fp.NackCode.BAD_VALUE, s
        for s in selected:
            st = self.staged[s]
            assert st.wave is not None and st.shape is not None
            a, d = st.wave.amplitude_mm, st.shape.duty
            peak = 2 * math.pi * st.wave.frequency_hz * a / (2 * min(d, 1 - d))
            if abs(st.shape.offset_mm) + a > self.cfg.travel_mm[s] or peak > self.cfg.speed_mm_s[s]:
                return fp.NackCode.LIMIT, s
        if msg.start_time_us:
            at = _unwrap_near(msg.start_time_us * 1e-6, self.now_s)
            if at < self.now_s - 1.0:
                return fp.NackCode.TIME_PAST, 0
        else:
            at = self.now_s
        self.pending_start = (max(at, self.now_s), msg.servo_mask)
        return None

    def _on_setpoint(self, msg: fp.Setpoint) -> None:
        if self.state not in (S.IDLE, S.DIRECT) or msg.servo >= N_SERVOS:
            return
        if self.state == S.IDLE:
            self.direct = self.hold.copy()
            self.state = S.DIRECT
            self.pending_start = None  # a Start never commits in DIRECT
            self._restart_watchdog()  # entering DIRECT
            if self.first_start_s is None:
                self.first_start_s = self.now_s
        self.direct[msg.servo] = msg.position_mm * 1e-3

    def _on_reset_plant(self, msg: fp.ResetPlant) -> Refusal:
        if self.state != S.IDLE:
            return fp.NackCode.BAD_STATE, int(self.state)
        stiffness = msg.stiffness_n_per_mm or None
        tick = self.tick
        self.plant = self.make_plant(stiffness)
        self.plant.reset(msg.seed)
        self.tick = tick  # the device clock runs on; only the robot is placed anew
        self.hold = self.plant.state().position_m.copy()
        self.command = self.hold.copy()  # the robot was placed, not driven, there
        self.distance_origin_m = self.plant.state().distance_m
        self.log("reset_plant", seed=msg.seed, stiffness_n_per_mm=stiffness)
        return None


Refusal = tuple[fp.NackCode, int] | None
# Each fault bit's FaultCode (the same names), for Nack FAULT_LATCHED's detail.
_FLAG_CODES = {f: fp.FaultCode[str(f.name)] for f in fp.FaultFlags if f.name in fp.FaultCode.__members__}


def _clip_i16(value: float, scale: float) -> float:
    """`value` clamped to an i16 field of `scale` (the encoder rounds it, by the spec's one rule)."""
    limit = 32767 * scale
    return max(-limit, min(limit, value))


def _reported_maxima(maxima: tuple[float, float, float]) -> tuple[float, float, float]:
    """Travel, current and speed maxima rounded toward zero to DeviceLimits' resolution."""
    fields = fp.DeviceLimits.FIELDS[1:]
    return tuple(math.floor(x * f.per_unit + 1e-9) / f.per_unit for x, f in zip(maxima, fields, strict=True))  # type: ignore[return-value]


def _unwrap_near(t_s: float, now_s: float) -> float:
    """A 32-bit µs device time, unwrapped to the wrap-around nearest `now_s`."""
    span = (1 << 32) * 1e-6
    return t_s + span * round((now_s - t_s) / span)


_HANDLERS: dict[type[fp.Message], Callable[[VirtualFirmware, Any], Refusal]] = {
    fp.GetInfo: VirtualFirmware._on_get_info,
    fp.Heartbeat: VirtualFirmware._on_heartbeat,
    fp.TimeSyncRequest: VirtualFirmware._on_time_sync,
    fp.EStop: VirtualFirmware._on_estop,
    fp.Stop: VirtualFirmware._on_stop,
    fp.ClearFault: VirtualFirmware._on_clear_fault,
    fp.ConfigureWatchdog: VirtualFirmware._on_watchdog,
    fp.ConfigureTelemetry: VirtualFirmware._on_telemetry_cfg,
    fp.ConfigureLimits: VirtualFirmware._on_limits,
    fp.StageWaveform: VirtualFirmware._on_stage_wave,
    fp.StageShape: VirtualFirmware._on_stage_shape,
    fp.Start: VirtualFirmware._on_start,
    fp.Setpoint: VirtualFirmware._on_setpoint,
    fp.ResetPlant: VirtualFirmware._on_reset_plant,
}
