"""Messages ⇄ CAN frames: an 11-bit id made of the message id and the device's node id.

    arbitration_id = (message_id << 4) | node_id        message_id: 7 bits, node_id: 4 bits

Node 0 is the broadcast address (host → every device); devices take 1–15. The data field is the
message payload (0–8 bytes, so every message fits a classic frame); CAN FD frames are accepted with
the same payload. Lower ids win arbitration, so an EStop beats everything.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_protocol.errors import (
    FrameLengthError,
    LocalProtocolError,
    RemoteProtocolError,
    UnknownMessageError,
)
from firmware_protocol.messages import DECODERS
from firmware_protocol.schema import Message

__all__ = ["BROADCAST_NODE", "CanFrame", "can_id", "decode_can", "encode_can", "split_can_id"]

NODE_BITS = 4
BROADCAST_NODE = 0
MAX_NODE = (1 << NODE_BITS) - 1


@dataclass(frozen=True, slots=True)
class CanFrame:
    """A CAN frame as the protocol sees it (hal converts to and from `can.Message`)."""

    arbitration_id: int
    data: bytes
    is_extended_id: bool = False
    is_fd: bool = False


def can_id(message_id: int, node: int) -> int:
    """The 11-bit arbitration id of a message to or from `node`."""
    if not 0 <= node <= MAX_NODE:
        raise LocalProtocolError(f"CAN node id {node} is out of range 0..{MAX_NODE}")
    return (message_id << NODE_BITS) | node


def split_can_id(arbitration_id: int) -> tuple[int, int]:
    """(message_id, node) of an 11-bit arbitration id."""
    return arbitration_id >> NODE_BITS, arbitration_id & MAX_NODE


def encode_can(msg: Message, node: int = 1) -> CanFrame:
    """The CAN frame that carries `msg` to or from `node`."""
    return CanFrame(can_id(msg.ID, node), msg.encode())


def decode_can(frame: CanFrame) -> tuple[int, Message]:
    """(node, message) of a received frame; RemoteProtocolError if it is not one of ours."""
    if frame.is_extended_id or not 0 <= frame.arbitration_id < 0x800:
        raise UnknownMessageError(f"CAN id {frame.arbitration_id:#x} is not an 11-bit id of this protocol")
    message_id, node = split_can_id(frame.arbitration_id)
    cls = DECODERS.get(message_id)
    try:
        if cls is None:
            raise UnknownMessageError(
                f"CAN id {frame.arbitration_id:#05x}: no message with id {message_id:#04x}"
            )
        if len(frame.data) != cls.SIZE:
            raise FrameLengthError(
                f"CAN id {frame.arbitration_id:#05x} ({cls.__name__}): {len(frame.data)} data bytes, "
                f"expected {cls.SIZE}"
            )
        return node, cls.decode(bytes(frame.data))
    except RemoteProtocolError as exc:
        exc.message_id, exc.payload = message_id, bytes(frame.data)
        raise
