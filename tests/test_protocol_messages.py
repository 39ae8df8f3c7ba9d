"""Messages validate themselves, fit a CAN frame, and the schema hash tracks their definitions."""

from __future__ import annotations

import dataclasses

import pytest

import firmware_protocol as fp
from firmware_protocol.schema import U8, Direction, Message, message, schema_hash, wire


def test_every_message_fits_a_classic_can_frame_and_ids_are_unique() -> None:
    assert all(0 <= m.SIZE <= 8 for m in fp.MESSAGES)
    assert len({m.ID for m in fp.MESSAGES}) == len(fp.MESSAGES)
    assert all(0 <= m.ID <= 0x7F for m in fp.MESSAGES)


def test_the_issue_message_set_is_covered() -> None:
    names = {m.__name__ for m in fp.MESSAGES}
    assert {
        "DeviceInfo",
        "ConfigureLimits",
        "StageWaveform",
        "StageShape",
        "Start",
        "Stop",
        "EStop",
        "Heartbeat",
        "ClearFault",
        "Setpoint",
        "Telemetry",
        "Status",
        "Fault",
        "TimeSyncRequest",
        "TimeSyncResponse",
        "Odometry",
        "Ack",
        "Nack",
        "ConfigureTelemetry",
        "ConfigureWatchdog",
    } <= names


def test_out_of_range_field_is_refused_naming_field_and_range() -> None:
    with pytest.raises(
        fp.LocalProtocolError, match=r"StageWaveform\.amplitude_mm = 170.0 is out of range 0\.\.100 mm"
    ):
        fp.StageWaveform(seq=1, servo=0, amplitude_mm=170.0, frequency_hz=2.0, phase_deg=0.0)


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"servo": 4}, r"servo = 4 is out of range 0\.\.3"),
        ({"servo": 1.0}, r"servo must be an integer"),
        ({"servo": True}, r"servo must be a number"),
        ({"phase_deg": float("nan")}, r"phase_deg = nan is out of range"),
        ({"phase_deg": 360.0}, r"phase_deg = 360.0 is out of range 0\.\.359\.99"),
        ({"frequency_hz": -0.1}, r"frequency_hz = -0.1 is out of range"),
        ({"frequency_hz": "2"}, r"frequency_hz must be a number"),
    ],
)
def test_bad_field_values_name_the_field(kwargs: dict[str, object], pattern: str) -> None:
    base: dict[str, object] = {
        "seq": 0,
        "servo": 0,
        "amplitude_mm": 10.0,
        "frequency_hz": 2.0,
        "phase_deg": 0.0,
    }
    with pytest.raises(fp.LocalProtocolError, match=pattern):
        fp.StageWaveform(**{**base, **kwargs})  # type: ignore[arg-type]


def test_enumerations_and_flags_are_checked() -> None:
    with pytest.raises(fp.LocalProtocolError, match="is not a NackCode"):
        fp.Nack(command_id=0x25, seq=1, error=99, detail=0)
    with pytest.raises(fp.LocalProtocolError, match="is not a FaultFlags"):
        fp.Status(state=1, faults=1 << 11, bus_voltage_v=12.0, schema_hash=0, heartbeat_seq=0, seq=0)
    ok = fp.Status(
        state=fp.DeviceState.RUNNING,
        faults=fp.FaultFlags.WATCHDOG | fp.FaultFlags.COMM,
        bus_voltage_v=12.0,
        schema_hash=fp.SCHEMA_HASH,
        heartbeat_seq=0,
        seq=0,
    )
    assert fp.Status.decode(ok.encode()) == ok


def test_messages_are_frozen_and_keyword_only() -> None:
    hb = fp.Heartbeat(seq=1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        hb.seq = 2  # type: ignore[misc]
    with pytest.raises(TypeError):
        fp.Heartbeat(1)  # type: ignore[misc]


def test_quantisation_rounds_to_the_nearest_raw_value() -> None:
    msg = fp.Setpoint(servo=0, seq=0, position_mm=1.23456)
    assert fp.Setpoint.decode(msg.encode()).position_mm == pytest.approx(1.23)


def test_decoding_a_field_out_of_range_is_the_remote_end_s_fault() -> None:
    bad = bytes([9, 0, 0, 0])  # Setpoint.servo = 9 (max 3)
    with pytest.raises(fp.FieldValueError, match=r"Setpoint\.servo = 9 is out of range"):
        fp.Setpoint.decode(bad)
    with pytest.raises(fp.FrameLengthError):
        fp.Setpoint.decode(bytes(3))


def test_schema_hash_changes_with_any_definition() -> None:
    @message(0x7E, Direction.HOST_TO_DEVICE)
    class Probe(Message):
        x: int = wire(U8, doc="x")

    @message(0x7E, Direction.HOST_TO_DEVICE)
    class ProbeScaled(Message):
        x: float = wire(U8, scale=0.5, doc="x")

    base = schema_hash(fp.MESSAGES)
    assert base == fp.SCHEMA_HASH
    with_probe = schema_hash((*fp.MESSAGES, Probe))
    assert with_probe != base
    assert schema_hash((*fp.MESSAGES, ProbeScaled)) not in (base, with_probe)


def test_layout_mistakes_are_caught_at_definition() -> None:
    with pytest.raises(TypeError, match="whole bytes"):
        from firmware_protocol.schema import U4

        @message(0x7D, Direction.HOST_TO_DEVICE)
        class Odd(Message):
            x: int = wire(U4, doc="x")


def test_public_api_is_exported() -> None:
    for name in fp.__all__:
        assert hasattr(fp, name), name
    public = {n for n in dir(fp) if not n.startswith("_") and n[0].isupper()}
    public.discard("MutantDict")  # what mutmut's trampolines add to a mutated module (bench/mutation.py)
    assert public <= set(fp.__all__) | {"MEANINGS"}
