"""What a Start does with staged targets beyond the first start from rest: they are read at the
commit, not at the Ack, and a phase difference changed while running is reached through the
coupling term of the waveform's equations, as the host's reference oscillator reaches it.
"""

from __future__ import annotations

import math
import time

import numpy as np

from firmware_protocol.waveform import Oscillator, ServoWave
from hal.conformance.context import PHASE_LIMIT_DEG, Context, Outcome, Wave, skip, wrap_deg
from hal.conformance.host import Problems
from hal.conformance.trace import fit_phases, fit_wave_phases

__all__ = ["check_coupling", "check_staged_at_commit"]

COMMIT_LEAD_S = 0.4  # a deferred Start this far ahead: room to stage again between its Ack and its time
RESTAGE_MARGIN_S = 0.1  # the restaging must be done this long before the commit to be judged
SETTLE_TAUS = 5.0  # the amplitude within e^-5 of its target
AMPLITUDE_TOLERANCE = 0.025  # of the first staging's amplitude: 5 % of the half
COUPLING_PER_S = 2.0  # k on every servo: the phase error decays at 2k = 4/s
COUPLING_STEP_DEG = 60.0  # how far servo 1's staged phase moves
COUPLING_LEAD_S = 0.3  # the retarget is a Start this far ahead of the device clock
COUPLING_WINDOWS = 4  # cycles fitted after the retarget (the last centred 3.5 cycles on: e^-7 of 60°)
COUPLING_LIMIT_DEG = 1.0  # the device's phase difference from the reference's, per cycle


def check_staged_at_commit(c: Context) -> Outcome:
    """A Start 0.4 s ahead; between its Ack and its time, every servo's wave staged again at half
    the amplitude: the run that commits is the half one (the staged values are read at the commit),
    the commanded waves fitted one cycle 5/α after the start at 0.5 ± 0.025 of the first staging.
    Then stopped, and started again with nothing staged anew: the half wave again (staging persists
    until replaced: a later Start commits it again)."""
    p = c.probe
    assert c.wave is not None
    w = c.wave
    period_s = 1.0 / w.frequency_hz
    c.recover_idle()
    c.stage()
    t0_s, mark, ans = c.start_at(COMMIT_LEAD_S)
    half = Wave(round(w.amplitude_mm / 2, 2), w.frequency_hz, w.alpha_per_s, w.coupling_per_s, w.phases_deg)
    staged = c.stage(half)
    restaged_host_s = time.monotonic()
    restaged_s = p.device_now_s()
    settle_s = SETTLE_TAUS / w.alpha_per_s
    c.sleep_until_device(t0_s + settle_s + period_s + 0.05)
    time.sleep(0.05)
    window = c.trace(mark).between(t0_s + settle_s, t0_s + settle_s + period_s)
    c.recover_idle()
    c.run = None
    _, amps = fit_phases(window, t0_s, w.frequency_hz, w.alpha_per_s)
    ratio = [a / w.amplitude_mm for a in amps]
    # again, with nothing staged since: what was staged is committed again
    t2_s, mark2, again = c.start_at(0.2)
    c.sleep_until_device(t2_s + settle_s + period_s + 0.05)
    time.sleep(0.05)
    window2 = c.trace(mark2).between(t2_s + settle_s, t2_s + settle_s + period_s)
    c.recover_idle()
    _, amps2 = fit_phases(window2, t2_s, w.frequency_hz, w.alpha_per_s)
    ratio2 = [a / w.amplitude_mm for a in amps2]
    problems = Problems()
    if not ans.acked:
        problems.append(f"the deferred Start: {ans.describe()} (expected Ack)")
    if not all(a.acked for a in staged):
        problems.append("the staging between the Ack and the commit was refused")
    late_s = restaged_s - (t0_s - RESTAGE_MARGIN_S)
    if late_s > 0:  # the restaging may have missed the commit: what it shows cannot be judged
        problems.append(
            f"the restaging ended only {(t0_s - restaged_s) * 1e3:.0f} ms before the commit",
            events=[(ans.sent_s, restaged_host_s, late_s)],
        )
    elif not all(abs(r - 0.5) <= AMPLITUDE_TOLERANCE for r in ratio):
        problems.append(
            f"amplitudes {', '.join(f'{r:.3f}' for r in ratio)} of the first staging (0.5: what was staged "
            "when the Start committed)"
        )
    if not again.acked:
        problems.append(f"a Start with the staging kept: {again.describe()} (expected Ack: staging persists)")
    elif not all(abs(r - 0.5) <= AMPLITUDE_TOLERANCE for r in ratio2):
        problems.append(
            f"started again with nothing staged anew: amplitudes {', '.join(f'{r:.3f}' for r in ratio2)} "
            "of the first staging (0.5: the staging persists)"
        )
    return Outcome(
        not problems,
        round(max(abs(r - 0.5) for r in ratio), 3) if ratio and all(map(math.isfinite, ratio)) else None,
        f"the amplitude staged at the commit: 0.5 ± {AMPLITUDE_TOLERANCE} of the first",
        detail="; ".join(problems)
        or f"amplitudes {', '.join(f'{r:.3f}' for r in ratio)} of the first staging, then "
        f"{', '.join(f'{r:.3f}' for r in ratio2)} started again",
        host=problems.demand(),
    )


def _reference(
    c: Context, coupled: Wave, moved: Wave, t0_s: float, t1_s: float, start_mm: list[float], end_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """The host's reference oscillator (firmware_protocol.waveform) at the device's control period:
    started from rest at `t0_s` at `start_mm`, retargeted to `moved` at the first tick from `t1_s`;
    its tick times and commanded positions (mm) up to `end_s`."""
    dt = (c.timing.control_period_us if c.timing is not None else 1000) * 1e-6

    def waves(w: Wave) -> list[ServoWave | None]:
        return [
            ServoWave(
                amplitude_m=w.amplitude_mm * 1e-3,
                frequency_hz=w.frequency_hz,
                phase_deg=w.phases_deg[s % len(w.phases_deg)],
                coupling_per_s=w.coupling_per_s,
                alpha_per_s=w.alpha_per_s,
            )
            for s in range(c.n)
        ]

    osc = Oscillator(c.n)
    osc.start(waves(coupled), np.array(start_mm) * 1e-3)
    n1 = math.ceil((t1_s - t0_s) / dt - 1e-9)
    n2 = math.ceil((end_s - t0_s) / dt)
    before = osc.run(n1, dt)
    osc.retarget(waves(moved))
    after = osc.run(n2 - n1, dt)
    times = t0_s + dt * np.arange(1, n2 + 1)
    return times, np.vstack([before, after]) * 1e3


def check_coupling(c: Context) -> Outcome:
    """Running from IDLE with coupling k = 2/s on every servo (locked: the term is zero), servo 1's
    staged phase moved 60° and committed by a Start 0.3 s ahead: over each of the next three cycles,
    the phase difference of the commanded waves (fitted per cycle) equals the host's reference
    oscillator's (eq. 12's coupling, an explicit Euler step at the device's control period, fitted
    the same way) within 1°, and the last cycle's is the new staged difference within 0.5°."""
    assert c.wave is not None
    w = c.wave
    if c.n < 2:
        return skip("one servo: no phase difference to couple")
    period_s = 1.0 / w.frequency_hz
    coupled = Wave(w.amplitude_mm, w.frequency_hz, w.alpha_per_s, COUPLING_PER_S, w.phases_deg)
    phases = tuple(
        (w.phases_deg[s % len(w.phases_deg)] + (COUPLING_STEP_DEG if s == 1 else 0.0)) % 360.0
        for s in range(c.n)
    )
    moved = Wave(w.amplitude_mm, w.frequency_hz, w.alpha_per_s, COUPLING_PER_S, phases)
    c.recover_idle()
    run = c.start_run(wave=coupled)
    if run is None:
        return Outcome(False, None, "", detail="the oscillator did not start")
    c.stage(moved)
    t1_s, _, ans = c.start_at(COUPLING_LEAD_S)
    end_s = t1_s + COUPLING_WINDOWS * period_s
    c.sleep_until_device(end_s + 0.05)
    time.sleep(0.05)
    tr = c.trace(run.mark)
    c.recover_idle()
    c.run = None
    first = tr.between(run.t0_s, run.t0_s + 0.01)
    start_mm = [float(first.command_mm[0, s]) if len(first.k) else 0.0 for s in range(c.n)]
    ref_t, ref_x = _reference(c, coupled, moved, run.t0_s, t1_s, start_mm, end_s + 0.01)
    problems = []
    if not ans.acked:
        problems.append(f"the retargeting Start: {ans.describe()} (expected Ack)")
    rows = []
    for j in range(COUPLING_WINDOWS):
        lo, hi = t1_s + j * period_s, t1_s + (j + 1) * period_s
        win = tr.between(lo, hi)
        dev, _ = fit_phases(win, run.t0_s, w.frequency_hz, w.alpha_per_s)
        sel = (ref_t >= lo) & (ref_t < hi)
        ref, _ = fit_wave_phases(ref_t[sel], ref_x[sel], run.t0_s, w.frequency_hz, w.alpha_per_s)
        rows.append((wrap_deg(dev[1] - dev[0]), wrap_deg(ref[1] - ref[0])))
    errors = [abs(wrap_deg(d - r)) for d, r in rows]
    worst = max(errors, default=math.nan)
    if not worst <= COUPLING_LIMIT_DEG:
        problems.append(
            "phase difference per cycle "
            + ", ".join(f"{d:.1f}°" for d, _ in rows)
            + " against the reference's "
            + ", ".join(f"{r:.1f}°" for _, r in rows)
        )
    target = wrap_deg(phases[1] - phases[0])
    if rows and not abs(wrap_deg(rows[-1][0] - target)) <= PHASE_LIMIT_DEG:
        problems.append(f"the last cycle's difference {rows[-1][0]:.2f}°, not the staged {target:.2f}°")
    return Outcome(
        not problems,
        round(worst, 3) if math.isfinite(worst) else None,
        f"≤ {COUPLING_LIMIT_DEG}° from the reference oscillator each cycle; the staged difference at the end",
        unit="°",
        detail="; ".join(problems)
        or "phase difference per cycle " + ", ".join(f"{d:.2f}° (reference {r:.2f}°)" for d, r in rows),
    )
