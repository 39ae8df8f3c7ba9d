"""Real time for the devices we emulate, and for the host threads that must keep it.

`PacedDevice` is the loop every emulated device shares (the virtual firmware and each servo
family's emulator): its clock is its plant's (device time = tick × dt), advanced in short blocks of
plant steps and paced so that device time runs `speed` times faster than wall time (as fast as it
can when `speed` is inf). Between blocks it serves its wire; a device fills in `service()` (read and
answer the wire for at most a given wall time) and `block(n)` (advance its plant by n steps).

A device the host holds off the CPU falls behind wall time. It then catches up as a real one keeps
its clock: the next block covers the ticks it is late too (up to `CATCH_UP_MAX_S` of device time
at once: `catch_up_ticks`, so not in scaled time, where blocks are already that long; far cheaper
per tick than short blocks), so device time keeps pace with wall time wherever the
device gets the CPU its ticks need rather than its blocks' overhead; its answers are then up to
that block late, as a firmware's are after an overrun. The halt event says how often and how far.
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

__all__ = ["PacedDevice", "PlantFactory", "block_ticks", "catch_up_ticks", "realtime_priority"]

PlantFactory = Callable[[float | None], Plant]  # stiffness in N/mm, None for a rigid spine
BLOCK_WALL_S = 0.002  # a block of plant steps covers about this much wall time (at most 50× speed)
CATCH_UP_MAX_S = 0.02  # a late device's block covers at most this much device time (a host's Start
# 20 ms ahead stays ahead)
EARLY_S = 100e-6  # a wait that ends this close to a block's time ends it (the kernel's timer slack)


def block_ticks(speed: float, dt_s: float) -> int:
    """Plant steps in a block at `speed`: about BLOCK_WALL_S of wall time, at least two."""
    return max(2, round(BLOCK_WALL_S * min(speed, 50.0) / dt_s))


def catch_up_ticks(speed: float, dt_s: float) -> int:
    """The most plant steps a device behind wall time runs in one block: CATCH_UP_MAX_S of device
    time, or an ordinary block where that is longer (scaled time: no catch-up beyond it)."""
    return max(block_ticks(speed, dt_s), round(CATCH_UP_MAX_S / dt_s))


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
        self.block_ticks = block_ticks(speed, self.dt)
        self.catch_up_ticks = catch_up_ticks(speed, self.dt)  # the longest block a late device runs
        self.tick = 0  # device time = tick × dt
        self.catch_ups = 0  # blocks run longer to catch up with wall time
        self.behind_max_s = 0.0  # the furthest behind wall time it fell (wall seconds)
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
    def block(self, n: int) -> bool:
        """Advance the plant by `n` steps (`block_ticks`, more when catching up); True if the device
        died instead."""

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
        paced = math.isfinite(self.speed)
        try:
            while not stop.is_set() and not self._stop.is_set():
                if on_main:
                    check_stop()  # `crawler emulate`: a signal that arrived inside the plant's C code
                due = wall0 + (self.now_s - dev0) / self.speed if paced else 0.0
                while True:  # the wire is served at least once a block, however late the block is
                    wait = due - time.monotonic()
                    self.service(max(0.0, min(wait, self.poll_s)))
                    if time.monotonic() >= due - EARLY_S:
                        break
                n = self.block_ticks
                if paced:
                    behind_s = time.monotonic() - due
                    late = int(behind_s * self.speed / self.dt)
                    if late > 0:
                        self.behind_max_s = max(self.behind_max_s, behind_s)
                        if late >= self.block_ticks and self.catch_up_ticks > n:
                            self.catch_ups += 1
                            n = min(self.catch_up_ticks, n + late)
                if self.block(n):
                    return
        finally:
            self.log("halt", catch_ups=self.catch_ups, behind_max_s=round(self.behind_max_s, 6))
