"""The one module a servo family imports, in the tree or from a package of its own: everything the
contract in docs/servos.md ("Writing a family") names, from where it lives.

The declaration
    `Backend`, the family's entry in the registry (`crawler.backends` entry points).

The host side
    `ServoBus` (what a family fills in: open, enable, cycle, disable, close), `BusFacts` and
    `Watchdog` (what `open` reports), `Feedback` (what each `cycle` reads), `SliderMapping`
    (rotation → slider mm), `connect` (a family's `open_robot` in one call: the `ServoRobot`, the
    plant channel of an emulator, cleanup on failure), `ServoLimits` (the `limits` a caller asks
    for), `ServoRobot`, `FloatArray`, and `drop_waiting` (empty a polled port's input before each
    question).

The URI
    `parse_query` (`kind:BASE?k=v&…` and `config=FILE`), `floats`, `two_ids`, `refuse_blank`;
    `DeviceUriError` for a URI that is wrong, `LinkError` for a bus that failed.

The emulator side
    `ServoEmulator` (the shared half: the plant in real or scaled time, the plant channel, the
    event log), `SerialServoEmulator` (that on a pty, with the wire's timing), `PlantFactory`,
    `Plant` and `PlantBlock` (what the emulator steps and reads back), `Pty` (the device end of a
    pseudo-terminal).
"""

from __future__ import annotations

from hal.device_io import Pty
from hal.errors import DeviceUriError, LinkError
from hal.plant import Plant, PlantBlock
from hal.robot import ServoLimits
from hal.servo.bus import (
    NO_WATCHDOG_WARNING,
    BusFacts,
    Feedback,
    FloatArray,
    ServoBus,
    SliderMapping,
    Watchdog,
    drop_waiting,
    floats,
    parse_query,
    refuse_blank,
    two_ids,
)
from hal.servo.emulator import PlantFactory, SerialServoEmulator, ServoEmulator
from hal.servo.registry import Backend
from hal.servo.robot import ServoRobot, connect

__all__ = [
    "NO_WATCHDOG_WARNING",
    "Backend",
    "BusFacts",
    "DeviceUriError",
    "Feedback",
    "FloatArray",
    "LinkError",
    "Plant",
    "PlantBlock",
    "PlantFactory",
    "Pty",
    "SerialServoEmulator",
    "ServoBus",
    "ServoEmulator",
    "ServoLimits",
    "ServoRobot",
    "SliderMapping",
    "Watchdog",
    "connect",
    "drop_waiting",
    "floats",
    "parse_query",
    "refuse_blank",
    "two_ids",
]
