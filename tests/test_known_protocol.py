"""Known answers for what a firmware author relies on: every scaled field's range in wire units
and its rounding at both edges, payload bytes worked out by hand, the CAN id packing, the schema
text and hash, the sans-I/O refusal rules, the fault texts with their units, the serial decoder's
offsets and bounds, and the reference waveform at hand-computed points.

Each expected figure is computed in a comment from the spec (docs/protocol.md), not copied from
the code's output.
"""

from __future__ import annotations

import enum
import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

import firmware_protocol as fp
from firmware_protocol.messages import FAULT_VALUE_UNITS, MEANINGS
from firmware_protocol.schema import I16, U8, FieldSpec, Message, message, wire
from firmware_protocol.serial import MAX_FRAME, MIN_UNSTUFFED, crc16
from firmware_protocol.waveform import Oscillator, ServoWave, duty_angle, position

# ------------------------------------------------------------------ scaled fields at their edges

# (message, field, scale, lowest raw, highest raw): range in wire units = ceil(lo/scale)..floor(hi/scale)
SCALED: list[tuple[type[Message], str, float, int, int]] = [
    (fp.Status, "bus_voltage_v", 0.001, 0, 65535),  # u16, no range given: the whole width
    (fp.Setpoint, "position_mm", 0.01, -32768, 32767),  # i16
    (fp.Telemetry, "position_mm", 0.01, -32768, 32767),
    (fp.Telemetry, "command_mm", 0.01, -32768, 32767),
    (fp.Telemetry, "current_a", 0.001, -32768, 32767),
    (fp.Odometry, "distance_mm", 0.1, -(1 << 23), (1 << 23) - 1),  # i24
    (fp.DeviceLimits, "travel_mm", 0.01, 0, 30000),  # 300 mm / 0.01
    (fp.DeviceLimits, "current_a", 0.001, 0, 30000),  # 30 A / 0.001
    (fp.DeviceLimits, "speed_mm_s", 0.1, 0, 50000),  # 5000 mm/s / 0.1
    (fp.ConfigureLimits, "travel_mm", 0.01, 0, 30000),
    (fp.ConfigureLimits, "current_a", 0.001, 0, 30000),
    (fp.ConfigureLimits, "speed_mm_s", 0.1, 0, 50000),
    (fp.StageWaveform, "amplitude_mm", 0.01, 0, 10000),  # 100 mm
    (fp.StageWaveform, "frequency_hz", 0.001, 0, 20000),  # 20 Hz
    (fp.StageWaveform, "phase_deg", 0.01, 0, 35999),  # 359.99°
    (fp.StageShape, "offset_mm", 0.01, -10000, 10000),  # ±100 mm
    (fp.StageShape, "duty", 0.004, 25, 225),  # 0.1 / 0.004 = 25, 0.9 / 0.004 = 225
    (fp.StageShape, "coupling_per_s", 0.01, 0, 20000),  # 200 /s
    (fp.StageShape, "alpha_per_s", 0.2, 1, 250),  # 0.2 / 0.2 = 1, 50 / 0.2 = 250
    (fp.ResetPlant, "stiffness_n_per_mm", 0.001, 0, 10_000_000),  # 10000 N/mm in a u24
]

# (message, field, lowest, highest) of integer fields given a narrower range than their width
INTEGER_RANGES: list[tuple[type[Message], str, int, int]] = [
    (fp.Ack, "command_id", 0, 0x7F),
    (fp.Nack, "command_id", 0, 0x7F),
    (fp.Setpoint, "servo", 0, 3),
    (fp.DeviceInfo, "servo_count", 1, 4),
    (fp.DeviceLimits, "servo", 0, 3),
    (fp.ConfigureTelemetry, "rate_hz", 0, 2000),
    (fp.ConfigureTelemetry, "status_rate_hz", 1, 100),
    (fp.ConfigureWatchdog, "timeout_ms", 10, 10000),
    (fp.StageWaveform, "servo", 0, 3),
    (fp.Telemetry, "servo", 0, 3),  # u2: the whole width
]


def spec_of(cls: type[Message], name: str) -> FieldSpec:
    return next(s for s in cls.FIELDS if s.name == name)


def valid_raw(cls: type[Message]) -> dict[str, int]:
    """A raw value in range for every field (the lowest, or the first enumeration member)."""
    out = {}
    for s in cls.FIELDS:
        out[s.name] = (
            int(next(iter(s.enum)))  # type: ignore[call-overload]
            if s.enum is not None
            else max(s.raw_range[0], 0)
            if s.raw_range[0] <= 0 <= s.raw_range[1]
            else s.raw_range[0]
        )
    return out


@pytest.mark.parametrize(
    ("cls", "name", "scale", "raw_lo", "raw_hi"), SCALED, ids=lambda x: getattr(x, "__name__", str(x))
)
def test_scaled_field_range_in_wire_units_and_both_edges_round_trip(
    cls: type[Message], name: str, scale: float, raw_lo: int, raw_hi: int
) -> None:
    spec = spec_of(cls, name)
    assert spec.scale == scale and spec.raw_range == (raw_lo, raw_hi)
    for raw in (raw_lo, raw_hi):
        msg = cls.from_raw(**{**valid_raw(cls), name: raw})
        back = cls.decode(msg.encode())
        assert getattr(back, name) == pytest.approx(raw * scale, abs=scale * 1e-6)
        assert back == cls.decode(back.encode())
        # within half a step of an edge rounds onto it and is accepted; beyond half a step is not
        edge = raw * scale
        inward = -1 if raw == raw_hi else 1
        near = dict(
            valid_raw(cls),
            **{
                k: (v if spec_of(cls, k).is_integer else v * spec_of(cls, k).scale)
                for k, v in valid_raw(cls).items()
            },
        )
        near[name] = edge - inward * 0.4 * scale
        kept = cls(**near)
        assert cls.decode(kept.encode()) == cls.decode(cls.from_raw(**{**valid_raw(cls), name: raw}).encode())
        near[name] = edge - inward * 0.6 * scale
        with pytest.raises(fp.LocalProtocolError, match=rf"^{cls.__name__}\.{name} = .* is out of range "):
            cls(**near)


@pytest.mark.parametrize(
    ("cls", "name", "lo", "hi"), INTEGER_RANGES, ids=lambda x: getattr(x, "__name__", str(x))
)
def test_integer_field_range_is_inclusive_at_both_ends(
    cls: type[Message], name: str, lo: int, hi: int
) -> None:
    assert spec_of(cls, name).raw_range == (lo, hi)
    base = valid_raw(cls)
    for v in (lo, hi):
        assert getattr(cls.decode(cls.from_raw(**{**base, name: v}).encode()), name) == v
    for v in (lo - 1, hi + 1):
        with pytest.raises(
            fp.LocalProtocolError, match=rf"^{cls.__name__}\.{name} = {v} is out of range {lo}\.\.{hi}"
        ):
            cls.from_raw(**{**base, name: v})


def test_out_of_range_from_the_device_names_field_and_range_in_its_unit() -> None:
    # ConfigureLimits travel raw 30001 (300.01 mm) is beyond 300 mm; StageShape duty raw 24 (0.096)
    payload = bytearray(fp.ConfigureLimits(seq=0, servo=0, travel_mm=1, current_a=1, speed_mm_s=1).encode())
    payload[2:4] = (30001).to_bytes(2, "little")
    with pytest.raises(fp.FieldValueError) as err:
        fp.ConfigureLimits.decode(bytes(payload))
    assert err.value.field == "travel_mm"
    assert str(err.value) == "ConfigureLimits.travel_mm = 300.01 is out of range 0..300 mm"
    with pytest.raises(fp.FieldValueError) as err:
        fp.Setpoint.decode(bytes([4, 0, 0, 0]))  # servo 4 of at most 3; an integer field has no unit
    assert str(err.value) == "Setpoint.servo = 4 is out of range 0..3"
    assert fp.Setpoint.first_invalid_field(bytes([4, 0, 0, 0])) == 0
    assert fp.Setpoint.first_invalid_field(bytes([3, 0, 0, 0])) is None


def test_local_range_errors_name_field_value_range_and_unit() -> None:
    with pytest.raises(fp.LocalProtocolError) as err:
        fp.StageShape(seq=0, servo=0, offset_mm=0, duty=0.09, coupling_per_s=1, alpha_per_s=1)
    assert str(err.value) == "StageShape.duty = 0.09 is out of range 0.1..0.9"
    with pytest.raises(fp.LocalProtocolError) as err:
        fp.StageWaveform(seq=0, servo=0, amplitude_mm=100.01, frequency_hz=1, phase_deg=0)
    assert str(err.value) == "StageWaveform.amplitude_mm = 100.01 is out of range 0..100 mm"
    with pytest.raises(
        fp.LocalProtocolError, match=r"^Setpoint.position_mm = nan is out of range -327.68..327.67 mm$"
    ):
        fp.Setpoint(servo=0, seq=0, position_mm=math.nan)
    with pytest.raises(fp.LocalProtocolError, match=r"^Heartbeat.seq must be a number, not True$"):
        fp.Heartbeat(seq=True)
    with pytest.raises(fp.LocalProtocolError, match=r"^Heartbeat.seq must be a number, not '1'$"):
        fp.Heartbeat(seq="1")  # type: ignore[arg-type]
    with pytest.raises(fp.LocalProtocolError, match=r"^Heartbeat.seq must be an integer, not 1.5$"):
        fp.Heartbeat(seq=1.5)  # type: ignore[arg-type]
    with pytest.raises(fp.LocalProtocolError, match=r"^Nack.error = 9 is not a NackCode$"):
        fp.Nack(command_id=1, seq=0, error=9, detail=0)  # type: ignore[arg-type]
    with pytest.raises(fp.LocalProtocolError, match=r"^Status.faults = 1024 is not a FaultFlags$"):
        fp.Status(state=1, faults=1 << 10, bus_voltage_v=0, schema_hash=0, heartbeat_seq=0, seq=0)  # type: ignore[arg-type]
    fp.Status(state=1, faults=(1 << 10) - 1, bus_voltage_v=0, schema_hash=0, heartbeat_seq=0, seq=0)  # type: ignore[arg-type]
    # a value of the field's own flag type is taken at once only if it sets no bit the type leaves
    # undefined (IntFlag keeps such bits: FaultFlags(1 << 10) is a value of the type)
    with pytest.raises(
        fp.LocalProtocolError, match=r"^Status.faults = <FaultFlags: 1024> is not a FaultFlags$"
    ):
        fp.Status(
            state=1, faults=fp.FaultFlags(1 << 10), bus_voltage_v=0, schema_hash=0, heartbeat_seq=0, seq=0
        )
    with pytest.raises(
        fp.LocalProtocolError, match=r"^Telemetry.flags = <ServoFlags: 64> is out of range 0..63$"
    ):
        fp.Telemetry(seq=0, servo=0, flags=fp.ServoFlags(64), position_mm=0, command_mm=0, current_a=0)
    # and a valid member ends nothing: the fields after it are checked all the same
    with pytest.raises(
        fp.LocalProtocolError, match=r"^Telemetry.position_mm = 400.0 is out of range -327.68..327.67 mm$"
    ):
        fp.Telemetry(
            seq=0, servo=0, flags=fp.ServoFlags.ENABLED, position_mm=400.0, command_mm=0, current_a=0
        )


# --------------------------------------------------------------------------- payloads by hand


def test_stage_waveform_at_its_maxima_packs_as_worked_out() -> None:
    # seq 1, servo 0; 100 mm / 0.01 = 10000 = 0x2710; 20 Hz / 0.001 = 20000 = 0x4E20;
    # 359.99° / 0.01 = 35999 = 0x8C9F; little-endian, in declaration order
    msg = fp.StageWaveform(seq=1, servo=0, amplitude_mm=100.0, frequency_hz=20.0, phase_deg=359.99)
    assert msg.encode() == bytes.fromhex("01 00 10 27 20 4e 9f 8c")


def test_sub_byte_fields_pack_least_significant_bit_first() -> None:
    # state u4 = 2 in bits 0–3, faults u12 = WATCHDOG|RESET = 0x201 in bits 4–15: 0x2012 → 12 20;
    # 6.0 V / 0.001 = 6000 = 0x1770 → 70 17; hash 0xABCD → cd ab; 7; 9
    status = fp.Status(
        state=fp.DeviceState.RUNNING, faults=fp.FaultFlags.WATCHDOG | fp.FaultFlags.RESET,
        bus_voltage_v=6.0, schema_hash=0xABCD, heartbeat_seq=7, seq=9,
    )  # fmt: skip
    assert status.encode() == bytes.fromhex("12 20 70 17 cd ab 07 09")
    back = fp.Status.decode(status.encode())
    assert (
        back.state is fp.DeviceState.RUNNING and back.faults == fp.FaultFlags.WATCHDOG | fp.FaultFlags.RESET
    )
    assert back.fields_dict() == {
        "state": 2, "faults": 0x201, "bus_voltage_v": 6.0, "schema_hash": 0xABCD,
        "heartbeat_seq": 7, "seq": 9,
    }  # fmt: skip
    assert type(back.fields_dict()["state"]) is int
    # seq 3; servo u2 = 1 in bits 8–9, flags u6 = 3 in bits 10–15: 1 | 3 << 2 = 0x0D;
    # −1.5 mm → −150 → 0xFF6A; 2.25 mm → 225 → 0x00E1; −0.5 A → −500 → 0xFE0C
    tel = fp.Telemetry(
        seq=3, servo=1, flags=fp.ServoFlags(3), position_mm=-1.5, command_mm=2.25, current_a=-0.5
    )
    assert tel.encode() == bytes.fromhex("03 0d 6a ff e1 00 0c fe")
    assert fp.Telemetry.decode(tel.encode()) == tel


def test_signed_fields_decode_their_extremes() -> None:
    # i16 raw 0x8000 = −32768 → −327.68 mm; 0x7FFF = 32767 → 327.67 mm
    low = fp.Setpoint.decode(bytes.fromhex("00 00 00 80"))
    high = fp.Setpoint.decode(bytes.fromhex("00 00 ff 7f"))
    assert low.position_mm == pytest.approx(-327.68) and high.position_mm == pytest.approx(327.67)
    # i24 raw 0x800000 = −8388608 → −838860.8 mm
    odo = fp.Odometry.decode(bytes.fromhex("00 00 00 00 00 00 80 00"))
    assert odo.distance_mm == pytest.approx(-838860.8)
    # i32 Fault.value −1 = ff ff ff ff
    assert fp.Fault.decode(bytes.fromhex("02 00 ff ff ff ff")).value == -1


def test_rounding_is_to_the_nearest_step_on_both_sides_of_zero() -> None:
    # −1.234 mm / 0.01 = −123.4 → −123 = 0xFF85; 1.236 mm → 123.6 → 124 = 0x007C
    assert fp.Setpoint(servo=0, seq=0, position_mm=-1.234).encode()[2:] == bytes.fromhex("85 ff")
    assert fp.Setpoint(servo=0, seq=0, position_mm=1.236).encode()[2:] == bytes.fromhex("7c 00")
    assert fp.Setpoint.SIZE == 4 and fp.Telemetry.SIZE == 8 and fp.EStop.SIZE == 0


def test_ties_round_away_from_zero_on_the_exact_product() -> None:
    # v3's one rule. 0.125 mm × 100 = 12.5 exactly: 13 (round-half-even gave 12), −0.125 → −13.
    assert fp.Setpoint(servo=0, seq=0, position_mm=0.125).encode()[2:] == bytes.fromhex("0d 00")
    assert fp.Setpoint(servo=0, seq=0, position_mm=-0.125).encode()[2:] == bytes.fromhex("f3 ff")
    # A duty of 0.25 × 250 = 62.5 exactly: 63 (0.25 / 0.004 in floating point is 62.4999…: 62).
    shape = fp.StageShape(seq=0, servo=0, offset_mm=0, duty=0.25, coupling_per_s=0, alpha_per_s=5)
    assert shape.encode()[4] == 63
    # 0.375 mm → 37.5 → 38; 2.5 raw units of α (0.5/s at 1/5) → 3; not ties: 0.29 mm → 29
    assert fp.to_raw(0.375, 100) == 38 and fp.to_raw(0.5, 5) == 3 and fp.to_raw(0.29, 100) == 29
    # 1.005 is 1.00499999999999989… in binary64: below the tie, 100 (the rule judges the exact value)
    assert fp.to_raw(1.005, 100) == 100
    # decoding divides (correctly rounded): raw 29 at 1/100 is 0.29, where 29 × 0.01 is 0.29000000000000004
    assert fp.Setpoint.decode(bytes.fromhex("00 00 1d 00")).position_mm == 0.29


def test_every_scale_is_one_over_a_whole_number() -> None:
    for msg in fp.MESSAGES:
        for spec in msg.FIELDS:
            assert spec.per_unit * spec.scale == pytest.approx(1, abs=1e-12), (msg.__name__, spec.name)
    with pytest.raises(TypeError, match="is not 1/n"):

        @message(0x7E, fp.Direction.HOST_TO_DEVICE)
        class Odd(Message):
            x: float = wire(U8, scale=0.3, doc="x")


def test_decode_refuses_a_payload_of_the_wrong_length_saying_both() -> None:
    with pytest.raises(fp.FrameLengthError, match=r"^Setpoint payload is 5 bytes, expected 4$"):
        fp.Setpoint.decode(bytes(5))
    with pytest.raises(fp.FrameLengthError, match=r"^Setpoint payload is 3 bytes, expected 4$"):
        fp.Setpoint.decode(bytes(3))


def test_message_declarations_are_checked() -> None:
    with pytest.raises(ValueError, match="0x80 does not fit 7 bits"):
        message(0x80, fp.Direction.HOST_TO_DEVICE)
    message(0x7F, fp.Direction.HOST_TO_DEVICE)  # the largest id is allowed
    with pytest.raises(TypeError, match=r"^Bad.x: range -1..1 does not fit u8×1$"):

        @message(0x70, fp.Direction.HOST_TO_DEVICE)
        class Bad(Message):
            x: int = wire(U8, lo=-1, hi=1, doc="")

    with pytest.raises(TypeError, match=r"^Odd is 12 bits: must be whole bytes, at most 8$"):

        @message(0x71, fp.Direction.HOST_TO_DEVICE)
        class Odd(Message):
            a: int = wire(U8, doc="")
            b: int = wire(fp.schema.U4, doc="")

    @message(0x72, fp.Direction.DEVICE_TO_HOST, acked=True)
    class Fine(Message):
        a: float = wire(I16, scale=0.5, lo=-10, hi=10, doc="")

    assert (Fine.ID, Fine.DIRECTION, Fine.ACKED, Fine.SIZE) == (0x72, fp.Direction.DEVICE_TO_HOST, True, 2)
    assert Fine.FIELDS[0].raw_range == (-20, 20) and Fine.FIELDS[0].shift == 0


# ---------------------------------------------------------------------------------------- CAN


def test_can_id_is_message_id_shifted_by_four_or_the_node() -> None:
    assert fp.can_id(0x11, 1) == 0x111  # Telemetry from node 1: 0x11 << 4 | 1
    assert fp.can_id(0x00, 0) == 0x000  # EStop to every node: the highest priority
    assert fp.can_id(0x7F, 15) == 0x7FF  # the largest 11-bit id
    assert fp.split_can_id(0x7FF) == (0x7F, 15) and fp.split_can_id(0x2A3) == (0x2A, 3)
    assert fp.BROADCAST_NODE == 0
    for node in (-1, 16):
        with pytest.raises(fp.LocalProtocolError, match=rf"^CAN node id {node} is out of range 0..15$"):
            fp.can_id(0x11, node)
    frame = fp.encode_can(fp.Heartbeat(seq=5))
    assert frame == fp.CanFrame(0x081, b"\x05") and not frame.is_extended_id and not frame.is_fd
    assert fp.encode_can(fp.Heartbeat(seq=5), node=15).arbitration_id == 0x08F


def test_can_frames_that_are_not_ours_are_refused_saying_why() -> None:
    assert fp.decode_can(fp.CanFrame(0x7FF & 0x08F, b"\x05")) == (15, fp.Heartbeat(seq=5))
    with pytest.raises(fp.UnknownMessageError, match=r"^CAN id 0x800 is not an 11-bit id of this protocol$"):
        fp.decode_can(fp.CanFrame(0x800, b""))
    with pytest.raises(fp.UnknownMessageError, match=r"^CAN id 0x81 is not an 11-bit id"):
        fp.decode_can(fp.CanFrame(0x081, b"\x05", is_extended_id=True))
    with pytest.raises(fp.UnknownMessageError, match=r"^CAN id 0x7f1: no message with id 0x7f$") as err:
        fp.decode_can(fp.CanFrame(0x7F1, b"\x01\x02"))
    assert (err.value.message_id, err.value.payload) == (0x7F, b"\x01\x02")
    with pytest.raises(
        fp.FrameLengthError, match=r"^CAN id 0x111 \(Telemetry\): 7 data bytes, expected 8$"
    ) as e2:
        fp.decode_can(fp.CanFrame(0x111, bytes(7)))
    assert (e2.value.message_id, e2.value.payload) == (0x11, bytes(7))
    with pytest.raises(fp.FieldValueError) as e3:
        fp.decode_can(fp.CanFrame(0x101, bytes([9, 0, 0, 0])))  # Setpoint servo 9
    assert (e3.value.message_id, e3.value.payload) == (0x10, bytes([9, 0, 0, 0]))
    assert fp.decode_can(fp.CanFrame(0x000, b"")) == (0, fp.EStop())
    # CAN FD frames carry the same payload
    assert fp.decode_can(fp.CanFrame(0x081, b"\x05", is_fd=True)) == (1, fp.Heartbeat(seq=5))


# ------------------------------------------------------------------------------ schema and hash


def test_schema_text_lines_are_the_canonical_form() -> None:
    text = fp.schema_text(fp.MESSAGES)
    lines = text.splitlines()
    assert text.endswith("\n") and len(lines) == len(fp.MESSAGES)
    assert lines[0] == "00 EStop HOST_TO_DEVICE"
    assert "0a Ack DEVICE_TO_HOST command_id:u8*1[0,127] seq:u8*1[0,255]" in lines
    assert "03 ClearFault HOST_TO_DEVICE ACKED seq:u8*1[0,255]" in lines
    # scale by repr, the range in raw integers, then the unit
    assert (
        "10 Setpoint HOST_TO_DEVICE servo:u8*1[0,3] seq:u8*1[0,255] position_mm:i16*0.01[-32768,32767]mm"
        in lines
    )
    shape = (
        "26 StageShape HOST_TO_DEVICE ACKED seq:u8*1[0,255] servo:u8*1[0,3] "
        "offset_mm:i16*0.01[-10000,10000]mm duty:u8*0.004[25,225] "
    )
    assert any(line.startswith(shape) for line in lines)
    assert "OdometryEvent" not in text and "PERIODIC=0,START_LINE=1,FINISH_LINE=2" in text
    ids = [int(line[:2], 16) for line in lines]
    assert ids == sorted(ids)  # sorted by id, whatever the order of MESSAGES


def test_schema_hash_is_the_first_two_bytes_of_sha256_big_endian() -> None:
    digest = hashlib.sha256(fp.schema_text(fp.MESSAGES).encode()).digest()
    assert digest[0] << 8 | digest[1] == fp.SCHEMA_HASH
    assert fp.schema_hash(fp.MESSAGES) == fp.SCHEMA_HASH
    assert fp.schema_hash(tuple(reversed(fp.MESSAGES))) == fp.SCHEMA_HASH
    assert fp.schema_hash(fp.MESSAGES[:-1]) != fp.SCHEMA_HASH
    # The contract firmware is built against (docs/protocol.md, vectors.json, the C header).
    assert fp.SCHEMA_HASH == 0xCB26 and fp.PROTOCOL_VERSION == 3


# ------------------------------------------------------------------------------ refusal_for


def test_refusal_for_unknown_and_device_to_host_ids_is_unknown_command() -> None:
    assert fp.refusal_for(0x7E, b"\x2a\x01") == fp.Nack(
        command_id=0x7E, seq=0x2A, error=fp.NackCode.UNKNOWN_COMMAND, detail=0
    )
    # a device → host id sent to a device: also unknown; no payload: seq 0
    assert fp.refusal_for(fp.Status.ID, b"") == fp.Nack(
        command_id=0x09, seq=0, error=fp.NackCode.UNKNOWN_COMMAND, detail=0
    )
    # an id beyond 7 bits is cut to 7 for the Nack's field
    assert fp.refusal_for(0xFE, b"\x05").command_id == 0x7E  # type: ignore[union-attr]


def test_refusal_for_acked_commands_gives_length_and_field_index() -> None:
    ok = fp.StageShape(seq=4, servo=0, offset_mm=0, duty=0.5, coupling_per_s=1, alpha_per_s=1).encode()
    assert fp.refusal_for(fp.StageShape.ID, ok) is None  # valid: act on it
    assert fp.refusal_for(fp.StageShape.ID, ok + b"\x00") == fp.Nack(
        command_id=0x26, seq=4, error=fp.NackCode.BAD_VALUE, detail=0xFF
    )
    assert fp.refusal_for(fp.StageShape.ID, ok[:-1]) == fp.Nack(
        command_id=0x26, seq=4, error=fp.NackCode.BAD_VALUE, detail=0xFF
    )
    bad = bytearray(ok)
    bad[4] = 0  # duty raw 0 (< 25): the fourth field, index 3
    assert fp.refusal_for(fp.StageShape.ID, bytes(bad)) == fp.Nack(
        command_id=0x26, seq=4, error=fp.NackCode.BAD_VALUE, detail=3
    )
    bad = bytearray(ok)
    bad[1] = 7  # servo 7: index 1
    assert fp.refusal_for(fp.StageShape.ID, bytes(bad)).detail == 1  # type: ignore[union-attr]


def test_refusal_for_an_unacked_message_is_silence() -> None:
    assert fp.refusal_for(fp.Setpoint.ID, bytes([9, 0, 0, 0])) is None  # bad servo, unacked
    assert fp.refusal_for(fp.Heartbeat.ID, b"") is None  # wrong length, unacked
    assert fp.refusal_for(fp.EStop.ID, b"") is None


# ------------------------------------------------------------------------- meanings and faults


@pytest.mark.parametrize(
    ("code", "servo", "value", "text"),
    [
        (fp.FaultCode.OVERCURRENT, 0, 10000, "over-current on servo 0: 10.0 A"),  # 10000 mA
        (fp.FaultCode.WATCHDOG, 0xFF, 523, "watchdog on the device: 523 ms"),
        (fp.FaultCode.TRAVEL_LIMIT, 1, -1534, "travel limit on servo 1: -15.34 mm"),  # 0.01 mm
        (fp.FaultCode.UNDERVOLTAGE, 0xFF, 4800, "undervoltage on the device: 4.80 V"),  # mV
        (fp.FaultCode.OVERVOLTAGE, 0xFF, 12345, "overvoltage on the device: 12.35 V"),
        (fp.FaultCode.STALL, 0, 250, "stall on servo 0: 2.50 mm"),
        (fp.FaultCode.COMM, 0xFF, 3, "comm on the device: 3 bad frames"),
        (fp.FaultCode.ESTOP, 0xFF, 0, "e-stop on the device"),
        (fp.FaultCode.INTERNAL, 0, 7, "internal on servo 0: 7 (firmware code)"),
        (fp.FaultCode.RESET, 0xFF, 0, "reset on the device: 0 (reset cause)"),
    ],
)
def test_describe_fault_gives_the_value_in_its_unit(
    code: fp.FaultCode, servo: int, value: int, text: str
) -> None:
    assert fp.describe_fault(code, servo, value) == text


def test_every_fault_value_unit_agrees_with_the_documented_meaning() -> None:
    # code: (the raw unit its meaning documents, the unit shown, raw → shown factor, decimals)
    table = {
        fp.FaultCode.WATCHDOG: ("ms since", "ms", 1.0, 0),
        fp.FaultCode.OVERCURRENT: ("in mA", "A", 0.001, 1),
        fp.FaultCode.TRAVEL_LIMIT: ("in 0.01 mm", "mm", 0.01, 2),
        fp.FaultCode.UNDERVOLTAGE: ("in mV", "V", 0.001, 2),
        fp.FaultCode.OVERVOLTAGE: ("in mV", "V", 0.001, 2),
        fp.FaultCode.STALL: ("in 0.01 mm", "mm", 0.01, 2),
        fp.FaultCode.COMM: ("count of bad frames", "bad frames", 1.0, 0),
        fp.FaultCode.ESTOP: ("value: 0", "", 0.0, 0),
        fp.FaultCode.INTERNAL: ("firmware-defined error code", "(firmware code)", 1.0, 0),
        fp.FaultCode.RESET: ("reset cause", "(reset cause)", 1.0, 0),
    }
    assert set(table) == set(fp.FaultCode) == set(FAULT_VALUE_UNITS)
    for code, (documented, unit, factor, decimals) in table.items():
        assert fp.meaning(code).startswith("value: ") and documented in fp.meaning(code), code
        assert FAULT_VALUE_UNITS[code] == (unit, factor, decimals), code


def test_meanings_are_keyed_by_type_so_equal_values_keep_their_own_text() -> None:
    # IDLE, WATCHDOG (code), WATCHDOG (flag), ENABLED, OSCILLATOR, UNKNOWN_COMMAND, START_LINE are all 1
    ones = [fp.DeviceState.IDLE, fp.FaultCode.WATCHDOG, fp.FaultFlags.WATCHDOG, fp.ServoFlags.ENABLED,
            fp.Capability.OSCILLATOR, fp.NackCode.UNKNOWN_COMMAND, fp.OdometryEvent.START_LINE]  # fmt: skip
    texts = [fp.meaning(m) for m in ones]
    assert len(set(texts)) == len(texts)
    assert fp.meaning(fp.ServoFlags.ENABLED) == "motor powered"
    assert (
        fp.meaning(fp.NackCode.TIME_PAST) == "Start's start_time_us is more than 1 s in the past; detail: 0"
    )
    for kind, table in MEANINGS.items():
        assert set(table) == set(kind), kind  # every member documented


# --------------------------------------------------------------------- serial frames, decoder


def test_frame_size_bounds_are_id_payload_crc_plus_cobs_overhead() -> None:
    assert MAX_FRAME == 1 + 8 + 2 + 1 and MIN_UNSTUFFED == 3
    longest = fp.encode_frame(
        fp.Telemetry(seq=1, servo=1, flags=fp.ServoFlags(1), position_mm=1, command_mm=1, current_a=1)
    )
    assert len(longest) == MAX_FRAME + 1  # and the delimiter
    with pytest.raises(fp.FrameLengthError, match=r"^frame of 13 bytes exceeds the maximum of 12$"):
        fp.decode_frame(bytes(range(1, 14)))
    with pytest.raises(fp.FrameLengthError, match=r"^frame of 2 bytes is shorter than id \+ CRC \(3\)$"):
        fp.decode_frame(bytes.fromhex("03 08 05"))  # COBS of 08 05: two bytes of body
    with pytest.raises(fp.CobsError, match=r"^bad COBS: "):
        fp.decode_frame(bytes.fromhex("05 08 05"))  # the code byte runs past the end


def test_crc_mismatch_names_both_crcs() -> None:
    good = fp.encode_frame(fp.Heartbeat(seq=0))[:-1]  # 02 08 03 a6 94: crc 0x94a6
    assert crc16(b"\x08\x00") == 0x94A6
    bad = good[:-1] + b"\x95"
    with pytest.raises(fp.CrcError, match=r"^CRC 0x95a6 does not match 0x94a6$"):
        fp.decode_frame(bad)


def test_unknown_id_in_an_intact_frame_keeps_id_and_payload_for_the_reply() -> None:
    body = b"\x7e\x01\x02"
    crc = crc16(body)
    from cobs import cobs

    with pytest.raises(fp.UnknownMessageError, match=r"^no message with id 0x7e$") as err:
        fp.decode_frame(cobs.encode(body + crc.to_bytes(2, "little")))
    assert (err.value.message_id, err.value.payload) == (0x7E, b"\x01\x02")


def test_decoder_reports_offsets_of_good_and_bad_frames_across_feeds() -> None:
    a = fp.encode_frame(fp.Heartbeat(seq=1))  # 6 bytes
    b = fp.encode_frame(fp.Stop(servo_mask=0xFF))  # 6 bytes
    garbage = bytes([0x55] * 13) + b"\x00"  # 13 bytes: one more than a frame may be
    d = fp.SerialDecoder()
    d.feed(a[:3])
    d.feed(a[3:] + garbage + b[:1])
    d.feed(b[1:] + b"\x00\x00")  # empty frames: idle fill
    events = list(d.events())
    assert [type(e).__name__ for e in events] == ["Decoded", "BadFrame", "Decoded"]
    assert [e.offset for e in events] == [0, 6, 6 + 14]
    bad = events[1]
    assert isinstance(bad, fp.BadFrame) and isinstance(bad.error, fp.FrameLengthError)
    assert str(bad.error) == "frame exceeds the maximum of 12"
    assert (d.frames_ok, d.frames_bad) == (2, 1) and list(d.errors) == [bad]


def test_decoder_overflow_is_exact_at_the_maximum_frame_split_or_not() -> None:
    twelve = bytes([0x55] * 12)  # as long as a frame may be: decoded (and found bad), not overflow
    for chunks in ([twelve + b"\x00"], [twelve[:5], twelve[5:], b"\x00"]):
        d = fp.SerialDecoder()
        for c in chunks:
            d.feed(c)
        (ev,) = list(d.events())
        assert isinstance(ev, fp.BadFrame) and not isinstance(ev.error, fp.FrameLengthError), chunks
        assert ev.offset == 0
    for chunks in ([twelve + b"\x55\x00"], [twelve[:5], twelve[5:], b"\x55", b"\x00"], [twelve, b"\x55\x00"]):
        d = fp.SerialDecoder()
        for c in chunks:
            d.feed(c)
        (ev,) = list(d.events())
        assert isinstance(ev, fp.BadFrame) and isinstance(ev.error, fp.FrameLengthError), chunks
        assert ev.offset == 0
    # after an overflow the next frame decodes, at its own offset
    d = fp.SerialDecoder()
    frame = fp.encode_frame(fp.Heartbeat(seq=9))
    d.feed(bytes([0x55] * 40))
    d.feed(b"\x55\x00" + frame)
    events = list(d.events())
    assert isinstance(events[0], fp.BadFrame) and events[0].offset == 0
    assert (
        isinstance(events[1], fp.Decoded)
        and events[1].offset == 42
        and events[1].message == fp.Heartbeat(seq=9)
    )


def test_messages_skips_bad_frames_and_errors_kept_are_bounded() -> None:
    d = fp.SerialDecoder(max_errors_kept=2)
    d.feed(b"\x01\x00" * 3 + fp.encode_frame(fp.Heartbeat(seq=2)))
    assert list(d.messages()) == [fp.Heartbeat(seq=2)]
    assert d.frames_bad == 3 and len(d.errors) == 2 and [e.offset for e in d.errors] == [2, 4]
    assert list(d.events()) == []


# ------------------------------------------------------------------------------------ waveform


def test_duty_angle_at_hand_computed_points() -> None:
    # D = 0.25: rising θ = φ / 0.5 up to φ = 2πD = π/2 (θ = π); then θ = (φ + π) / 1.5
    assert duty_angle(math.pi / 4, 0.25) == pytest.approx(math.pi / 2)
    assert duty_angle(math.pi / 2, 0.25) == pytest.approx(math.pi)
    assert duty_angle(math.pi, 0.25) == pytest.approx(2 * math.pi / 1.5)  # (π + π) / 1.5
    assert duty_angle(2 * math.pi - 1e-12, 0.25) == pytest.approx(2 * math.pi)
    assert duty_angle(2 * math.pi + math.pi / 4, 0.25) == pytest.approx(math.pi / 2)  # φ mod 2π
    # x = a cos θ + o: D = 0.25, φ = π/4: θ = π/2 → x = o
    assert position(np.array([math.pi / 4]), np.array([0.01]), np.array([0.002]), np.array([0.25]))[
        0
    ] == pytest.approx(0.002)
    assert position(np.array([0.0]), np.array([0.01]), np.array([0.002]), np.array([0.5]))[
        0
    ] == pytest.approx(0.012)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"amplitude_m": -1e-9}, "amplitude_m"),
        ({"frequency_hz": -1e-9}, "frequency_hz"),
        ({"duty": 0.0}, "duty"),
        ({"duty": 1.0}, "duty"),
        ({"coupling_per_s": -1e-9}, "coupling_per_s"),
        ({"alpha_per_s": 0.0}, "alpha_per_s"),
        ({"amplitude_m": math.inf}, "amplitude_m"),
        ({"frequency_hz": math.nan}, "frequency_hz"),
    ],
)
def test_servo_wave_edges_are_refused_naming_the_value(kwargs: dict[str, float], name: str) -> None:
    args = {"amplitude_m": 0.01, "frequency_hz": 1.0, **kwargs}
    with pytest.raises(fp.LocalProtocolError, match=rf"^ServoWave\.{name} = .* is not allowed$"):
        ServoWave(**args)


def test_servo_wave_edges_that_are_allowed() -> None:
    ServoWave(amplitude_m=0.0, frequency_hz=0.0, coupling_per_s=0.0, duty=1e-9, alpha_per_s=1e-9)
    with pytest.raises(fp.LocalProtocolError, match=r"^ServoWave.phase_deg and offset_m must be finite$"):
        ServoWave(amplitude_m=0.0, frequency_hz=0.0, phase_deg=math.inf)
    with pytest.raises(fp.LocalProtocolError, match=r"^ServoWave.phase_deg and offset_m must be finite$"):
        ServoWave(amplitude_m=0.0, frequency_hz=0.0, offset_m=math.nan)


def test_oscillator_steps_by_hand() -> None:
    with pytest.raises(fp.LocalProtocolError, match=r"^an oscillator needs at least one servo, not 0$"):
        Oscillator(0)
    osc = Oscillator(2)
    with pytest.raises(fp.LocalProtocolError, match=r"^1 waves given for 2 servos$"):
        osc.start([ServoWave(amplitude_m=0.01, frequency_hz=1.0)], [0.0, 0.0])
    assert osc.run(0, 0.001).shape == (0, 2)
    # f = 1 Hz, α = 10/s, from rest at 2 mm: after one 0.1 s step, φ = 2π·0.1, a = 0.01·(1 − e^−1),
    # o = 0.002·e^−1 (the offset target is 0)
    w = ServoWave(amplitude_m=0.01, frequency_hz=1.0, alpha_per_s=10.0)
    osc.start([w, None], [0.002, 0.0])
    x = osc.step(0.1)
    a = 0.01 * (1 - math.exp(-1.0))
    o = 0.002 * math.exp(-1.0)
    assert osc.phase_rad[0] == pytest.approx(0.2 * math.pi)
    assert osc.amplitude_m[0] == pytest.approx(a) and osc.offset_m[0] == pytest.approx(o)
    assert x[0] == pytest.approx(a * math.cos(0.2 * math.pi) + o)
    assert x[1] == 0.0 and not osc.running[1]
    # stop: the amplitude decays towards 0; settled only below 1 µm
    osc.stop()
    assert not osc.settled
    osc.run(int(1.0 / 0.001), 0.001)  # e^−10 · 6.3 mm = 0.29 µm
    assert osc.settled


def test_oscillator_locked_block_equals_steps_and_unlocked_couples() -> None:
    # the closed form (locked, equal frequencies) and explicit steps agree
    w0 = ServoWave(amplitude_m=0.01, frequency_hz=2.0, phase_deg=0.0)
    w1 = ServoWave(amplitude_m=0.01, frequency_hz=2.0, phase_deg=90.0)
    a, b = Oscillator(2), Oscillator(2)
    a.start([w0, w1], [0.0, 0.0])
    b.start([w0, w1], [0.0, 0.0])
    block = a.run(50, 0.001)
    steps = np.stack([b.step(0.001) for _ in range(50)])
    np.testing.assert_allclose(block, steps, atol=1e-12)
    # different frequencies are not locked: the coupling acts; 1e-3 rad of lag error pulls at k·sin
    c = Oscillator(2)
    rear = ServoWave(amplitude_m=0.01, frequency_hz=2.0, coupling_per_s=10.0)
    c.start(
        [rear, ServoWave(amplitude_m=0.01, frequency_hz=2.0, coupling_per_s=10.0, phase_deg=180.0)],
        [0.0, 0.0],
    )
    c.phase_rad[1] += 1e-3  # front ahead of its target by 1 mrad
    before = c.phase_rad.copy()
    c.step(0.001)
    # rear: ω + k·sin(+1e-3); front: ω + k·sin(−1e-3); one 1 ms Euler step
    omega = 2 * math.pi * 2.0
    assert c.phase_rad[0] - before[0] == pytest.approx(0.001 * (omega + 10.0 * math.sin(1e-3)), rel=1e-9)
    assert c.phase_rad[1] - before[1] == pytest.approx(0.001 * (omega - 10.0 * math.sin(1e-3)), rel=1e-9)


# ------------------------------------------------------------------------------------ exports


def test_dbc_signals_carry_each_field_s_layout_scale_range_and_unit() -> None:
    # Read back through cantools (an independent DBC parser), field by field against the schema.
    import cantools

    from firmware_protocol.export.dbc import export_dbc

    db = cantools.database.load_string(export_dbc(node=3), "dbc")
    assert isinstance(db, cantools.database.can.Database)
    for msg in fp.MESSAGES:
        m = db.get_message_by_name(msg.__name__)
        assert m.frame_id == (msg.ID << 4) | 3 and m.length == msg.SIZE
        sender = "HOST" if msg.DIRECTION is fp.Direction.HOST_TO_DEVICE else "DEVICE"
        assert m.senders == [sender], msg.__name__
        assert m.comment == (msg.__doc__ or "").strip().splitlines()[0].replace('"', "'")
        assert [s.name for s in m.signals] == [f.name for f in msg.FIELDS]
        for spec in msg.FIELDS:
            s = m.get_signal_by_name(spec.name)
            where = f"{msg.__name__}.{spec.name}"
            assert (s.start, s.length, s.byte_order) == (spec.shift, spec.wire.bits, "little_endian"), where
            assert s.is_signed is spec.wire.signed and s.offset == 0, where
            assert s.scale == pytest.approx(spec.scale, rel=1e-12), where
            assert s.minimum == pytest.approx(spec.raw_range[0] * spec.scale, abs=1e-9), where
            assert s.maximum == pytest.approx(spec.raw_range[1] * spec.scale, abs=1e-9), where
            assert (s.unit or "") == spec.unit and s.comment == spec.doc, where
            assert s.receivers == ["DEVICE" if sender == "HOST" else "HOST"], where
            if spec.enum is not None and not issubclass(spec.enum, enum.IntFlag):
                assert {int(k): str(v) for k, v in (s.choices or {}).items()} == {
                    int(e): e.name for e in spec.enum
                }
            else:
                assert not s.choices, where
    assert f"schema 0x{fp.SCHEMA_HASH:04X}" in export_dbc(node=3).splitlines()[0]


C_HEADER_SHA256 = "29cc47d7faa22fa069e87f95f0c46350f0a3c2da8e199bc2a43b1fc47572df54"


def test_c_header_is_the_one_firmware_is_built_from() -> None:
    # firmware/include/crawler_protocol.h is what the C firmware compiles; its digest is pinned here
    # so that the header's text is checked where that folder is not at hand (bench/mutation.py's
    # copy). A deliberate change: regenerate the header (`crawler export c-header -o …`) and this.
    from firmware_protocol.export.c_header import export_c_header

    text = export_c_header()
    assert hashlib.sha256(text.encode()).hexdigest() == C_HEADER_SHA256
    committed = Path(__file__).resolve().parents[1] / "firmware" / "include" / "crawler_protocol.h"
    if committed.exists():
        assert committed.read_text() == text
    assert f"#define CRAWLER_SCHEMA_HASH 0x{fp.SCHEMA_HASH:04X}u " in text


# ------------------------------------------------------------------- edges the survivors showed


def test_c_integer_literals_at_the_int32_edge() -> None:
    from firmware_protocol.export.c_header import _int_literal, c_type
    from firmware_protocol.schema import WireType

    # −2³¹ has no literal in C (2147483648 does not fit an int): it is written as (−2³¹ + 1) − 1
    assert _int_literal(-(2**31)) == "(-2147483647LL - 1)"
    assert _int_literal(-(2**31) + 1) == "(-2147483647)"
    assert (_int_literal(0), _int_literal(-1), _int_literal(4294967295)) == ("0", "(-1)", "4294967295")
    assert (c_type(fp.schema.U2), c_type(I16), c_type(fp.schema.U24)) == ("uint8_t", "int16_t", "uint32_t")
    with pytest.raises(ValueError, match=r"^no C type for u40$"):
        c_type(WireType(40, False))


def test_dbc_is_written_for_node_1_unless_asked() -> None:
    from firmware_protocol.export.dbc import export_dbc

    assert export_dbc() == export_dbc(node=1) != export_dbc(node=2)


def test_integer_range_messages_write_whole_numbers_in_full() -> None:
    # u32: 0..4294967295, not 0..4.29497e+09
    with pytest.raises(
        fp.LocalProtocolError, match=r"^SampleClock.sample_index = 4294967296 is out of range 0..4294967295$"
    ):
        fp.SampleClock(sample_index=2**32, device_time_us=0)


def test_an_undefined_enumeration_value_from_the_device_names_field_and_value() -> None:
    with pytest.raises(fp.FieldValueError) as err:
        fp.Nack.decode(bytes([0x25, 1, 200, 0]))  # error code 200
    assert err.value.field == "error" and str(err.value).startswith("Nack.error: 200 is not a valid NackCode")
    assert fp.Nack.first_invalid_field(bytes([0x25, 1, 200, 0])) == 2
    with pytest.raises(fp.FieldValueError) as err:
        fp.Status.decode(bytes.fromhex("01 40 00 00 00 00 00 00"))  # faults bit 10: not a FaultFlags bit
    assert (
        err.value.field == "faults"
        and str(err.value) == "Status.faults: 0x400 sets bits FaultFlags does not define"
    )


def test_flag_masks_and_enum_decoders_work_from_a_cold_start() -> None:
    from firmware_protocol.schema import _FLAG_MASKS, _EnumDecoder, _flag_mask

    _FLAG_MASKS.clear()  # as in a process that has not used them yet
    assert _flag_mask(fp.FaultFlags) == 0x3FF and _FLAG_MASKS[fp.FaultFlags] == 0x3FF  # ten bits
    assert _flag_mask(fp.ServoFlags) == 0x3F and _flag_mask(fp.FaultFlags) == 0x3FF
    dec = _EnumDecoder(fp.NackCode)
    assert dec(4) is fp.NackCode.LIMIT and dec(4) is fp.NackCode.LIMIT and dec.cache == {4: fp.NackCode.LIMIT}
    flags = _EnumDecoder(fp.ServoFlags)
    assert flags(3) == fp.ServoFlags.ENABLED | fp.ServoFlags.OSCILLATING
    with pytest.raises(ValueError, match="sets bits ServoFlags does not define"):
        flags(0x40)


def test_serial_decoder_keeps_100_errors_by_default_and_counts_offsets_over_many_feeds() -> None:
    d = fp.SerialDecoder()
    d.feed(b"\x01\x00" * 101)
    assert d.frames_bad == 101 and len(d.errors) == 100 and d.errors[0].offset == 2
    d = fp.SerialDecoder()
    d.feed(b"\x00\x00\x00")  # 3 bytes of idle fill
    d.feed(b"\x00" * 4)  # 4 more
    d.feed(fp.encode_frame(fp.Heartbeat(seq=1)))  # a frame starting at byte 7
    (ev,) = list(d.events())
    assert isinstance(ev, fp.Decoded) and ev.offset == 7


def test_oscillator_of_one_servo_and_a_start_that_skips_one() -> None:
    osc = Oscillator(1)
    osc.start([ServoWave(amplitude_m=0.01, frequency_hz=1.0)], [0.0])
    assert osc.running.tolist() == [True]
    two = Oscillator(2)
    two.start([None, ServoWave(amplitude_m=0.01, frequency_hz=1.0, phase_deg=90.0)], [0.0, 0.003])
    assert two.running.tolist() == [False, True]
    assert two.phase_rad[1] == pytest.approx(math.pi / 2) and two.offset_m[1] == 0.003


def test_offset_moves_to_its_target_from_where_the_servo_was() -> None:
    # from 0 towards O = 2 mm at α = 10/s: o = O + (0 − O)·e^(−α t) = 2 mm·(1 − e^(−α t))
    w = ServoWave(amplitude_m=0.0, frequency_hz=1.0, offset_m=0.002, alpha_per_s=10.0)
    a, b = Oscillator(1), Oscillator(1)
    a.start([w], [0.0])
    b.start([w], [0.0])
    a.step(0.1)
    assert a.offset_m[0] == pytest.approx(0.002 * (1 - math.exp(-1.0)))
    b.run(100, 0.001)  # the same 0.1 s as a block
    assert b.offset_m[0] == pytest.approx(0.002 * (1 - math.exp(-1.0)))


def test_a_block_at_unequal_frequencies_is_stepped_with_its_coupling() -> None:
    # 2 Hz and 2.5 Hz pulled together at k = 10/s: a block must equal one period at a time
    waves = [
        ServoWave(amplitude_m=0.01, frequency_hz=2.0, coupling_per_s=10.0),
        ServoWave(amplitude_m=0.01, frequency_hz=2.5, coupling_per_s=10.0, phase_deg=180.0),
    ]
    a, b = Oscillator(2), Oscillator(2)
    a.start(waves, [0.0, 0.0])
    b.start(waves, [0.0, 0.0])
    block = a.run(200, 0.001)
    steps = np.stack([b.step(0.001) for _ in range(200)])
    np.testing.assert_allclose(block, steps, atol=1e-12)
    # and the coupling acted: the front's phase rate is below 2π·2.5 (pulled towards the rear's)
    free = math.radians(180.0) + 2 * math.pi * 2.5 * 0.2
    assert (a.phase_rad[1] - free) % (2 * math.pi) > math.pi  # behind where it would be unpulled
