"""Messages ⇄ a serial byte stream: COBS frames with a CRC, delimited by 0x00.

    frame   = COBS(message_id ‖ payload ‖ crc16_le) ‖ 0x00
    crc16   = CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0)
              over message_id ‖ payload, sent least-significant byte first

`SerialDecoder` is sans-I/O: feed it whatever chunks arrive, then take the decoded items. Bad frames
are reported one by one and it resynchronises at the next 0x00; however much garbage it is fed, it
holds at most one maximum-size frame of it.
"""

from __future__ import annotations

import binascii
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass

from cobs import cobs

from firmware_protocol.errors import (
    CobsError,
    CrcError,
    FrameLengthError,
    RemoteProtocolError,
    UnknownMessageError,
)
from firmware_protocol.messages import DECODERS
from firmware_protocol.schema import MAX_PAYLOAD, Message

__all__ = [
    "MAX_FRAME",
    "BadFrame",
    "Decoded",
    "SerialDecoder",
    "crc16",
    "decode_frame",
    "encode_frame",
    "encode_raw_frame",
]

DELIMITER = b"\x00"
CRC_INIT = 0xFFFF
# id + payload + CRC, COBS-encoded (one overhead byte per 254), not counting the delimiter.
MAX_UNSTUFFED = 1 + MAX_PAYLOAD + 2
MAX_FRAME = MAX_UNSTUFFED + 1
MIN_UNSTUFFED = 1 + 2


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of `data`."""
    return binascii.crc_hqx(data, CRC_INIT)


def encode_frame(msg: Message) -> bytes:
    """The bytes that carry `msg` on a serial link, delimiter included."""
    return encode_raw_frame(msg.ID, msg.encode())


def encode_raw_frame(message_id: int, payload: bytes) -> bytes:
    """An intact serial frame (good COBS and CRC, delimiter included) of any id byte and payload,
    valid message or not: what `encode_frame` sends, and what tests and vectors need of bad ones."""
    body = bytes((message_id,)) + payload
    stuffed: bytes = cobs.encode(body + crc16(body).to_bytes(2, "little"))
    return stuffed + DELIMITER


def decode_frame(stuffed: bytes) -> Message:
    """The message in one COBS frame (delimiter removed); RemoteProtocolError if there is none."""
    if len(stuffed) > MAX_FRAME:
        raise FrameLengthError(f"frame of {len(stuffed)} bytes exceeds the maximum of {MAX_FRAME}")
    try:
        body = cobs.decode(stuffed)
    except cobs.DecodeError as exc:
        raise CobsError(f"bad COBS: {exc}") from None
    if len(body) < MIN_UNSTUFFED:
        raise FrameLengthError(f"frame of {len(body)} bytes is shorter than id + CRC ({MIN_UNSTUFFED})")
    content, received = body[:-2], int.from_bytes(body[-2:], "little")
    if crc16(content) != received:
        raise CrcError(f"CRC {received:#06x} does not match {crc16(content):#06x}")
    return _decode_content(content[0], content[1:])


def _decode_content(message_id: int, payload: bytes) -> Message:
    """The message an intact frame carries; the error keeps the id and payload for a reply."""
    cls = DECODERS.get(message_id)
    try:
        if cls is None:
            raise UnknownMessageError(f"no message with id {message_id:#04x}")
        return cls.decode(payload)
    except RemoteProtocolError as exc:
        exc.message_id, exc.payload = message_id, bytes(payload)
        raise


@dataclass(frozen=True, slots=True)
class Decoded:
    """A message, and the byte offset in the stream where its frame began."""

    offset: int
    message: Message


@dataclass(frozen=True, slots=True)
class BadFrame:
    """A frame that could not be decoded, where it began, and why."""

    offset: int
    error: RemoteProtocolError


class SerialDecoder:
    """Streaming decoder: `feed(chunk)`, then `messages()` (or `events()` to see bad frames too)."""

    def __init__(self, max_errors_kept: int = 100) -> None:
        self._partial = bytearray()
        self._partial_offset = 0  # stream offset of the partial frame's first byte
        self._overflow = False  # the partial frame grew past MAX_FRAME: drop to the next delimiter
        self._consumed = 0  # stream offset of the next byte fed
        self._pending: deque[Decoded | BadFrame] = deque()
        self.frames_ok = 0
        self.frames_bad = 0
        self.errors: deque[BadFrame] = deque(maxlen=max_errors_kept)

    def feed(self, data: bytes) -> None:
        """Take the next bytes of the stream (any length, any split)."""
        start = 0
        base = self._consumed
        self._consumed += len(data)
        while True:
            end = data.find(0, start)
            if end < 0:
                self._stash(data, start, len(data), base)
                return
            if self._partial or self._overflow:
                self._stash(data, start, end, base)
                offset, stuffed, overflow = self._partial_offset, bytes(self._partial), self._overflow
                self._partial.clear()
                self._overflow = False
            else:
                offset, stuffed, overflow = base + start, data[start:end], end - start > MAX_FRAME
            if overflow:
                self._report(BadFrame(offset, FrameLengthError(f"frame exceeds the maximum of {MAX_FRAME}")))
            elif stuffed:  # empty frames (back-to-back delimiters) are idle fill, not errors
                self._decode(offset, stuffed)
            start = end + 1

    def _stash(self, data: bytes, start: int, end: int, base: int) -> None:
        if start == end or self._overflow:
            return
        if not self._partial:
            self._partial_offset = base + start
        if len(self._partial) + end - start > MAX_FRAME:
            self._partial.clear()
            self._overflow = True
        else:
            self._partial += data[start:end]

    def _decode(self, offset: int, stuffed: bytes) -> None:
        try:
            msg = decode_frame(stuffed)
        except RemoteProtocolError as exc:
            self._report(BadFrame(offset, exc))
        else:
            self.frames_ok += 1
            self._pending.append(Decoded(offset, msg))

    def _report(self, bad: BadFrame) -> None:
        self.frames_bad += 1
        self.errors.append(bad)
        self._pending.append(bad)

    def events(self) -> Iterator[Decoded | BadFrame]:
        """Every frame completed so far, good or bad, in stream order."""
        pending = self._pending
        while pending:
            yield pending.popleft()

    def messages(self) -> Iterator[Message]:
        """The messages completed so far; bad frames are counted in `frames_bad` and kept in `errors`."""
        pending = self._pending
        while pending:
            item = pending.popleft()
            if isinstance(item, Decoded):
                yield item.message
