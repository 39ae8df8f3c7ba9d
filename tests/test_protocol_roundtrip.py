"""Every message type round-trips through every codec (property tests)."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import firmware_protocol as fp
from tests.strategies import any_message, message_of


@pytest.mark.parametrize("cls", fp.MESSAGES, ids=lambda c: c.__name__)
@given(data=st.data())
@settings(max_examples=60, deadline=None)
def test_payload_can_and_serial_round_trip(cls: type[fp.Message], data: st.DataObject) -> None:
    msg = data.draw(message_of(cls))
    payload = msg.encode()
    assert len(payload) == cls.SIZE
    assert cls.decode(payload) == msg

    node = data.draw(st.integers(0, 15))
    frame = fp.encode_can(msg, node)
    assert frame.arbitration_id == (cls.ID << 4) | node
    assert fp.decode_can(frame) == (node, msg)

    wire_bytes = fp.encode_frame(msg)
    assert wire_bytes.endswith(b"\x00") and wire_bytes.count(0) == 1
    assert len(wire_bytes) <= fp.MAX_FRAME + 1
    assert fp.decode_frame(wire_bytes[:-1]) == msg


@given(msgs=st.lists(any_message, min_size=1, max_size=20), cuts=st.lists(st.integers(0, 400), max_size=10))
@settings(max_examples=200, deadline=None)
def test_stream_decodes_the_same_however_it_is_split(msgs: list[fp.Message], cuts: list[int]) -> None:
    stream = b"".join(fp.encode_frame(m) for m in msgs)
    points = sorted({0, len(stream), *(c % (len(stream) + 1) for c in cuts)})
    decoder = fp.SerialDecoder()
    got = []
    for a, b in itertools.pairwise(points):
        decoder.feed(stream[a:b])
        got.extend(decoder.messages())
    assert got == msgs
    assert decoder.frames_bad == 0


@given(msgs=st.lists(any_message, min_size=1, max_size=8))
@settings(max_examples=100, deadline=None)
def test_stream_fed_one_byte_at_a_time(msgs: list[fp.Message]) -> None:
    decoder = fp.SerialDecoder()
    got: list[fp.Message] = []
    for byte in b"".join(fp.encode_frame(m) for m in msgs):
        decoder.feed(bytes((byte,)))
        got.extend(decoder.messages())
    assert got == msgs
