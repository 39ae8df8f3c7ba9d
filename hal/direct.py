"""Direct-setpoint mode, for firmware without an on-board oscillator: the host runs the reference
oscillator and streams `Setpoint` messages at a fixed rate, measuring its own timing jitter.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

import firmware_protocol as fp
from firmware_protocol.waveform import Oscillator, ServoWave

__all__ = ["JitterStats", "SetpointStreamer"]


@dataclass(frozen=True, slots=True)
class JitterStats:
    """How regular the stream was: send times against the schedule, in microseconds."""

    rate_hz: float
    sent: int
    late_median_us: float
    late_p99_us: float
    late_max_us: float
    interval_sd_us: float

    def as_dict(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in self.__slots__}


class SetpointStreamer:
    """A thread that advances the oscillator one period at a time and sends each servo's position.

    The oscillator advances in device time (`drift` device seconds per host second), so a device in
    scaled time gets the waveform it would run itself.
    """

    def __init__(
        self,
        send: Callable[[fp.Message], None],
        n_servos: int,
        *,
        rate_hz: float = 250.0,
        drift: float = 1.0,
        travel_m: Sequence[float] | None = None,
    ) -> None:
        if rate_hz < 1:
            raise ValueError(f"a setpoint rate of {rate_hz} Hz is too low")
        self._send = send
        self.rate_hz = rate_hz
        self.drift = drift
        self.osc = Oscillator(n_servos)
        self._travel = np.array(travel_m if travel_m is not None else [np.inf] * n_servos)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._late: list[float] = []
        self._sent_at: list[float] = []
        self._seq = 0
        self.failure: BaseException | None = None

    def start(self, waves: Sequence[ServoWave | None], position_m: Sequence[float] | np.ndarray) -> None:
        with self._lock:
            self.osc.start(waves, position_m)
        self._thread = threading.Thread(target=self._loop, name="setpoint-stream", daemon=True)
        self._thread.start()

    def retarget(self, waves: Sequence[ServoWave | None]) -> None:
        with self._lock:
            self.osc.retarget(waves)

    def soft_stop(self) -> None:
        with self._lock:
            self.osc.stop()

    @property
    def settled(self) -> bool:
        with self._lock:
            return self.osc.settled

    def halt(self) -> None:
        """Stop streaming (the device then holds the last setpoint)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(2.0)

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        start = time.perf_counter()
        k = 0
        while not self._stop.is_set():
            k += 1
            due = start + k * period
            wait = due - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            now = time.perf_counter()
            self._late.append(now - due)
            self._sent_at.append(now)
            with self._lock:
                x = np.clip(self.osc.step(period * self.drift), -self._travel, self._travel)
            self._seq = (self._seq + 1) % 256
            try:
                for servo, pos in enumerate(x):
                    self._send(fp.Setpoint(servo=servo, seq=self._seq, position_mm=float(pos) * 1e3))
            except Exception as exc:  # the link failed: the session reports it; stop streaming
                self.failure = exc
                return

    def stats(self) -> JitterStats:
        late = np.array(self._late) * 1e6
        intervals = np.diff(np.array(self._sent_at)) * 1e6
        if not len(late):
            return JitterStats(self.rate_hz, 0, *(4 * [float("nan")]))
        return JitterStats(
            rate_hz=self.rate_hz,
            sent=len(late),
            late_median_us=float(np.median(late)),
            late_p99_us=float(np.percentile(late, 99)),
            late_max_us=float(late.max()),
            interval_sd_us=float(intervals.std()) if len(intervals) > 1 else float("nan"),
        )
