"""The device clock against the host's, from time-sync exchanges: `ClockEstimate` (the session's
and the conformance probe's)."""

from __future__ import annotations

import math
from collections import deque

import numpy as np

__all__ = ["ClockEstimate"]


class ClockEstimate:
    """Device clock against host clock, device ≈ offset + drift × host, from time-sync exchanges.

    Each exchange gives (host midpoint, device time); the fit is least squares over the last 32,
    weighting out exchanges whose round trip is far above the best.
    """

    def __init__(self) -> None:
        self._points: deque[tuple[float, float, float]] = deque(maxlen=32)  # host_mid, device_s, rtt
        self.offset_s = 0.0
        self.drift = 1.0
        self.samples = 0

    def add(self, host_send_s: float, host_recv_s: float, device_s: float) -> None:
        self._points.append(((host_send_s + host_recv_s) / 2, device_s, host_recv_s - host_send_s))
        self.samples += 1
        pts = np.array(self._points)
        good = pts[pts[:, 2] <= 3 * pts[:, 2].min() + 2e-3]  # drop exchanges delayed on the way
        if len(good) < 3 or np.ptp(good[:, 0]) <= 0.05:
            good = pts
        if len(good) >= 2 and np.ptp(good[:, 0]) > 0.05:
            drift, offset = np.polyfit(good[:, 0] - good[0, 0], good[:, 1], 1)
            self.drift, self.offset_s = float(drift), float(offset - drift * good[0, 0])
        else:
            last = good[-1]
            self.offset_s = float(last[1] - self.drift * last[0])

    @property
    def points(self) -> int:
        """How many exchanges the fit and `drift_bounds` hold (the newest, at most 32)."""
        return len(self._points)

    @property
    def span(self) -> tuple[float, float]:
        """The host times (midpoints) of the oldest and newest exchange held; NaN with none."""
        if not self._points:
            return (math.nan, math.nan)
        mids = [p[0] for p in self._points]
        return (min(mids), max(mids))

    @property
    def drift_bounds(self) -> tuple[float, float]:
        """The rates the exchanges allow, whatever the delays were: each device time was stamped
        between its request's send and its answer's receipt (less the stamp's resolution `q`: a
        device may stamp the start of its control tick), so for exchanges i before j the rate lies
        within (dev_j − dev_i) / (recv_j − send_i + q) … (dev_j − dev_i) / (send_j − recv_i − q);
        the intersection over every pair, for the finest q of 0, 1 and 2 ms (the spec's control
        periods) the exchanges agree with. (NaN, NaN) with no two exchanges 50 ms apart, or where
        none agrees (a device whose clock jumped or wanders)."""
        pts = sorted(self._points)
        for q in (0.0, 0.001, 0.002):
            lo, hi = -math.inf, math.inf
            for i, (mid_i, dev_i, rtt_i) in enumerate(pts):
                for mid_j, dev_j, rtt_j in pts[i + 1 :]:
                    if mid_j - mid_i < 0.05:
                        continue
                    reach = (rtt_i + rtt_j) / 2 + q
                    lo = max(lo, (dev_j - dev_i) / (mid_j - mid_i + reach))
                    if mid_j - mid_i > reach:
                        hi = min(hi, (dev_j - dev_i) / (mid_j - mid_i - reach))
            if not (math.isfinite(lo) and math.isfinite(hi)):
                return (math.nan, math.nan)
            if lo <= hi:
                return (lo, hi)
        return (math.nan, math.nan)

    def device_time(self, host_s: float) -> float:
        """The device clock at host time `host_s`: the fit, anchored at the latest exchange (a device
        whose clock wanders, like a virtual one falling behind its pace, stays close)."""
        if not self._points:
            return self.offset_s + self.drift * host_s
        host_mid, device_s, _ = self._points[-1]
        return device_s + self.drift * (host_s - host_mid)

    @property
    def best_rtt_s(self) -> float:
        return min((p[2] for p in self._points), default=math.nan)
