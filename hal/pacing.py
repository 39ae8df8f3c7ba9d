"""Real time for the devices we emulate, and for the host threads that must keep it.

`PacedDevice` is the loop every emulated device shares (the virtual firmware and each servo
family's emulator): its clock is its plant's (device time = tick × dt), advanced in short blocks of
plant steps and paced so that device time runs `speed` times faster than wall time (as fast as it
can when `speed` is inf). Between blocks it serves its wire; a device fills in `service()` (read and
answer the wire for at most a given wall time) and `block()` (advance one block of its plant).
Every notable event goes to an optional JSON-lines log, so tests can check from the device side.

`realtime_priority()` raises the calling thread to a real-time priority where the host allows it.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import IO, Any

from hal.plant import Plant
from hal.signals import check_stop

__all__ = ["PacedDevice", "PlantFactory", "realtime_priority"]

PlantFactory = Callable[[float | None], Plant]  # stiffness in N/mm, None for a rigid spine
BLOCK_WALL_S = 0.002  # a block of plant steps covers about this much wall time (at most 50× speed)


def realtime_priority() -> bool:
    """Run the calling thread at a real-time priority (SCHED_FIFO) where the host allows it (root,
    or CAP_SYS_NICE / an rtprio limit): a stream of goals must not wait behind other processes.
    False where it may not; the stream then runs at normal priority (see docs/servos.md)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))  # 0: this thread, on Linux
        return True
    except (AttributeError, OSError):
        return False


class PacedDevice(ABC):
    """Run with `run(stop_event)` (blocks) or `start()` / `stop()` on a thread of its own."""

    thread_name = "device"
    poll_s = 0.005  # the longest the wire goes unserved while the next block is not yet due

    def __init__(self, make_plant: PlantFactory, *, speed: float, events: IO[str] | None) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be positive, not {speed}")
        self.make_plant = make_plant
        self.speed = speed
        self.plant = make_plant(None)
        self.plant.reset(0)
        self.dt = self.plant.dt_s
        self.block_ticks = max(2, round(BLOCK_WALL_S * min(speed, 50.0) / self.dt))
        self.tick = 0  # device time = tick × dt
        self._events = events
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def now_s(self) -> float:
        return self.tick * self.dt

    def log(self, kind: str, **data: Any) -> None:
        if self._events is not None:
            self._events.write(
                json.dumps({"t": round(self.now_s, 6), "wall": time.time(), "event": kind, **data}) + "\n"
            )
            self._events.flush()

    # ------------------------------------------------------------------ the device's part
    @abstractmethod
    def service(self, timeout_s: float) -> None:
        """Read the wire for at most `timeout_s` (wall), act on what arrived, send what is due."""

    @abstractmethod
    def block(self) -> bool:
        """Advance the plant by one block of `block_ticks` steps; True if the device died instead."""

    def on_boot(self) -> dict[str, Any]:
        """Called on the device's thread as its loop starts; the result joins the boot event."""
        return {"speed": self.speed}

    # ------------------------------------------------------------------ running
    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, name=self.thread_name, daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Ask the loop to end and wait for its thread up to `timeout_s` (a loop stuck in a read
        must not hang whoever stops it)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def run(self, stop: threading.Event | None = None) -> None:
        """The device's main loop, until `stop` (or `self.stop()`), or until it dies."""
        stop = stop or self._stop
        on_main = threading.current_thread() is threading.main_thread()  # where signals arrive
        wall0 = time.monotonic()
        dev0 = self.now_s
        self.log("boot", **self.on_boot())
        try:
            while not stop.is_set() and not self._stop.is_set():
                if on_main:
                    check_stop()  # `crawler emulate`: a signal that arrived inside the plant's C code
                due = wall0 + (self.now_s - dev0) / self.speed if math.isfinite(self.speed) else 0.0
                while True:
                    wait = due - time.monotonic()
                    self.service(max(0.0, min(wait, self.poll_s)))
                    if wait <= 0:
                        break
                if self.block():
                    return
        finally:
            self.log("halt")
