"""Conversion between python-can's `can.Message` and the protocol's `CanFrame`, and log reading.

The protocol package never sees python-can; this is the one place the two meet.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import can

from firmware_protocol import CanFrame

__all__ = ["from_can_message", "read_can_log", "to_can_message"]


def to_can_message(frame: CanFrame, timestamp: float = 0.0) -> can.Message:
    return can.Message(
        timestamp=timestamp,
        arbitration_id=frame.arbitration_id,
        data=frame.data,
        is_extended_id=frame.is_extended_id,
        is_fd=frame.is_fd,
    )


def from_can_message(msg: can.Message) -> CanFrame:
    return CanFrame(msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.is_fd)


def read_can_log(path: Path) -> Iterator[can.Message]:
    """Every frame of a candump .log, .asc, .blf (or any format python-can reads), in order."""
    reader = can.LogReader(str(path))
    try:
        yield from reader
    finally:
        reader.stop()
