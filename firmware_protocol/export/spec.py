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
width. A field's physical value is `raw × scale`, and every scale is 1/n for a whole n (0.01 mm is
1/100 mm): compute it as raw / n, which is correctly rounded, not as raw × 0.01.
- **Rounding, one rule for every sender**: a physical value x becomes the integer nearest to x × n,
  ties away from zero, judged on the exact product of the number the sender holds (a binary64 or
  binary32 value) and n. So 0.125 mm is 13 (not 12, as round-half-to-even gives), −0.125 mm is −13,
  a duty of 0.25 is 63 (0.25f / 0.004f in binary32 is 62.499996: multiply by 250 instead). The
  header's `…_to_raw()` helpers and the host follow this rule; the test vectors' `rounding` list
  holds its ties.
- A receiver must reject a payload whose length differs from the message's size, and a field whose
  raw value is outside the listed range or enumeration (Nack `BAD_VALUE` on the device; the host
  counts it as a remote protocol error). The one exception is EStop: any intact frame of id 0x00 is
  an EStop, whatever its length.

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
stop anything) until a ClearFault. The device sends one `Fault RESET` (servo 0xFF, value = the reset
cause) as it boots, whether or not a host listens, and never again: a host that connects later
learns of the restart from the RESET bit in Status, which is the lasting record.
- **BOOT** lasts at most 1 s after power-on. The device sends Status, answers GetInfo and
  TimeSyncRequest, serves EStop, Stop and Heartbeat, ignores Setpoint, and answers every acked
  command with `Nack BAD_STATE` (detail 0 = BOOT). A host waits for a Status that shows another state.
- **IDLE**: servos hold position. Waveforms may be staged (`StageWaveform`, `StageShape`); nothing
  moves until `Start`. The first `Setpoint` enters DIRECT.
- **Staging.** A servo *has something staged* once it has accepted both a StageWaveform and a
  StageShape since boot: there are no defaults for A, f, p, O, D, k or α. Staging is accepted in IDLE,
  RUNNING, STOPPING and DIRECT and changes nothing until a Start commits it; what is staged stays
  staged (a Start commits it, a later Start commits it again) until replaced or the device resets.
- **Start** commits the staged parameters of the selected servos at `start_time_us` (device time;
  0 = on receipt, never a time: a host that means device time 0 sends 1) together, like a deferred
  trigger. Bits of `servo_mask` for servos the device lacks are ignored; a mask that selects none of
  its servos is refused (`Nack BAD_SERVO`, detail 0xFF). The staged values are read **at the commit**:
  a StageWaveform accepted between the Start's Ack and its commit time is part of it. Until the commit
  the device stays in its state (from IDLE: still IDLE, the watchdog disarmed, the distance not
  reset); at the commit tick it enters (or stays in) RUNNING; a commit from IDLE also restarts the
  watchdog window and the distance at 0 (one while RUNNING or STOPPING restarts neither). A Start
  not yet committed is cancelled by a Stop, by anything that latches FAULT or ESTOP, and by a
  Setpoint that enters DIRECT: it never commits in another state than the one it was accepted in
  (IDLE, RUNNING or STOPPING). From IDLE each oscillator starts with φ_i = p_i, a_i = 0 and o_i at
  the servo's **measured** position (a soft start through α). While RUNNING (or STOPPING), a Start
  adopts the staged targets and the oscillator reaches them smoothly. Start is refused, in this
  order: with `Nack BAD_SERVO` (detail 0xFF) when its mask selects none of the device's servos; with
  `Nack BAD_STATE` in DIRECT; with `Nack BAD_VALUE` (detail = servo) when a selected servo has
  nothing staged (every selected servo is looked at for this before any limit); with `Nack LIMIT`
  (detail = servo) when |O_i| + A_i exceeds the servo's travel or the peak speed 2π·f·A_i /
  (2·min(D, 1 − D)) exceeds its speed limit; with `Nack TIME_PAST` (below). Whether `start_time_us`
  is past is decided on the wrapping clock by the signed 32-bit difference d = (start_time_us − now)
  mod 2³² read as int32: d ≥ 0 commits at that time (so a start may be scheduled up to about 35
  minutes ahead); −1,000,000 ≤ d < 0 (up to 1 s late) commits at once; d < −1,000,000 is refused
  with `Nack TIME_PAST`.
- **Stop** (soft, unacked) stops **every** servo whatever its mask (hosts send 0xFF), and in every
  state cancels a Start not yet committed (in IDLE too, where it changes nothing else). From
  RUNNING, target amplitudes become zero and decay at α (STOPPING); when every amplitude is below
  1 µm the servos hold their last command and the state is IDLE. In DIRECT the servos hold their last
  command (the setpoint after the limits: a clipped move stops where it is) and the state is IDLE at
  once. In FAULT and ESTOP it changes nothing else.
- **EStop** (unacked, never refused): motors unpowered at once, whatever the state. Any intact frame
  of id 0x00 is an EStop whatever its payload length (on CAN, any data frame of that id, whatever
  its DLC; remote frames are not part of this protocol and are ignored). In ESTOP nothing holds the
  sliders: each servo's reported command stays at the position measured at the EStop, and an
  accepted ClearFault powers them again holding where they are then measured (no move back). The
  device enters ESTOP, sets the fault bit ESTOP **and** sends one `Fault ESTOP` (servo 0xFF, value
  0) when it was not already e-stopped. ESTOP is latched until an accepted ClearFault.
- **FAULT** and **ESTOP** refuse every acked command but ClearFault with `Nack FAULT_LATCHED`
  (detail = the FaultCode of the one latched bit, 0 if several; RESET and COMM, which are
  informational, do not count); GetInfo, TimeSyncRequest, Heartbeat, EStop and
  Stop are served as usual, and Setpoint is ignored. In FAULT every servo's Telemetry flag FAULT is
  set, whichever servo (or the whole device) the fault concerned: a fault stops them all.
- **Holding.** Where this spec says the servos *hold where they are* (a latched fault, the watchdog,
  a ClearFault that leaves FAULT or ESTOP), each holds its **measured** position at that moment: a
  servo behind its command stops where it is instead of catching up (from a fault, its command goes
  there within the speed limit). An EStop holds nothing (the motors are unpowered): the command it
  reports stays at the position measured at the EStop. Where the spec says they *hold their last
  command* (the end of a soft stop, Stop in DIRECT), the command stays where it was on the last
  control period.
- **ClearFault** clears every latched bit; from FAULT or ESTOP the device enters IDLE (servos hold
  where they are). It is refused with `Nack FAULT_LATCHED` (detail = the FaultCode) while a cause
  persists — a current still above its limit, a hardware e-stop input still asserted — and then
  nothing is cleared. In IDLE, RUNNING, STOPPING or DIRECT it is accepted, clears the bits (RESET,
  COMM) and changes nothing else. In BOOT it is refused like every acked command.
- **Setpoint** (unacked) is acted on in IDLE (it enters DIRECT) and DIRECT; in every other state it
  is ignored, and one naming a servo the device lacks is ignored too.
- **ConfigureLimits**, **ConfigureTelemetry** and **ConfigureWatchdog** are accepted in IDLE,
  RUNNING, STOPPING and DIRECT; new limits apply from the next control period (a command beyond a
  lowered travel is clipped, with LIMITED).
- A device that reports capability `VIRTUAL` is a simulation; with `PLANT_RESET` it accepts
  `ResetPlant` (only in IDLE; `Nack BAD_STATE` otherwise), which resets the simulated robot alone: its
  pose, speeds, spine and scatter seed; the servos then hold where it stands and the distance restarts
  at 0. The state, the staged waveforms, the limits, the streams, the watchdog and the device clock
  are as they were.

### The order of refusals
An acked command is judged in this order, and the first rule it breaks names the Nack:
1. the very command answered last (same id, seq and payload bytes): its answer again, acting once;
2. a wrong payload length: `BAD_VALUE`, detail 0xFF;
3. a field out of its range or enumeration: `BAD_VALUE`, detail = the first such field's index;
4. BOOT: `BAD_STATE`, detail 0;
5. FAULT or ESTOP, for any command but ClearFault: `FAULT_LATCHED`;
6. the command's own rules, in this order: a servo the device lacks or a mask that selects none of
   its servos (`BAD_SERVO`); a capability it lacks (`UNSUPPORTED`); the state (`BAD_STATE`); a value
   in range that the device cannot take (`BAD_VALUE`: nothing staged for a Start, detail the servo;
   a telemetry rate that is not a whole number of control periods, detail 1); the limits (`LIMIT`);
   the time (`TIME_PAST`); for ClearFault, a cause that persists (`FAULT_LATCHED`).

### The watchdog
- The watchdog is **armed only in RUNNING, STOPPING and DIRECT** — the states in which the servos
  follow a moving command. In BOOT, IDLE, FAULT and ESTOP it is disarmed and never trips, so a
  device left alone between host sessions stays IDLE.
- Its window **restarts** at power-on, at every Heartbeat, at an accepted ClearFault, at an accepted
  ConfigureWatchdog, at a Start's commit from IDLE and on entering DIRECT (the command that moves
  the robot from rest came from a live host; a Start while RUNNING or STOPPING, and a Setpoint in
  DIRECT, do not restart it: only a Heartbeat says the host is still there). While armed, when more
  than the timeout has passed since the window last restarted, the device stops the oscillators and
  setpoint streams at once (the servos hold where they are), sends `Fault WATCHDOG` (value = the ms
  since the last restart), sets the fault bit and enters FAULT. A device checks at least every
  control period, so it trips within the timeout plus one period.
- The timeout is **500 ms** from power-on until a `ConfigureWatchdog` sets another (10–10,000 ms);
  a reset restores 500 ms. The `crawler` host configures 250 ms, and sends a Heartbeat every 20 ms
  (at least four per timeout), its first one before any ClearFault.

### Limits
- At boot each servo's limits are the firmware's own maxima, which the device reports in one
  `DeviceLimits` per servo after every `DeviceInfo`, each rounded toward zero to its field's
  resolution (the one exception to the rounding rule: a reported maximum is never above what the
  firmware allows), and compares a ConfigureLimits raw value against that reported raw value, so the
  reported maxima themselves are always accepted. `ConfigureLimits` may lower them, never raise
  them (`Nack LIMIT`, detail = servo). A host applies the lower of what its user asked and these, and
  refuses a trial that needs more before anything moves.
- Commands are clipped to ±travel and to the speed limit (Telemetry flag LIMITED); a current above
  the limit sends `Fault OVERCURRENT` (value in mA) and enters FAULT with the servos holding where
  they are.

### Streams and timing
- **Status** is sent at `status_rate_hz` (default 10 Hz) in every state, BOOT included.
- **Telemetry** is off at boot (`rate_hz` 0) until configured; a sample must fall every whole number
  of control periods (`Nack BAD_VALUE`, detail 1, otherwise); 100 Hz always does.
- **The session boundary.** A device's streams outlive a host: when a host leaves, the device goes on
  sending Status, Odometry and the telemetry it was configured for. A new host owns the telemetry
  stream from the Ack of its own ConfigureTelemetry: the device sends that Ack before the first frame
  of the new stream, which begins with SampleClock(sample_index 0). Telemetry and SampleClocks that
  arrive before the Ack are the previous configuration's, and a host counts no loss in them.
- **Odometry** (capability `ODOMETRY`): a PERIODIC message at 100 Hz in every state, with the distance
  since the last Start from IDLE; a Start while RUNNING does not reset it. A `FINISH_LINE` event
  (capability `FINISH_LINE`) is sent once per run, at the device time the sensor saw the robot.
- **Control period**: the reference firmware runs the oscillator and the servo loop at dt = 1 ms.
  A device may use any dt from 500 to 2000 µs that divides 10,000 µs (500, 625, 1000, 1250 or
  2000 µs, so Odometry's 100 Hz is a whole number of periods), and reports it in `DeviceTiming`.
  From IDLE every servo starts at its exact phase and, at equal frequencies, the phase difference
  stays what was staged (p_j − p_i, exact in raw units: a device should keep phases in a fixed-point
  fraction of a turn, as the reference firmware does, or in double precision, so that no rounding
  builds up over a run: float32 phases lose 0.01° within minutes); the coupling term is zero. While
  the coupling re-phases the oscillators after a retarget, 2 ms against 1 ms changes the phase
  difference by at most 0.2° (measured: 180° → 90° with k = 10/s).

### Answers to what a device does not expect
- An unknown message id, or (on serial) a device → host id received by the device:
  `Nack UNKNOWN_COMMAND` with `command_id` = that id's low 7 bits (a serial frame's id byte may be
  0x80–0xFF), `seq` = its first payload byte (0 if the payload is empty), detail 0. On CAN a device
  ignores device → host ids: other devices send them.
- An acked command whose payload length is wrong: `Nack BAD_VALUE`, detail 0xFF; one whose field is
  out of range: `Nack BAD_VALUE`, detail = the index of that field in the message's table (0 = seq).
  Their `seq` is the first payload byte. Unacked messages with such errors are dropped.
- A serial frame with a bad CRC or bad COBS, shorter than an id and a CRC, or over-long: dropped,
  counted, fault bit COMM set (informational); the receiver resynchronises at the next 0x00. When
  the bit goes from clear to set the device sends one `Fault COMM` (servo 0xFF, value = the bad
  frames counted since boot); more bad frames while it is set send nothing (a noisy line must not
  flood the link), and after a ClearFault the next bad frame sends one again. An intact frame with a
  wrong length or value is not a framing error: it is refused (acked commands) or dropped, and sets
  no COMM bit. None of these may disturb a running oscillator.

### For the host
A trial's course is 2300 mm by default (`crawler trial --distance MM`). The `crawler` host opens a
session in this order: (serial) a lone 0x00; GetInfo, reading DeviceInfo (it refuses another
protocol version or schema hash), DeviceTiming and the DeviceLimits; it waits up to 0.5 s for a
Status and, while the device is in BOOT, up to 1.5 s for another state; then a Heartbeat (and every
20 ms from then on, for as long as it holds the link), Stop, ClearFault, seven TimeSyncRequests 20 ms
apart, ConfigureWatchdog, ConfigureTelemetry (at the highest rate of at most 500 Hz the control period
allows), and one ConfigureLimits per servo (the lower of what its user asked and the DeviceLimits).

## Changes from version 2
- `DeviceTiming` (0x2A, new): the control period, sent after DeviceInfo; GetInfo's answer is
  DeviceInfo, DeviceTiming, then the DeviceLimits. The period must divide 10 ms.
- One rounding rule (nearest, ties away from zero, on the exact product) for every sender, and
  scales are 1/n: v2's host rounded half to even and the header divided by a float scale.
- An EStop of any payload length is an EStop (v2 dropped one of the wrong length).
- Stop cancels a pending Start in every state, IDLE included; Stop in DIRECT holds the last command
  after the limits (v2: the setpoint, which a speed-clipped servo then went on moving to).
- What "nothing staged" means (both StageWaveform and StageShape since boot; no defaults), when the
  staged values are read (at the commit), and when a deferred Start enters RUNNING (at the commit).
- `servo_mask`: absent servos' bits ignored, a mask selecting none refused with `BAD_SERVO` 0xFF.
- `start_time_us` 0 is "on receipt" only; "hold where they are" is the measured position (and in
  ESTOP the command stays at the position measured at the EStop); the FAULT servo flag is set on
  every servo in FAULT; where Setpoint, staging and the Configure commands are accepted; what
  ResetPlant resets; what cancels a pending Start; which commits restart the watchdog window
  (from IDLE only); DeviceLimits round toward zero.
- `Fault COMM` once as the bit is set; `Fault RESET` once at boot, the RESET bit being the record.
- The order of refusals; the session boundary (the Ack of ConfigureTelemetry before the new stream).
- The schema text: each line ends with a newline, the last one too.
- The C header: a `…_check()` per message returning the index of the first bad field (what
  `Nack BAD_VALUE` must carry), scales as whole `…_PER_UNIT` counts, `…_from_raw()` as raw / n and
  `…_to_raw()` by the rounding rule. The test vectors add refusals, rounding ties and bad frames.

## Changes from version 1 to 2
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
    parts.append(
        "## Schema text\nThe schema hash is computed over exactly this text (UTF-8): one line per "
        "message, each line ending with a newline (LF), the last one too.\n"
    )
    from firmware_protocol.schema import schema_text

    parts.append("```\n" + schema_text(MESSAGES) + "```\n")
    return "\n".join(parts)
