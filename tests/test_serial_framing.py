"""Serial framing: a table of (message, bytes) checked both ways, errors reported one by one."""

from __future__ import annotations

import crc as crclib
import pytest

import firmware_protocol as fp
from firmware_protocol.serial import MAX_FRAME, crc16

# Written out by hand from the spec, COBS(id ‖ payload ‖ crc16-le) ‖ 00, with each CRC taken from
# the independent `crc` library (CRC-16/IBM-3740 = CCITT-FALSE), not from our code.
FRAMES: list[tuple[fp.Message, str]] = [
    (fp.EStop(), "01 03 f0 e1 00"),
    (fp.GetInfo(), "04 20 92 c5 00"),
    (fp.Heartbeat(seq=0), "02 08 03 a6 94 00"),
    (fp.Stop(servo_mask=0xFF), "05 02 ff 9d 65 00"),
    (
        fp.Telemetry(seq=5, servo=1, flags=3, position_mm=-3.21, command_mm=4.5, current_a=-0.123),
        "0c 11 05 0d bf fe c2 01 85 ff 2b 5f 00",
    ),
    (fp.Ack(command_id=0x27, seq=0), "03 0a 27 03 2c 94 00"),
]


@pytest.mark.parametrize(
    ("msg", "hexbytes"), FRAMES, ids=lambda x: type(x).__name__ if isinstance(x, fp.Message) else ""
)
def test_frame_table_both_ways(msg: fp.Message, hexbytes: str) -> None:
    expected = bytes.fromhex(hexbytes)
    assert fp.encode_frame(msg) == expected
    decoder = fp.SerialDecoder()
    for b in expected:  # one byte at a time
        decoder.feed(bytes((b,)))
    assert list(decoder.messages()) == [msg]


def test_crc_is_ccitt_false_as_an_independent_library_computes_it() -> None:
    independent = crclib.Calculator(crclib.Crc16.IBM_3740)  # the catalogue name of CRC-16/CCITT-FALSE
    assert crc16(b"123456789") == 0x29B1 == independent.checksum(b"123456789")
    for data in (b"", b"\x00", bytes(range(256)), b"\x11\x05\x0d\xbf"):
        assert crc16(data) == independent.checksum(data)


def _events(data: bytes) -> list[fp.Decoded | fp.BadFrame]:
    decoder = fp.SerialDecoder()
    decoder.feed(data)
    return list(decoder.events())


def test_each_kind_of_bad_frame_is_a_distinct_error_and_the_next_frame_survives() -> None:
    good = fp.encode_frame(fp.Heartbeat(seq=7))
    flipped = bytearray(good)
    flipped[2] ^= 0x40
    body = bytes([0x7F])
    from cobs import cobs

    unknown = cobs.encode(body + crc16(body).to_bytes(2, "little")) + b"\x00"
    body = bytes([fp.Heartbeat.ID, 1, 2])  # a Heartbeat with 2 payload bytes
    wrong_len = cobs.encode(body + crc16(body).to_bytes(2, "little")) + b"\x00"
    short = cobs.encode(b"\x08") + b"\x00"
    bad_cobs = b"\x05\x01\x00"
    too_long = b"\x01" * (MAX_FRAME + 5) + b"\x00"
    stream = bytes(flipped) + unknown + wrong_len + short + bad_cobs + too_long + good
    events = _events(stream)
    kinds = [type(e.error) if isinstance(e, fp.BadFrame) else type(e.message) for e in events]
    assert kinds == [
        fp.CrcError,
        fp.UnknownMessageError,
        fp.FrameLengthError,
        fp.FrameLengthError,
        fp.CobsError,
        fp.FrameLengthError,
        fp.Heartbeat,
    ]
    offsets = [e.offset for e in events]
    assert offsets[0] == 0 and offsets[-1] == len(stream) - len(good)


def test_bad_field_value_from_the_device_is_reported_not_raised() -> None:
    from cobs import cobs

    body = bytes([fp.Nack.ID, 0x25, 1, 200, 0])  # NackCode 200 does not exist
    frame = cobs.encode(body + crc16(body).to_bytes(2, "little")) + b"\x00"
    (event,) = _events(frame)
    assert isinstance(event, fp.BadFrame) and isinstance(event.error, fp.FieldValueError)


def test_garbage_without_delimiters_holds_bounded_memory() -> None:
    decoder = fp.SerialDecoder()
    junk = bytes(range(1, 256)) * 40
    for _ in range(400):  # 4 MB of non-zero bytes
        decoder.feed(junk)
        assert len(decoder._partial) <= MAX_FRAME
    decoder.feed(b"\x00" + fp.encode_frame(fp.Heartbeat(seq=1)))
    events = list(decoder.events())
    assert isinstance(events[0], fp.BadFrame) and isinstance(events[0].error, fp.FrameLengthError)
    assert events[0].offset == 0
    assert [e.message for e in events[1:] if isinstance(e, fp.Decoded)] == [fp.Heartbeat(seq=1)]
    assert decoder.frames_bad == 1 and decoder.frames_ok == 1


def test_empty_frames_are_idle_fill() -> None:
    assert [e.message for e in _events(b"\x00\x00" + fp.encode_frame(fp.GetInfo()) + b"\x00")] == [
        fp.GetInfo()
    ]  # type: ignore[union-attr]


def test_errors_kept_are_bounded_but_all_are_counted() -> None:
    decoder = fp.SerialDecoder(max_errors_kept=5)
    decoder.feed(b"\x05\x01\x00" * 50)
    assert list(decoder.messages()) == []
    assert decoder.frames_bad == 50 and len(decoder.errors) == 5
