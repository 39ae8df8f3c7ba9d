"""What every check shares: the spec's numbers each is judged by and the section it checks, the
suite's options, a check's `Outcome`, and the `Context` (the probe, what the handshake learnt, the
oscillator run in progress) with the helpers that bring the device to the state a check needs.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

import firmware_protocol as fp
from hal.conformance.host import HostDemand, HostMonitor, Problems
from hal.conformance.probe import Answer, Probe, Rx
from hal.conformance.trace import Trace, decode_telemetry

__all__ = ["Check", "Context", "Outcome", "Problems", "Run", "Soak", "SuiteOptions", "Wave", "skip"]

S = fp.DeviceState
F = fp.ServoFlags
ACK_LIMIT_S = 0.010  # the spec's number: an acked command is answered within 10 ms
MAX_CONTROL_PERIOD_S = 0.002  # the spec allows any control period from 0.5 to 2 ms
STATUS_HZ = 50  # the suite asks for Status at 50 Hz, so a state change shows within 20 ms
STATUS_RATE_TOLERANCE = 0.05  # timed on the device clock to a sample: the device's own rounding
PHASE_LIMIT_DEG = 0.5
START_FIT_LIMIT_S = 500e-6
START_LEAD_S = 0.6  # far enough ahead that a host's clock mapping never puts it in the device's past
RATE_TOLERANCE = 0.01
TELEMETRY_FALLBACK_HZ = (500, 250, 200, 100)  # divide every control rate of 0.5–2 ms periods
HOST_RATE_MIN_SOAK_S = 5.0  # shorter soaks (--quick) report the host-clock rate without judging it
HOST_JITTER_S = 0.02  # how far off a busy host may time the soak's first or last moment
SOAK_TAIL_WAIT_S = 0.25  # how long after the soak the host waits for the samples its window owes
ODOMETRY_HZ = 100.0
ODOMETRY_RATE_TOLERANCE = 0.20  # the host times each message itself; a rate off by a little is harmless
ODOMETRY_BACKWARD_MM = 0.5
ODOMETRY_RESET_AFTER_S = 0.003  # the first message surely sent after the Start committed
ODOMETRY_COAST_MM_S = 300.0  # the most a robot still rolling from its last run moves on: 2× its crawl
SAMPLE_CLOCK_EVERY = 128
MAX_GAP_SAMPLES = 4  # a few lost frames are the link's; a longer gap is a device that stalled
TRIP_EARLY_S = 0.02  # how well a loaded host maps its Heartbeat's send time onto the device clock
ALPHA_TOLERANCE = 0.10
RAW_MM = 0.015  # one raw unit of command_mm (0.01 mm) plus rounding
SETPOINT_LIMIT_MM = RAW_MM  # |command − last setpoint|: the command is the setpoint, to the unit

NO_CAPABILITY = fp.Capability(0)
SEC_INFO = "DeviceInfo — 0x21, DeviceLimits — 0x29; For the host"
SEC_ACKS = "Sequence numbers, acknowledgements and timing"
SEC_LIMITS = "Limits; States (Start)"
SEC_START = "States (Start); Start — 0x27"
SEC_STREAMS = "Sequence numbers, acknowledgements and timing (Telemetry, SampleClock)"
SEC_SYNC = "Sequence numbers, acknowledgements and timing (TimeSyncRequest)"
SEC_WATCHDOG = "The watchdog"
SEC_ESTOP = "States (EStop)"
SEC_STOP = "States (Stop); The waveform (discretisation)"
SEC_CLEAR = "States (ClearFault)"
SEC_DIRECT = "States (IDLE: the first Setpoint enters DIRECT; Stop in DIRECT)"
SEC_ODOMETRY = "Streams and timing (Odometry)"
SEC_GARBAGE = "Answers to what a device does not expect"
SEC_RESET = "States (ResetPlant)"
SEC_WAVEFORM = "The waveform (duty factor)"
SEC_LATCHED = "States (FAULT and ESTOP); The watchdog"
SEC_CLIP = "Limits (commands clipped, over-current)"


@dataclass(frozen=True, slots=True)
class SuiteOptions:
    """How the suite runs. `host_allowance_s` is added to the spec's 10 ms for what the host itself
    adds to every round trip (a Python reader thread on a pty or USB-serial link); see
    docs/conformance.md."""

    soak_s: float = 10.0
    telemetry_rate_hz: int = 1000
    watchdog_ms: int = 200
    heartbeat_period_s: float = 0.02
    host_allowance_s: float = 0.005
    ack_wait_s: float = 0.25
    latency_rounds: int = 20


@dataclass(frozen=True, slots=True)
class Outcome:
    """What one check found. A failed timing check carries `host`, what the host would have had to
    lose for the failure to be its doing, and `window`, the span of host time (time.monotonic())
    it was measured over when that is not the check's own run (the soak's, shared by the stream
    checks); the suite marks it inconclusive when the host did lose that much there."""

    passed: bool
    measured: float | int | str | None
    limit: str
    unit: str = ""
    detail: str = ""
    skipped: bool = False
    host: HostDemand | None = None
    window: tuple[float, float] | None = None


def skip(reason: str) -> Outcome:
    return Outcome(True, None, "", detail=reason, skipped=True)


@dataclass(frozen=True, slots=True)
class Wave:
    """The oscillator the suite runs: one amplitude and frequency, a phase per servo."""

    amplitude_mm: float
    frequency_hz: float
    alpha_per_s: float
    coupling_per_s: float
    phases_deg: tuple[float, ...]


@dataclass(slots=True)
class Run:
    """An oscillator run the suite started: the requested device start time and where it began in
    the record."""

    t0_s: float
    mark: int
    start: Answer


@dataclass(slots=True)
class Soak:
    """What arrived over the soak: the window `end_host_s - seconds` .. `end_host_s` of the host's
    monotonic clock (the clock of `Rx.host_s`), and the same moments on the device's clock
    (`device_window`, from a time sync at each end; None where none was answered, or the two
    disagree with the host's by more than half: the window is then counted on the host's clock).
    `rxs` and `trace` hold what arrived from the soak's start until `until_host_s`, when the
    window's last sample had come (or the host stopped waiting for it); `counted` holds from a
    little before the start, so that a window whose start was mapped early finds its samples."""

    rxs: list[Rx]
    trace: Trace
    counted: Trace
    bad_frames: int
    seconds: float
    end_host_s: float
    device_window: tuple[float, float] | None
    until_host_s: float
    restarted: bool = False  # a SampleClock's index went back: telemetry restarted in the soak
    # samples sent twice, and frames a gap left the seq unable to place (`Trace.misplaced`), per
    # servo, over the soak's own frames (and on to the SampleClock after them, which tells the two
    # apart for frames that came after the soak's last one)
    duplicates: list[int] = field(default_factory=list)
    misplaced: list[int] = field(default_factory=list)

    @property
    def window(self) -> tuple[float, float]:
        """The host's span the stream was watched over (its last samples' wait included)."""
        return (self.end_host_s - self.seconds, self.until_host_s)

    @property
    def window_seconds(self) -> float:
        """The window's length on the clock it is counted on."""
        if self.device_window is None:
            return self.seconds
        return self.device_window[1] - self.device_window[0]

    def due(self, rate_hz: float) -> int:
        """Samples per servo the window should hold at `rate_hz`."""
        return round(rate_hz * self.window_seconds)

    def inside(self) -> Trace:
        """The samples in the window: by their device time, or (no mapping) by their arrival."""
        if self.device_window is None:
            return self.trace.arrived_within(self.end_host_s - self.seconds, self.end_host_s)
        return self.counted.between(*self.device_window)

    def arrived(self, n_servos: int) -> list[int]:
        """Samples per servo in the window that arrived (once; a duplicate is not another)."""
        inside = self.inside()
        return [int(np.sum(inside.flags[:, s] >= 0)) for s in range(n_servos)]

    @staticmethod
    def slack(rate_hz: float) -> int:
        """Samples the window may lack through where its edges fall: each end's device time is
        mapped from the host's by a time sync a busy host may stamp up to HOST_JITTER_S off (or,
        counted on the host's clock, its first or last frame seen that late); and one in flight."""
        return math.ceil(2 * HOST_JITTER_S * rate_hz) + 1


@dataclass(slots=True)
class Context:
    """What the checks share."""

    probe: Probe
    opts: SuiteOptions
    host: HostMonitor | None = None  # the host's own scheduling, measured beside the suite
    on_progress: Callable[[str], None] | None = None  # what the suite is doing, for a waiting user
    info: fp.DeviceInfo | None = None
    limits: dict[int, fp.DeviceLimits] = field(default_factory=dict)
    wave: Wave | None = None
    run: Run | None = None
    # the first cycle's fit: phases, amplitudes, RMS residuals
    first_fit: tuple[list[float], list[float], list[float]] | None = None
    first_run: Run | None = None  # the run they were fitted in
    first_window: tuple[float, float] | None = None  # when that run was measured (host time)
    soak: Soak | None = None
    telemetry_ack_mark: int | None = None  # where the setup's ConfigureTelemetry was acked
    # the telemetry rate the checks run at: the highest of at most the suite's that the device's
    # control period allows (a 2 ms device: 500 Hz); without a DeviceTiming, the highest of
    # TELEMETRY_FALLBACK_HZ it accepts
    telemetry_hz: int = 0
    timing: fp.DeviceTiming | None = None  # the device's DeviceTiming, from the handshake
    reset_at_connect: bool = False  # the RESET bit was set at connect: no host has cleared it since boot
    abort: str | None = None  # set when nothing after this can be judged (no device, wrong protocol)

    def __post_init__(self) -> None:
        self.telemetry_hz = self.telemetry_hz or self.opts.telemetry_rate_hz

    @property
    def n(self) -> int:
        return self.info.servo_count if self.info is not None else 2

    @property
    def caps(self) -> fp.Capability:
        return fp.Capability(self.info.capabilities) if self.info is not None else fp.Capability(0)

    def progress(self, text: str) -> None:
        if self.on_progress is not None:
            self.on_progress(text)

    # ------------------------------------------------------------------ state helpers
    def status(self) -> fp.Status | None:
        return self.probe.fresh_status(0.5)

    def recover_idle(self, timeout_s: float = 3.0) -> bool:
        """Bring the device to IDLE: Stop, and ClearFault if something is latched."""
        p = self.probe
        p.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
        st = self.status()
        if st is not None and st.state in (S.FAULT, S.ESTOP):
            p.command(fp.ClearFault, self.opts.ack_wait_s)
        if p.wait_state({S.IDLE}, timeout_s):
            self.run = None
            return True
        return False

    def stage(self, wave: Wave | None = None, duties: tuple[float, ...] = (0.5,)) -> list[Answer]:
        """Stage every servo's waveform and shape (servo s the duty factor `duties[s % len]`)."""
        w = wave or self.wave
        assert w is not None
        p, wait = self.probe, self.opts.ack_wait_s
        out = []
        for s in range(self.n):
            out.append(
                p.command(
                    fp.StageWaveform,
                    wait,
                    servo=s,
                    amplitude_mm=w.amplitude_mm,
                    frequency_hz=w.frequency_hz,
                    phase_deg=w.phases_deg[s % len(w.phases_deg)],
                )
            )
            out.append(
                p.command(
                    fp.StageShape,
                    wait,
                    servo=s,
                    offset_mm=0.0,
                    duty=duties[s % len(duties)],
                    coupling_per_s=w.coupling_per_s,
                    alpha_per_s=w.alpha_per_s,
                )
            )
        return out

    def start_run(
        self, delay_s: float = 0.15, wave: Wave | None = None, duties: tuple[float, ...] = (0.5,)
    ) -> Run | None:
        """Stage the suite's wave (or `wave`, `duties`) and Start it `delay_s` ahead on the device
        clock (on a whole millisecond, where the reference firmware's ticks fall); None if it did not
        start."""
        p = self.probe
        self.stage(wave, duties)
        t0_s, mark, ans = self.start_at(delay_s)
        if isinstance(ans.reply, fp.Nack):
            return None
        if not p.wait_state({S.RUNNING}, delay_s + 2.0, since=mark):  # a loaded host's device is late
            return None
        self.run = Run(t0_s, mark, ans)
        return self.run

    def start_at(self, delay_s: float) -> tuple[float, int, Answer]:
        """A Start of every servo `delay_s` ahead on the device clock, on a whole millisecond (where
        the reference firmware's ticks fall), of whatever is staged: its device time, the record's
        mark before it, and its answer."""
        p = self.probe
        p.sync_now()
        t0_us = round((p.device_now_s() + delay_s) * 1e3) * 1000
        mark = p.mark()
        ans = p.command(
            fp.Start,
            self.opts.ack_wait_s,
            servo_mask=fp.ALL_SERVOS,
            start_time_us=(t0_us % (1 << 32)) or 1000,
        )
        return t0_us * 1e-6, mark, ans

    def ensure_running(self, settled_s: float = 0.3) -> Run | None:
        """The oscillator run in progress, or a new one; waits until it is `settled_s` old."""
        st = self.status()
        if self.run is None or st is None or st.state != S.RUNNING:
            self.recover_idle()
            if self.start_run() is None:
                return None
        assert self.run is not None
        left = self.run.t0_s + settled_s - self.probe.device_now_s()
        if left > 0:
            time.sleep(left)
        return self.run

    def configure_limits(
        self,
        servo: int,
        travel_mm: float | None = None,
        current_a: float | None = None,
        speed_mm_s: float | None = None,
    ) -> Answer:
        """ConfigureLimits for `servo`: the values given, the device's own maxima (DeviceLimits) for
        the others."""
        lim = self.limits[servo]
        return self.probe.command(
            fp.ConfigureLimits,
            self.opts.ack_wait_s,
            servo=servo,
            travel_mm=lim.travel_mm if travel_mm is None else travel_mm,
            current_a=lim.current_a if current_a is None else current_a,
            speed_mm_s=lim.speed_mm_s if speed_mm_s is None else speed_mm_s,
        )

    def device_stamp(self, timeout_s: float = 0.5) -> float:
        """The device time at which the device received a TimeSyncRequest sent now (from its
        answer; NaN if none came). A link delivers in order, so it falls after whatever was sent
        before it and before whatever is sent after: an order on the device's own clock, whatever
        the host's load."""
        p = self.probe
        mark = p.mark()
        p.sync()
        rx = p.wait_for(lambda m: isinstance(m, fp.TimeSyncResponse), timeout_s, mark)
        return rx.device_s if rx is not None else math.nan

    def held_mm(self) -> list[float]:
        """Each servo's latest commanded position (mm; 0 where none was received): where a device
        in IDLE holds."""
        time.sleep(0.05)
        tr = self.trace(max(0, self.probe.mark() - 1500))  # the latest samples, a SampleClock among them
        hold = []
        for s in range(self.n):
            col = tr.command_mm[:, s]
            col = col[np.isfinite(col)]
            hold.append(float(col[-1]) if len(col) else 0.0)
        return hold

    def since_clock(self, since: int, until: int | None = None) -> list[Rx]:
        """What was received after `since` (until `until`), from the SampleClock before it on: the
        samples in it can be indexed and timed (a device whose SampleClocks are rare still is)."""
        anchor = self.probe.last_index(fp.SampleClock, since)
        return self.probe.since(since if anchor is None else anchor, until)

    def trace(self, since: int, until: int | None = None) -> Trace:
        """The telemetry received after `since`, decoded from the SampleClock before it (so a window
        without a SampleClock of its own is still indexed and timed, as far as its seq allows)."""
        p = self.probe
        anchor = p.last_index(fp.SampleClock, since)
        rxs = p.since(since if anchor is None else anchor, until)
        tr = decode_telemetry(rxs, self.telemetry_hz, self.n)
        if anchor is None or anchor == since:
            return tr
        first = p.since(since, since + 1)
        return tr.arrived_from(first[0].host_s) if first else tr.between(math.inf, math.inf)

    def sleep_until_device(self, t_s: float) -> None:
        left = t_s - self.probe.device_now_s()
        if left > 0:
            time.sleep(left)


Runner = Callable[[Context], Outcome]


@dataclass(frozen=True, slots=True)
class Check:
    name: str
    section: str
    run: Runner
    needs: fp.Capability = NO_CAPABILITY
    doc: str = ""


def ms(x_s: float | None) -> str:
    return "—" if x_s is None or not math.isfinite(x_s) else f"{x_s * 1e3:.2f} ms"


def wrap_deg(x: float) -> float:
    return (x + 180.0) % 360.0 - 180.0


def nacked(ans: Answer) -> str:
    return ans.describe()
