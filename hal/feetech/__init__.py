"""The Feetech family: two STS/SMS serial-bus servos (the STS3215) on one bus, through Feetech's
feetech-servo-sdk. `bus` is the host side (the `ServoBus`, the URI, `open_robot`), `table` the
control table from Feetech's memory table, `emulator` two emulated servos on a pty. Declared here
for the registry; the emulator is named, not imported, so using the servos never loads it.
"""

from __future__ import annotations

from hal.feetech.bus import open_robot, parse_uri
from hal.servo.registry import Backend

__all__ = ["BACKEND"]

BACKEND = Backend(
    kind="feetech",
    summary="two Feetech STS/SMS servos (STS3215) on one serial bus (feetech-servo-sdk); no watchdog",
    open_robot=open_robot,
    parse_uri=parse_uri,
    make_emulator="hal.feetech.emulator:FeetechEmulator",
    uri_example="feetech:/dev/ttyACM0?ids=1,2&baudrate=1000000",
)
