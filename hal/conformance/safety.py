"""What stops the robot: EStop on both servos, the watchdog, ClearFault after a fault, and ResetPlant
(a virtual device's) refused while running.
"""

from __future__ import annotations

import itertools
import math
import time

import numpy as np

import firmware_protocol as fp
from hal.conformance.context import (
    ACK_LIMIT_S,
    MAX_GAP_SAMPLES,
    RAW_MM,
    STATUS_HZ,
    STATUS_RATE_TOLERANCE,
    TRIP_EARLY_S,
    Context,
    F,
    Outcome,
    S,
    ms,
)
from hal.conformance.host import Problems
from hal.conformance.limits import held_where_measured
from hal.conformance.trace import status_rate

INFORMATIONAL = fp.FaultFlags.RESET | fp.FaultFlags.COMM  # latched bits that stop nothing

__all__ = [
    "check_clear_fault",
    "check_estop",
    "check_estop_any_length",
    "check_latched",
    "check_reset_plant",
    "check_watchdog",
    "check_watchdog_direct",
]

LATCHED_WATCH_TIMEOUTS = 3  # the heartbeat paused this many watchdog timeouts while latched


def _latched_detail(c: Context) -> tuple[int, str]:
    """The Nack FAULT_LATCHED detail the latest Status calls for: the FaultCode of its one latched
    bit (RESET and COMM are informational and do not count), 0 if several; and the bits, named."""
    st = c.status()
    bits = [f for f in fp.FaultFlags if st is not None and st.faults & f and f not in INFORMATIONAL]
    names = "|".join(f.name or "?" for f in bits) or "none"
    return (int(fp.FaultCode[str(bits[0].name)]) if len(bits) == 1 else 0), names


def _watchdog_fault(msg: fp.Message) -> bool:
    return isinstance(msg, fp.Fault) and msg.code == fp.FaultCode.WATCHDOG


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
    sent_e = p.send(fp.EStop())
    t_e = p.device_time(sent_e)
    in_estop = p.wait_state({S.ESTOP}, 0.5, since=mark)
    time.sleep(0.1)
    p.send(fp.EStop())  # already e-stopped: no second Fault
    time.sleep(0.15)
    refused = p.command(fp.ConfigureWatchdog, o.ack_wait_s, timeout_ms=500)
    rxs = p.since(mark)
    tr = c.trace(run.mark)
    tr = tr.between(t_e - 0.05, math.inf)
    problems = Problems()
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
        limit_s = ACK_LIMIT_S + o.host_allowance_s
        if not latency <= limit_s:
            problems.append(
                f"unpowered {ms(latency)} after the send",
                events=[(sent_e, sent_e + latency, latency - limit_s)],
            )
        elif latency < -(1.0 / c.telemetry_hz + TRIP_EARLY_S):
            # (the send's device time comes through the time syncs: on a loaded host that mapping
            # may put it up to TRIP_EARLY_S late, as the watchdog check allows; −3.1 ms was seen)
            # before it was sent: no device does that; its sample times or its clock are wrong
            problems.append(
                f"unpowered {ms(-latency)} before the send: the samples' times (SampleClock) and the "
                "device clock (TimeSync) disagree"
            )
    faults = [rx.msg for rx in rxs if isinstance(rx.msg, fp.Fault) and rx.msg.code == fp.FaultCode.ESTOP]
    if len(faults) != 1:
        problems.append(f"{len(faults)} Fault ESTOP for two EStops (one expected)")
    elif (faults[0].servo, faults[0].value) != (0xFF, 0):
        problems.append(f"Fault ESTOP servo {faults[0].servo} value {faults[0].value}")
    last = next((rx.msg for rx in reversed(rxs) if isinstance(rx.msg, fp.Status)), None)
    if not in_estop or last is None or last.state != S.ESTOP or not last.faults & fp.FaultFlags.ESTOP:
        problems.append("no Status ESTOP with the ESTOP bit")
    detail, bits = _latched_detail(c)
    if not refused.nack(fp.NackCode.FAULT_LATCHED, detail):
        problems.append(
            f"in ESTOP {refused.describe()} (expected Nack FAULT_LATCHED detail {detail}: latched {bits})"
        )
    c.recover_idle()
    return Outcome(
        not problems,
        round(latency * 1e3, 2) if math.isfinite(latency) else None,
        f"both unpowered in one sample ≤ {(ACK_LIMIT_S + o.host_allowance_s) * 1e3:g} ms after the send; "
        "one Fault ESTOP; latched",
        unit="ms",
        detail="; ".join(problems),
        host=problems.demand(),
    )


def check_estop_any_length(c: Context) -> Outcome:
    """An EStop frame with a payload (1 byte; an EStop has none) while running is an EStop all the
    same: ESTOP, one Fault ESTOP, every servo unpowered. Cleared afterwards."""
    p = c.probe
    run = c.ensure_running(settled_s=0.2)
    if run is None:
        return Outcome(False, None, "", detail="the oscillator did not start")
    mark = p.mark()
    p.send_raw(fp.EStop.ID, b"\x01")
    in_estop = p.wait_state({S.ESTOP}, 0.5, since=mark)
    time.sleep(0.05)
    rxs = p.since(mark)
    tr = c.trace(mark)
    problems = []
    if not in_estop:
        problems.append("no Status ESTOP after an EStop of 1 byte (it was dropped)")
    answered = [
        rx.msg for rx in rxs if isinstance(rx.msg, fp.Ack | fp.Nack) and rx.msg.command_id == fp.EStop.ID
    ]
    if answered:
        problems.append(f"the EStop was answered ({answered[0]!r}): an EStop is never answered")
    if sum(1 for rx in rxs if isinstance(rx.msg, fp.Fault) and rx.msg.code == fp.FaultCode.ESTOP) != 1:
        problems.append("not one Fault ESTOP")
    powered = [s for s in range(c.n) if tr.switch(s, F.ENABLED, False) is None]
    if powered:
        problems.append(f"servo(s) {powered} still powered")
    c.recover_idle()
    return Outcome(
        not problems,
        "e-stopped" if in_estop else "ignored",
        "ESTOP, one Fault ESTOP, every servo unpowered",
        detail="; ".join(problems),
    )


def check_watchdog_direct(c: Context) -> Outcome:
    """With the watchdog at 200 ms, in DIRECT (Setpoints at 100 Hz holding where the servos are):
    the heartbeat paused while the Setpoints go on trips it within timeout + two heartbeat periods
    of the last Heartbeat (on the device clock where the telemetry shows the servos leave DIRECT,
    else by the Fault's arrival; plus the host allowance; a Setpoint is not among what restarts
    the window), Fault WATCHDOG, FAULT latched. Leaves the device IDLE."""
    p, o = c.probe, c.opts
    timeout_s = o.watchdog_ms / 1000
    limit_hi = timeout_s + 2 * o.heartbeat_period_s + o.host_allowance_s
    c.recover_idle()
    p.command(fp.ConfigureWatchdog, o.ack_wait_s, timeout_ms=o.watchdog_ms)
    tr = c.trace(max(0, p.mark() - 1500))  # the latest samples: where the servos are commanded now
    hold = []
    for s in range(c.n):
        col = tr.command_mm[:, s]
        col = col[np.isfinite(col)]
        hold.append(round(float(col[-1]), 2) if len(col) else 0.0)
    seqs = [0] * c.n

    def setpoints() -> None:
        for s in range(c.n):
            p.send(fp.Setpoint(servo=s, seq=seqs[s], position_mm=hold[s]))
            seqs[s] = (seqs[s] + 1) % 256
        time.sleep(0.01)

    mark = p.mark()
    for _ in range(20):
        setpoints()
    in_direct = p.wait_state({S.DIRECT}, 0.1, since=mark)
    p.sync_now(5)
    mark = p.mark()
    h_last = p.heartbeat(False)
    t_hb = p.device_time(h_last)
    fault_rx = None
    deadline = time.monotonic() + 4 * timeout_s + 0.5
    while fault_rx is None and time.monotonic() < deadline:
        setpoints()
        fault_rx = next((rx for rx in p.since(mark) if _watchdog_fault(rx.msg)), None)
    p.heartbeat(True)
    problems = Problems()
    if not in_direct:
        problems.append("no Status DIRECT")
    # On the device clock where the telemetry shows it (the first sample with no servo DIRECT), as
    # the RUNNING watchdog check does: by the Fault's arrival, a virtual device running behind real
    # time on a loaded host seemed to trip 149 ms after the last Heartbeat (its clock 51 ms behind)
    trip_s = math.nan if fault_rx is None else fault_rx.host_s - h_last
    tr = c.trace(mark).between(t_hb, math.inf)
    idx = np.flatnonzero(np.logical_and.reduce([tr.lacks(s, F.DIRECT) for s in range(c.n)]))
    if fault_rx is not None and len(idx):
        trip_s = float(tr.time_s[idx[0]]) - t_hb
    if fault_rx is None:
        problems.append(f"no Fault WATCHDOG in DIRECT within {4 * timeout_s + 0.5:g} s, Setpoints streaming")
    elif not timeout_s - TRIP_EARLY_S <= trip_s <= limit_hi:
        problems.append(
            f"tripped {ms(trip_s)} after the last Heartbeat",
            events=[_trip_stall(h_last, trip_s, timeout_s, limit_hi, o.heartbeat_period_s)],
        )
    st = c.status()
    if fault_rx is not None and (st is None or st.state != S.FAULT or not st.faults & fp.FaultFlags.WATCHDOG):
        problems.append(f"not latched: Status {S(st.state).name if st else 'none'}")
    c.recover_idle()
    return Outcome(
        not problems,
        round(trip_s * 1e3, 1) if math.isfinite(trip_s) else None,
        f"tripped in DIRECT {timeout_s * 1e3:g}–{limit_hi * 1e3:g} ms after the last Heartbeat; latched",
        unit="ms",
        detail="; ".join(problems),
        host=problems.demand(),
    )


def _trip_stall(
    h_last: float, trip_s: float, timeout_s: float, limit_hi_s: float, heartbeat_s: float
) -> tuple[float, float, float]:
    """The host stall that would explain a watchdog trip outside its window (from, to, at least): a
    late one, a stall by the excess between the last Heartbeat and the trip seen; an early one, a
    Heartbeat sent a timeout less a period late in the timeout before the last."""
    if trip_s > limit_hi_s:
        return (h_last, h_last + trip_s, trip_s - limit_hi_s)
    return (h_last - 2 * timeout_s, h_last, timeout_s - heartbeat_s)


def _early_trip(
    c: Context, since: int, until: int, started: float, timeout_s: float, heartbeat_s: float
) -> tuple[str, list[tuple[float, float, float]] | None] | None:
    """A Fault WATCHDOG between `since` and `until` (record positions), before the heartbeat was
    paused: what to say, and the host stall that would explain it (the host's own Heartbeats, sent
    from `started` on, leaving a gap of a timeout less a period: a busy host), else None."""
    p = c.probe
    fault = next((rx for rx in p.since(since, until) if _watchdog_fault(rx.msg)), None)
    if fault is None:
        return None
    sent = [t for t in p.heartbeats_sent if started <= t <= fault.host_s]
    gaps = [(y - x, x, y) for x, y in itertools.pairwise(sent)]
    gap, a, b = max(gaps, default=(math.nan, started, fault.host_s))
    text = f"tripped before the heartbeat was paused (the host's Heartbeats at most {ms(gap)} apart)"
    # the host's doing only if its own Heartbeats left the device a timeout (less a period) of quiet
    return text, [(a, b, timeout_s - heartbeat_s)] if gap >= timeout_s - heartbeat_s else None


def check_watchdog(c: Context) -> Outcome:
    """With the watchdog at 200 ms: not armed in IDLE (no trip with the heartbeat paused for three
    timeouts); while running, the heartbeat paused trips it within timeout + two heartbeat periods
    (the servos stop, Fault WATCHDOG with the quiet ms); latched until cleared (still FAULT with the
    heartbeat back, acked commands Nacked FAULT_LATCHED). Leaves the device in FAULT."""
    p, o = c.probe, c.opts
    timeout_s = o.watchdog_ms / 1000
    hb_s = o.heartbeat_period_s
    limit_hi = timeout_s + 2 * hb_s
    problems = Problems()
    notes: list[str] = []
    c.recover_idle()
    p.command(fp.ConfigureWatchdog, o.ack_wait_s, timeout_ms=o.watchdog_ms)
    mark = p.mark()
    p.heartbeat(False)
    time.sleep(3 * timeout_s + 0.1)
    idle_rxs = p.since(mark)
    p.heartbeat(True)
    if any(_watchdog_fault(rx.msg) for rx in idle_rxs) or any(
        isinstance(rx.msg, fp.Status) and rx.msg.state != S.IDLE for rx in idle_rxs
    ):
        problems.append("tripped in IDLE")
    started = time.monotonic()
    run = c.start_run()
    if run is None:
        return Outcome(False, None, "", detail="; ".join([*problems, "the oscillator did not start"]))
    time.sleep(0.2)
    p.command(fp.ConfigureWatchdog, o.ack_wait_s, timeout_ms=o.watchdog_ms)
    p.sync_now(5)
    mark = p.mark()
    early = _early_trip(c, run.mark, mark, started, timeout_s, hb_s)
    if early is not None:  # it tripped with the heartbeat still going: nothing else to time
        text, events = early
        problems.append(text, events=events)
        c.run = None
        return Outcome(
            False, None, f"{timeout_s * 1e3:g}…{limit_hi * 1e3:g} ms (timeout + 2 heartbeat periods)",
            unit="ms", detail="; ".join(problems), host=problems.demand(),
        )  # fmt: skip
    h_last = p.heartbeat(False)
    t_hb = p.device_time(h_last)
    fault_rx = p.wait_for(_watchdog_fault, 4 * timeout_s + 0.5, mark)
    time.sleep(0.05)
    tr = c.trace(run.mark).between(t_hb, math.inf)
    idx = np.flatnonzero(np.logical_and.reduce([tr.lacks(s, F.OSCILLATING) for s in range(c.n)]))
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
        problems.append(
            f"tripped {ms(trip_s)} after the last Heartbeat",
            events=[_trip_stall(h_last, trip_s, timeout_s, limit_hi, hb_s)],
        )
    p.heartbeat(True)
    time.sleep(2 * timeout_s)
    st = c.status()
    if st is None or st.state != S.FAULT or not st.faults & fp.FaultFlags.WATCHDOG:
        problems.append(f"not latched: Status {S(st.state).name if st else 'none'} with the heartbeat back")
    # In FAULT every servo's FAULT flag, whichever the fault concerned (the watchdog: the device)
    latched = c.trace(run.mark).between(p.device_now_s() - 0.2, math.inf)
    unflagged = [s for s in range(c.n) if len(latched.k) and np.any(latched.lacks(s, F.FAULT))]
    if unflagged:
        problems.append(f"in FAULT, Telemetry without the FAULT flag on servo(s) {unflagged}")
    refused = p.command(fp.ConfigureWatchdog, o.ack_wait_s, timeout_ms=500)
    detail, bits = _latched_detail(c)
    if not refused.nack(fp.NackCode.FAULT_LATCHED, detail):
        problems.append(
            f"latched: {refused.describe()} (expected Nack FAULT_LATCHED detail {detail}: latched {bits})"
        )
    for s in range(c.n):  # held where each servo was measured as the watchdog stopped it
        problem, note = held_where_measured(c.trace(run.mark), s)
        if problem:
            problems.append(problem)
        elif note:
            notes.append(note)
    c.run = None
    return Outcome(
        not problems,
        round(trip_s * 1e3, 1) if math.isfinite(trip_s) else None,
        f"{timeout_s * 1e3:g}…{limit_hi * 1e3:g} ms (timeout + 2 heartbeat periods); "
        "latched; not armed in IDLE",
        unit="ms",
        detail="; ".join([*notes, *problems]),
        host=problems.demand(),
    )


def _latch(c: Context) -> fp.DeviceState | None:
    """The latched state the device is in (the watchdog's FAULT, left by `check_watchdog`), or an
    EStop's ESTOP where nothing is latched; None if neither could be had."""
    st = c.status()
    if st is not None and st.state in (S.FAULT, S.ESTOP):
        return S(st.state)
    c.probe.send(fp.EStop())
    return S.ESTOP if c.probe.wait_state({S.ESTOP}, 0.5) else None


def check_latched(c: Context) -> Outcome:
    """Latched (the watchdog's FAULT, or an EStop's ESTOP if nothing is latched): a Stop changes
    nothing; GetInfo is answered with DeviceInfo and a TimeSyncRequest with TimeSyncResponse; a
    Setpoint is ignored (no DIRECT, every command still); the watchdog is disarmed (the heartbeat
    paused for three timeouts: no Fault WATCHDOG); Status at the configured rate throughout, every
    one showing the latched state. Leaves the device latched, as it found it."""
    p, o = c.probe, c.opts
    latched = _latch(c)
    if latched is None:
        return Outcome(False, None, "", detail="could not latch a fault (no watchdog trip, EStop ignored)")
    hold = c.held_mm()
    mark = p.mark()
    p.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
    time.sleep(0.1)
    # The order of refusals: a bad field or length is named before the latch, and nothing is acted on
    p.send_raw(fp.ConfigureWatchdog.ID, bytes((0x4A,)) + (9).to_bytes(2, "little"))  # 9 ms: field 1
    p.send_raw(fp.ClearFault.ID, bytes((0x4B, 0x00)))  # 2 bytes: a wrong length (and no clearing)
    order_expected = {
        (fp.ConfigureWatchdog.ID, 0x4A): (fp.NackCode.BAD_VALUE, 1),
        (fp.ClearFault.ID, 0x4B): (fp.NackCode.BAD_VALUE, 0xFF),
    }
    time.sleep(0.1)
    info_mark = p.mark()
    p.send(fp.GetInfo())
    info = p.wait_for(lambda m: isinstance(m, fp.DeviceInfo), 0.5, info_mark)
    synced = math.isfinite(c.device_stamp())
    for seq in range(10):  # 100 ms of Setpoints 1 mm from where servo 0 holds
        p.send(fp.Setpoint(servo=0, seq=seq, position_mm=round(hold[0] + 1.0, 2)))
        time.sleep(0.01)
    p.heartbeat(False)
    time.sleep(LATCHED_WATCH_TIMEOUTS * o.watchdog_ms / 1000 + 0.05)
    p.heartbeat(True)
    time.sleep(0.05)
    rxs = p.since(mark)
    tr = c.trace(mark)
    problems = []
    others = sorted({S(rx.msg.state).name for rx in rxs if isinstance(rx.msg, fp.Status)} - {latched.name})
    if others:
        problems.append(f"left {latched.name}: Status {', '.join(others)} (after a Stop, a Setpoint)")
    if info is None:
        problems.append(f"GetInfo not answered in {latched.name}")
    if not synced:
        problems.append(f"TimeSyncRequest not answered in {latched.name}")
    if any(_watchdog_fault(rx.msg) for rx in rxs):
        problems.append(f"the watchdog tripped in {latched.name} (disarmed there)")
    answers = {(rx.msg.command_id, rx.msg.seq): rx.msg for rx in rxs if isinstance(rx.msg, fp.Ack | fp.Nack)}
    for (cid, seq), (code, detail) in order_expected.items():
        got = answers.get((cid, seq))
        if not isinstance(got, fp.Nack) or (got.error, got.detail) != (code, detail):
            said = (
                "nothing"
                if got is None
                else (
                    "Ack" if isinstance(got, fp.Ack) else f"Nack {fp.NackCode(got.error).name} {got.detail}"
                )
            )
            problems.append(
                f"in {latched.name}, a bad {fp.DECODERS[cid].__name__} answered {said} (expected Nack "
                f"{code.name} {detail}: a bad field or length comes before the latch)"
            )
    for s in range(c.n):
        if np.any(tr.has(s, F.DIRECT)):
            problems.append(f"servo {s}: DIRECT after a Setpoint in {latched.name}")
        moved = tr.command_moved_mm(s)
        if moved > 2 * RAW_MM:
            problems.append(f"servo {s}: the command moved {moved:.2f} mm while latched")
    rate, _ = status_rate(c.since_clock(mark), c.telemetry_hz, c.n)
    if not abs(rate / STATUS_HZ - 1) <= STATUS_RATE_TOLERANCE:
        problems.append(f"Status at {rate:.1f} Hz in {latched.name} ({STATUS_HZ} Hz configured)")
    return Outcome(
        not problems,
        latched.name,
        f"still {latched.name} after Stop and Setpoint; GetInfo, time sync served; no watchdog trip; "
        f"Status {STATUS_HZ} Hz",
        detail="; ".join(problems) or f"Status {rate:.1f} Hz on the device clock, every one {latched.name}",
    )


def check_clear_fault(c: Context) -> Outcome:
    """From a latched state (the watchdog's FAULT, or an EStop's): ClearFault is Acked, the device is
    IDLE with no fault bit; in RUNNING it is Acked, clears the bits and the oscillator runs on."""
    p, o = c.probe, c.opts
    if _latch(c) is None:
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
