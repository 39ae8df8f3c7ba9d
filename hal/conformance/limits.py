"""The limits a device enforces on itself: commands clipped to the travel and the speed limit (flag
LIMITED), and a current above its limit latched as Fault OVERCURRENT. Each check lowers a limit
through ConfigureLimits, as a bench user can, drives the device past it, and restores the device's
own maxima (`DeviceLimits`) before it returns.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

import firmware_protocol as fp
from hal.conformance.context import RAW_MM, Context, F, Outcome, S, skip
from hal.conformance.trace import FloatArray, Trace

__all__ = ["check_clipping", "check_overcurrent", "held_where_measured"]

CLIP_SPEED_MM_S = 20.0  # the lowered speed limit: a 1.5 mm step takes 75 ms, 75 samples at 1 kHz
CLIP_STEP_MM = 1.5  # the step inside the travel, clipped by speed alone
CLIP_ROOM_MM = 3.0  # the lowered travel: this far beyond where the servo holds
CLIP_BEYOND_MM = 2.0  # the Setpoint past the lowered travel
SPEED_WINDOW_S = 0.010  # the speed is judged over this much device time (ten samples at 1 kHz)
LIMITED_SHARE = 0.9  # of the samples a limit clips, at least this share flagged LIMITED
CURRENT_SHARE = 0.5  # the lowered current limit: this share of what the servo draws running
OVERCURRENT_WAIT_S = 2.0  # after the Start, the longest the suite waits for the Fault


def _restore(c: Context, servos: range) -> list[str]:
    """Each servo's limits back at the device's own maxima; what refused. Refused as latched (a
    fault during the check: a watchdog a stalled host let trip), again once out of the latch, so
    that no later check runs inside the lowered limits."""
    out = []
    for s in servos:
        ans = c.configure_limits(s)
        if ans.nack(fp.NackCode.FAULT_LATCHED):
            c.recover_idle()
            ans = c.configure_limits(s)
        if not isinstance(ans.reply, fp.Ack):
            out.append(f"restoring servo {s}'s limits: {ans.describe()}")
    return out


@dataclass(frozen=True, slots=True)
class _Plan:
    """One servo's clipping run: from `hold` a step to `inside` (speed-limited), then a Setpoint at
    `beyond`, past the lowered `travel` on the side `sign`."""

    hold: float
    sign: float
    travel: float
    speed: float

    @property
    def inside(self) -> float:
        return round(self.hold + self.sign * CLIP_STEP_MM, 2)

    @property
    def beyond(self) -> float:
        return round(self.sign * (self.travel + CLIP_BEYOND_MM), 2)


def _fastest(t: FloatArray, x: FloatArray) -> float:
    """The fastest the command moved over any SPEED_WINDOW_S of device time (mm/s)."""
    ok = np.isfinite(x)
    t, x = t[ok], x[ok]
    if len(t) < 2:
        return math.nan
    j = np.searchsorted(t, t + SPEED_WINDOW_S * 0.999)
    keep = j < len(t)
    i, j = np.flatnonzero(keep), j[keep]
    if not len(i):
        return math.nan
    return float(np.max(np.abs(x[j] - x[i]) / (t[j] - t[i])))


def _judge_clip(tr: Trace, s: int, plan: _Plan) -> tuple[list[str], dict[str, float]]:
    """What servo `s`'s samples show against its plan: the speed, the travel and the flag."""
    x = tr.command_mm[:, s]
    limited = tr.has(s, F.LIMITED)
    seen = np.isfinite(x)
    problems: list[str] = []
    fastest = _fastest(tr.time_s, x)
    # the ramp to `inside`: from the first sample off the hold to the first one there
    off = np.flatnonzero(seen & (np.abs(x - plan.hold) > 0.05))
    at_inside = np.flatnonzero(seen & (np.abs(x - plan.inside) <= RAW_MM))
    reached = at_inside[at_inside > off[0]] if len(off) else at_inside[:0]
    if not len(off) or not len(reached):
        problems.append(f"servo {s}: the command never went {plan.hold:.2f} → {plan.inside:.2f} mm")
        return problems, {"fastest": fastest}
    ramp = np.arange(off[0] + 1, reached[0] - 1)
    # the hold at `inside`, before the Setpoint beyond the travel moved it on
    left = np.flatnonzero(seen & (np.arange(len(x)) > reached[0]) & (np.abs(x - plan.inside) > RAW_MM))
    settled = np.arange(reached[0] + 5, (left[0] if len(left) else len(x)) - 1)
    edge = plan.sign * plan.travel
    at_edge = np.flatnonzero(seen & (np.abs(x - edge) <= RAW_MM))
    furthest = float(np.nanmax(plan.sign * x))
    # 5 %: the samples are timed by the spec's t_k from their SampleClock, which a telemetry rate
    # off by a little (a rule of its own) stretches; a device that does not clip is many times over
    limit = plan.speed * 1.05 + RAW_MM / SPEED_WINDOW_S
    if not fastest <= limit:
        problems.append(
            f"servo {s}: moved {fastest:.1f} mm/s over {SPEED_WINDOW_S * 1e3:g} ms, "
            f"the speed limit {plan.speed:g} mm/s"
        )
    if furthest > plan.travel + RAW_MM:
        problems.append(f"servo {s}: commanded to {plan.sign * furthest:+.2f} mm, travel ±{plan.travel:g} mm")
    if not len(at_edge):
        problems.append(f"servo {s}: never commanded to the travel {edge:+.2f} mm (asked {plan.beyond:+.2f})")
    shares = {
        "ramp": float(np.mean(limited[ramp])) if len(ramp) else math.nan,
        "edge": float(np.mean(limited[at_edge])) if len(at_edge) else math.nan,
        "inside": float(np.mean(limited[settled])) if len(settled) else math.nan,
    }
    if len(ramp) and not shares["ramp"] >= LIMITED_SHARE:
        problems.append(f"servo {s}: LIMITED on {shares['ramp']:.0%} of the speed-clipped samples")
    if len(at_edge) and not shares["edge"] >= LIMITED_SHARE:
        problems.append(f"servo {s}: LIMITED on {shares['edge']:.0%} of the samples held at the travel")
    if len(settled) and shares["inside"] > 0:
        problems.append(f"servo {s}: LIMITED on {shares['inside']:.0%} of the samples inside both limits")
    return problems, {"fastest": fastest, **shares}


def _describe_clip(s: int, pl: _Plan, fig: dict[str, float]) -> str:
    def share(key: str) -> str:
        x = fig.get(key, math.nan)
        return f"{x:.0%}" if math.isfinite(x) else "—"

    return (
        f"servo {s}: {pl.hold:+.2f} → {pl.inside:+.2f} → {pl.beyond:+.2f} mm asked, travel ±{pl.travel:g}, "
        f"LIMITED on {share('ramp')} of the ramp, {share('edge')} at the travel, {share('inside')} inside"
    )


def check_clipping(c: Context) -> Outcome:
    """In DIRECT, with each servo's travel lowered to 3 mm beyond where it holds and its speed to
    20 mm/s: a Setpoint 1.5 mm away is reached no faster than the speed limit, one 2 mm past the
    travel stops at the travel, and Telemetry flags LIMITED while either clips and not once the
    command is inside both."""
    p = c.probe
    c.recover_idle()
    hold = c.held_mm()
    plans: dict[int, _Plan] = {}
    notes: list[str] = []
    for s in range(c.n):
        lim = c.limits[s]
        sign = 1.0 if hold[s] >= 0 else -1.0
        travel = round(abs(hold[s]) + CLIP_ROOM_MM, 2)
        if travel > lim.travel_mm:
            notes.append(f"servo {s} holds {hold[s]:+.2f} mm, {CLIP_ROOM_MM:g} mm from its travel: not tried")
            continue
        plans[s] = _Plan(hold[s], sign, travel, min(CLIP_SPEED_MM_S, 0.5 * lim.speed_mm_s))
    if not plans:
        return skip("; ".join(notes))
    refused = []
    for s, plan in plans.items():
        ans = c.configure_limits(s, travel_mm=plan.travel, speed_mm_s=plan.speed)
        if not isinstance(ans.reply, fp.Ack):
            refused.append(
                f"ConfigureLimits servo {s} (travel {plan.travel:g} mm, speed {plan.speed:g} mm/s): "
                f"{ans.describe()} (expected Ack: a limit may be lowered)"
            )
    mark = p.mark()
    seqs = dict.fromkeys(plans, 0)
    for stage_s, target in ((0.1, "hold"), (0.3, "inside"), (0.35, "beyond")):
        end = time.monotonic() + stage_s
        while time.monotonic() < end:
            for s, plan in plans.items():
                p.send(fp.Setpoint(servo=s, seq=seqs[s], position_mm=getattr(plan, target)))
                seqs[s] = (seqs[s] + 1) % 256
            time.sleep(0.01)
    time.sleep(0.05)
    tr = c.trace(mark)
    p.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
    p.wait_state({S.IDLE}, 0.5)
    problems = refused + _restore(c, range(c.n))
    figures = {}
    for s, plan in plans.items():
        found, figures[s] = _judge_clip(tr, s, plan)
        problems += found
    c.recover_idle()
    fastest = max((f["fastest"] for f in figures.values() if math.isfinite(f["fastest"])), default=math.nan)
    return Outcome(
        not problems,
        round(fastest, 1) if math.isfinite(fastest) else None,
        f"≤ the lowered speed limit ({', '.join(f'{pl.speed:g}' for pl in plans.values())} mm/s), within the "
        "lowered travel, LIMITED only while clipped",
        unit="mm/s",
        detail="; ".join(problems + notes + [_describe_clip(s, pl, figures[s]) for s, pl in plans.items()]),
    )


def _unlatch_and_restore(c: Context, attempts: int = 3) -> list[str]:
    """Out of the over-current FAULT with servo 0's limits back at its maxima. ConfigureLimits is
    refused while latched, and a servo holding where a fault stopped it can draw more than the
    lowered limit (ClearFault refused while the cause persists, or FAULT again a tick after it):
    so EStop first (the motors unpowered, the current gone), then ClearFault once it has settled
    with the limits restored right behind it; again if the device latched before they were."""
    p = c.probe
    left: list[str] = []
    for _ in range(attempts):
        p.send(fp.EStop())
        p.wait_state({S.ESTOP}, 0.3)
        time.sleep(0.2)
        # the ClearFault and the limits back to back, not the limits after the ClearFault's Ack: a
        # device reads both before its next tick, and a loaded host cannot open a tick between them
        p.send(fp.ClearFault(seq=p.next_seq()))
        left = _restore(c, range(1))
        if not left:
            return []
    return left


def check_overcurrent(c: Context) -> Outcome:
    """Servo 0's current limit lowered to half of what it draws running the suite's wave: the
    device sends Fault OVERCURRENT (servo 0, the current in mA, above the limit), enters FAULT and
    holds (the command still); then out of it (`_unlatch_and_restore`) with the limits restored."""
    p = c.probe
    run = c.ensure_running(0.6)
    if run is None:
        return Outcome(False, None, "", detail="the suite's wave did not start")
    mark = p.mark()
    time.sleep(0.5)
    drawn = c.trace(mark).current_a[:, 0]
    drawn = np.abs(drawn[np.isfinite(drawn)])
    if not len(drawn) or float(np.percentile(drawn, 90)) < 0.002:
        c.recover_idle()
        return skip("servo 0's telemetry shows no current running the suite's wave: nothing to exceed")
    typical = float(np.percentile(drawn, 90))
    limit_a = max(0.001, round(CURRENT_SHARE * typical, 3))
    c.recover_idle()
    ans = c.configure_limits(0, current_a=limit_a)
    problems = []
    if not isinstance(ans.reply, fp.Ack):
        problems.append(f"ConfigureLimits servo 0 at {limit_a:g} A: {ans.describe()} (expected Ack)")
    mark_run = p.mark()
    started = c.start_run() is not None  # a device that faults at once may show no RUNNING
    fault = p.wait_for(
        lambda m: isinstance(m, fp.Fault) and m.code == fp.FaultCode.OVERCURRENT, OVERCURRENT_WAIT_S, mark_run
    )
    latched = p.wait_state({S.FAULT}, 0.2, since=mark_run)
    after = p.mark()
    time.sleep(0.15)
    tr_after = c.trace(after)
    tr_run = c.trace(mark_run, after)
    peak = float(np.nanmax(np.abs(tr_run.current_a[:, 0]))) if tr_run.current_a.size else math.nan
    if not started and fault is None:
        problems.append("the wave did not start, and no Fault OVERCURRENT came")
    if fault is None:
        problems.append(
            f"no Fault OVERCURRENT within {OVERCURRENT_WAIT_S:g} s of running with servo 0's limit at "
            f"{limit_a:g} A (its telemetry showed up to {peak:.3f} A)"
        )
    else:
        msg = fault.msg
        assert isinstance(msg, fp.Fault)
        if msg.servo != 0:
            problems.append(f"Fault OVERCURRENT names servo {msg.servo} (servo 0's limit was lowered)")
        if not msg.value >= round(limit_a * 1000):
            problems.append(f"Fault OVERCURRENT value {msg.value} mA, not above the {limit_a * 1e3:g} mA")
    if not latched:
        problems.append("no Status FAULT")
    notes = []
    tr_fault = c.trace(mark_run)
    for s in range(c.n if fault is not None else 0):  # the hold, after a fault that came
        problem, note = held_where_measured(tr_fault, s)
        problems += [problem] if problem else []
        notes += [note] if note else []
        moved = tr_after.command_moved_mm(s)
        if moved > 2 * RAW_MM:
            problems.append(f"servo {s}: the command moved {moved:.2f} mm after the fault (hold)")
        if np.any(tr_after.has(s, F.OSCILLATING)):
            problems.append(f"servo {s}: still OSCILLATING after the fault")
    problems += _unlatch_and_restore(c)
    c.recover_idle()
    value = fault.msg.value if fault is not None and isinstance(fault.msg, fp.Fault) else None
    return Outcome(
        not problems,
        value,
        f"Fault OVERCURRENT (servo 0) above the lowered {limit_a * 1000:g} mA, FAULT, holding",
        unit="mA",
        detail="; ".join(problems)
        or "; ".join(notes)
        + ("; " if notes else "")
        + f"running drew {typical * 1000:.0f} mA (90th percentile) on servo 0; the limit lowered to "
        f"{limit_a * 1000:g} mA; Fault OVERCURRENT {value} mA, FAULT, the servos held where they were",
    )


def held_where_measured(tr: Trace, s: int) -> tuple[str | None, str | None]:
    """A fault holds servo `s` where it is: its held command is the position measured as the fault
    came, not the command it was behind. "As it came" is the last sample before the FAULT flag or the
    first with it (a device may latch in the tick of either: the first FAULT sample's position is the
    one it read in the faulting tick); either is the measured position, within two raw units. Judged
    only where the command was further than twice that from both: (problem, note)."""
    sw = tr.switch(s, F.FAULT, True)
    if sw is None or sw[1] + 1 >= len(tr.k):
        return None, None
    before, after = sw
    measured = [float(tr.position_mm[before, s]), float(tr.position_mm[after, s])]
    commanded = float(tr.command_mm[before, s])
    held = float(np.nanmedian(tr.command_mm[after : after + 20, s]))
    tolerance = 2 * RAW_MM
    where = f"measured {measured[0]:.2f}–{measured[1]:.2f} mm as it came"
    if not min(abs(commanded - m) for m in measured) > 2 * tolerance:  # either reading holds there
        return None, f"servo {s} was on its command at the fault ({where}): where it is held is not judged"
    if min(abs(held - m) for m in measured) <= tolerance:
        return None, f"servo {s} held at {held:.2f} mm, {where} (commanded {commanded:.2f})"
    return (
        f"servo {s} held at {held:.2f} mm after the fault, {where} (commanded {commanded:.2f} mm): hold "
        "where it is, the measured position",
        None,
    )
