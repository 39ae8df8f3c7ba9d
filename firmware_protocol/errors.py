"""The protocol package's errors.

    ProtocolError (ValueError)
    ├── LocalProtocolError        a message we were asked to build is invalid (our fault)
    └── RemoteProtocolError       bytes or a frame from the other end are invalid (their fault)
        ├── CrcError              a serial frame's CRC does not match
        ├── CobsError             a serial frame is not valid COBS
        ├── FrameLengthError      a frame is too long, too short, or its payload has the wrong length
        ├── UnknownMessageError   a frame carries a message id we do not define
        └── FieldValueError       a field decoded to a value outside its range or enumeration

Every decoder in this package raises (or reports) only these; anything else is a bug.
"""

from __future__ import annotations

__all__ = [
    "CobsError",
    "CrcError",
    "FieldValueError",
    "FrameLengthError",
    "LocalProtocolError",
    "ProtocolError",
    "RemoteProtocolError",
    "UnknownMessageError",
]


class ProtocolError(ValueError):
    """Base of every error this package raises."""


class LocalProtocolError(ProtocolError):
    """A message we built is invalid: nothing was sent."""


class RemoteProtocolError(ProtocolError):
    """What the other end sent is invalid.

    When the frame itself arrived intact (CRC good) but its message is not valid, `message_id` and
    `payload` say what it carried, so a device can answer it as the spec asks (`refusal_for`).
    """

    message_id: int | None = None
    payload: bytes | None = None


class CrcError(RemoteProtocolError):
    """A serial frame's CRC does not match its contents."""


class CobsError(RemoteProtocolError):
    """A serial frame is not valid COBS."""


class FrameLengthError(RemoteProtocolError):
    """A frame, or the payload inside it, has the wrong length."""


class UnknownMessageError(RemoteProtocolError):
    """A frame carries a message id this protocol does not define."""


class FieldValueError(RemoteProtocolError):
    """A field decoded to a value outside its range or enumeration (`field` names it)."""

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field
