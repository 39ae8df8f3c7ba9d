"""What the suite measures from a stretch of received frames: telemetry samples on the device clock
(indices unwrapped through SampleClock), loss counts, and least-squares fits of the commanded waves.

Nothing here touches a link: each function takes the received messages and returns numbers, so a
check reads as "record, then judge".
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

import firmware_protocol as fp
from hal.conformance.probe import Rx

__all__ = ["Trace", "decode_telemetry", "fit_decay", "fit_phases", "fit_wave_phases", "status_rate"]

FloatArray = NDArray[np.float64]
SEQ_BEHIND = 16  # a frame may arrive at most this many samples late
FIELDS = 4  # a sample's values per servo: position, command, flags, current


@dataclass(frozen=True, slots=True)
class Trace:
    """Telemetry samples, one row per sample index k (NaN / -1 where a servo's frame is missing)."""

    k: NDArray[np.int64]  # (N,)
    time_s: FloatArray  # (N,) device clock, from the SampleClock before the sample
    host_s: FloatArray  # (N,) host time the sample's first frame arrived
    position_mm: FloatArray  # (N, S)
    command_mm: FloatArray  # (N, S)
    flags: NDArray[np.int64]  # (N, S)
    received: list[int]  # frames per servo
    duplicates: list[int]  # frames of a (k, servo) already seen
    clocks: list[tuple[int, float]] = field(default_factory=list)  # SampleClock (index, device s)
    unanchored: int = 0  # frames before any SampleClock
    # frames whose seq put them on a sample already held, with other values, where the next
    # SampleClock shows that samples were skipped: not the device sending a sample twice but frames
    # the 8-bit seq cannot place after a gap of 240 samples or more (frames the host did not read in
    # time, dropped by a device's full buffer). Their samples count as lost too (holes).
    misplaced: list[int] = field(default_factory=list)
    # such frames after the last SampleClock, which no later one has yet explained either way
    unresolved: list[int] = field(default_factory=list)
    current_a: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))  # (N, S)

    @property
    def lost(self) -> list[int]:
        """Samples missing per servo between the first and the last sample seen."""
        return [int(np.sum(self.flags[:, s] < 0)) for s in range(self.flags.shape[1])]

    def lacks(self, s: int, flag: fp.ServoFlags) -> NDArray[np.bool_]:
        """Samples of servo `s` received without `flag` (missing samples are neither)."""
        f = self.flags[:, s]
        out: NDArray[np.bool_] = (f >= 0) & ((f & int(flag)) == 0)
        return out

    def command_moved_mm(self, s: int) -> float:
        """How far servo `s`'s command moved over the trace: the span of its samples (0 without)."""
        x = self.command_mm[:, s]
        x = x[np.isfinite(x)]
        return float(np.ptp(x)) if len(x) else 0.0

    def has(self, s: int, flag: fp.ServoFlags) -> NDArray[np.bool_]:
        f = self.flags[:, s]
        out: NDArray[np.bool_] = (f >= 0) & ((f & int(flag)) != 0)
        return out

    @property
    def longest_gap(self) -> list[int]:
        """The longest run of consecutive missing samples per servo (a stall, not a lone lost frame)."""
        out = []
        for s in range(self.flags.shape[1]):
            run = best = 0
            for missing in self.flags[:, s] < 0:
                run = run + 1 if missing else 0
                best = max(best, run)
            out.append(best)
        return out

    def switch(self, s: int, flag: fp.ServoFlags, on: bool) -> tuple[int, int] | None:
        """Rows (last before, first after) around the first sample of servo `s` whose `flag` is set
        (`on`) or clear (not `on`); None if it never is. A lost frame widens the interval."""
        valid = self.flags[:, s] >= 0
        state = ((self.flags[:, s] & int(flag)) != 0) == on
        hits = np.flatnonzero(valid & state)
        if not len(hits):
            return None
        first = int(hits[0])
        before = np.flatnonzero(valid[:first])
        return (int(before[-1]) if len(before) else -1), first

    def between(self, t0_s: float, t1_s: float) -> Trace:
        """The samples with t0 ≤ time < t1."""
        return self._select((self.time_s >= t0_s) & (self.time_s < t1_s))

    def arrived_within(self, h0_s: float, h1_s: float) -> Trace:
        """The samples whose first frame arrived at host time h0 ≤ t ≤ h1."""
        return self._select((self.host_s >= h0_s) & (self.host_s <= h1_s))

    def arrived_from(self, host_s: float) -> Trace:
        """The samples whose first frame arrived at or after host time `host_s`."""
        return self._select(self.host_s >= host_s)

    def _select(self, sel: NDArray[np.bool_]) -> Trace:
        return Trace(
            self.k[sel],
            self.time_s[sel],
            self.host_s[sel],
            self.position_mm[sel],
            self.command_mm[sel],
            self.flags[sel],
            self.received,
            self.duplicates,
            self.clocks,
            self.unanchored,
            self.misplaced,
            self.unresolved,
            self.current_a[sel],
        )


def _same(held: Sequence[float], values: Sequence[float]) -> bool:
    """The same sample's values, NaN equal to NaN."""
    return all(a == b or (math.isnan(a) and math.isnan(b)) for a, b in zip(held, values, strict=True))


def decode_telemetry(rxs: Sequence[Rx], rate_hz: float, n_servos: int) -> Trace:
    """The telemetry in `rxs`, indexed by full sample index and timed by the SampleClocks among them."""
    anchors: list[tuple[int, float]] = []
    rows: dict[int, list[float]] = {}
    host: dict[int, float] = {}
    received = [0] * n_servos
    duplicates = [0] * n_servos
    misplaced = [0] * n_servos
    clashes = [0] * n_servos
    last_k: int | None = None
    unanchored = 0
    for rx in rxs:
        msg = rx.msg
        if isinstance(msg, fp.SampleClock):
            if anchors and msg.sample_index < anchors[-1][0]:
                # telemetry restarted: what came before belongs to another count
                anchors, rows, host, last_k = [], {}, {}, None
                received, duplicates, misplaced = [0] * n_servos, [0] * n_servos, [0] * n_servos
                clashes = [0] * n_servos
            # Frames since the last SampleClock that landed on a sample already held, with other
            # values: misplaced if this SampleClock shows samples were skipped (a gap the 8-bit seq
            # could not bridge), else the device repeated a seq (duplicates).
            gap = last_k is not None and msg.sample_index - 1 > last_k
            into = misplaced if gap else duplicates
            for s in range(n_servos):
                into[s] += clashes[s]
            clashes = [0] * n_servos
            anchors.append((msg.sample_index, rx.device_s))
            if last_k is None or msg.sample_index - 1 > last_k:
                last_k = msg.sample_index - 1
        elif isinstance(msg, fp.Telemetry):
            if last_k is None:
                unanchored += 1
                continue
            if msg.servo >= n_servos:
                continue
            delta = (msg.seq - last_k) % 256
            if delta >= 256 - SEQ_BEHIND:
                delta -= 256
            k = last_k + delta
            last_k = max(last_k, k)
            row = rows.setdefault(k, [math.nan] * (FIELDS * n_servos))
            host.setdefault(k, rx.host_s)
            base = FIELDS * msg.servo
            values = (msg.position_mm, msg.command_mm, float(int(msg.flags)), msg.current_a)
            if not math.isnan(row[base + 2]):
                if _same(row[base : base + FIELDS], values):
                    duplicates[msg.servo] += 1
                else:
                    clashes[msg.servo] += 1
                continue
            row[base : base + FIELDS] = values
            received[msg.servo] += 1
    if not rows:
        empty = np.zeros((0, n_servos))
        return Trace(
            np.zeros(0, np.int64),
            np.zeros(0),
            np.zeros(0),
            empty,
            empty,
            np.zeros((0, n_servos), np.int64),
            received,
            duplicates,
            anchors,
            unanchored,
            misplaced,
            clashes,
            empty,
        )
    k_arr = np.arange(min(rows), max(rows) + 1, dtype=np.int64)
    data = np.full((len(k_arr), n_servos, FIELDS), np.nan)
    host_arr = np.full(len(k_arr), np.nan)
    for k, row in rows.items():
        data[k - k_arr[0]] = np.array(row).reshape(n_servos, FIELDS)
        host_arr[k - k_arr[0]] = host[k]
    idx = np.array([a[0] for a in anchors], dtype=np.int64)
    dev = np.array([a[1] for a in anchors])
    which = np.clip(np.searchsorted(idx, k_arr, side="right") - 1, 0, len(idx) - 1)
    time_s = dev[which] + (k_arr - idx[which]) / rate_hz
    flags = np.where(np.isnan(data[:, :, 2]), -1, np.nan_to_num(data[:, :, 2])).astype(np.int64)
    return Trace(
        k_arr,
        time_s,
        host_arr,
        data[:, :, 0],
        data[:, :, 1],
        flags,
        received,
        duplicates,
        anchors,
        unanchored,
        misplaced,
        clashes,
        data[:, :, 3],
    )


def fit_phases(
    trace: Trace, t0_s: float, frequency_hz: float, alpha_per_s: float
) -> tuple[list[float], list[float]]:
    """Each servo's phase (degrees) and amplitude (mm) in the commanded positions of `trace`, for an
    oscillator started from rest at `t0_s`: x = g(τ)·A·cos(2πfτ + p) + u + v·e^(−ατ), g = 1 − e^(−ατ)
    (the soft start of eq. 12 at D = 0.5), fitted by linear least squares in A·cos p, A·sin p, u, v."""
    return fit_wave_phases(trace.time_s, trace.command_mm, t0_s, frequency_hz, alpha_per_s)


def fit_wave_phases(
    time_s: FloatArray, command_mm: FloatArray, t0_s: float, frequency_hz: float, alpha_per_s: float
) -> tuple[list[float], list[float]]:
    """`fit_phases` on bare arrays: sample times (N) and commanded positions (N, servos)."""
    phases, amps, _ = fit_wave(time_s, command_mm, t0_s, frequency_hz, alpha_per_s)
    return phases, amps


def fit_wave(
    time_s: FloatArray, command_mm: FloatArray, t0_s: float, frequency_hz: float, alpha_per_s: float
) -> tuple[list[float], list[float], list[float]]:
    """`fit_wave_phases` and each servo's RMS residual (mm) of the fit: what of the commanded wave is
    not the soft-started sinusoid (a wave of another shape leaves its harmonics here)."""
    tau = time_s - t0_s
    w = 2 * math.pi * frequency_hz
    env = np.exp(-alpha_per_s * tau)
    g = 1.0 - env
    phases, amps, residuals = [], [], []
    for s in range(command_mm.shape[1]):
        x = command_mm[:, s]
        ok = np.isfinite(x)
        if ok.sum() < 8:
            phases.append(math.nan)
            amps.append(math.nan)
            residuals.append(math.nan)
            continue
        basis = np.column_stack([g * np.cos(w * tau), g * np.sin(w * tau), np.ones_like(tau), env])[ok]
        coef, *_ = np.linalg.lstsq(basis, x[ok], rcond=None)
        c, sn = float(coef[0]), float(coef[1])
        phases.append(math.degrees(math.atan2(-sn, c)) % 360.0)
        amps.append(math.hypot(c, sn))
        residuals.append(float(np.sqrt(np.mean((basis @ coef - x[ok]) ** 2))))
    return phases, amps, residuals


def fit_decay(
    trace: Trace, t0_s: float, frequency_hz: float, t_ref_s: float, phases_deg: Sequence[float]
) -> tuple[list[float], list[float]]:
    """Each servo's decay rate α (1/s) and the fit's RMS residual (mm) in the commanded positions
    after a Stop at `t0_s`, the oscillator's phase running on from `phases_deg` at `t_ref_s`:
    x = u + B·e^(−α(t − t0))·cos(2πf(t − t_ref) + p). α is found on a log grid refined by golden
    section; u and B by linear least squares for each α."""
    tau = trace.time_s - t0_s
    w = 2 * math.pi * frequency_hz
    alphas, residuals = [], []
    for s in range(trace.command_mm.shape[1]):
        x = trace.command_mm[:, s]
        ok = np.isfinite(x)
        t, xs = tau[ok], x[ok]
        wave = np.cos(w * (trace.time_s[ok] - t_ref_s) + math.radians(phases_deg[s]))
        if len(t) < 8:
            alphas.append(math.nan)
            residuals.append(math.nan)
            continue

        def rms(alpha: float, t: FloatArray = t, xs: FloatArray = xs, wave: FloatArray = wave) -> float:
            basis = np.column_stack([np.exp(-alpha * t) * wave, np.ones_like(t)])
            coef, *_ = np.linalg.lstsq(basis, xs, rcond=None)
            return float(np.sqrt(np.mean((basis @ coef - xs) ** 2)))

        grid = np.logspace(-2, 3, 120)
        errs = [rms(a) for a in grid]
        i = int(np.argmin(errs))
        lo, hi = math.log(grid[max(i - 1, 0)]), math.log(grid[min(i + 1, len(grid) - 1)])
        ratio = (math.sqrt(5) - 1) / 2
        for _ in range(40):
            a, b = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
            if rms(math.exp(a)) < rms(math.exp(b)):
                hi = b
            else:
                lo = a
        best = math.exp((lo + hi) / 2)
        alphas.append(best)
        residuals.append(rms(best))
    return alphas, residuals


def status_rate(rxs: Sequence[Rx], rate_hz: float, n_servos: int) -> tuple[float, int]:
    """Status messages per second of device time over `rxs`, and how many were sent (by their seq):
    from the first Status to the last, timed by the telemetry samples that arrived between them
    (a link delivers a device's frames in the order sent, so a Status came after the sample before
    it), which a host's late reading or a device's slow clock cannot skew; from the first
    SampleClock on (the samples before it have no index). NaN, 0 without two Status after it."""
    clocks = [i for i, rx in enumerate(rxs) if isinstance(rx.msg, fp.SampleClock)]
    if not clocks:
        return math.nan, 0
    at = [i for i, rx in enumerate(rxs) if isinstance(rx.msg, fp.Status) and i > clocks[0]]
    if len(at) < 2:
        return math.nan, 0
    anchor = max(i for i in clocks if i < at[0])
    first = decode_telemetry(rxs[anchor : at[0]], rate_hz, n_servos)
    last = decode_telemetry(rxs[anchor : at[-1]], rate_hz, n_servos)
    if not len(first.k) or not len(last.k) or last.k[-1] <= first.k[-1]:
        return math.nan, 0
    sent = 0
    for a, b in itertools.pairwise(at):
        prev, cur = rxs[a].msg, rxs[b].msg
        assert isinstance(prev, fp.Status) and isinstance(cur, fp.Status)
        sent += (cur.seq - prev.seq) % 256  # Status.seq counts every Status sent
    return sent * rate_hz / float(last.k[-1] - first.k[-1]), sent
