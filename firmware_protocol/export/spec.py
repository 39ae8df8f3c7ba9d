"""The written specification, docs/protocol.md: prose kept here, every table generated from the code.

A test regenerates it and fails if the committed file differs, so the spec cannot drift from the codec.
"""

from __future__ import annotations

import enum

from firmware_protocol import MAX_FRAME, PROTOCOL_VERSION, SCHEMA_HASH
from firmware_protocol.can import can_id
from firmware_protocol.messages import MEANINGS, MESSAGES, ServoFlags, Telemetry
from firmware_protocol.schema import Direction, FieldSpec, Message, _fmt
from firmware_protocol.serial import encode_frame

__all__ = ["export_spec"]

_EXAMPLE = Telemetry(seq=5, servo=1, flags=ServoFlags(3), position_mm=-3.21, command_mm=4.5, current_a=-0.123)

_INTRO = """\
# crawler firmware protocol, version {version}

This is the contract between the host (the `crawler` software) and the robot's microcontroller. It
is generated from the message definitions in `firmware_protocol/` (`crawler export spec`); a test
fails if this file and the code disagree. With it, the C header (`crawler export c-header`) and the
test vectors (`firmware_protocol/vectors.json`) a firmware author can implement the device side.

- Protocol version: **{version}**. Schema hash: **0x{hash:04X}** — the first two bytes (big-endian)
  of the SHA-256 of the canonical schema text (`firmware_protocol.schema_text`), in the spirit of
  MAVLink's CRC_EXTRA. It changes whenever any message, field, type, scale, range or enumeration
  changes. The device reports both in `DeviceInfo` and the hash in every `Status`; the host refuses
  a device whose version or hash differ from its own, naming both.
- Byte order: little-endian throughout.
- Units: millimetres, seconds, amperes, volts and degrees on the wire, as fixed-point integers.

## Payload layout
Every message is a fixed-size payload of 0–8 bytes, so it fits one classic CAN frame. Its fields
are packed **least-significant bit first, in the order listed**, into one little-endian integer:
field 0 occupies bits 0…w₀−1, field 1 the next w₁ bits, and so on (a DBC file calls this Intel byte
order; most fields are whole bytes, a few share one). Signed fields are two's complement of their
width. A field's physical value is `raw × scale`; the host rounds to the nearest raw value when it
encodes. A receiver must reject a payload whose length differs from the message's size, and a field
whose raw value is outside the listed range or enumeration (Nack `BAD_VALUE` on the device; the
host counts it as a remote protocol error).

## CAN
- Classic CAN, 11-bit identifiers: `arbitration_id = (message_id << 4) | node_id`. The message id
  is 7 bits (0x00–0x7F), the node id 4 bits. Devices take node ids 1–15 (default 1); node 0 is the
  broadcast address, used only by the host (a device acts on messages to its own id and to node 0).
  Replies carry the device's own node id.
- The data field is the payload, DLC = the message's size. Lower ids win arbitration, and ids are
  grouped by urgency: 0x00–0x07 safety, 0x08–0x0F link upkeep, 0x10–0x1F real-time streams,
  0x20–0x3F configuration. An EStop (CAN id 0x000/0x00N) beats every other frame on the bus.
- CAN FD is optional (capability `CAN_FD`): the same payloads in FD frames; nothing needs more than
  8 bytes. Extended (29-bit) ids are not part of this protocol and are ignored.
- Bit rate: 1 Mbit/s by default (a classic 1 Mbit/s bus carries about 8,000 frames/s at most).

## Serial
- A frame is `COBS(message_id ‖ payload ‖ crc16) ‖ 0x00`: Consistent Overhead Byte Stuffing, so the
  only 0x00 on the line is the delimiter. `crc16` is CRC-16/CCITT-FALSE (polynomial 0x1021, initial
  value 0xFFFF, no reflection, no final XOR; check value 0x29B1 for ASCII "123456789") over
  `message_id ‖ payload`, sent low byte first.
- The largest frame is {max_frame} bytes before the delimiter (1 + 8 + 2 bytes, plus one COBS
  overhead byte). A receiver discards anything longer up to the next 0x00 and reports it; it
  resynchronises at every 0x00, so a sender may send a lone 0x00 at any time (for example after
  opening the port) and empty frames are ignored.
- Example: `{example_name}` is the frame `{example_hex}`.
- Any baud rate; 1,000,000 baud by default on USB-serial links. No flow control.

## Sequence numbers, acknowledgements and timing
- Commands marked *acked* carry a `seq` chosen by the host (it increments it per command). The
  device answers each with `Ack` (accepted: it has taken effect, or is staged) or `Nack` (refused:
  nothing of it took effect), echoing `command_id` and `seq`, within 10 ms. The host waits for the
  answer before sending the next acked command and retries it (the same message, byte for byte)
  after a timeout; a device that receives again the very command it answered last (same id, seq
  and payload) must answer it again without acting twice. A host starts each session at a random
  `seq`, so a new session's first command is not taken for the last one's retry.
- Streams carry their own counters for loss detection: `Heartbeat.seq`, `Status.seq`,
  `Setpoint.seq` (per servo) and `Telemetry.seq` (the sample index modulo 256).
- Telemetry is sampled on a timer at `ConfigureTelemetry.rate_hz`: sample k of every selected servo
  is taken at the same instant, and `Telemetry.seq = k mod 256`. `SampleClock` ties a full sample
  index to the device clock when telemetry starts, then at least every 128 samples and once a second
  (so a host never has to guess across a wrap of the 8-bit seq), and the host knows every sample's
  device time exactly: `t_k = device_time_us + (k − sample_index) · 10⁶ / rate_hz`.
- The device clock is a free-running microsecond counter (32 bits, wrapping). `TimeSyncRequest` is
  answered at once by `TimeSyncResponse`, carrying the host's time back with the device time of
  receipt; from several exchanges the host estimates offset and drift.

## Device behaviour
States (`DeviceState`): BOOT → IDLE after start-up (with fault bit RESET set until cleared).
- **IDLE**: servos hold position. Waveforms may be staged (`StageWaveform`, `StageShape`); nothing
  moves until `Start`. The first `Setpoint` enters DIRECT.
- **Start** commits every staged parameter of the selected servos at `start_time_us` (device time;
  0 = on receipt) together, like a deferred trigger. From IDLE each oscillator starts with φ_i = p_i,
  a_i = 0 and o_i at the servo's current position (a soft start through α); the state becomes
  RUNNING. While RUNNING, a Start adopts newly staged targets and the oscillator reaches them
  smoothly. Start is refused (`Nack LIMIT`, detail = servo) when |O_i| + A_i exceeds the servo's
  travel or the peak speed 2π·f·A_i / (2·min(D, 1 − D)) exceeds its speed limit, and (`TIME_PAST`)
  when `start_time_us` is more than 1 s in the past.
- **Stop** (soft, unacked): target amplitudes become zero and decay at α (STOPPING); when every
  amplitude is below 1 µm the servos hold and the state is IDLE. In DIRECT, Stop holds the last
  setpoint and returns to IDLE.
- **EStop**: motors unpowered at once, whatever the state; ESTOP is latched until `ClearFault`.
- **Watchdog**: whenever a servo is powered, a gap of more than the watchdog timeout (default 500 ms;
  `ConfigureWatchdog`) between Heartbeats makes the device stop the oscillators and setpoint
  streams at once (the servos hold where they are), send `Fault WATCHDOG`, set the fault bit and
  enter FAULT. The host sends Heartbeats at least four times per timeout.
- **Limits** (`ConfigureLimits`, per servo; at boot, the firmware's own maxima, which a
  ConfigureLimits may lower but not raise: `Nack LIMIT`): commands are clipped to ±travel and to the
  speed limit (Telemetry flag LIMITED); a current above the limit sends `Fault OVERCURRENT` and enters
  FAULT with the servos holding.
- **FAULT** and **ESTOP** refuse everything but GetInfo, TimeSyncRequest, Heartbeat, EStop, Stop and
  ClearFault (`Nack FAULT_LATCHED`). `ClearFault` returns to IDLE and clears the fault bits.
- **Status** is sent at `status_rate_hz` (default 10 Hz) in every state; **telemetry** is off at
  boot (`rate_hz` 0) until configured.
- A device that reports capability `VIRTUAL` is a simulation; with `PLANT_RESET` it accepts
  `ResetPlant`, which puts the simulated robot back at the start (only in IDLE).

## The waveform (on-board oscillator)
{waveform}

## Messages
| id | CAN id (node 1) | message | direction | bytes | acked |
|---|---|---|---|---|---|
{summary}
"""


def _range(spec: FieldSpec) -> str:
    if spec.enum is not None:
        return f"`{spec.enum.__name__}`"
    lo, hi = (r * spec.scale for r in spec.raw_range)
    return f"{_fmt(round(lo, 9))} … {_fmt(round(hi, 9))}"


def _message_section(msg: type[Message]) -> list[str]:
    doc = " ".join(line.strip() for line in (msg.__doc__ or "").strip().splitlines() if line.strip())
    out = [
        f"### {msg.__name__} — 0x{msg.ID:02X}",
        f"{msg.DIRECTION.value}, {msg.SIZE} bytes{', acked' if msg.ACKED else ''}. {doc}",
        "",
    ]
    if not msg.FIELDS:
        return [*out, "No fields (an empty payload).", ""]
    out += ["| bits | field | type | scale | unit | range | meaning |", "|---|---|---|---|---|---|---|"]
    for s in msg.FIELDS:
        bits = f"{s.shift}–{s.shift + s.wire.bits - 1}"
        scale = "1" if s.is_integer else f"{s.scale:g}"
        out.append(f"| {bits} | `{s.name}` | {s.wire.name} | {scale} | {s.unit} | {_range(s)} | {s.doc} |")
    return [*out, ""]


def _enum_section(kind: type[enum.IntEnum] | type[enum.IntFlag]) -> list[str]:
    flag = issubclass(kind, enum.IntFlag)
    doc = (kind.__doc__ or "").strip().splitlines()[0]
    out = [f"### {kind.__name__}{' (bit flags)' if flag else ''}", doc, "", "| value | name | meaning |"]
    out.append("|---|---|---|")
    out += [f"| {f'0x{int(m):X}' if flag else int(m)} | {m.name} | {MEANINGS.get(m, '')} |" for m in kind]
    return [*out, ""]


def _waveform_text() -> str:
    from firmware_protocol import waveform

    lines = (waveform.__doc__ or "").strip().splitlines()[1:]
    body, block = [], False
    for line in lines:
        if line.startswith("    ") and not block:
            body.append("```")
            block = True
        elif block and line and not line.startswith("    "):
            while body[-1] == "":
                body.pop()
            body += ["```", ""]
            block = False
        body.append(line[4:] if block else line)
    if block:
        body.append("```")
    return "\n".join(body).strip()


def export_spec() -> str:
    """The text of docs/protocol.md."""
    summary = "\n".join(
        f"| 0x{m.ID:02X} | 0x{can_id(m.ID, 1):03X} | [{m.__name__}](#{m.__name__.lower()}--0x{m.ID:02x}) "
        f"| {'host → device' if m.DIRECTION is Direction.HOST_TO_DEVICE else 'device → host'} "
        f"| {m.SIZE} | {'yes' if m.ACKED else ''} |"
        for m in MESSAGES
    )
    text = _INTRO.format(
        version=PROTOCOL_VERSION,
        hash=SCHEMA_HASH,
        max_frame=MAX_FRAME,
        example_name=repr(_EXAMPLE),
        example_hex=encode_frame(_EXAMPLE).hex(" "),
        waveform=_waveform_text(),
        summary=summary,
    )
    parts = [text]
    for msg in MESSAGES:
        parts += _message_section(msg)
    parts.append("## Enumerations\n")
    seen: dict[str, type[enum.IntEnum] | type[enum.IntFlag]] = {}
    for msg in MESSAGES:
        for s in msg.FIELDS:
            if s.enum is not None:
                seen.setdefault(s.enum.__name__, s.enum)
    for kind in seen.values():
        parts += _enum_section(kind)
    parts.append("## Schema text\nThe schema hash is computed over exactly this text (UTF-8):\n")
    from firmware_protocol.schema import schema_text

    parts.append("```\n" + schema_text(MESSAGES) + "```\n")
    return "\n".join(parts)
