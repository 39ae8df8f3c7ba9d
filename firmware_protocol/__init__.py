"""What both ends of the wire agree on, with no I/O: messages, codecs, framing, the waveform.

    from firmware_protocol import SerialDecoder, StageWaveform, encode_frame
    frame = encode_frame(StageWaveform(seq=1, servo=0, amplitude_mm=10, frequency_hz=2.3, phase_deg=0))
    decoder = SerialDecoder(); decoder.feed(frame)
    for msg in decoder.messages(): ...

The written specification (docs/protocol.md) is generated from these definitions by
`crawler export spec`.
"""

from __future__ import annotations

from firmware_protocol.can import BROADCAST_NODE, CanFrame, can_id, decode_can, encode_can, split_can_id
from firmware_protocol.errors import (
    CobsError,
    CrcError,
    FieldValueError,
    FrameLengthError,
    LocalProtocolError,
    ProtocolError,
    RemoteProtocolError,
    UnknownMessageError,
)
from firmware_protocol.messages import (
    ALL_SERVOS,
    DECODERS,
    MESSAGES,
    Ack,
    Capability,
    ClearFault,
    ConfigureLimits,
    ConfigureTelemetry,
    ConfigureWatchdog,
    DeviceInfo,
    DeviceLimits,
    DeviceState,
    DeviceTiming,
    EStop,
    Fault,
    FaultCode,
    FaultFlags,
    GetInfo,
    Heartbeat,
    Nack,
    NackCode,
    Odometry,
    OdometryEvent,
    ResetPlant,
    SampleClock,
    ServoFlags,
    Setpoint,
    StageShape,
    StageWaveform,
    Start,
    Status,
    Stop,
    Telemetry,
    TimeSyncRequest,
    TimeSyncResponse,
    describe_fault,
    meaning,
    refusal_for,
    telemetry_rate_for,
)
from firmware_protocol.schema import Direction, FieldSpec, Message, schema_hash, schema_text, to_raw
from firmware_protocol.serial import (
    MAX_FRAME,
    BadFrame,
    Decoded,
    SerialDecoder,
    crc16,
    decode_frame,
    encode_frame,
    encode_raw_frame,
)

PROTOCOL_VERSION = 3
"""Bumped by hand when the meaning of the protocol changes in a way the schema hash cannot see."""

SCHEMA_HASH = schema_hash(MESSAGES)
"""16-bit hash of every message definition; both ends must carry the same one."""

__all__ = [
    "ALL_SERVOS",
    "BROADCAST_NODE",
    "DECODERS",
    "MAX_FRAME",
    "MESSAGES",
    "PROTOCOL_VERSION",
    "SCHEMA_HASH",
    "Ack",
    "BadFrame",
    "CanFrame",
    "Capability",
    "ClearFault",
    "CobsError",
    "ConfigureLimits",
    "ConfigureTelemetry",
    "ConfigureWatchdog",
    "CrcError",
    "Decoded",
    "DeviceInfo",
    "DeviceLimits",
    "DeviceState",
    "DeviceTiming",
    "Direction",
    "EStop",
    "Fault",
    "FaultCode",
    "FaultFlags",
    "FieldSpec",
    "FieldValueError",
    "FrameLengthError",
    "GetInfo",
    "Heartbeat",
    "LocalProtocolError",
    "Message",
    "Nack",
    "NackCode",
    "Odometry",
    "OdometryEvent",
    "ProtocolError",
    "RemoteProtocolError",
    "ResetPlant",
    "SampleClock",
    "SerialDecoder",
    "ServoFlags",
    "Setpoint",
    "StageShape",
    "StageWaveform",
    "Start",
    "Status",
    "Stop",
    "Telemetry",
    "TimeSyncRequest",
    "TimeSyncResponse",
    "UnknownMessageError",
    "can_id",
    "crc16",
    "decode_can",
    "decode_frame",
    "describe_fault",
    "encode_can",
    "encode_frame",
    "encode_raw_frame",
    "meaning",
    "refusal_for",
    "schema_hash",
    "schema_text",
    "split_can_id",
    "telemetry_rate_for",
    "to_raw",
]
