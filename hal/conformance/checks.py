"""The checks, one small function each, and the table that orders them.

Every check takes the shared `Context` (the probe, what the handshake learnt, the oscillator run in
progress) and returns an `Outcome`: passed or not, the figure it measured, the limit it judged by.
The table order matters: checks leave the device in a known state for the next (IDLE, RUNNING or
latched) and share one oscillator run where that is the point (the soak runs the oscillator that
the Start check started; garbage is sent while it runs). Each check brings the device to the state
it needs itself (`Context.ensure_running`, `Context.recover_idle`), so any one can run alone.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

import firmware_protocol as fp
from hal.conformance.probe import Answer, Probe, Rx
from hal.conformance.trace import Trace, decode_telemetry, fit_decay, fit_phases

__all__ = ["CHECKS", "Check", "Context", "Outcome", "SuiteOptions"]

S = fp.DeviceState
F = fp.ServoFlags
ACK_LIMIT_S = 0.010  # the spec's number: an acked command is answered within 10 ms
MAX_CONTROL_PERIOD_S = 0.002  # the spec allows any control period from 0.5 to 2 ms
STATUS_HZ = 50  # the suite asks for Status at 50 Hz, so a state change shows within 20 ms
PHASE_LIMIT_DEG = 0.5
START_FIT_LIMIT_S = 500e-6
START_LEAD_S = 0.6  # far enough ahead that a host's clock mapping never puts it in the device's past
RATE_TOLERANCE = 0.01
HOST_RATE_MIN_SOAK_S = 5.0  # shorter soaks (--quick) report the host-clock rate without judging it
HOST_JITTER_S = 0.02  # how late the host may see the soak's first or last frame (a busy host)
ODOMETRY_HZ = 100.0
ODOMETRY_RATE_TOLERANCE = 0.20  # the host times each message itself; a rate off by a little is harmless
ODOMETRY_BACKWARD_MM = 0.5
ODOMETRY_RESET_AFTER_S = 0.003  # the first message surely sent after the Start committed
SAMPLE_CLOCK_EVERY = 128
MAX_GAP_SAMPLES = 4  # a few lost frames are the link's; a longer gap is a device that stalled
TRIP_EARLY_S = 0.02  # how well a loaded host maps its Heartbeat's send time onto the device clock
ALPHA_TOLERANCE = 0.10
SETPOINT_LIMIT_MM = 0.015  # one raw unit of command_mm (0.01 mm) plus rounding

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
    """What one check found."""

    passed: bool
    measured: float | int | str | None
    limit: str
    unit: str = ""
    detail: str = ""
    skipped: bool = False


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
    rxs: list[Rx]
    trace: Trace
    bad_frames: int
    seconds: float


@dataclass(slots=True)
class Context:
    """What the checks share."""

    probe: Probe
    opts: SuiteOptions
    info: fp.DeviceInfo | None = None
    limits: dict[int, fp.DeviceLimits] = field(default_factory=dict)
    wave: Wave | None = None
    run: Run | None = None
    first_fit: tuple[list[float], list[float]] | None = None  # phases and amplitudes, first cycle
    first_run: Run | None = None  # the run they were fitted in
    soak: Soak | None = None
    telemetry_ack_mark: int | None = None  # where the setup's ConfigureTelemetry was acked
    abort: str | None = None  # set when nothing after this can be judged (no device, wrong protocol)

    @property
    def n(self) -> int:
        return self.info.servo_count if self.info is not None else 2

    @property
    def caps(self) -> fp.Capability:
        return fp.Capability(self.info.capabilities) if self.info is not None else fp.Capability(0)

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

    def stage(self, wave: Wave | None = None) -> list[Answer]:
        """Stage every servo's waveform and shape."""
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
                    duty=0.5,
                    coupling_per_s=w.coupling_per_s,
                    alpha_per_s=w.alpha_per_s,
                )
            )
        return out

    def start_run(self, delay_s: float = 0.15) -> Run | None:
        """Stage the suite's wave and Start it `delay_s` ahead on the device clock (on a whole
        millisecond, where the reference firmware's ticks fall); None if it did not start."""
        p = self.probe
        self.stage()
        p.sync_now()
        t0_us = round((p.device_now_s() + delay_s) * 1e3) * 1000
        t0_s = t0_us * 1e-6
        mark = p.mark()
        ans = p.command(
            fp.Start,
            self.opts.ack_wait_s,
            servo_mask=fp.ALL_SERVOS,
            start_time_us=(t0_us % (1 << 32)) or 1000,
        )
        if isinstance(ans.reply, fp.Nack):
            return None
        if not p.wait_state({S.RUNNING}, delay_s + 2.0, since=mark):  # a loaded host's device is late
            return None
        self.run = Run(t0_s, mark, ans)
        return self.run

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

    def trace(self, since: int, until: int | None = None) -> Trace:
        """The telemetry received after `since`, decoded from the SampleClock before it (so a window
        without a SampleClock of its own is still indexed and timed, as far as its seq allows)."""
        p = self.probe
        anchor = p.last_index(fp.SampleClock, since)
        rxs = p.since(since if anchor is None else anchor, until)
        tr = decode_telemetry(rxs, self.opts.telemetry_rate_hz, self.n)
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


def _ms(x_s: float | None) -> str:
    return "—" if x_s is None or not math.isfinite(x_s) else f"{x_s * 1e3:.2f} ms"


def _wrap_deg(x: float) -> float:
    return (x + 180.0) % 360.0 - 180.0


def _nacked(ans: Answer) -> str:
    return ans.describe()


# ---------------------------------------------------------------------------------- handshake


def check_handshake(c: Context) -> Outcome:
    """GetInfo → DeviceInfo (version, schema, servo count) and one DeviceLimits per servo; a Status
    out of BOOT carrying the schema; then the session setup every host makes is accepted."""
    p = c.probe
    limit = f"v{fp.PROTOCOL_VERSION}, schema 0x{fp.SCHEMA_HASH:04X}, one DeviceLimits per servo, setup Acked"
    mark = p.mark()
    info_rx = None
    for _ in range(3):
        p.send(fp.GetInfo())
        info_rx = p.wait_for(lambda m: isinstance(m, fp.DeviceInfo), 0.5, mark)
        if info_rx is not None:
            break
    if info_rx is None or not isinstance(info_rx.msg, fp.DeviceInfo):
        c.abort = "no DeviceInfo from the device"
        return Outcome(False, "no DeviceInfo", limit, detail="no answer to 3 GetInfo (0.5 s each)")
    info = info_rx.msg
    c.info = info
    time.sleep(0.1)
    after = p.since(mark)
    i = next(j for j, rx in enumerate(after) if rx is info_rx)
    servos: list[int] = []
    for rx in after[i + 1 :]:
        if isinstance(rx.msg, fp.DeviceInfo):
            break
        if isinstance(rx.msg, fp.DeviceLimits):
            servos.append(rx.msg.servo)
            c.limits[rx.msg.servo] = rx.msg
    problems = []
    if info.protocol_version != fp.PROTOCOL_VERSION:
        problems.append(f"protocol v{info.protocol_version}")
    if info.schema_hash != fp.SCHEMA_HASH:
        problems.append(f"schema 0x{info.schema_hash:04X}")
    if problems:
        c.abort = "the device speaks another protocol"
    if sorted(servos) != list(range(info.servo_count)):
        problems.append(f"DeviceLimits for servos {servos}, expected one each for 0..{info.servo_count - 1}")
        if not all(s in c.limits for s in range(info.servo_count)):
            c.abort = c.abort or "the device's limits are unknown"
    for s, lim in sorted(c.limits.items()):
        if min(lim.travel_mm, lim.current_a, lim.speed_mm_s) <= 0:
            problems.append(f"servo {s} DeviceLimits has a zero maximum")
    status = p.wait_for(lambda m: isinstance(m, fp.Status) and m.state != S.BOOT, 1.5, mark)
    if status is None or not isinstance(status.msg, fp.Status):
        problems.append("no Status out of BOOT within 1.5 s")
    elif status.msg.schema_hash != fp.SCHEMA_HASH:
        problems.append(f"Status carries schema 0x{status.msg.schema_hash:04X}")
    if c.abort is None:
        problems += _setup(c)
    caps = "|".join(f.name or "?" for f in fp.Capability if f & info.capabilities) or "none"
    lims = "; ".join(
        f"servo {s}: {v.travel_mm:g} mm, {v.current_a:g} A, {v.speed_mm_s:g} mm/s"
        for s, v in sorted(c.limits.items())
    )
    measured = f"v{info.protocol_version}, schema 0x{info.schema_hash:04X}, {info.servo_count} servos, {caps}"
    detail = f"firmware {info.firmware_major}.{info.firmware_minor}.{info.firmware_patch}; limits {lims}" + (
        "; " + "; ".join(problems) if problems else ""
    )
    return Outcome(not problems, measured, limit, detail=detail)


def _setup(c: Context) -> list[str]:
    """What every host does after the handshake; the refusals, if any."""
    p, o = c.probe, c.opts
    p.heartbeat(True)
    p.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
    answers = [p.command(fp.ClearFault, o.ack_wait_s)]
    for s in range(c.n):
        lim = c.limits[s]
        answers.append(
            p.command(
                fp.ConfigureLimits,
                o.ack_wait_s,
                servo=s,
                travel_mm=lim.travel_mm,
                current_a=lim.current_a,
                speed_mm_s=lim.speed_mm_s,
            )
        )
    answers.append(p.command(fp.ConfigureWatchdog, o.ack_wait_s, timeout_ms=500))
    mark = p.mark()
    tel = p.command(
        fp.ConfigureTelemetry,
        o.ack_wait_s,
        rate_hz=o.telemetry_rate_hz,
        servo_mask=fp.ALL_SERVOS,
        status_rate_hz=STATUS_HZ,
    )
    answers.append(tel)
    c.telemetry_ack_mark = mark
    p.sync_now(5)
    travel = min(c.limits[s].travel_mm for s in range(c.n))
    speed = min(c.limits[s].speed_mm_s for s in range(c.n))
    amplitude = round(max(0.2, min(5.0, 0.3 * travel)), 2)
    frequency = min(2.0, 0.5 * speed / (2 * math.pi * amplitude))
    phases = tuple((150.0 * s) % 360.0 for s in range(c.n))
    # No coupling: a phase wrong at the start then stays wrong, where coupling would hide it in a cycle.
    c.wave = Wave(amplitude, round(frequency, 3), 20.0, 0.0, phases)
    problems = [f"setup {a.describe()}" for a in answers if not a.acked]
    if not p.wait_state({S.IDLE}, 3.0):
        problems.append("the device did not reach IDLE after Stop and ClearFault")
    return problems


# ---------------------------------------------------------------------------------- acks


def check_retry(c: Context) -> Outcome:
    """ConfigureTelemetry sent twice byte for byte: answered both times, acted on once (acting again
    would restart telemetry at sample 0 with a SampleClock); the same command with a new seq is
    acted on (so the test can see acting)."""
    p, o = c.probe, c.opts
    c.recover_idle()
    fields = dict(rate_hz=o.telemetry_rate_hz, servo_mask=fp.ALL_SERVOS, status_rate_hz=STATUS_HZ)
    cmd = fp.ConfigureTelemetry(seq=p.next_seq(), **fields)
    first = p.resend(cmd, o.ack_wait_s)
    time.sleep(0.2)
    mark = p.mark()
    retry = p.resend(cmd, o.ack_wait_s)
    time.sleep(0.2)
    restarted = [
        rx for rx in p.since(mark) if isinstance(rx.msg, fp.SampleClock) and rx.msg.sample_index == 0
    ]
    answers = p.replies_to(cmd)
    mark2 = p.mark()
    fresh = p.command(fp.ConfigureTelemetry, o.ack_wait_s, **fields)
    time.sleep(0.1)
    fresh_acted = any(
        isinstance(rx.msg, fp.SampleClock) and rx.msg.sample_index == 0 for rx in p.since(mark2)
    )
    c.telemetry_ack_mark = mark2
    problems = []
    if not first.acked:
        problems.append(f"first send: {first.describe()}")
    if not retry.acked:
        problems.append(f"retry: {retry.describe()}")
    if restarted:
        problems.append("the retry was acted on again (telemetry restarted at sample 0)")
    if answers != 2:
        problems.append(f"{answers} answers to two sends")
    if not fresh.acked or not fresh_acted:
        problems.append(f"a new seq was not acted on ({fresh.describe()}, restart seen: {fresh_acted})")
    measured = (
        f"retry {retry.describe()} in {_ms(retry.latency_s)}; acted again: {'yes' if restarted else 'no'}"
    )
    return Outcome(
        not problems,
        measured,
        "answered again, acted on once",
        detail="; ".join(problems) or f"{answers} answers",
    )


def check_acked_latency(c: Context) -> Outcome:
    """Every acked command the suite sent (and a burst of the harmless ones in IDLE) answered, the
    99th percentile within 10 ms plus the host allowance."""
    p, o = c.probe, c.opts
    c.recover_idle()
    missed: dict[int, int] = {}
    w = c.wave
    for r in range(o.latency_rounds):
        s = r % c.n
        lim = c.limits[s]
        cmds: list[tuple[type[fp.Message], dict[str, object]]] = [
            (fp.ClearFault, {}),
            (fp.ConfigureWatchdog, {"timeout_ms": 500}),
            (
                fp.ConfigureLimits,
                {
                    "servo": s,
                    "travel_mm": lim.travel_mm,
                    "current_a": lim.current_a,
                    "speed_mm_s": lim.speed_mm_s,
                },
            ),
        ]
        if w is not None:
            cmds.append(
                (
                    fp.StageWaveform,
                    {
                        "servo": s,
                        "amplitude_mm": w.amplitude_mm,
                        "frequency_hz": w.frequency_hz,
                        "phase_deg": w.phases_deg[s % len(w.phases_deg)],
                    },
                )
            )
            cmds.append(
                (
                    fp.StageShape,
                    {
                        "servo": s,
                        "offset_mm": 0.0,
                        "duty": 0.5,
                        "coupling_per_s": w.coupling_per_s,
                        "alpha_per_s": w.alpha_per_s,
                    },
                )
            )
        for kind, fields in cmds:
            if missed.get(kind.ID, 0) >= 2:
                continue  # it does not answer this one: no need to wait for it again
            ans = p.command(kind, o.ack_wait_s, **fields)
            if ans.reply is None:
                missed[kind.ID] = missed.get(kind.ID, 0) + 1
    answers = list(p.answers)
    lat = np.array([a.latency_s for a in answers if a.latency_s is not None])
    missing: dict[str, int] = {}
    for a in answers:
        if a.reply is None:
            name = f"{type(a.command).__name__} (0x{a.command.ID:02X})"
            missing[name] = missing.get(name, 0) + 1
    acked_ids = {m.ID for m in fp.MESSAGES if m.ACKED}
    if not c.caps & fp.Capability.PLANT_RESET:
        acked_ids.discard(fp.ResetPlant.ID)
    unexercised = sorted(acked_ids - {a.command.ID for a in answers})
    limit_s = ACK_LIMIT_S + o.host_allowance_s
    p50, p99, worst = (
        (float(np.percentile(lat, 50)), float(np.percentile(lat, 99)), float(lat.max()))
        if len(lat)
        else (math.nan,) * 3
    )
    passed = not missing and len(lat) > 0 and p99 <= limit_s
    detail = f"{len(answers)} commands, p50 {_ms(p50)}, p99 {_ms(p99)}, max {_ms(worst)}"
    if missing:
        detail += "; never answered: " + ", ".join(f"{k} ×{v}" for k, v in missing.items())
    if unexercised:
        detail += "; not exercised: " + ", ".join(f"0x{i:02X}" for i in unexercised)
    detail += f"; limit = the spec's 10 ms + {o.host_allowance_s * 1e3:g} ms host allowance"
    return Outcome(
        passed,
        round(p99 * 1e3, 3) if len(lat) else None,
        f"p99 ≤ {limit_s * 1e3:g} ms, none unanswered",
        unit="ms",
        detail=detail,
    )


# ---------------------------------------------------------------------------------- limits


def check_limits(c: Context) -> Outcome:
    """Start beyond a servo's travel or speed, and ConfigureLimits above DeviceLimits, are refused with
    Nack LIMIT naming the servo, and nothing moves."""
    p, o = c.probe, c.opts
    assert c.wave is not None
    c.recover_idle()
    c.stage()
    mark = p.mark()
    results: list[tuple[str, Answer, int]] = []
    notes = []
    # Beyond travel, on the last servo (so the detail must name it, not servo 0).
    s_t = c.n - 1
    lim_t = c.limits[s_t]
    reach = lim_t.travel_mm + 1.0
    if reach <= 200.0:
        amp = min(100.0, reach)
        off = round(reach - amp, 2)
        f_slow = round(max(0.001, min(c.wave.frequency_hz, 0.25 * lim_t.speed_mm_s / (2 * math.pi * amp))), 3)
        p.command(
            fp.StageWaveform, o.ack_wait_s, servo=s_t, amplitude_mm=amp, frequency_hz=f_slow, phase_deg=0.0
        )
        p.command(
            fp.StageShape,
            o.ack_wait_s,
            servo=s_t,
            offset_mm=off,
            duty=0.5,
            coupling_per_s=0.0,
            alpha_per_s=c.wave.alpha_per_s,
        )
        results.append(
            ("travel", p.command(fp.Start, o.ack_wait_s, servo_mask=fp.ALL_SERVOS, start_time_us=0), s_t)
        )
        c.recover_idle(1.0)
        c.stage()
    else:
        notes.append(
            f"travel {lim_t.travel_mm:g} mm cannot be exceeded by one command (|O|+A ≤ 200 mm): not tried"
        )
    # Beyond speed, on servo 0.
    lim_s = c.limits[0]
    amp = round(
        min(max(c.wave.amplitude_mm, 1.5 * lim_s.speed_mm_s / (2 * math.pi * 18.0)), 0.9 * lim_s.travel_mm), 2
    )
    f_fast = 1.5 * lim_s.speed_mm_s / (2 * math.pi * amp)
    if f_fast <= 20.0:
        p.command(
            fp.StageWaveform,
            o.ack_wait_s,
            servo=0,
            amplitude_mm=amp,
            frequency_hz=round(f_fast, 3),
            phase_deg=0.0,
        )
        results.append(
            ("speed", p.command(fp.Start, o.ack_wait_s, servo_mask=fp.ALL_SERVOS, start_time_us=0), 0)
        )
        c.recover_idle(1.0)
        c.stage()
    else:
        notes.append(f"speed {lim_s.speed_mm_s:g} mm/s cannot be exceeded within 20 Hz: not tried")
    # ConfigureLimits above the device's own maxima.
    above = fp.ConfigureLimits.FIELDS[2].hi
    if lim_s.travel_mm + 1.0 <= above:
        results.append(
            (
                "ConfigureLimits",
                p.command(
                    fp.ConfigureLimits,
                    o.ack_wait_s,
                    servo=0,
                    travel_mm=lim_s.travel_mm + 1.0,
                    current_a=lim_s.current_a,
                    speed_mm_s=lim_s.speed_mm_s,
                ),
                0,
            )
        )
    time.sleep(0.15)
    rxs = p.since(mark)
    moved_state = [
        rx.msg.state
        for rx in rxs
        if isinstance(rx.msg, fp.Status) and rx.msg.state in (S.RUNNING, S.STOPPING)
    ]
    tr = c.trace(mark)
    oscillating = int(sum(np.sum(tr.has(s, F.OSCILLATING)) for s in range(c.n)))
    problems = [
        f"{what}: {a.describe()} (expected Nack LIMIT detail {servo})"
        for what, a, servo in results
        if not a.nack(fp.NackCode.LIMIT, servo)
    ]
    if moved_state or oscillating:
        problems.append(
            f"it moved: {len(moved_state)} Status RUNNING/STOPPING, {oscillating} samples OSCILLATING"
        )
    refused = sum(1 for _, a, s in results if a.nack(fp.NackCode.LIMIT, s))
    c.recover_idle()
    return Outcome(
        bool(results) and not problems,
        f"{refused}/{len(results)} refused with Nack LIMIT (servo named); "
        f"moved: {'yes' if moved_state or oscillating else 'no'}",
        "every one refused, nothing moves",
        detail="; ".join(problems + notes) or ", ".join(f"{w}: {a.describe()}" for w, a, _ in results),
    )


# ---------------------------------------------------------------------------------- Start, phase


def check_start_time(c: Context) -> Outcome:
    """Start at a device time 600 ms ahead: both servos show OSCILLATING from the same sample, the
    first one at or after the requested time and within one sample period of it, and the commanded
    waves (fitted over the first cycle) started within 500 µs of it."""
    assert c.wave is not None
    c.recover_idle()
    run = c.start_run(delay_s=START_LEAD_S)
    if run is None:
        return Outcome(False, None, "", detail="the Start was refused or the device never entered RUNNING")
    period_s = 1.0 / c.wave.frequency_hz
    c.sleep_until_device(run.t0_s + period_s + 0.05)
    tr = c.trace(run.mark)
    sample_s = 1.0 / c.opts.telemetry_rate_hz
    problems = []
    switches = [tr.switch(s, F.OSCILLATING, True) for s in range(c.n)]
    err_flags = math.nan
    first_k: list[int] = []
    if any(sw is None for sw in switches):
        problems.append("a servo never showed OSCILLATING")
    else:
        before = max(sw[0] for sw in switches if sw is not None)
        after = min(sw[1] for sw in switches if sw is not None)
        first_k = [int(tr.k[sw[1]]) for sw in switches if sw is not None]
        if before >= after:
            problems.append(f"servos began at different samples {first_k}")
        else:
            err_flags = float(tr.time_s[before + 1]) - run.t0_s
            if not -1e-4 <= err_flags <= sample_s + 1e-4:
                problems.append(f"first OSCILLATING sample {err_flags * 1e6:+.0f} µs from the requested time")
    window = tr.between(run.t0_s, run.t0_s + period_s)
    phases, amps = fit_phases(window, run.t0_s, c.wave.frequency_hz, c.wave.alpha_per_s)
    c.first_fit = (phases, amps)
    c.first_run = run
    lags = [_wrap_deg(c.wave.phases_deg[s] - phases[s]) / (360.0 * c.wave.frequency_hz) for s in range(c.n)]
    worst = max((abs(x) for x in lags), default=math.nan)
    if not worst <= START_FIT_LIMIT_S:
        problems.append(f"the commanded waves started {', '.join(f'{x * 1e6:+.0f}' for x in lags)} µs off")
    return Outcome(
        not problems,
        round(worst * 1e6, 1) if math.isfinite(worst) else None,
        f"|start error| ≤ {START_FIT_LIMIT_S * 1e6:g} µs (from the commanded waves); "
        "first OSCILLATING sample "
        f"of both servos the same, 0…{sample_s * 1e6:g} µs after the requested time",
        unit="µs",
        detail=f"first OSCILLATING sample {err_flags * 1e6:+.0f} µs after the requested time "
        f"(samples {first_k}); " + "; ".join(problems),
    )


def check_phase(c: Context) -> Outcome:
    """The phase difference of the commanded waves over the first cycle equals the staged one."""
    assert c.wave is not None
    if c.first_fit is None or c.run is None:
        c.recover_idle()
        run = c.start_run()
        if run is None:
            return Outcome(False, None, "", detail="the oscillator did not start")
        period_s = 1.0 / c.wave.frequency_hz
        c.sleep_until_device(run.t0_s + period_s + 0.05)
        window = c.trace(run.mark).between(run.t0_s, run.t0_s + period_s)
        c.first_fit = fit_phases(window, run.t0_s, c.wave.frequency_hz, c.wave.alpha_per_s)
    phases, amps = c.first_fit
    errors = [
        _wrap_deg((phases[s] - phases[0]) - (c.wave.phases_deg[s] - c.wave.phases_deg[0]))
        for s in range(1, c.n)
    ]
    worst = max((abs(e) for e in errors), default=math.nan)
    return Outcome(
        worst <= PHASE_LIMIT_DEG,
        round(worst, 3) if math.isfinite(worst) else None,
        f"≤ {PHASE_LIMIT_DEG}° over the first cycle",
        unit="°",
        detail="fitted phases "
        + ", ".join(f"{x:.2f}°" for x in phases)
        + f" (staged {', '.join(f'{x:g}°' for x in c.wave.phases_deg)}), amplitudes "
        + ", ".join(f"{a:.3f} mm" for a in amps),
    )


# ---------------------------------------------------------------------------------- garbage


def _garbage_battery(c: Context) -> list[tuple[str, Callable[[], float], tuple[int, int, int, int] | None]]:
    """(what, send it, the Nack expected as (command_id, seq, error, detail) or None for silence)."""
    from cobs import cobs

    p = c.probe
    serial = hasattr(p.link, "port")
    shape = bytearray(
        fp.StageShape(
            seq=0x45, servo=0, offset_mm=0.0, duty=0.5, coupling_per_s=10.0, alpha_per_s=10.0
        ).encode()
    )
    shape[4] = 0  # duty raw 0: below its range (field 3)
    wave = bytearray(
        fp.StageWaveform(seq=0x46, servo=0, amplitude_mm=1.0, frequency_hz=1.0, phase_deg=0.0).encode()
    )
    wave[1] = 9  # servo 9: above its range (field 1)
    unknown = fp.NackCode.UNKNOWN_COMMAND
    bad = fp.NackCode.BAD_VALUE
    items: list[tuple[str, Callable[[], float], tuple[int, int, int, int] | None]] = []
    if serial:
        body = bytes((fp.ConfigureWatchdog.ID,)) + fp.ConfigureWatchdog(seq=0x47, timeout_ms=10).encode()
        bad_crc = cobs.encode(body + ((fp.crc16(body) ^ 0x0101).to_bytes(2, "little"))) + b"\x00"
        items += [
            (
                "an over-long frame",
                lambda: p.send_raw(0, b"", serial_bytes=bytes(range(1, 60)) + b"\x00"),
                None,
            ),
            ("a bad CRC", lambda: p.send_raw(0, b"", serial_bytes=bad_crc), None),
            ("bad COBS", lambda: p.send_raw(0, b"", serial_bytes=b"\x07\x01\x02\x00"), None),
            ("a device → host id", lambda: p.send_raw(fp.Ack.ID, b"\x33\x00"), (fp.Ack.ID, 0x33, unknown, 0)),
        ]
    else:
        items.append(
            ("a device → host id (ignored on CAN)", lambda: p.send_raw(fp.Ack.ID, b"\x33\x00"), None)
        )
    items += [
        ("unknown id 0x40", lambda: p.send_raw(0x40, b"\x77\x01"), (0x40, 0x77, unknown, 0)),
        ("unknown id 0x7F, empty", lambda: p.send_raw(0x7F, b""), (0x7F, 0, unknown, 0)),
        (
            "StageWaveform of 3 bytes",
            lambda: p.send_raw(fp.StageWaveform.ID, b"\x44\x00\x00"),
            (fp.StageWaveform.ID, 0x44, bad, 0xFF),
        ),
        (
            "StageShape duty out of range",
            lambda: p.send_raw(fp.StageShape.ID, bytes(shape)),
            (fp.StageShape.ID, 0x45, bad, 3),
        ),
        (
            "StageWaveform servo out of range",
            lambda: p.send_raw(fp.StageWaveform.ID, bytes(wave)),
            (fp.StageWaveform.ID, 0x46, bad, 1),
        ),
        ("Heartbeat of 2 bytes (unacked: dropped)", lambda: p.send_raw(fp.Heartbeat.ID, b"\x01\x02"), None),
    ]
    return items


def check_garbage(c: Context) -> Outcome:
    """While the oscillator runs: garbage, bad CRC, bad COBS, unknown and device → host ids, bad
    lengths and out-of-range fields. Each answered exactly as the spec says (or not at all), and the
    oscillator undisturbed: no sample lost, OSCILLATING throughout, the phases of the commanded waves
    in the cycle after equal to those in the cycle before (≤ 0.5°)."""
    p = c.probe
    assert c.wave is not None
    run = c.ensure_running(settled_s=0.3)
    if run is None:
        return Outcome(False, None, "", detail="the oscillator did not start")
    period_s = 1.0 / c.wave.frequency_hz
    c.sleep_until_device(run.t0_s + period_s + 0.05)
    t_before = p.device_now_s()
    mark = p.mark()
    expected: list[tuple[int, int, int, int]] = []
    silent = []
    for what, send, nack in _garbage_battery(c):
        send()
        if nack is None:
            silent.append(what)
        else:
            expected.append(nack)
        time.sleep(0.01)
    t_after = p.device_now_s()
    time.sleep(period_s + 0.15)
    rxs = p.since(mark)
    got = [
        (rx.msg.command_id, rx.msg.seq, int(rx.msg.error), rx.msg.detail)
        if isinstance(rx.msg, fp.Nack)
        else (rx.msg.command_id, rx.msg.seq, -1, -1)
        for rx in rxs
        if isinstance(rx.msg, fp.Ack | fp.Nack)
    ]
    problems = []
    missing = [e for e in expected if e not in got]
    extra = [g for g in got if g not in expected]
    for cid, seq, err, det in missing:
        problems.append(f"no Nack {fp.NackCode(err).name} detail {det} seq {seq} for id 0x{cid:02X}")
    for cid, seq, err, det in extra:
        kind = "Ack" if err < 0 else f"Nack {fp.NackCode(err).name} detail {det}"
        problems.append(f"unexpected {kind} id 0x{cid:02X} seq {seq}")
    full = c.trace(run.mark)
    before = full.between(t_before - period_s, t_before)
    after = full.between(t_after + 0.02, t_after + 0.02 + period_s)
    span = full.between(t_before - period_s, t_after + 0.02 + period_s)
    ph0, _ = fit_phases(before, run.t0_s, c.wave.frequency_hz, c.wave.alpha_per_s)
    ph1, _ = fit_phases(after, run.t0_s, c.wave.frequency_hz, c.wave.alpha_per_s)
    shift = max((abs(_wrap_deg(a - b)) for a, b in zip(ph1, ph0, strict=True)), default=math.nan)
    if not shift <= PHASE_LIMIT_DEG:
        problems.append(f"the phase moved by {shift:.2f}°")
    gaps = span.longest_gap
    if max(gaps, default=0) > MAX_GAP_SAMPLES or len(span.k) == 0:
        problems.append(f"telemetry stopped: gaps of {gaps} samples")
    not_osc = [int(np.sum(span.lacks(s, F.OSCILLATING))) for s in range(c.n)]
    if any(not_osc):
        problems.append(f"samples without OSCILLATING {not_osc}")
    states = {S(rx.msg.state).name for rx in rxs if isinstance(rx.msg, fp.Status)}
    if states - {"RUNNING"}:
        problems.append(f"states seen {sorted(states)}")
    return Outcome(
        not problems,
        f"{len(expected) - len(missing)}/{len(expected)} Nacks as specified, "
        f"{len(extra)} unexpected answers; "
        f"phase moved {shift:.3f}°",
        f"every answer as the spec says, {len(silent)} silent; "
        f"oscillator undisturbed (≤ {PHASE_LIMIT_DEG}°, no loss)",
        detail="; ".join(problems),
    )


# ---------------------------------------------------------------------------------- streams


def _soak(c: Context) -> Soak:
    """The oscillator running, telemetry at the suite's rate, for `soak_s`: shared by the stream checks."""
    if c.soak is not None:
        return c.soak
    p = c.probe
    c.ensure_running()
    mark, bad0, t0 = p.mark(), p.frames_bad, time.monotonic()
    time.sleep(c.opts.soak_s)
    mark1, bad1 = p.mark(), p.frames_bad
    rxs = p.since(mark, mark1)
    c.soak = Soak(
        rxs, decode_telemetry(rxs, c.opts.telemetry_rate_hz, c.n), bad1 - bad0, time.monotonic() - t0
    )
    return c.soak


def check_telemetry_rate(c: Context) -> Outcome:
    """The sample rate over the soak, on the device clock (SampleClock) within ±1 % of the configured
    rate, and on the host clock (the earliest frame arrivals) within ±1 % plus 20 ms of arrival
    jitter over the soak (judged for soaks of 5 s or more: a short one is all jitter)."""
    soak = _soak(c)
    rate = c.opts.telemetry_rate_hz
    clocks = soak.trace.clocks
    dev_rate = host_rate = math.nan
    if len(clocks) >= 2 and clocks[-1][1] > clocks[0][1]:
        dev_rate = (clocks[-1][0] - clocks[0][0]) / (clocks[-1][1] - clocks[0][1])
    host_rate = _host_rate(soak.trace, rate)
    host_tolerance = RATE_TOLERANCE + HOST_JITTER_S / soak.seconds
    host_judged = soak.seconds >= HOST_RATE_MIN_SOAK_S
    passed = abs(dev_rate / rate - 1) <= RATE_TOLERANCE and (
        not host_judged or abs(host_rate / rate - 1) <= host_tolerance
    )
    return Outcome(
        bool(passed),
        round(dev_rate, 2) if math.isfinite(dev_rate) else None,
        f"{rate} Hz ± {RATE_TOLERANCE:.0%} on the device clock, ± {host_tolerance:.1%} on the host's"
        + ("" if host_judged else f" (host's judged from a {HOST_RATE_MIN_SOAK_S:g} s soak)"),
        unit="Hz",
        detail=f"device clock {dev_rate:.2f} Hz, host clock {host_rate:.2f} Hz over {soak.seconds:.1f} s "
        f"(host tolerance: 1 % + {HOST_JITTER_S * 1e3:g} ms of arrival jitter over the soak)",
    )


def _host_rate(tr: Trace, rate_hz: float) -> float:
    """The sample rate on the host clock, from the least-delayed arrivals in the first and the last
    fifth of the soak (frames bunch up after a host stall; the earliest arrivals show the sampling)."""
    ok = np.isfinite(tr.host_s)
    k, h = tr.k[ok], tr.host_s[ok]
    if len(k) < 10:
        return math.nan
    lag = h - k / rate_hz
    n = max(1, len(k) // 5)
    i0, i1 = int(np.argmin(lag[:n])), len(k) - n + int(np.argmin(lag[-n:]))
    if h[i1] <= h[i0]:
        return math.nan
    return float((k[i1] - k[i0]) / (h[i1] - h[i0]))


def check_sample_clock(c: Context) -> Outcome:
    """SampleClock when telemetry starts (index 0 before the first sample), then at least every 128
    samples and once a second."""
    soak = _soak(c)
    p = c.probe
    clocks = soak.trace.clocks
    problems = []
    gaps_k = [b[0] - a[0] for a, b in itertools.pairwise(clocks)]
    gaps_t = [b[1] - a[1] for a, b in itertools.pairwise(clocks)]
    worst_k = max(gaps_k, default=0)
    worst_t = max(gaps_t, default=0.0)
    if len(clocks) < 2:
        problems.append(f"{len(clocks)} SampleClock in {soak.seconds:.1f} s")
    if worst_k > SAMPLE_CLOCK_EVERY:
        problems.append(f"a gap of {worst_k} samples")
    if worst_t > 1.0 + 1.0 / c.opts.telemetry_rate_hz:
        problems.append(f"a gap of {worst_t:.3f} s")
    if c.telemetry_ack_mark is not None:
        # The restart is where SampleClock(0) appears (its Ack may come before or after it); the
        # next frame must be sample 0's, or the SampleClock came after the sample it anchors.
        after = p.since(c.telemetry_ack_mark)
        i0 = next((i for i, rx in enumerate(after) if isinstance(rx.msg, fp.SampleClock)
                   and rx.msg.sample_index == 0), None)  # fmt: skip
        if i0 is None:
            problems.append("no SampleClock(sample_index=0) when telemetry (re)started")
        else:
            nxt = next((rx.msg for rx in after[i0 + 1 :] if isinstance(rx.msg, fp.Telemetry)), None)
            if nxt is not None and nxt.seq != 0:
                problems.append(f"the first sample after SampleClock(0) has seq {nxt.seq}")
    return Outcome(
        not problems,
        worst_k,
        f"≤ {SAMPLE_CLOCK_EVERY} samples and ≤ 1 s apart; index 0 first",
        unit="samples",
        detail=f"{len(clocks)} SampleClock over {soak.seconds:.1f} s, largest gap {worst_t * 1e3:.1f} ms; "
        + "; ".join(problems),
    )


def check_zero_loss(c: Context) -> Outcome:
    """Over the soak every sample of every servo arrived, once, and no frame was bad."""
    soak = _soak(c)
    tr = soak.trace
    lost = tr.lost
    total = sum(lost) + sum(tr.duplicates) + soak.bad_frames
    return Outcome(
        total == 0 and len(tr.k) > 0,
        total,
        "0 lost, 0 duplicated, 0 bad frames",
        unit="frames",
        detail=f"{len(tr.k)} samples × {c.n} servos over {soak.seconds:.1f} s; lost {lost}, duplicated "
        f"{tr.duplicates}, bad frames {soak.bad_frames}",
    )


def check_odometry(c: Context) -> Outcome:
    """Odometry PERIODIC at 100 Hz (±5 %) on an increasing device clock, its distance never going back
    by more than 0.5 mm, and reset at the Start from IDLE."""
    soak = _soak(c)
    od = [
        (rx.device_s, rx.msg.distance_mm)
        for rx in soak.rxs
        if isinstance(rx.msg, fp.Odometry) and rx.msg.event == fp.OdometryEvent.PERIODIC
    ]
    problems = []
    if len(od) < 3:
        return Outcome(False, None, "", detail=f"{len(od)} Odometry PERIODIC in {soak.seconds:.1f} s")
    t = np.array([x[0] for x in od])
    d = np.array([x[1] for x in od])
    if np.any(np.diff(t) <= 0):
        problems.append("device time not increasing")
    rate = (len(t) - 1) / (t[-1] - t[0]) if t[-1] > t[0] else math.nan
    if not abs(rate / ODOMETRY_HZ - 1) <= ODOMETRY_RATE_TOLERANCE:
        problems.append(f"rate {rate:.1f} Hz")
    back = float(np.max(np.maximum.accumulate(d) - d))
    if back > ODOMETRY_BACKWARD_MM:
        problems.append(f"went back by {back:.1f} mm")
    if c.run is not None:
        first = next(
            (
                rx
                for rx in c.probe.since(c.run.mark)
                if isinstance(rx.msg, fp.Odometry) and rx.device_s >= c.run.t0_s + ODOMETRY_RESET_AFTER_S
            ),
            None,
        )
        if first is not None and isinstance(first.msg, fp.Odometry) and abs(first.msg.distance_mm) > 1.0:
            problems.append(f"not reset at Start: {first.msg.distance_mm:.1f} mm just after it")
    return Outcome(
        not problems,
        round(back, 2),
        f"≤ {ODOMETRY_BACKWARD_MM} mm backwards; {ODOMETRY_HZ:g} Hz ± {ODOMETRY_RATE_TOLERANCE:.0%}; "
        "reset at Start",
        unit="mm",
        detail=f"{len(od)} messages at {rate:.1f} Hz, {d[0]:.1f} → {d[-1]:.1f} mm; " + "; ".join(problems),
    )


def check_time_sync(c: Context) -> Outcome:
    """20 TimeSyncRequests answered at once (median round trip within 10 ms plus the host
    allowance), the host time echoed exactly and the device clock increasing; the device clock's
    rate against the host's over the whole run is reported, not judged."""
    p, o = c.probe, c.opts
    n0 = len(p.sync_rtts_s)
    mark = p.mark()
    sent = 20
    for _ in range(sent):
        before = len(p.sync_rtts_s)
        p.sync()
        deadline = time.monotonic() + 0.1
        while len(p.sync_rtts_s) == before and time.monotonic() < deadline:
            time.sleep(0.0005)
        time.sleep(0.005)
    time.sleep(0.05)
    rtts = np.array(p.sync_rtts_s[n0:])
    dev = [rx.device_s for rx in p.since(mark) if isinstance(rx.msg, fp.TimeSyncResponse)]
    problems = []
    answered = len(dev)
    if answered < sent:
        problems.append(f"{answered}/{sent} answered")
    if p.sync_echo_errors:
        problems.append(f"{p.sync_echo_errors} responses echo a host time never sent")
    if any(b < a for a, b in itertools.pairwise(dev)):
        problems.append("device time not increasing")
    limit_s = ACK_LIMIT_S + o.host_allowance_s
    p99 = float(np.percentile(rtts, 99)) if len(rtts) else math.nan
    p50 = float(np.percentile(rtts, 50)) if len(rtts) else math.nan
    if not p50 <= limit_s:  # the median: 20 exchanges' p99 is their worst, a hiccup of the host
        problems.append(f"round trip median {_ms(p50)}")
    drift = p.clock.drift  # reported, not judged: a virtual device's clock wanders with its host's load
    return Outcome(
        not problems,
        round(p50 * 1e3, 3) if math.isfinite(p50) else None,
        f"all answered, echo exact, device time increasing, round trip median ≤ {limit_s * 1e3:g} ms",
        unit="ms",
        detail=f"round trip p50 {_ms(p50)}, p99 {_ms(p99)}; clock rate {drift:.6f} from {p.clock.samples} "
        "exchanges; " + "; ".join(problems),
    )


# ---------------------------------------------------------------------------------- stop, estop, watchdog


def check_stop_decay(c: Context) -> Outcome:
    """Stop (sent with servo_mask 0x01: a v2 device stops every servo whatever the mask) makes every
    commanded amplitude decay at the staged α (±10 %, fitted), then IDLE once below 1 µm."""
    p = c.probe
    assert c.wave is not None
    run = c.ensure_running(settled_s=0.4)
    if run is None:
        return Outcome(False, None, "", detail="the oscillator did not start")
    p.sync_now(5)
    mark = p.mark()
    t_stop = p.device_time(p.send(fp.Stop(servo_mask=0x01)))
    alpha = c.wave.alpha_per_s
    settle_s = math.log(c.wave.amplitude_mm / 1e-3) / alpha
    idle = p.wait_for(lambda m: isinstance(m, fp.Status) and m.state == S.IDLE, settle_s + 0.5, mark)
    time.sleep(0.05)
    window = c.trace(mark).between(t_stop + 0.02, t_stop + min(settle_s, 3.0 / alpha) + 0.02)
    phases = c.first_fit[0] if c.first_fit is not None and c.run is c.first_run else list(c.wave.phases_deg)
    alphas, res = fit_decay(window, t_stop, c.wave.frequency_hz, run.t0_s, phases)
    errors = [abs(a / alpha - 1) for a in alphas]
    worst_i = int(np.argmax(errors)) if errors else 0
    problems = []
    if not max(errors, default=math.inf) <= ALPHA_TOLERANCE:
        problems.append("decay rate off")
    states = {S(rx.msg.state).name for rx in p.since(mark) if isinstance(rx.msg, fp.Status)}
    if "STOPPING" not in states:
        problems.append("no Status STOPPING")
    if idle is None:
        problems.append(f"not IDLE within {settle_s + 0.5:.2f} s")
    c.run = None
    return Outcome(
        not problems,
        round(alphas[worst_i], 3) if alphas and math.isfinite(alphas[worst_i]) else None,
        f"{alpha:g} /s ± {ALPHA_TOLERANCE:.0%}; IDLE within {settle_s + 0.5:.2f} s",
        unit="1/s",
        detail="fitted α "
        + ", ".join(f"{a:.2f}" for a in alphas)
        + " /s (RMS residual "
        + ", ".join(f"{r:.3f}" for r in res)
        + " mm); states "
        + ", ".join(sorted(states))
        + "; "
        + "; ".join(problems),
    )


def check_estop(c: Context) -> Outcome:
    """EStop while running: every servo unpowered (ENABLED clear) in the same sample, within 10 ms
    plus the host allowance of the send, their commands still from then on; one Fault ESTOP (servo
    0xFF, value 0), also for a second EStop; Status ESTOP with the ESTOP bit; acked commands then
    Nacked FAULT_LATCHED. Cleared afterwards."""
    p, o = c.probe, c.opts
    run = c.ensure_running(settled_s=0.3)
    if run is None:
        return Outcome(False, None, "", detail="the oscillator did not start")
    p.sync_now(5)
    mark = p.mark()
    t_e = p.device_time(p.send(fp.EStop()))
    in_estop = p.wait_state({S.ESTOP}, 0.5, since=mark)
    time.sleep(0.1)
    p.send(fp.EStop())  # already e-stopped: no second Fault
    time.sleep(0.15)
    refused = p.command(fp.ConfigureWatchdog, o.ack_wait_s, timeout_ms=500)
    rxs = p.since(mark)
    tr = c.trace(run.mark)
    tr = tr.between(t_e - 0.05, math.inf)
    problems = []
    switches = []
    for s in range(c.n):
        sw = tr.switch(s, F.ENABLED, False)
        if sw is None:
            problems.append(f"servo {s} still powered")
            continue
        switches.append(sw)
        off = sw[1]
        later = tr.command_mm[off:, s]
        later = later[np.isfinite(later)]
        if len(later) and np.ptp(later) > 0.02:
            problems.append(f"servo {s} command moved {np.ptp(later):.2f} mm after it")
        if np.any(tr.has(s, F.OSCILLATING)[off:]):
            problems.append(f"servo {s} still OSCILLATING")
    latency = math.nan
    if len(switches) == c.n:
        before, after = max(sw[0] for sw in switches), min(sw[1] for sw in switches)
        if before >= after:
            problems.append(f"servos unpowered at different samples {[int(tr.k[sw[1]]) for sw in switches]}")
        latency = float(tr.time_s[before + 1]) - t_e
        if not latency <= ACK_LIMIT_S + o.host_allowance_s:
            problems.append(f"unpowered {_ms(latency)} after the send")
    faults = [rx.msg for rx in rxs if isinstance(rx.msg, fp.Fault) and rx.msg.code == fp.FaultCode.ESTOP]
    if len(faults) != 1:
        problems.append(f"{len(faults)} Fault ESTOP for two EStops (one expected)")
    elif (faults[0].servo, faults[0].value) != (0xFF, 0):
        problems.append(f"Fault ESTOP servo {faults[0].servo} value {faults[0].value}")
    last = next((rx.msg for rx in reversed(rxs) if isinstance(rx.msg, fp.Status)), None)
    if not in_estop or last is None or last.state != S.ESTOP or not last.faults & fp.FaultFlags.ESTOP:
        problems.append("no Status ESTOP with the ESTOP bit")
    if not (
        refused.nack(fp.NackCode.FAULT_LATCHED, int(fp.FaultCode.ESTOP))
        or refused.nack(fp.NackCode.FAULT_LATCHED, 0)
    ):
        problems.append(f"in ESTOP {refused.describe()} (expected Nack FAULT_LATCHED)")
    c.recover_idle()
    return Outcome(
        not problems,
        round(latency * 1e3, 2) if math.isfinite(latency) else None,
        f"both unpowered in one sample ≤ {(ACK_LIMIT_S + o.host_allowance_s) * 1e3:g} ms after the send; "
        "one Fault ESTOP; latched",
        unit="ms",
        detail="; ".join(problems),
    )


def check_watchdog(c: Context) -> Outcome:
    """With the watchdog at 200 ms: not armed in IDLE (no trip with the heartbeat paused for three
    timeouts); while running, the heartbeat paused trips it within timeout + two heartbeat periods
    (the servos stop, Fault WATCHDOG with the quiet ms); latched until cleared (still FAULT with the
    heartbeat back, acked commands Nacked FAULT_LATCHED). Leaves the device in FAULT."""
    p, o = c.probe, c.opts
    timeout_s = o.watchdog_ms / 1000
    hb_s = o.heartbeat_period_s
    limit_hi = timeout_s + 2 * hb_s
    problems: list[str] = []
    notes: list[str] = []
    c.recover_idle()
    p.command(fp.ConfigureWatchdog, o.ack_wait_s, timeout_ms=o.watchdog_ms)
    mark = p.mark()
    p.heartbeat(False)
    time.sleep(3 * timeout_s + 0.1)
    idle_rxs = p.since(mark)
    p.heartbeat(True)
    if any(isinstance(rx.msg, fp.Fault) and rx.msg.code == fp.FaultCode.WATCHDOG for rx in idle_rxs) or any(
        isinstance(rx.msg, fp.Status) and rx.msg.state != S.IDLE for rx in idle_rxs
    ):
        problems.append("tripped in IDLE")
    run = c.start_run()
    if run is None:
        return Outcome(False, None, "", detail="; ".join([*problems, "the oscillator did not start"]))
    time.sleep(0.2)
    p.command(fp.ConfigureWatchdog, o.ack_wait_s, timeout_ms=o.watchdog_ms)
    p.sync_now(5)
    mark = p.mark()
    h_last = p.heartbeat(False)
    t_hb = p.device_time(h_last)
    fault_rx = p.wait_for(
        lambda m: isinstance(m, fp.Fault) and m.code == fp.FaultCode.WATCHDOG, 4 * timeout_s + 0.5, mark
    )
    time.sleep(0.05)
    tr = c.trace(run.mark).between(t_hb, math.inf)
    stopped = np.ones(len(tr.k), dtype=bool)
    for s in range(c.n):
        stopped &= (tr.flags[:, s] >= 0) & ((tr.flags[:, s] & int(F.OSCILLATING)) == 0)
    idx = np.flatnonzero(stopped)
    trip_s = math.nan
    if len(idx):
        trip_s = float(tr.time_s[idx[0]]) - t_hb
    elif fault_rx is not None:
        trip_s = fault_rx.host_s - h_last  # no telemetry: the Fault's arrival
    if fault_rx is None:
        problems.append("no Fault WATCHDOG")
    elif isinstance(fault_rx.msg, fp.Fault):
        problems_value = not o.watchdog_ms <= fault_rx.msg.value <= limit_hi * 1e3 + 5
        notes.append(f"Fault WATCHDOG value {fault_rx.msg.value} ms")
        if problems_value:
            problems.append(f"Fault value {fault_rx.msg.value} ms")
    if not timeout_s - TRIP_EARLY_S <= trip_s <= limit_hi:
        problems.append(f"tripped {_ms(trip_s)} after the last Heartbeat")
    p.heartbeat(True)
    time.sleep(2 * timeout_s)
    st = c.status()
    if st is None or st.state != S.FAULT or not st.faults & fp.FaultFlags.WATCHDOG:
        problems.append(f"not latched: Status {S(st.state).name if st else 'none'} with the heartbeat back")
    refused = p.command(fp.ConfigureWatchdog, o.ack_wait_s, timeout_ms=500)
    if not (
        refused.nack(fp.NackCode.FAULT_LATCHED, int(fp.FaultCode.WATCHDOG))
        or refused.nack(fp.NackCode.FAULT_LATCHED, 0)
    ):
        problems.append(f"latched: {refused.describe()} (expected Nack FAULT_LATCHED)")
    c.run = None
    return Outcome(
        not problems,
        round(trip_s * 1e3, 1) if math.isfinite(trip_s) else None,
        f"{timeout_s * 1e3:g}…{limit_hi * 1e3:g} ms (timeout + 2 heartbeat periods); "
        "latched; not armed in IDLE",
        unit="ms",
        detail="; ".join(notes + problems),
    )


def check_clear_fault(c: Context) -> Outcome:
    """From a latched state (the watchdog's FAULT, or an EStop's): ClearFault is Acked, the device is
    IDLE with no fault bit; in RUNNING it is Acked, clears the bits and the oscillator runs on."""
    p, o = c.probe, c.opts
    st = c.status()
    latched = st is not None and st.state in (S.FAULT, S.ESTOP)
    if not latched:
        p.send(fp.EStop())
        latched = p.wait_state({S.ESTOP}, 0.5)
    if not latched:
        return Outcome(
            False, None, "", detail="could not latch a fault to clear (no watchdog trip, EStop ignored)"
        )
    problems = []
    clear = p.command(fp.ClearFault, o.ack_wait_s)
    if not clear.acked:
        problems.append(f"from FAULT/ESTOP: {clear.describe()}")
    st = c.status()
    st = c.status()  # the second is certainly after the ClearFault
    if st is None or st.state != S.IDLE or st.faults:
        problems.append(
            f"then Status {S(st.state).name if st else 'none'} faults 0x{st.faults if st else 0:X}"
        )
    run = c.start_run()
    if run is None:
        problems.append("would not start afterwards")
    else:
        time.sleep(0.3)
        mark = p.mark()
        again = p.command(fp.ClearFault, o.ack_wait_s)
        time.sleep(0.3)
        st = c.status()
        if not again.acked:
            problems.append(f"in RUNNING: {again.describe()}")
        if st is None or st.state != S.RUNNING or st.faults:
            problems.append(f"in RUNNING it changed the state: Status {S(st.state).name if st else 'none'}")
        tr = c.trace(mark)
        not_osc = [int(np.sum(tr.lacks(s, F.OSCILLATING))) for s in range(c.n)]
        if any(not_osc) or max(tr.longest_gap, default=0) > MAX_GAP_SAMPLES:
            problems.append(
                f"in RUNNING it disturbed the oscillator (not oscillating {not_osc}, gaps {tr.longest_gap})"
            )
    return Outcome(
        not problems,
        f"latched → {clear.describe()}; running → {'Ack' if run and again.acked else '—'}",
        "Ack, IDLE with no fault bit; in RUNNING Ack and nothing else changes",
        detail="; ".join(problems),
    )


def check_setpoint(c: Context) -> Outcome:
    """From IDLE, Setpoints streamed at 100 Hz ramp both servos by 1 mm: the device enters DIRECT, the
    commanded position (Telemetry.command_mm) is the last setpoint, and Stop returns to IDLE at once
    holding it."""
    p = c.probe
    c.recover_idle()
    time.sleep(0.05)
    tr = c.trace(max(0, p.mark() - 1500))  # the latest samples, with a SampleClock among them
    hold = []
    for s in range(c.n):
        col = tr.command_mm[:, s]
        col = col[np.isfinite(col)]
        hold.append(float(col[-1]) if len(col) else 0.0)
    step = [min(1.0, 0.1 * c.limits[s].travel_mm) * (1 if hold[s] <= 0 else -1) for s in range(c.n)]
    mark = p.mark()
    seqs = [0] * c.n
    steps = 30
    for i in range(1, steps + 1):
        for s in range(c.n):
            p.send(fp.Setpoint(servo=s, seq=seqs[s], position_mm=round(hold[s] + step[s] * i / steps, 2)))
            seqs[s] = (seqs[s] + 1) % 256
        time.sleep(0.01)
    target = [round(hold[s] + step[s], 2) for s in range(c.n)]
    time.sleep(0.15)
    in_direct = p.wait_state({S.DIRECT}, 0.1, since=mark)
    mark_stop = p.mark()
    p.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
    idle = p.wait_for(lambda m: isinstance(m, fp.Status) and m.state == S.IDLE, 0.2, mark_stop)
    time.sleep(0.1)
    tr = c.trace(mark)
    problems = []
    if not in_direct:
        problems.append("no Status DIRECT")
    errs = []
    for s in range(c.n):
        # The device's own record, not the host's clock: its last samples in DIRECT, and after them.
        direct = np.flatnonzero(tr.has(s, F.DIRECT))
        if len(direct) < 10:
            problems.append(f"servo {s}: {len(direct)} samples flagged DIRECT")
            continue
        last = direct[-1]
        for col in (tr.command_mm[last - 9 : last + 1, s], tr.command_mm[last + 1 :, s]):
            col = col[np.isfinite(col)]
            if len(col):
                errs.append(float(np.max(np.abs(col - target[s]))))
    if idle is None:
        problems.append("not IDLE within 0.2 s of Stop")
    worst = max(errs, default=math.nan)
    if not worst <= SETPOINT_LIMIT_MM:
        problems.append(f"command {worst:.3f} mm from the last setpoint")
    return Outcome(
        not problems,
        round(worst, 4) if math.isfinite(worst) else None,
        f"|command − last setpoint| ≤ {SETPOINT_LIMIT_MM} mm, DIRECT, IDLE at once on Stop",
        unit="mm",
        detail=f"ramped {', '.join(f'{h:.2f}→{t:.2f}' for h, t in zip(hold, target, strict=True))} mm; "
        + "; ".join(problems),
    )


def check_reset_plant(c: Context) -> Outcome:
    """ResetPlant (PLANT_RESET only) is Acked in IDLE and refused with Nack BAD_STATE (detail RUNNING)
    while running."""
    p, o = c.probe, c.opts
    c.recover_idle()
    idle = p.command(fp.ResetPlant, o.ack_wait_s, seed=1, stiffness_n_per_mm=0.0)
    problems = []
    if not idle.acked:
        problems.append(f"in IDLE: {idle.describe()}")
    running = None
    if c.start_run() is None:
        problems.append("would not start")
    else:
        running = p.command(fp.ResetPlant, o.ack_wait_s, seed=1, stiffness_n_per_mm=0.0)
        if not running.nack(fp.NackCode.BAD_STATE, int(S.RUNNING)):
            problems.append(f"in RUNNING: {running.describe()} (expected Nack BAD_STATE detail 2)")
    c.recover_idle()
    return Outcome(
        not problems,
        f"IDLE: {idle.describe()}; RUNNING: {running.describe() if running else '—'}",
        "Ack in IDLE; Nack BAD_STATE detail 2 in RUNNING",
        detail="; ".join(problems),
    )


CHECKS: tuple[Check, ...] = (
    Check("handshake", SEC_INFO, check_handshake),
    Check("retry_answered_once", SEC_ACKS, check_retry),
    Check("limits_refused", SEC_LIMITS, check_limits, fp.Capability.OSCILLATOR),
    Check("direct_setpoints", SEC_DIRECT, check_setpoint, fp.Capability.DIRECT_SETPOINT),
    Check("start_at_device_time", SEC_START, check_start_time, fp.Capability.OSCILLATOR),
    Check("phase_first_cycle", SEC_START, check_phase, fp.Capability.OSCILLATOR),
    Check("garbage_and_unknown_ids", SEC_GARBAGE, check_garbage, fp.Capability.OSCILLATOR),
    Check("telemetry_rate", SEC_STREAMS, check_telemetry_rate),
    Check("sample_clock_cadence", SEC_STREAMS, check_sample_clock),
    Check("telemetry_zero_loss", SEC_STREAMS, check_zero_loss),
    Check("odometry_monotone", SEC_ODOMETRY, check_odometry, fp.Capability.ODOMETRY),
    Check("time_sync", SEC_SYNC, check_time_sync),
    Check("stop_decays_at_alpha", SEC_STOP, check_stop_decay, fp.Capability.OSCILLATOR),
    Check("reset_plant", SEC_RESET, check_reset_plant, fp.Capability.PLANT_RESET | fp.Capability.OSCILLATOR),
    Check("watchdog", SEC_WATCHDOG, check_watchdog, fp.Capability.OSCILLATOR),
    Check("clear_fault", SEC_CLEAR, check_clear_fault, fp.Capability.OSCILLATOR),
    Check("estop_both_servos", SEC_ESTOP, check_estop, fp.Capability.OSCILLATOR),
    Check("acked_within_10ms", SEC_ACKS, check_acked_latency),
)
"""Every check, in the order they run (see the module docstring for why the order matters)."""
