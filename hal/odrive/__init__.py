"""The ODrive family: two ODrive axes over CANSimple on any python-can bus. `bus` is the host side
(the `ServoBus`, the URI, `open_robot`), `messages` the CANSimple messages (from ODrive's DBC,
`odrive.dbc`), `emulator` two emulated axes on a socketcand server or a python-can bus. Declared
here for the registry; the emulator is named, not imported, so using the axes never loads it.
"""

from __future__ import annotations

from hal.odrive.bus import open_robot, parse_uri
from hal.servo.registry import Backend

__all__ = ["BACKEND"]

BACKEND = Backend(
    kind="odrive",
    summary="two ODrive axes over CANSimple on any python-can bus",
    open_robot=open_robot,
    parse_uri=parse_uri,
    make_emulator="hal.odrive.emulator:OdriveEmulator",
    uri_example="odrive:socketcan:can0?nodes=0,1",
)
