"""Late answers on the polled serial buses: an answer that came after its question gave up on it
must not be taken for the next one's. Each family's bus alone against its emulator."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from tests.emulator import emulator

pytest.importorskip("scservo_sdk")
pytest.importorskip("dynamixel_sdk")


def _port(uri: str) -> str:
    return uri.partition(":")[2].partition("?")[0]


def _answers_arrived(ser: object, quiet_s: float = 0.05, timeout_s: float = 5.0) -> int:
    """How many bytes wait in the host's input once the servos have finished answering (nothing new
    for `quiet_s`), rather than after a fixed wait a loaded host may outlast."""
    deadline = time.monotonic() + timeout_s
    last, since = -1, time.monotonic()
    while time.monotonic() < deadline:
        n = int(ser.in_waiting)  # type: ignore[attr-defined]
        if n != last:
            last, since = n, time.monotonic()
        elif n > 0 and time.monotonic() - since >= quiet_s:
            return n
        time.sleep(0.005)
    return last


def test_feetech_drops_late_answers_before_each_question(tmp_path: Path) -> None:
    """A host that gave up on an answer (the SDK's timeout) finds it in its buffer at the next
    question, and the SDK takes the first packet with a matching id: the bus drops what is waiting
    before each question, so every cycle reads its own answers. The bus alone, no robot thread."""
    from hal.feetech.bus import FeetechBus

    with emulator(tmp_path, "--kind", "feetech") as emu:
        bus = FeetechBus(_port(emu.uri), (1, 2), 1_000_000)
        try:
            bus.open()
            bus.enable(np.array([0.5, 0.5]))  # hold at 2048 steps
            first = bus.cycle(None)
            assert first.fresh and abs(first.position_rev - 0.5).max() < 2 / 4096
            # stale answers: both servos' feedback asked for and left unread, then a move
            bus._sync_read.txPacket()
            bus._port.is_using = False  # as the SDK's reader leaves it when it gives up waiting
            assert _answers_arrived(bus._port.ser) == 2 * (6 + 15)
            goal = np.array([0.5 + 100 / 4096, 0.5 - 100 / 4096])
            bus.cycle(goal, np.array([0.5, 0.5]), 0.05)  # 100 steps in 50 ms
            time.sleep(0.3)
            fb = bus.cycle(None)
            assert fb.fresh
            assert abs(fb.position_rev - goal).max() < 3 / 4096, fb.position_rev * 4096  # today's, not stale
            assert bus.late_bytes == 2 * (6 + 15)
        finally:
            bus.disable()
            bus.close()


def test_dynamixel_takes_no_late_answer_for_the_next(tmp_path: Path) -> None:
    """An answer that came after the SDK gave up waiting for it is not taken for the next question's:
    ROBOTIS's SDK empties the port's input before every packet it sends (PortHandler.clearPort;
    Feetech's only flushes its output, and hal.feetech drops the input itself). The bus alone."""
    from hal.dynamixel.bus import DynamixelBus

    with emulator(tmp_path, "--dynamixel", "?baudrate=1000000") as emu:
        # the longest Bus Watchdog: a host stalled 250 ms (CI's was, once) trips the default, and a
        # tripped servo refuses new goals, which is not what this test is about
        bus = DynamixelBus(_port(emu.uri), (1, 2), 1_000_000, fast=True, watchdog_ms=2540)
        try:
            bus.open()
            bus.enable(np.array([0.5, 0.5]))  # hold at 2048 pulses
            assert bus.cycle(None).fresh
            bus._sync_read.txPacket()  # both servos' feedback asked for and left unread
            bus._port.is_using = False  # as the SDK's reader leaves it when it gives up waiting
            assert _answers_arrived(bus._port.ser) > 0
            goal = np.array([0.5 + 100 / 4096, 0.5 - 100 / 4096])
            bus.cycle(goal, np.array([0.5, 0.5]), 0.05)  # 100 pulses in 50 ms
            time.sleep(0.3)
            fb = bus.cycle(None)
            assert fb.fresh
            assert abs(fb.position_rev - goal).max() < 3 / 4096, fb.position_rev * 4096  # today's, not stale
        finally:
            bus.disable()
            bus.close()
