"""The hal package's errors, and what each means for the robot.

    HalError
    ├── LinkError (ConnectionError)          the link failed: port, bus or socket; the device may be running
    │   ├── LinkLost                         no Status from the device within the link timeout
    │   └── AckTimeout (TimeoutError)        an acked command got no Ack or Nack
    ├── TelemetryTimeout (TimeoutError)      telemetry stopped arriving while the robot ran
    ├── ProtocolMismatch                     the device speaks another protocol version or schema
    ├── DeviceFault                          the device reported a fault (it has stopped its servos)
    ├── CommandRefused                       the device answered a command with a Nack
    ├── LimitError (ValueError)              a command outside the configured travel/current/speed: not sent
    └── DeviceUriError (ValueError)          a device URI that cannot be parsed or opened

Errors from pyserial, python-can and sockets are translated into these at the boundary
(`raise LinkError(...) from exc`). Every error that ends a run leaves the robot stopped first.
"""

from __future__ import annotations

__all__ = [
    "AckTimeout",
    "CommandRefused",
    "DeviceFault",
    "DeviceUriError",
    "HalError",
    "LimitError",
    "LinkError",
    "LinkLost",
    "ProtocolMismatch",
    "TelemetryTimeout",
]


class HalError(Exception):
    """Base of every error hal raises."""


class LinkError(HalError, ConnectionError):
    """The port, bus or socket failed."""


class LinkLost(LinkError):
    """The device went quiet: no Status within the link timeout."""


class AckTimeout(LinkError, TimeoutError):
    """An acked command was neither acknowledged nor refused in time."""


class TelemetryTimeout(HalError, TimeoutError):
    """Telemetry stopped arriving while the robot was running."""


class ProtocolMismatch(HalError):
    """The device's protocol version or schema hash differs from the host's."""


class DeviceFault(HalError):
    """The device reported a fault and stopped its servos."""


class CommandRefused(HalError):
    """The device refused a command (Nack)."""


class LimitError(HalError, ValueError):
    """A command outside the configured limits; nothing was sent."""


class DeviceUriError(HalError, ValueError):
    """A device URI that cannot be parsed or opened."""
