"""How well the host kept time while the suite ran, so that a busy host is reported, not blamed on
the device.

A check that times something (a latency, a rate, samples lost through a buffer the host did not
empty) measures the host with it. `HostMonitor` runs beside the suite: a thread that wakes every
`PERIOD_S` on a deadline and records how late it woke (the host's own timers), and after each wake a
round trip over loopback UDP to a small echo process of its own (how soon *another* process is
scheduled: the POSIX or virtual firmware on the same host, or the driver stack of a USB adapter).
`HostMonitor.stalls(t0, t1)` gives what the host lost over a window of `time.monotonic()`: its worst
single stall and all of them together. The suite (`run_on_link`) marks a failed timing check
`inconclusive` when the host lost at least as much time as the failure's size in host time
(`Outcome.host`, a `HostDemand`); see docs/conformance.md, "A busy host".
"""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["LONG_STALL_S", "STALL_FLOOR_S", "HostDemand", "HostMonitor", "HostStalls", "Problems"]

PERIOD_S = 0.005  # one wake and one round trip every 5 ms
STALL_FLOOR_S = 0.002  # lateness below this is a healthy host's scheduling, not a stall
# Only stalls this long add up to samples lost: shorter ones are latency a buffer absorbs, not time
# the host lost (a loaded host's thousands of 3-10 ms delays summed to 2.7 s over a 5.5 s soak in
# CI, and excused a firmware's own 2.5 s of loss). The suite's arrival jitter, HOST_JITTER_S.
LONG_STALL_S = 0.020
ECHO_TIMEOUT_S = 1.0  # a round trip longer than this is recorded as this (and the echo is re-asked)

# The echo process: binds loopback only, prints its port, echoes every datagram until stdin closes.
_ECHO = """
import socket, sys, threading, os
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
print(s.getsockname()[1], flush=True)
threading.Thread(target=lambda: (sys.stdin.read(), os._exit(0)), daemon=True).start()
while True:
    data, addr = s.recvfrom(64)
    s.sendto(data, addr)
"""


@dataclass(frozen=True, slots=True)
class HostStalls:
    """What the host lost over a window: the worst single stall, the sum of those above
    `LONG_STALL_S` (what can have overflowed a buffer), and how many samples the window held (0:
    the monitor was not running)."""

    worst_s: float
    total_s: float
    samples: int

    def as_dict(self) -> dict[str, float | int]:
        return {
            "worst_ms": round(self.worst_s * 1e3, 2),
            "total_ms": round(self.total_s * 1e3, 2),
            "samples": self.samples,
        }


NO_STALLS = HostStalls(0.0, 0.0, 0)


Event = tuple[float, float, float]  # (from, to, at least): one stall that long between those times


@dataclass(frozen=True, slots=True)
class HostDemand:
    """What a failure asks of the host for it to be the host's doing: over the check's window, one
    stall of at least `worst_s` and stalls adding up to at least `total_s` (samples the host did
    not read in time, in seconds of stream); and for each of `events` (a late answer: from its
    send to its arrival), a stall at least that long within it."""

    worst_s: float = 0.0
    total_s: float = 0.0
    events: tuple[Event, ...] = ()

    def explained_by(self, host: HostMonitor, window: tuple[float, float]) -> bool:
        """Whether the host lost that much there (each figure known to a period of the monitor:
        a stall that began just after a wake is seen up to a period short)."""
        res = host.period_s
        st = host.stalls(*window)
        if not (
            st.worst_s > STALL_FLOOR_S
            and st.worst_s + res >= self.worst_s
            and st.total_s + res >= self.total_s
        ):
            return False
        for t0, t1, need_s in self.events:
            worst = host.stalls(t0, t1).worst_s
            if not (worst > STALL_FLOOR_S and worst + res >= need_s):
                return False
        return True

    @property
    def need_s(self) -> float:
        """The largest of its figures: what the detail quotes."""
        return max([self.worst_s, self.total_s, *(e[2] for e in self.events)])

    def __or__(self, other: HostDemand) -> HostDemand:
        """Both at once."""
        return HostDemand(
            max(self.worst_s, other.worst_s), max(self.total_s, other.total_s), self.events + other.events
        )


class Problems:
    """What a check found wrong, each with what a busy host would have had to lose to cause it
    (`append(text)` alone: nothing a host does, e.g. a wrong value or a missing Nack). Iterates as
    the texts; `demand()` is what all of them together ask (None when any is not a host's doing)."""

    def __init__(self) -> None:
        self._items: list[tuple[str, HostDemand | None]] = []

    def append(
        self,
        text: str,
        *,
        worst_s: float | None = None,
        total_s: float | None = None,
        events: Sequence[Event] | None = None,
    ) -> None:
        """`worst_s`, `total_s`: over the check's window; `events`: one stall within each span."""
        demand = None
        if worst_s is not None or total_s is not None or events is not None:
            demand = HostDemand(
                max(worst_s or 0.0, 0.0),
                max(total_s or 0.0, 0.0),
                tuple((t0, t1, max(need, 0.0)) for t0, t1, need in events or ()),
            )
        self._items.append((text, demand))

    def __iter__(self) -> Iterator[str]:
        return (text for text, _ in self._items)

    def __len__(self) -> int:
        return len(self._items)

    def demand(self) -> HostDemand | None:
        if not self._items or any(d is None for _, d in self._items):
            return None
        out = HostDemand()
        for _, d in self._items:
            assert d is not None
            out = out | d
        return out


class HostMonitor:
    """Samples the host's scheduling until `close()`. Each sample is (when it ended, how long the
    host stalled before it): the timer's lateness, and the loopback round trip less the quiet
    round trip (the lowest seen)."""

    def __init__(self, period_s: float = PERIOD_S) -> None:
        self.period_s = period_s
        self._end: list[float] = []
        self._late: list[float] = []
        self._rtt: list[float] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._echo: subprocess.Popen[str] | None = None
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self.error = ""

    def start(self) -> HostMonitor:
        """Start the echo process and the sampling thread. Where that fails (no loopback, no
        process), the monitor records nothing and says why in `summary()`: no check is then
        excused by the host."""
        try:
            self._echo = subprocess.Popen(
                [sys.executable, "-c", _ECHO], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
            )
            assert self._echo.stdout is not None
            port = int(self._echo.stdout.readline())
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sock.connect(("127.0.0.1", port))
            self._sock.settimeout(ECHO_TIMEOUT_S)
        except (OSError, ValueError) as exc:
            self.error = f"the host's scheduling was not measured: {exc}"
            self.close()
            return self
        self._thread = threading.Thread(target=self._loop, name="host-monitor", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        if self._sock is not None:
            self._sock.close()
        if self._echo is not None:
            try:
                if self._echo.stdin is not None:
                    self._echo.stdin.close()
                self._echo.wait(2.0)
            except (OSError, subprocess.TimeoutExpired):
                self._echo.kill()
                self._echo.wait()

    def __enter__(self) -> HostMonitor:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _loop(self) -> None:
        assert self._sock is not None
        sock, seq = self._sock, 0
        deadline = time.monotonic() + self.period_s
        while not self._stop.is_set():
            wait = deadline - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            woke = time.monotonic()
            late = max(0.0, woke - deadline)
            seq += 1
            tag = seq.to_bytes(4, "little")
            rtt = ECHO_TIMEOUT_S
            try:
                sock.send(tag)
                while True:  # a late echo of an earlier ping is not this one's
                    if sock.recv(64) == tag:
                        rtt = time.monotonic() - woke
                        break
            except OSError:
                pass  # a timeout: recorded as ECHO_TIMEOUT_S
            end = time.monotonic()
            with self._lock:
                self._end.append(end)
                self._late.append(late)
                self._rtt.append(rtt)
            deadline = max(deadline + self.period_s, end)  # a stall is recorded once, not caught up

    def _arrays(self) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            end, late, rtt = np.array(self._end), np.array(self._late), np.array(self._rtt)
        if len(end) == 0:
            return end, end
        quiet = float(np.min(rtt))
        return end, np.maximum(late, rtt - quiet)

    def stalls(self, t0: float, t1: float) -> HostStalls:
        """What the host lost between `t0` and `t1` (time.monotonic()): each stall that overlaps the
        window, counted for the part inside it (a stall that began before a late answer was sent, or
        ended after the window, cost that answer or window only its overlap: a CI host's echo held
        off 50 ms before a forced 0.4 s stop once "explained" a span that ended before the stop)."""
        end, stall = self._arrays()
        if len(end) == 0:
            return NO_STALLS
        start = end - stall
        inside = (end >= t0) & (start <= t1)
        if not inside.any():
            return NO_STALLS
        s = np.minimum(end[inside], t1) - np.maximum(start[inside], t0)
        return HostStalls(float(s.max()), float(s[s >= LONG_STALL_S].sum()), int(inside.sum()))

    def summary(self) -> dict[str, float | int | str]:
        """The whole run: timer lateness and the loopback round trip, median, 99th percentile and
        worst, in ms."""
        with self._lock:
            late, rtt = np.array(self._late), np.array(self._rtt)
        if len(late) == 0:
            return {"samples": 0, "error": self.error or "no samples"}

        def ms(x: float) -> float:
            return round(x * 1e3, 2)

        return {
            "samples": len(late),
            "timer_late_p50_ms": ms(float(np.median(late))),
            "timer_late_p99_ms": ms(float(np.percentile(late, 99))),
            "timer_late_max_ms": ms(float(late.max())),
            "loopback_rtt_p50_ms": ms(float(np.median(rtt))),
            "loopback_rtt_p99_ms": ms(float(np.percentile(rtt, 99))),
            "loopback_rtt_max_ms": ms(float(rtt.max())),
            "stalled_ms": ms(self.stalls(-math.inf, math.inf).total_s),
        }
