"""The drive: commands beyond the limits refused, the Start at its device time, the phase difference
from the first cycle, the soft stop's decay at α, and direct setpoints.
"""

from __future__ import annotations

import itertools
import math
import time

import numpy as np

import firmware_protocol as fp
from hal.conformance.context import (
    ALPHA_TOLERANCE,
    MAX_CONTROL_PERIOD_S,
    PHASE_LIMIT_DEG,
    RAW_MM,
    SETPOINT_LIMIT_MM,
    START_FIT_LIMIT_S,
    START_LEAD_S,
    STATUS_HZ,
    Context,
    F,
    Outcome,
    S,
    Wave,
    wrap_deg,
)
from hal.conformance.probe import Answer
from hal.conformance.trace import FloatArray, fit_decay, fit_phases, fit_wave

__all__ = [
    "check_duty",
    "check_limits",
    "check_phase",
    "check_retarget",
    "check_setpoint",
    "check_start_late",
    "check_start_time",
    "check_stop_decay",
    "falling_share",
]

RETARGET_SETTLE_TAUS = 5.0  # the new amplitude within e^-5 (0.7 %) of its target
RETARGET_AMPLITUDE_TOLERANCE = 0.025  # of the old amplitude: 5 % of the new
LATE_START_S = 0.5  # inside the second a late Start commits at once
ODD_TELEMETRY_HZ = 7  # a rate no control rate of 500, 1000 or 2000 Hz is a whole multiple of
DUTIES = (0.3, 0.7)  # staged on alternate servos: a device that runs 1 − D fails as one that runs 0.5
DUTY_TOLERANCE = 0.01  # of the period; the crossings are timed to a fraction of a sample
DUTY_ALPHA_PER_S = 50.0  # the amplitude within 1e-6 of its target 0.3 s after the Start
DUTY_SETTLE_S = 0.3
DUTY_PERIODS = 2
DEFERRED_MARGIN_S = 0.1  # a Status received this long before a Start's time was sent before it
UNSTAGED_LEAD_S = 2.0  # a Start that should be refused is deferred this far: a Stop cancels it if not


def _refusable_start(c: Context, mask: int) -> Answer:
    """A Start the device should refuse, scheduled UNSTAGED_LEAD_S ahead so that, if it is taken
    anyway, the Stop sent at once cancels it before anything moves."""
    p = c.probe
    ahead_us = round((p.device_now_s() + UNSTAGED_LEAD_S) * 1e6) % (1 << 32) or 1
    ans = p.command(fp.Start, c.opts.ack_wait_s, servo_mask=mask, start_time_us=ahead_us)
    if isinstance(ans.reply, fp.Ack):
        p.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
    return ans


def _unstaged_start(c: Context) -> tuple[Answer, str | None]:
    """A Start of servo 0 before this suite has staged anything: Nack BAD_VALUE detail 0 if nothing was
    staged since the device booted. Scheduled UNSTAGED_LEAD_S ahead, so that if something was (a
    previous session's waveform: staging persists), the Stop sent at once cancels it before it moves.
    An Ack is a failure where the RESET bit was still set at connect (no host had cleared it since
    the boot, so no session like this one ran); otherwise the rule cannot be judged here, as the note
    says."""
    ans = _refusable_start(c, 0x01)
    if isinstance(ans.reply, fp.Ack):
        if c.reset_at_connect:
            return ans, None  # judged: a fresh device with nothing staged took it
        return ans, (
            "a Start of servo 0 before the suite staged anything was accepted: something was staged "
            "before this session (staging lasts until the device resets), so 'nothing staged' is not "
            "judged (cancelled by a Stop; run the suite on a freshly started device to judge it)"
        )
    return ans, None


def check_limits(c: Context) -> Outcome:
    """Start beyond a servo's travel or speed, and ConfigureLimits above DeviceLimits, are refused with
    Nack LIMIT naming the servo; telemetry at 7 Hz (it divides no control rate) with Nack BAD_VALUE
    detail 1; a Start 2 s in the past with Nack TIME_PAST; a deferred Start is cancelled by a Stop
    sent before its time; and nothing moves. Before the suite stages anything: a Start of an unstaged
    servo is refused with Nack BAD_VALUE (detail the servo). A Start, and a telemetry stream, whose
    servo_mask selects none of the device's servos, with Nack BAD_SERVO detail 0xFF; ConfigureLimits
    of a servo it lacks (within the field's range), with Nack BAD_SERVO naming it."""
    p, o = c.probe, c.opts
    assert c.wave is not None
    c.recover_idle()
    mark = p.mark()
    unstaged, unstaged_note = _unstaged_start(c)
    half_staged = None
    if unstaged.nack(fp.NackCode.BAD_VALUE, 0):  # nothing was staged: now the waveform alone
        w = c.wave
        p.command(fp.StageWaveform, o.ack_wait_s, servo=0, amplitude_mm=w.amplitude_mm,
                  frequency_hz=w.frequency_hz, phase_deg=w.phases_deg[0])  # fmt: skip
        half_staged, _ = _unstaged_start(c)
    c.stage()
    results: list[tuple[str, Answer, int]] = []
    notes = [unstaged_note] if unstaged_note else []
    # servo masks that select none of the device's servos (0, and the bits of servos it lacks)
    absent_bits = fp.ALL_SERVOS & ~((1 << c.n) - 1) & 0x0F
    empty: list[tuple[str, Answer]] = []
    masks = (0x00, absent_bits) if absent_bits else (0x00,)
    # (a device that read the mask as every servo: cancelled before it moves)
    empty += [(f"Start mask 0x{mask:02X}", _refusable_start(c, mask)) for mask in masks]
    for mask in masks:
        tel = p.command(
            fp.ConfigureTelemetry,
            o.ack_wait_s,
            rate_hz=c.telemetry_hz,
            servo_mask=mask,
            status_rate_hz=STATUS_HZ,
        )
        empty.append((f"ConfigureTelemetry mask 0x{mask:02X}", tel))
        if isinstance(tel.reply, fp.Ack):  # a stream of no servo: the suite's own back
            p.command(
                fp.ConfigureTelemetry, o.ack_wait_s, rate_hz=c.telemetry_hz, servo_mask=fp.ALL_SERVOS,
                status_rate_hz=STATUS_HZ,
            )  # fmt: skip
    absent_servo = None
    if c.n <= fp.ConfigureLimits.FIELDS[1].raw_range[1]:
        lim0 = c.limits[0]
        absent_servo = p.command(
            fp.ConfigureLimits, o.ack_wait_s, servo=c.n, travel_mm=lim0.travel_mm, current_a=lim0.current_a,
            speed_mm_s=lim0.speed_mm_s,
        )  # fmt: skip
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
    # A telemetry rate that divides no control rate of 0.5, 1 or 2 ms (nor any not a multiple of 7 Hz)
    streams = dict(servo_mask=fp.ALL_SERVOS, status_rate_hz=STATUS_HZ)
    odd_rate = p.command(fp.ConfigureTelemetry, o.ack_wait_s, rate_hz=ODD_TELEMETRY_HZ, **streams)
    if isinstance(odd_rate.reply, fp.Ack):  # the device took it: the suite's own rate back
        p.command(fp.ConfigureTelemetry, o.ack_wait_s, rate_hz=c.telemetry_hz, **streams)
    # A Start 2 s behind the device clock, beyond the second a late Start may be: TIME_PAST.
    past_us = round((p.device_now_s() - 2.0) * 1e6) % (1 << 32) or 1
    past = p.command(fp.Start, o.ack_wait_s, servo_mask=fp.ALL_SERVOS, start_time_us=past_us)
    # A Start deferred START_LEAD_S, then a Stop before it commits: cancelled, so nothing moves.
    ahead_s = p.device_now_s() + START_LEAD_S
    deferred = p.command(
        fp.Start, o.ack_wait_s, servo_mask=fp.ALL_SERVOS, start_time_us=round(ahead_s * 1e6) % (1 << 32) or 1
    )
    cancel_mark = p.mark()
    p.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
    c.sleep_until_device(ahead_s + 0.3)  # past the time it would have started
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
    if unstaged_note is None and not unstaged.nack(fp.NackCode.BAD_VALUE, 0):
        problems.append(
            f"a Start of servo 0 with nothing staged: {unstaged.describe()} (expected Nack BAD_VALUE 0)"
        )
    if half_staged is not None and not half_staged.nack(fp.NackCode.BAD_VALUE, 0):
        problems.append(
            f"a Start of servo 0 with only its StageWaveform staged: {half_staged.describe()} (expected Nack "
            "BAD_VALUE 0: a StageShape is needed too, there are no defaults)"
        )
    problems += [
        f"{what} (selects no servo): {a.describe()} (expected Nack BAD_SERVO detail 0xFF)"
        for what, a in empty
        if not a.nack(fp.NackCode.BAD_SERVO, 0xFF)
    ]
    if absent_servo is not None and not absent_servo.nack(fp.NackCode.BAD_SERVO, c.n):
        problems.append(
            f"ConfigureLimits of servo {c.n} (it has {c.n}): {absent_servo.describe()} "
            f"(expected Nack BAD_SERVO {c.n})"
        )
    if not odd_rate.nack(fp.NackCode.BAD_VALUE, 1):
        problems.append(
            f"ConfigureTelemetry at {ODD_TELEMETRY_HZ} Hz: {odd_rate.describe()} (expected Nack BAD_VALUE "
            "detail 1: it divides no control rate)"
        )
    if not past.nack(fp.NackCode.TIME_PAST):
        problems.append(f"Start 2 s in the past: {past.describe()} (expected Nack TIME_PAST)")
    if not isinstance(deferred.reply, fp.Ack):
        problems.append(f"a deferred Start: {deferred.describe()} (expected Ack)")
    went = [rx for rx in p.since(cancel_mark) if isinstance(rx.msg, fp.Status) and rx.msg.state == S.RUNNING]
    if went:
        problems.append("a deferred Start went ahead after a Stop sent before its time (Status RUNNING)")
    if moved_state or oscillating:
        problems.append(
            f"it moved: {len(moved_state)} Status RUNNING/STOPPING, {oscillating} samples OSCILLATING"
        )
    refused = sum(1 for _, a, s in results if a.nack(fp.NackCode.LIMIT, s))
    c.recover_idle()
    return Outcome(
        bool(results) and not problems,
        f"{refused}/{len(results)} refused with Nack LIMIT (servo named), the past Start "
        f"{'refused' if past.nack(fp.NackCode.TIME_PAST) else 'not refused'}, {ODD_TELEMETRY_HZ} Hz "
        f"telemetry {'refused' if odd_rate.nack(fp.NackCode.BAD_VALUE, 1) else 'not refused'}; "
        f"moved: {'yes' if moved_state or oscillating else 'no'}",
        "every one refused, nothing moves",
        detail="; ".join(problems + notes)
        or ", ".join(f"{w}: {a.describe()}" for w, a, _ in [*results, ("past", past, 0)]),
    )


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
    sample_s = 1.0 / c.telemetry_hz
    problems = []
    # until its commit a deferred Start leaves the device IDLE (Statuses sent well before t0)
    p = c.probe
    early = sorted(
        {S(rx.msg.state).name for rx in p.since(run.mark) if isinstance(rx.msg, fp.Status)
         and rx.host_s > run.start.sent_s and p.device_time(rx.host_s) < run.t0_s - DEFERRED_MARGIN_S
         and rx.msg.state != S.IDLE}
    )  # fmt: skip
    if early:
        problems.append(f"Status {', '.join(early)} before the Start's time (IDLE until the commit)")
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
    w = c.wave
    c.first_fit = fit_wave(window.time_s, window.command_mm, run.t0_s, w.frequency_hz, w.alpha_per_s)
    phases = c.first_fit[0]
    c.first_run = run
    c.first_window = (run.start.sent_s, time.monotonic())
    lags = [wrap_deg(c.wave.phases_deg[s] - phases[s]) / (360.0 * c.wave.frequency_hz) for s in range(c.n)]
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


def check_start_late(c: Context) -> Outcome:
    """A Start 0.5 s behind the device clock (inside the second a late Start may be): Acked, and it
    commits at once: RUNNING, and every servo's first OSCILLATING sample the same one, after a
    TimeSyncRequest sent just before the Start reached the device and no later than two control
    periods and a sample after one sent once the Ack came (both by the device's own stamps)."""
    p, o = c.probe, c.opts
    c.recover_idle()
    c.stage()
    p.sync_now()
    mark = p.mark()
    before = c.device_stamp()
    late_us = round((p.device_now_s() - LATE_START_S) * 1e6) % (1 << 32) or 1
    ans = p.command(fp.Start, o.ack_wait_s, servo_mask=fp.ALL_SERVOS, start_time_us=late_us)
    after = c.device_stamp()
    running = p.wait_state({S.RUNNING}, 0.5, since=mark)
    time.sleep(0.1)
    tr = c.trace(mark)
    c.recover_idle()
    c.run = None
    problems = []
    if not ans.acked:
        problems.append(f"{ans.describe()} (expected Ack: up to 1 s late commits at once)")
    if not running:
        problems.append("no Status RUNNING within 0.5 s")
    if not (math.isfinite(before) and math.isfinite(after)):
        problems.append("a TimeSyncRequest around the Start was not answered")
    first = [tr.switch(s, F.OSCILLATING, True) for s in range(c.n)]
    starts = {int(tr.k[f[1]]) for f in first if f is not None}
    hi = after + 2 * MAX_CONTROL_PERIOD_S + 1.0 / c.telemetry_hz
    at = math.nan
    if None in first or len(starts) != 1:
        problems.append(f"first OSCILLATING samples {sorted(starts)} (every servo's the same one expected)")
    else:
        f0 = first[0]
        assert f0 is not None
        at = float(tr.time_s[f0[1]])
        if not before <= at <= hi:
            problems.append(
                f"the oscillators committed {1e3 * (at - before):+.1f} ms after the device had the time sync "
                f"sent before the Start (expected by {1e3 * (hi - before):.1f} ms, the one after the Ack "
                "and two control periods and a sample)"
            )
    return Outcome(
        not problems,
        round(1e3 * (at - before), 2) if math.isfinite(at) else None,
        f"a Start {LATE_START_S:g} s late Acked and committed on receipt (between two time syncs "
        "around it, on the device's clock)",
        unit="ms",
        detail="; ".join(problems),
    )


def check_phase(c: Context) -> Outcome:
    """The phase difference of the commanded waves over the first cycle equals the staged one; the
    wave's amplitude is the staged one and its shape a cosine (`wave_tolerance_mm`). Judged on
    `check_start_time`'s run where it is still the one running (over that run's window)."""
    assert c.wave is not None
    window = c.first_window
    if c.first_fit is None or c.run is None:
        t0 = time.monotonic()
        c.recover_idle()
        run = c.start_run()
        if run is None:
            return Outcome(False, None, "", detail="the oscillator did not start")
        period_s = 1.0 / c.wave.frequency_hz
        c.sleep_until_device(run.t0_s + period_s + 0.05)
        cycle = c.trace(run.mark).between(run.t0_s, run.t0_s + period_s)
        w = c.wave
        c.first_fit = fit_wave(cycle.time_s, cycle.command_mm, run.t0_s, w.frequency_hz, w.alpha_per_s)
        window = (t0, time.monotonic())
    phases, amps, residuals = c.first_fit
    errors = [
        wrap_deg((phases[s] - phases[0]) - (c.wave.phases_deg[s] - c.wave.phases_deg[0]))
        for s in range(1, c.n)
    ]
    worst = max((abs(e) for e in errors), default=math.nan)
    problems = []
    if not worst <= PHASE_LIMIT_DEG:
        problems.append(f"phase difference {worst:.2f}° off the staged one")
    # the wave itself: x = a cos θ + o, with a reaching A at α (eq. 12), not another shape or size
    a_mm = c.wave.amplitude_mm
    tol = wave_tolerance_mm(a_mm)
    for s in range(c.n):
        if not abs(amps[s] - a_mm) <= tol:
            problems.append(f"servo {s}: amplitude {amps[s]:.3f} mm, staged {a_mm:g} mm (± {tol:.3f})")
        if not residuals[s] <= tol:
            problems.append(
                f"servo {s}: {residuals[s]:.3f} mm RMS off a soft-started cosine (≤ {tol:.3f}): "
                "the commanded wave is not x = a cos θ + o"
            )
    return Outcome(
        not problems,
        round(worst, 3) if math.isfinite(worst) else None,
        f"≤ {PHASE_LIMIT_DEG}° over the first cycle; amplitude A ± {tol:.3f} mm, "
        f"≤ {tol:.3f} mm RMS off the cosine",
        unit="°",
        detail="fitted phases "
        + ", ".join(f"{x:.2f}°" for x in phases)
        + f" (staged {', '.join(f'{x:g}°' for x in c.wave.phases_deg)}), amplitudes "
        + ", ".join(f"{a:.3f} mm" for a in amps)
        + ", RMS residuals "
        + ", ".join(f"{r:.4f} mm" for r in residuals)
        + ("; " + "; ".join(problems) if problems else ""),
        window=window,
    )


def wave_tolerance_mm(amplitude_mm: float) -> float:
    """How far a first cycle's fitted amplitude may be from the staged A, and likewise how far (RMS)
    the commanded positions may be from the fitted soft-started cosine: 1 % of A, and never below
    two raw steps of the commanded position (0.01 mm each) for the wire's rounding. A triangle of
    the same amplitude fits a cosine of 0.81·A, 6.9 % of A RMS off it."""
    return max(0.01 * amplitude_mm, 2 * RAW_MM)


def check_retarget(c: Context) -> Outcome:
    """While RUNNING, the suite's wave staged again at half its amplitude and Started at once: Acked,
    Status RUNNING throughout, and one cycle 5/α later the commanded waves at half the amplitude
    (± 5 %) and at the phases fitted over the cycle before the Start (± 0.5°): a Start while
    running adopts the new targets through α and keeps φ, where a restart from rest would put φ
    back to p at the new Start."""
    p, o = c.probe, c.opts
    assert c.wave is not None
    w = c.wave
    period_s = 1.0 / w.frequency_hz
    run = c.ensure_running(settled_s=period_s + 0.1)  # a whole cycle run before the retarget
    if run is None:
        return Outcome(False, None, "", detail="the oscillator did not start")
    half = Wave(round(w.amplitude_mm / 2, 2), w.frequency_hz, w.alpha_per_s, w.coupling_per_s, w.phases_deg)
    mark = p.mark()
    c.stage(half)
    t1 = p.device_now_s()
    ans = p.command(fp.Start, o.ack_wait_s, servo_mask=fp.ALL_SERVOS, start_time_us=0)
    settle_s = RETARGET_SETTLE_TAUS / w.alpha_per_s
    c.sleep_until_device(t1 + settle_s + period_s + 0.05)
    time.sleep(0.05)
    tr = c.trace(run.mark)
    before = tr.between(max(run.t0_s, t1 - period_s - 0.02), t1 - 0.02)
    after = tr.between(t1 + settle_s, t1 + settle_s + period_s)
    states = {S(rx.msg.state).name for rx in p.since(mark) if isinstance(rx.msg, fp.Status)}
    c.recover_idle()
    c.run = None
    ran, _ = fit_phases(before, run.t0_s, w.frequency_hz, w.alpha_per_s)
    phases, amps = fit_phases(after, run.t0_s, w.frequency_hz, w.alpha_per_s)
    problems = []
    if not ans.acked:
        problems.append(f"{ans.describe()} (expected Ack: a Start while RUNNING retargets)")
    if states - {"RUNNING"}:
        problems.append(f"states seen after the Start: {sorted(states)} (RUNNING throughout expected)")
    off = [abs(wrap_deg(ph - r)) for ph, r in zip(phases, ran, strict=True)]
    ratio = [a / w.amplitude_mm for a in amps]
    worst = max(off, default=math.nan)
    if not worst <= PHASE_LIMIT_DEG:
        problems.append(f"phases {', '.join(f'{x:.2f}°' for x in off)} off where they ran on")
    if not all(abs(r - 0.5) <= RETARGET_AMPLITUDE_TOLERANCE for r in ratio):
        problems.append(f"amplitudes {', '.join(f'{r:.3f}' for r in ratio)} of the old (0.5 staged)")
    return Outcome(
        not problems,
        round(worst, 3) if math.isfinite(worst) else None,
        f"≤ {PHASE_LIMIT_DEG}° from the phase it ran on; amplitude 0.5 ± {RETARGET_AMPLITUDE_TOLERANCE} "
        "of the old; RUNNING throughout",
        unit="°",
        detail="; ".join(problems)
        or f"amplitudes {', '.join(f'{r:.3f}' for r in ratio)} of the old, {settle_s:.2f} s after the Start",
    )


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


def _crossings(t: FloatArray, x: FloatArray, level: float) -> list[tuple[float, int]]:
    """Where `x` crosses `level`: (time, +1 upwards or −1 downwards), interpolated between samples."""
    above = x > level
    out = []
    for i in np.flatnonzero(above[1:] != above[:-1]):
        frac = (level - x[i]) / (x[i + 1] - x[i])
        out.append((float(t[i] + frac * (t[i + 1] - t[i])), 1 if above[i + 1] else -1))
    return out


def falling_share(t: FloatArray, x: FloatArray) -> float:
    """The share of its period a wave spends falling (+a towards −a): from the times it crosses two
    levels, halfway between its centre and each extreme. Falling from the upper level's crossing
    to the lower's takes 2D(π − 2θ₁)/ω, rising back 2(1 − D)(π − 2θ₁)/ω (θ₁ = π/3 at these levels),
    so their ratio gives D whatever the amplitude, and to a fraction of a sample."""
    ok = np.isfinite(x)
    t, x = t[ok], x[ok]
    if len(x) < 3:
        return math.nan
    centre, half = (np.max(x) + np.min(x)) / 2, (np.max(x) - np.min(x)) / 2
    hi, lo = centre + half / 2, centre - half / 2
    events = sorted(
        [(when, "hi", way) for when, way in _crossings(t, x, hi)]
        + [(when, "lo", way) for when, way in _crossings(t, x, lo)]
    )
    falls, rises = [], []
    for (t_a, level_a, way_a), (t_b, level_b, way_b) in itertools.pairwise(events):
        if (level_a, way_a, level_b, way_b) == ("hi", -1, "lo", -1):
            falls.append(t_b - t_a)
        elif (level_a, way_a, level_b, way_b) == ("lo", 1, "hi", 1):
            rises.append(t_b - t_a)
    if not falls or not rises:
        return math.nan
    fall, rise = float(np.mean(falls)), float(np.mean(rises))  # a window may hold one more of either
    return fall / (fall + rise)


def check_duty(c: Context) -> Outcome:
    """Duty factors 0.3 and 0.7 staged on alternate servos (α 50/s, the suite's amplitude and
    phases): over two whole periods once the amplitude has settled, each commanded wave moves from
    +a to −a for D of its period (the waveform's θ piecewise in φ)."""
    assert c.wave is not None
    w = c.wave
    duties = tuple(DUTIES[s % len(DUTIES)] for s in range(c.n))
    speed = min(c.limits[s].speed_mm_s for s in range(c.n))
    # the peak speed 2πfA / (2·min(D, 1 − D)) at half the speed limit, as the suite's wave
    narrowest = min(min(d, 1 - d) for d in duties)
    f = min(w.frequency_hz, 0.5 * speed * 2 * narrowest / (2 * math.pi * w.amplitude_mm))
    wave = Wave(w.amplitude_mm, round(f, 3), DUTY_ALPHA_PER_S, 0.0, w.phases_deg)
    c.recover_idle()
    run = c.start_run(wave=wave, duties=duties)
    if run is None:
        c.recover_idle()
        return Outcome(False, None, "", detail=f"the oscillator did not start with duty factors {duties}")
    t0, t1 = run.t0_s + DUTY_SETTLE_S, run.t0_s + DUTY_SETTLE_S + DUTY_PERIODS / wave.frequency_hz
    c.sleep_until_device(t1 + 0.05)
    time.sleep(0.05)
    tr = c.trace(run.mark).between(t0, t1)
    c.recover_idle()
    c.run = None
    shares = [falling_share(tr.time_s, tr.command_mm[:, s]) for s in range(c.n)]
    errors = [abs(m - d) for m, d in zip(shares, duties, strict=True)]
    worst = max(errors) if errors and all(math.isfinite(e) for e in errors) else math.nan
    return Outcome(
        worst <= DUTY_TOLERANCE,
        round(worst, 4) if math.isfinite(worst) else None,
        f"|measured − staged D| ≤ {DUTY_TOLERANCE} of the period",
        detail=", ".join(
            f"servo {s}: D {d:g} staged, falling for {m:.3f} of the period"
            for s, (d, m) in enumerate(zip(duties, shares, strict=True))
        )
        + f" ({wave.amplitude_mm:g} mm at {wave.frequency_hz:g} Hz, {len(tr.k)} samples)",
    )


def check_setpoint(c: Context) -> Outcome:
    """From IDLE, Setpoints streamed at 100 Hz ramp both servos by 1 mm: the device enters DIRECT, the
    commanded position (Telemetry.command_mm) is the last setpoint, a Start is refused with Nack
    BAD_STATE, and Stop returns to IDLE at once holding it."""
    p = c.probe
    c.recover_idle()
    hold = c.held_mm()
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
    # a Start in DIRECT is refused (BAD_STATE); nothing staged need be looked at for that
    in_direct_start = p.command(fp.Start, c.opts.ack_wait_s, servo_mask=fp.ALL_SERVOS, start_time_us=0)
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
    if not in_direct_start.nack(fp.NackCode.BAD_STATE):
        problems.append(f"Start in DIRECT: {in_direct_start.describe()} (expected Nack BAD_STATE)")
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
