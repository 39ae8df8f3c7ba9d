"""The streams: telemetry at its rate with no loss, the SampleClock's cadence, odometry, and time sync,
judged over the soak (a long run of the oscillator).
"""

from __future__ import annotations

import itertools
import math
import time

import numpy as np

import firmware_protocol as fp
from hal.conformance.context import (
    ACK_LIMIT_S,
    HOST_JITTER_S,
    HOST_RATE_MIN_SOAK_S,
    ODOMETRY_BACKWARD_MM,
    ODOMETRY_COAST_MM_S,
    ODOMETRY_HZ,
    ODOMETRY_RATE_TOLERANCE,
    ODOMETRY_RESET_AFTER_S,
    RATE_TOLERANCE,
    SAMPLE_CLOCK_EVERY,
    SOAK_TAIL_WAIT_S,
    STATUS_HZ,
    STATUS_RATE_TOLERANCE,
    Context,
    Outcome,
    Soak,
    ms,
)
from hal.conformance.host import HostDemand, Problems
from hal.conformance.probe import Rx
from hal.conformance.trace import Trace, decode_telemetry, status_rate

__all__ = [
    "check_odometry",
    "check_sample_clock",
    "check_telemetry_rate",
    "check_time_sync",
    "check_zero_loss",
]


RESTARTED = "telemetry restarted during the soak (a SampleClock's index went back)"


def _soak(c: Context) -> Soak:
    """The oscillator running, telemetry at the suite's rate, for `soak_s`: shared by the stream
    checks. The window's ends are mapped onto the device's clock by a time sync at each, and the
    samples its clock put in that window are counted wherever they arrived: from a little before
    the soak (a mapping a busy host stamped late puts the start early) to up to SOAK_TAIL_WAIT_S
    after it (a reader or a device a busy host held back sends them late; a stream that stopped
    never does)."""
    if c.soak is not None:
        return c.soak
    p = c.probe
    c.ensure_running()
    synced = p.sync_now()
    mark, bad0, t0 = p.mark(), p.frames_bad, time.monotonic()
    d0 = p.device_time(t0)
    c.progress(f"soak: {c.opts.soak_s:g} s of telemetry at {c.telemetry_hz} Hz, the oscillator running")
    time.sleep(c.opts.soak_s)
    t1 = time.monotonic()
    synced = p.sync_now() and synced
    d1 = p.device_time(t1)
    seconds = t1 - t0
    # the window on the device's clock, where both ends were mapped and agree with the host's
    mapped = synced and math.isfinite(d0) and math.isfinite(d1) and 0.5 <= (d1 - d0) / seconds <= 2.0
    until = _wait_for_samples(c, mark, d1, t1 + SOAK_TAIL_WAIT_S) if mapped else time.monotonic()
    mark1, bad1 = p.mark(), p.frames_bad
    rxs = p.since(mark, mark1)
    indices = [rx.msg.sample_index for rx in rxs if isinstance(rx.msg, fp.SampleClock)]
    trace = decode_telemetry(rxs, c.telemetry_hz, c.n)
    dups, misplaced = _duplicates(c, trace, mark, mark1)
    c.soak = Soak(
        rxs,
        trace,
        c.trace(p.mark_at(t0 - SOAK_TAIL_WAIT_S), mark1),
        bad1 - bad0,
        seconds,
        t1,
        (d0, d1) if mapped else None,
        until,
        restarted=any(b < a for a, b in itertools.pairwise(indices)),
        duplicates=dups,
        misplaced=misplaced,
    )
    return c.soak


def _duplicates(c: Context, trace: Trace, mark: int, mark1: int) -> tuple[list[int], list[int]]:
    """The soak's duplicates and misplaced frames. Frames that landed on a held sample after the
    soak's last SampleClock are told apart by the next one (a gap, or not): wait for it (one comes
    at least once a second) and decode through it; without it, count them as duplicates."""
    if not sum(trace.unresolved):
        return list(trace.duplicates), list(trace.misplaced)
    p = c.probe
    if p.wait_for(lambda m: isinstance(m, fp.SampleClock), 1.0 + SOAK_TAIL_WAIT_S, mark1) is not None:
        trace = decode_telemetry(p.since(mark, p.mark()), c.telemetry_hz, c.n)
    return [d + u for d, u in zip(trace.duplicates, trace.unresolved, strict=True)], list(trace.misplaced)


def _wait_for_samples(c: Context, since: int, device_s: float, deadline: float) -> float:
    """Host time when every servo's last sample before `device_s` (device clock) had arrived, waiting
    until `deadline` at most (then `deadline`)."""
    p, rate = c.probe, c.telemetry_hz
    while True:
        tr = c.trace(max(since, p.mark() - 4 * SAMPLE_CLOCK_EVERY * c.n))  # the newest few hundred frames
        last = tr.time_s >= device_s - 1.0 / rate
        if all(np.any(last & (tr.flags[:, s] >= 0)) for s in range(c.n)) or time.monotonic() >= deadline:
            return time.monotonic()
        time.sleep(0.005)


def check_telemetry_rate(c: Context) -> Outcome:
    """The sample rate over the soak, on the device clock (SampleClock) within ±1 % of the configured
    rate, and on the host clock (the earliest frame arrivals) within ±1 % plus 20 ms of arrival
    jitter over the soak (judged for soaks of 5 s or more: a short one is all jitter); and the
    samples that arrived over the whole soak window, per servo, what that rate owes it (less
    `Soak.slack` for where the window's edges fall). Rates measured between the first and the last
    sample received alone would pass a stream that stopped part-way through the soak."""
    soak = _soak(c)
    rate = c.telemetry_hz
    clocks = soak.trace.clocks
    dev_rate = host_rate = math.nan
    if len(clocks) >= 2 and clocks[-1][1] > clocks[0][1]:
        dev_rate = (clocks[-1][0] - clocks[0][0]) / (clocks[-1][1] - clocks[0][1])
    host_rate = _host_rate(soak.trace, rate)
    host_tolerance = RATE_TOLERANCE + HOST_JITTER_S / soak.seconds
    host_judged = soak.seconds >= HOST_RATE_MIN_SOAK_S
    due, slack = soak.due(rate), Soak.slack(rate)
    arrived = min(soak.arrived(c.n), default=0)
    # each shortfall as the seconds of stream a host that did not read in time would have cost
    problems = Problems()
    if math.isnan(dev_rate):  # no host stall keeps a device from sending SampleClocks
        problems.append("fewer than two SampleClocks over the soak: the device's rate cannot be timed")
    elif not abs(dev_rate / rate - 1) <= RATE_TOLERANCE:
        problems.append("device clock rate", total_s=abs(dev_rate / rate - 1) * soak.seconds)
    if host_judged and not abs(host_rate / rate - 1) <= host_tolerance:
        problems.append("host clock rate", total_s=abs(host_rate / rate - 1) * soak.seconds)
    if not arrived >= due - slack:
        problems.append("samples short", total_s=(due - slack - arrived) / rate)
    if soak.restarted:  # no host makes a device restart its count
        problems.append(RESTARTED)
    passed = not problems
    # the figure shown: the device clock's rate, or the soak's own where too few samples came
    shown = dev_rate if arrived >= due - slack else arrived / soak.window_seconds
    return Outcome(
        bool(passed),
        round(shown, 2) if math.isfinite(shown) else None,
        f"{rate} Hz ± {RATE_TOLERANCE:.0%} on the device clock, ± {host_tolerance:.1%} on the host's"
        + ("" if host_judged else f" (host's judged from a {HOST_RATE_MIN_SOAK_S:g} s soak)")
        + f"; ≥ {due - slack} of {due} samples per servo over the soak",
        unit="Hz",
        detail=f"device clock {dev_rate:.2f} Hz, host clock {host_rate:.2f} Hz over {soak.seconds:.1f} s "
        f"(host tolerance: 1 % + {HOST_JITTER_S * 1e3:g} ms of arrival jitter over the soak); "
        f"{arrived} of {due} samples due arrived for the servo with fewest ({_tail(soak)})",
        host=problems.demand(),
        window=soak.window,
    )


def _tail(soak: Soak) -> str:
    """The window on the device's clock, and how long after it the host had its last sample."""
    if soak.device_window is None:
        return "no time sync mapped the soak onto the device's clock: counted as they arrived"
    return (
        f"the soak's {soak.seconds:.3f} s were {soak.window_seconds:.3f} s on the device's clock, "
        f"its last sample in {ms(soak.until_host_s - soak.end_host_s)}"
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
    """SampleClock when telemetry starts (index 0 after the ConfigureTelemetry's Ack, before the first
    sample), then at least every 128 samples and once a second."""
    soak = _soak(c)
    p = c.probe
    clocks = soak.trace.clocks
    problems = Problems()
    gaps_k = [b[0] - a[0] for a, b in itertools.pairwise(clocks)]
    gaps_t = [b[1] - a[1] for a, b in itertools.pairwise(clocks)]
    worst_k = max(gaps_k, default=0)
    worst_t = max(gaps_t, default=0.0)
    if len(clocks) < 2:
        problems.append(f"{len(clocks)} SampleClock in {soak.seconds:.1f} s")
    rate = c.telemetry_hz
    if worst_k > SAMPLE_CLOCK_EVERY:  # (or a SampleClock frame the host let a buffer drop)
        problems.append(f"a gap of {worst_k} samples", total_s=(worst_k - SAMPLE_CLOCK_EVERY) / rate)
    if worst_t > 1.0 + 1.0 / rate:
        problems.append(f"a gap of {worst_t:.3f} s", total_s=worst_t - 1.0)
    # and from the last SampleClock to the soak's end, on the host's clock: a stream that stopped
    last_clock = max((rx.host_s for rx in soak.rxs if isinstance(rx.msg, fp.SampleClock)), default=math.nan)
    tail_s = soak.end_host_s - last_clock
    if math.isfinite(tail_s) and tail_s > 1.0 + 1.0 / rate + HOST_JITTER_S:
        problems.append(f"none in the soak's last {tail_s:.3f} s", worst_s=tail_s - 1.0)
        worst_t = max(worst_t, tail_s)
    if c.telemetry_ack_mark is not None:
        # The restart is where SampleClock(0) appears, after the ConfigureTelemetry's Ack (the session
        # boundary: what came before the Ack is the previous configuration's); the next frame must be
        # sample 0's, or the SampleClock came after the sample it anchors.
        after = p.since(c.telemetry_ack_mark)
        i0 = next((i for i, rx in enumerate(after) if isinstance(rx.msg, fp.SampleClock)
                   and rx.msg.sample_index == 0), None)  # fmt: skip
        i_ack = next((i for i, rx in enumerate(after) if isinstance(rx.msg, fp.Ack)
                      and rx.msg.command_id == fp.ConfigureTelemetry.ID), None)  # fmt: skip
        if i0 is None:
            problems.append("no SampleClock(sample_index=0) when telemetry (re)started")
        elif i_ack is not None and i0 < i_ack:
            problems.append(
                "SampleClock(0) before the ConfigureTelemetry's Ack (the new stream must follow it)"
            )
        if i0 is not None:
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
        host=problems.demand(),
        window=soak.window,
    )


def check_zero_loss(c: Context) -> Outcome:
    """Over the soak every sample of every servo arrived, once, and no frame was bad. Lost counts
    the samples the soak's window owed a servo and did not bring (less `Soak.slack` for its
    edges), not only the holes between the first and the last sample that arrived."""
    soak = _soak(c)
    tr = soak.inside()
    dups, misplaced = soak.duplicates, soak.misplaced
    due, slack = soak.due(c.telemetry_hz), Soak.slack(c.telemetry_hz)
    lost = [max(inside, due - slack - got) for inside, got in zip(tr.lost, soak.arrived(c.n), strict=True)]
    # (a misplaced frame's sample is a hole, counted in lost already)
    total = sum(lost) + sum(dups) + soak.bad_frames
    # lost samples may be a host that did not read them in time, and so may the frames such a gap
    # left the seq unable to place; a sample sent twice, a bad frame or a restart are not
    host = None
    if total and not sum(dups) and not soak.bad_frames and not soak.restarted and len(tr.k):
        host = HostDemand(total_s=max(lost) / c.telemetry_hz)
    return Outcome(
        total == 0 and len(tr.k) > 0 and not soak.restarted,
        total,
        "0 lost, 0 duplicated, 0 bad frames",
        unit="frames",
        detail=f"{len(tr.k)} samples × {c.n} servos over {soak.seconds:.1f} s ({due} due); lost {lost}, "
        f"duplicated {dups}, bad frames {soak.bad_frames}"
        + (f" ({misplaced} frames unplaceable after a gap, among the lost)" if sum(misplaced) else "")
        + (f"; {RESTARTED}" if soak.restarted else ""),
        host=host,
        window=soak.window,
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
    problems = Problems()
    if len(od) < 3:
        return Outcome(False, None, "", detail=f"{len(od)} Odometry PERIODIC in {soak.seconds:.1f} s")
    t = np.array([x[0] for x in od])
    d = np.array([x[1] for x in od])
    if np.any(np.diff(t) <= 0):
        problems.append("device time not increasing")
    rate = (len(t) - 1) / (t[-1] - t[0]) if t[-1] > t[0] else math.nan
    if not abs(rate / ODOMETRY_HZ - 1) <= ODOMETRY_RATE_TOLERANCE:
        problems.append(f"rate {rate:.1f} Hz", total_s=abs(1 - rate / ODOMETRY_HZ) * (t[-1] - t[0]))
    back = float(np.max(np.maximum.accumulate(d) - d))
    if back > ODOMETRY_BACKWARD_MM:
        problems.append(f"went back by {back:.1f} mm")
    if c.run is not None:
        reset = _odometry_reset(c.probe.since(c.run.mark), c.run.t0_s)
        if reset is not None:
            problems.append(reset)
    return Outcome(
        not problems,
        round(back, 2),
        f"≤ {ODOMETRY_BACKWARD_MM} mm backwards; {ODOMETRY_HZ:g} Hz ± {ODOMETRY_RATE_TOLERANCE:.0%}; "
        "reset at Start",
        unit="mm",
        detail=f"{len(od)} messages at {rate:.1f} Hz, {d[0]:.1f} → {d[-1]:.1f} mm; " + "; ".join(problems),
        host=problems.demand(),
        window=soak.window,
    )


def _odometry_reset(rxs: list[Rx], t0_s: float) -> str | None:
    """Whether the distance was reset at the Start from IDLE at `t0_s`: the first Odometry after it
    within 1 mm of zero, or of where the robot could have rolled since (a robot still coasting from
    the last run when a Start comes moves on at its speed); what is wrong, or None."""
    od = [
        (rx.device_s, rx.msg.distance_mm)
        for rx in rxs
        if isinstance(rx.msg, fp.Odometry) and rx.msg.event == fp.OdometryEvent.PERIODIC
    ]
    after = [(t, d) for t, d in od if t >= t0_s + ODOMETRY_RESET_AFTER_S]
    if not after:
        return None
    t1, d1 = after[0]
    # (a device that does not reset shows the distance of the runs before: tens of mm or more)
    if abs(d1) <= 1.0 + ODOMETRY_COAST_MM_S * (t1 - t0_s):
        return None
    return f"not reset at Start: {d1:.1f} mm {1e3 * (t1 - t0_s):.0f} ms after it"


def check_status_rate(c: Context) -> Outcome:
    """Status at the configured 50 Hz over the soak (RUNNING): the Status messages sent (Status.seq
    counts them) per second of device time, timed by the telemetry samples between the first and
    the last (`trace.status_rate`), so neither a host reading late nor a device clock running slow
    against the host's moves it."""
    soak = _soak(c)
    p = c.probe
    rxs = c.since_clock(p.mark_at(soak.end_host_s - soak.seconds), p.mark_at(soak.until_host_s))
    rate, sent = status_rate(rxs, c.telemetry_hz, c.n)
    received = sum(isinstance(rx.msg, fp.Status) for rx in soak.rxs)
    ok = abs(rate / STATUS_HZ - 1) <= STATUS_RATE_TOLERANCE
    return Outcome(
        ok,
        round(rate, 2) if math.isfinite(rate) else None,
        f"{STATUS_HZ} Hz ± {STATUS_RATE_TOLERANCE:.0%} on the device clock",
        unit="Hz",
        detail=f"{sent} Status sent over the soak, {received} received"
        + (
            ""
            if math.isfinite(rate)
            else "; too few Status, or no SampleClock before the first, to time them"
        ),
        window=soak.window,
    )


def check_time_sync(c: Context) -> Outcome:
    """20 TimeSyncRequests answered at once (median round trip within 10 ms plus the host
    allowance), the host time echoed exactly, the device clock increasing and, where these exchanges
    bound its rate against the host's, within ±1 % of it; the rate fitted over the whole run is
    reported, not judged."""
    p, o = c.probe, c.opts
    start_s = time.monotonic()
    n0 = len(p.sync_spans)
    mark = p.mark()
    sent = 20
    for _ in range(sent):
        before = len(p.sync_spans)
        p.sync()
        deadline = time.monotonic() + 0.1
        while len(p.sync_spans) == before and time.monotonic() < deadline:
            time.sleep(0.0005)
        time.sleep(0.005)
    time.sleep(0.05)
    rtts = np.array([t1 - t0 for t0, t1 in p.sync_spans[n0:]])
    dev = [rx.device_s for rx in p.since(mark) if isinstance(rx.msg, fp.TimeSyncResponse)]
    problems = Problems()
    # The device clock's rate against the host's, bounded by the newest exchanges (these and those
    # before them; each stamp lies between its request's send and its answer's receipt): judged
    # only where the bounds exclude the ±1 % every rate of the spec is judged to, so a host that
    # delayed them widens the bounds and cannot make a good clock fail; a device whose clock lagged
    # while its host stalled (a virtual one) is the host's doing if it stalled that long.
    rate_lo, rate_hi = p.clock.drift_bounds
    first_s, last_s = p.clock.span
    if rate_lo > 1 + RATE_TOLERANCE or rate_hi < 1 - RATE_TOLERANCE:
        off = rate_lo - 1 if rate_lo > 1 else 1 - rate_hi
        problems.append(
            f"the device clock runs {rate_lo:.4f}–{rate_hi:.4f}× the host's over {last_s - first_s:.1f} s "
            f"(a microsecond counter: ± {RATE_TOLERANCE:.0%})",
            worst_s=off * (last_s - first_s),
        )
    answered = len(dev)
    if answered < sent:  # each waited for 100 ms: a host stalled that long misses its answer
        problems.append(f"{answered}/{sent} answered", worst_s=0.1)
    if p.sync_echo_errors:
        problems.append(f"{p.sync_echo_errors} responses echo a host time never sent")
    if any(b < a for a, b in itertools.pairwise(dev)):
        problems.append("device time not increasing")
    limit_s = ACK_LIMIT_S + o.host_allowance_s
    p99 = float(np.percentile(rtts, 99)) if len(rtts) else math.nan
    p50 = float(np.percentile(rtts, 50)) if len(rtts) else math.nan
    if not p50 <= limit_s:  # the median: 20 exchanges' p99 is their worst, a hiccup of the host
        # the host's doing only if it stalled, by the excess, in every exchange over the limit
        late = [(t0, t1, t1 - t0 - limit_s) for t0, t1 in p.sync_spans[n0:] if t1 - t0 > limit_s]
        problems.append(f"round trip median {ms(p50)}", events=late)
    drift = p.clock.drift  # reported, not judged: a virtual device's clock wanders with its host's load
    return Outcome(
        not problems,
        round(p50 * 1e3, 3) if math.isfinite(p50) else None,
        f"all answered, echo exact, device time increasing at 1 ± {RATE_TOLERANCE:g} of the host's rate, "
        f"round trip median ≤ {limit_s * 1e3:g} ms",
        unit="ms",
        detail=f"round trip p50 {ms(p50)}, p99 {ms(p99)}; clock rate {drift:.6f} from {p.clock.samples} "
        f"exchanges (the newest {p.clock.points} bound it to {rate_lo:.4f}–{rate_hi:.4f}); "
        + "; ".join(problems),
        host=problems.demand(),
        window=(min(first_s, start_s), time.monotonic()) if math.isfinite(first_s) else None,
    )
