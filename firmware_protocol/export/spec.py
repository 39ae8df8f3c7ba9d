"""The written specification, docs/protocol.md: prose kept here, every table generated from the code.

A test regenerates it and fails if the committed file differs, so the spec cannot drift from the codec.
"""

from __future__ import annotations

import enum
import math

from firmware_protocol import MAX_FRAME, PROTOCOL_VERSION, SCHEMA_HASH
from firmware_protocol.can import can_id
from firmware_protocol.messages import MESSAGES, ServoFlags, Telemetry, meaning
from firmware_protocol.schema import Direction, FieldSpec, Message
from firmware_protocol.serial import encode_frame

__all__ = ["export_spec"]

_EXAMPLE = Telemetry(seq=5, servo=1, flags=ServoFlags(3), position_mm=-3.21, command_mm=4.5, current_a=-0.123)

_INTRO = """\
# crawler firmware protocol, version {version}

This is the contract between the host (the `crawler` software) and the robot's microcontroller. It
is generated from the message definitions in the host's code (`crawler export spec`), and a test
fails if the two disagree. With this text, the C header (`crawler export c-header -o crawler_protocol.h`)
and the test vectors (`crawler export vectors -o vectors.json`: every message's payload, CAN frame
and serial frame, for a firmware's own tests), a firmware author can implement the device side
without reading the host's code. `crawler conformance --device URI` grades a firmware against it.

- Protocol version: **{version}**. Schema hash: **0x{hash:04X}** — the first two bytes (big-endian)
  of the SHA-256 of the canonical schema text at the end of this document, in the spirit of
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
Everything below is what a device must do; where a rule names a number, that number is the rule.

### States
`DeviceState`: BOOT → IDLE after start-up, with fault bit RESET set (informational; it does not
stop anything) until a ClearFault, and one `Fault RESET` sent.
- **BOOT** lasts at most 1 s after power-on. The device sends Status, answers GetInfo and
  TimeSyncRequest, and answers every acked command with `Nack BAD_STATE` (detail 0 = BOOT). A host
  waits for a Status that shows another state.
- **IDLE**: servos hold position. Waveforms may be staged (`StageWaveform`, `StageShape`); nothing
  moves until `Start`. The first `Setpoint` enters DIRECT.
- **Start** commits every staged parameter of the selected servos at `start_time_us` (device time;
  0 = on receipt) together, like a deferred trigger. From IDLE each oscillator starts with φ_i = p_i,
  a_i = 0 and o_i at the servo's **measured** position (a soft start through α); the state becomes
  RUNNING. While RUNNING (or STOPPING), a Start adopts newly staged targets and the oscillator
  reaches them smoothly. Start is refused with `Nack LIMIT` (detail = servo) when |O_i| + A_i exceeds
  the servo's travel or the peak speed 2π·f·A_i / (2·min(D, 1 − D)) exceeds its speed limit; with
  `Nack BAD_VALUE` (detail = servo) when a selected servo has nothing staged; with `Nack BAD_STATE`
  in DIRECT. Whether `start_time_us` is past is decided on the wrapping clock by the signed 32-bit
  difference d = (start_time_us − now) mod 2³² read as int32: d ≥ 0 commits at that time (so a start
  may be scheduled up to about 35 minutes ahead); −1,000,000 ≤ d < 0 (up to 1 s late) commits at
  once; d < −1,000,000 is refused with `Nack TIME_PAST`.
- **Stop** (soft, unacked) stops **every** servo whatever its mask (hosts send 0xFF) and cancels a
  Start not yet committed: target amplitudes become zero and decay at α (STOPPING); when every
  amplitude is below 1 µm the servos hold and the state is IDLE. In DIRECT, Stop holds the last
  setpoint and returns to IDLE at once. In IDLE, FAULT and ESTOP it changes nothing.
- **EStop** (unacked, never refused): motors unpowered at once, whatever the state. The device
  enters ESTOP, sets the fault bit ESTOP **and** sends one `Fault ESTOP` (servo 0xFF, value 0) when
  it was not already e-stopped. ESTOP is latched until an accepted ClearFault.
- **FAULT** and **ESTOP** refuse every acked command but ClearFault with `Nack FAULT_LATCHED`
  (detail = the FaultCode that latched, 0 if several); GetInfo, TimeSyncRequest, Heartbeat, EStop and
  Stop are served as usual, and Setpoint is ignored.
- **ClearFault** clears every latched bit; from FAULT or ESTOP the device enters IDLE (servos hold
  where they are). It is refused with `Nack FAULT_LATCHED` (detail = the FaultCode) while a cause
  persists — a current still above its limit, a hardware e-stop input still asserted — and then
  nothing is cleared. In RUNNING, STOPPING or DIRECT it is accepted, clears the bits (RESET, COMM)
  and changes nothing else. In BOOT it is refused like every acked command.
- A device that reports capability `VIRTUAL` is a simulation; with `PLANT_RESET` it accepts
  `ResetPlant`, which puts the simulated robot back at the start (only in IDLE; `Nack BAD_STATE`
  otherwise).

### The watchdog
- The watchdog is **armed only in RUNNING, STOPPING and DIRECT** — the states in which the servos
  follow a moving command. In BOOT, IDLE, FAULT and ESTOP it is disarmed and never trips, so a
  device left alone between host sessions stays IDLE.
- Its window **restarts** at power-on, at every Heartbeat, at an accepted ClearFault, at an accepted
  ConfigureWatchdog, and on entering RUNNING or DIRECT (the command that moves the robot came from a
  live host). While armed, when more than the timeout has passed since the window last restarted,
  the device stops the oscillators and setpoint streams at once (the servos hold where they are),
  sends `Fault WATCHDOG` (value = the ms since the last restart), sets the fault bit and enters FAULT.
  A device checks at least every control period, so it trips within the timeout plus one period.
- The timeout is **500 ms** from power-on until a `ConfigureWatchdog` sets another (10–10,000 ms);
  a reset restores 500 ms. The `crawler` host configures 250 ms, and sends a Heartbeat every 20 ms
  (at least four per timeout), its first one before any ClearFault.

### Limits
- At boot each servo's limits are the firmware's own maxima, which the device reports in one
  `DeviceLimits` per servo after every `DeviceInfo`. `ConfigureLimits` may lower them, never raise
  them (`Nack LIMIT`, detail = servo). A host applies the lower of what its user asked and these, and
  refuses a trial that needs more before anything moves.
- Commands are clipped to ±travel and to the speed limit (Telemetry flag LIMITED); a current above
  the limit sends `Fault OVERCURRENT` (value in mA) and enters FAULT with the servos holding.

### Streams and timing
- **Status** is sent at `status_rate_hz` (default 10 Hz) in every state, BOOT included.
- **Telemetry** is off at boot (`rate_hz` 0) until configured; the rate must divide the control rate
  (`Nack BAD_VALUE`, detail 1, otherwise).
- **Odometry** (capability `ODOMETRY`): a PERIODIC message at 100 Hz in every state, with the distance
  since the last Start from IDLE; a Start while RUNNING does not reset it. A `FINISH_LINE` event
  (capability `FINISH_LINE`) is sent once per run, at the device time the sensor saw the robot.
- **Control period**: the reference firmware runs the oscillator and the servo loop at dt = 1 ms.
  A device may use any dt from 0.5 to 2 ms: from IDLE every servo starts at its exact phase and,
  at equal frequencies, the phase difference stays exact whatever dt (the coupling term is zero);
  while the coupling re-phases the oscillators after a retarget, 2 ms against 1 ms changes the phase
  difference by at most 0.2° (measured: 180° → 90° with k = 10/s).

### Answers to what a device does not expect
- An unknown message id, or (on serial) a device → host id received by the device:
  `Nack UNKNOWN_COMMAND` with `command_id` = that id's low 7 bits (a serial frame's id byte may be
  0x80–0xFF), `seq` = its first payload byte (0 if the payload is empty), detail 0. On CAN a device
  ignores device → host ids: other devices send them.
- An acked command whose payload length is wrong: `Nack BAD_VALUE`, detail 0xFF; one whose field is
  out of range: `Nack BAD_VALUE`, detail = the index of that field in the message's table (0 = seq).
  Their `seq` is the first payload byte. Unacked messages with such errors are dropped.
- A serial frame with a bad CRC or bad COBS, or an over-long frame: dropped, counted, fault bit COMM
  set (informational); the receiver resynchronises at the next 0x00. None of these may disturb a
  running oscillator.

### For the host
A trial's course is 2300 mm by default (`crawler trial --distance MM`). The host opens a session by
sending 0x00, GetInfo (it reads DeviceInfo and the DeviceLimits), a Heartbeat, Stop, ClearFault,
time syncs, ConfigureWatchdog, ConfigureLimits and ConfigureTelemetry, then heartbeats every 20 ms
for as long as it holds the link.

## Changes from version 1
- `DeviceLimits` (0x29, new): the device reports each servo's maxima after DeviceInfo.
- The watchdog runs only in RUNNING, STOPPING and DIRECT, and the events that restart it are listed;
  v1 said "whenever a servo is powered", which tripped a literal device between host sessions. The
  default timeout is one number: 500 ms until configured.
- `Stop` stops every servo whatever its mask; EStop sends `Fault ESTOP` and sets the ESTOP bit.
- Rules that v1 left open are now given: BOOT, the control period, where the offset starts, Start
  times in the past on the wrapping clock, Odometry rate and reset, ClearFault while running and
  when a cause persists, and the Nack detail and seq for bad values and unknown ids.
- Every enumeration member has its own meaning (v1's tables repeated other members' text) and every
  FaultCode the unit of `Fault.value`.
- The C header names scaled fields by their raw unit (`position_raw`, in 0.01 mm) and has inline
  physical ↔ raw helpers; the schema text lists raw ranges.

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
    lo, hi = spec.raw_range
    if spec.is_integer:
        return f"{lo} … {hi}"
    decimals = max(0, -math.floor(math.log10(spec.scale) + 1e-9))  # the scale's own resolution
    return f"{lo * spec.scale:.{decimals}f} … {hi * spec.scale:.{decimals}f}"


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
    out += [f"| {f'0x{int(m):X}' if flag else int(m)} | {m.name} | {meaning(m)} |" for m in kind]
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
