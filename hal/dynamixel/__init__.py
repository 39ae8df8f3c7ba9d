"""The DYNAMIXEL family: two ROBOTIS X-series servos on one serial bus (Protocol 2.0, through
ROBOTIS's dynamixel-sdk). `bus` is the host side (the `ServoBus`, the URI, `open_robot`), `table`
the control table from the e-manual, `emulator` two emulated servos on a pty. Declared here for the
registry; the emulator is named, not imported, so using the servos never loads it.
"""

from __future__ import annotations

from hal.dynamixel.bus import open_robot, parse_uri
from hal.servo.registry import Backend

__all__ = ["BACKEND"]

BACKEND = Backend(
    kind="dynamixel",
    summary="two DYNAMIXEL X-series servos on one serial bus (Protocol 2.0, dynamixel-sdk)",
    open_robot=open_robot,
    parse_uri=parse_uri,
    make_emulator="hal.dynamixel.emulator:DynamixelEmulator",
    uri_example="dynamixel:/dev/ttyUSB0?ids=1,2&baudrate=57600",
)
