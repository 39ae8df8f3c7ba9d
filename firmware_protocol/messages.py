"""Every message of the host ⇄ device protocol, with its id, direction, fields and enumerations.

Ids are 7 bits; on CAN a lower id wins arbitration, so ids are grouped by urgency:
0x00–0x07 safety, 0x08–0x0F link upkeep, 0x10–0x1F real-time streams, 0x20–0x3F configuration.
Commands marked acked carry a `seq` that the device echoes in its Ack or Nack.
"""

from __future__ import annotations

import enum

from firmware_protocol.schema import (
    I16,
    I24,
    I32,
    U2,
    U4,
    U6,
    U8,
    U12,
    U16,
    U24,
    U32,
    Direction,
    Message,
    message,
    wire,
)

__all__ = [
    "DECODERS",
    "FAULT_VALUE_UNITS",
    "MEANINGS",
    "MESSAGES",
    "Ack",
    "Capability",
    "ClearFault",
    "ConfigureLimits",
    "ConfigureTelemetry",
    "ConfigureWatchdog",
    "DeviceInfo",
    "DeviceLimits",
    "DeviceState",
    "DeviceTiming",
    "EStop",
    "Fault",
    "FaultCode",
    "FaultFlags",
    "GetInfo",
    "Heartbeat",
    "Nack",
    "NackCode",
    "Odometry",
    "OdometryEvent",
    "ResetPlant",
    "SampleClock",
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
    "describe_fault",
    "meaning",
    "telemetry_rate_for",
]

H2D = Direction.HOST_TO_DEVICE
D2H = Direction.DEVICE_TO_HOST
ALL_SERVOS = 0xFF
SEQ_DOC = "command sequence number (host's choice, usually incrementing), echoed in the Ack or Nack"
SERVO_DOC = "servo index (0 = rear, 1 = front)"
MASK_DOC = "bit i selects servo i; 0xFF = every servo"


class DeviceState(enum.IntEnum):
    """The device's state machine (see the protocol spec for the transitions)."""

    BOOT = 0
    IDLE = 1
    RUNNING = 2
    STOPPING = 3
    DIRECT = 4
    FAULT = 5
    ESTOP = 6


class FaultFlags(enum.IntFlag):
    """Latched fault bits, reported in Status (cleared by ClearFault)."""

    WATCHDOG = 1 << 0
    OVERCURRENT = 1 << 1
    TRAVEL_LIMIT = 1 << 2
    UNDERVOLTAGE = 1 << 3
    OVERVOLTAGE = 1 << 4
    STALL = 1 << 5
    COMM = 1 << 6
    ESTOP = 1 << 7
    INTERNAL = 1 << 8
    RESET = 1 << 9


class FaultCode(enum.IntEnum):
    """What a Fault message reports; `value` is in the unit given here."""

    WATCHDOG = 1
    OVERCURRENT = 2
    TRAVEL_LIMIT = 3
    UNDERVOLTAGE = 4
    OVERVOLTAGE = 5
    STALL = 6
    COMM = 7
    ESTOP = 8
    INTERNAL = 9
    RESET = 10


class ServoFlags(enum.IntFlag):
    """Per-servo status bits in each Telemetry sample."""

    ENABLED = 1 << 0
    OSCILLATING = 1 << 1
    DIRECT = 1 << 2
    LIMITED = 1 << 3
    OVERCURRENT = 1 << 4
    FAULT = 1 << 5


class Capability(enum.IntFlag):
    """What a device can do, reported in DeviceInfo."""

    OSCILLATOR = 1 << 0
    DIRECT_SETPOINT = 1 << 1
    CURRENT_SENSE = 1 << 2
    ODOMETRY = 1 << 3
    FINISH_LINE = 1 << 4
    VIRTUAL = 1 << 5
    PLANT_RESET = 1 << 6
    CAN_FD = 1 << 7


class NackCode(enum.IntEnum):
    """Why a command was refused; `detail` is given per code."""

    UNKNOWN_COMMAND = 1
    BAD_VALUE = 2
    BAD_STATE = 3
    LIMIT = 4
    BAD_SERVO = 5
    UNSUPPORTED = 6
    FAULT_LATCHED = 7
    TIME_PAST = 8


class OdometryEvent(enum.IntEnum):
    """Why an Odometry message was sent."""

    PERIODIC = 0
    START_LINE = 1
    FINISH_LINE = 2


MEANINGS: dict[type[enum.Enum], dict[enum.Enum, str]] = {
    DeviceState: {
        DeviceState.BOOT: "starting up (at most 1 s after power-on); answers GetInfo and TimeSyncRequest, "
        "Nacks other acked commands with BAD_STATE",
        DeviceState.IDLE: "servos hold position; waveforms may be staged; the watchdog is disarmed",
        DeviceState.RUNNING: "the on-board oscillators drive the servos; the watchdog is armed",
        DeviceState.STOPPING: "soft stop in progress: amplitudes decaying towards zero at α; watchdog armed",
        DeviceState.DIRECT: "following streamed Setpoint messages; the watchdog is armed",
        DeviceState.FAULT: "a latched fault stopped the servos (they hold where they were measured); "
        "ClearFault to leave",
        DeviceState.ESTOP: "e-stopped: motors unpowered; ClearFault to leave",
    },
    FaultFlags: {
        FaultFlags.WATCHDOG: "no Heartbeat within the watchdog timeout while the watchdog was armed",
        FaultFlags.OVERCURRENT: "a motor current exceeded its configured limit",
        FaultFlags.TRAVEL_LIMIT: "a slider reached the end of its configured travel",
        FaultFlags.UNDERVOLTAGE: "the motor supply fell below the firmware's minimum",
        FaultFlags.OVERVOLTAGE: "the motor supply rose above the firmware's maximum",
        FaultFlags.STALL: "a servo could not follow its command",
        FaultFlags.COMM: "received serial frames with a bad CRC, bad COBS or over-long (informational: "
        "does not stop the servos)",
        FaultFlags.ESTOP: "an EStop was received",
        FaultFlags.INTERNAL: "a firmware-internal error (its Fault value says which)",
        FaultFlags.RESET: "the device restarted (set at boot until cleared; informational): the lasting "
        "record of a restart, since the Fault RESET sent at boot may reach no host",
    },
    FaultCode: {
        FaultCode.WATCHDOG: "value: ms since the last watchdog restart (Heartbeat) when it tripped",
        FaultCode.OVERCURRENT: "value: the measured current in mA (absolute)",
        FaultCode.TRAVEL_LIMIT: "value: the slider position in 0.01 mm",
        FaultCode.UNDERVOLTAGE: "value: the bus voltage in mV, below the firmware's minimum",
        FaultCode.OVERVOLTAGE: "value: the bus voltage in mV, above the firmware's maximum",
        FaultCode.STALL: "value: the following error in 0.01 mm",
        FaultCode.COMM: "value: the count of bad frames received since boot (sent once as the COMM bit "
        "is set, not per frame)",
        FaultCode.ESTOP: "value: 0 (the EStop message itself)",
        FaultCode.INTERNAL: "value: a firmware-defined error code",
        FaultCode.RESET: "value: a firmware-defined reset cause (0 = power-on)",
    },
    ServoFlags: {
        ServoFlags.ENABLED: "motor powered",
        ServoFlags.OSCILLATING: "the on-board oscillator drives this servo",
        ServoFlags.DIRECT: "streamed setpoints drive this servo",
        ServoFlags.LIMITED: "the command was clipped to the configured travel or speed",
        ServoFlags.OVERCURRENT: "current above the configured limit this sample",
        ServoFlags.FAULT: "the device is in FAULT: set on every servo, since any fault stops them all",
    },
    Capability: {
        Capability.OSCILLATOR: "runs the reference oscillator on board (StageWaveform/StageShape/Start)",
        Capability.DIRECT_SETPOINT: "follows streamed Setpoint messages",
        Capability.CURRENT_SENSE: "Telemetry.current_a is measured (otherwise 0)",
        Capability.ODOMETRY: "sends Odometry PERIODIC with the distance travelled (100 Hz)",
        Capability.FINISH_LINE: "sends an Odometry FINISH_LINE event when the robot crosses a "
        "finish-line sensor",
        Capability.VIRTUAL: "a simulated device, not a robot",
        Capability.PLANT_RESET: "accepts ResetPlant (places the simulated robot at the start by itself)",
        Capability.CAN_FD: "accepts CAN FD frames",
    },
    NackCode: {
        NackCode.UNKNOWN_COMMAND: "the message id is not a host → device message; detail: 0, seq: the first "
        "payload byte (0 if none)",
        NackCode.BAD_VALUE: "a field is out of range or the payload length is wrong; detail: index of the "
        "offending field (0 = first), 0xFF for a wrong length",
        NackCode.BAD_STATE: "not allowed in this state; detail: the DeviceState the device is in",
        NackCode.LIMIT: "beyond the device's limits; detail: the servo index whose limit the command exceeds",
        NackCode.BAD_SERVO: "no such servo; detail: the servo index that does not exist, 0xFF for a "
        "servo_mask that selects none of the device's servos",
        NackCode.UNSUPPORTED: "the device lacks a capability; detail: the Capability bit number",
        NackCode.FAULT_LATCHED: "a fault is latched (or its cause persists, for ClearFault); detail: the "
        "FaultCode concerned, 0 if none in particular",
        NackCode.TIME_PAST: "Start's start_time_us is more than 1 s in the past; detail: 0",
    },
    OdometryEvent: {
        OdometryEvent.PERIODIC: "a regular distance update (100 Hz)",
        OdometryEvent.START_LINE: "the robot crossed the start-line sensor",
        OdometryEvent.FINISH_LINE: "the robot crossed the finish-line sensor",
    },
}
"""What each enumeration member means, per enumeration (for FaultCode: the unit of Fault.value; for
NackCode: Nack.detail). Keyed by type first: IntEnum members of different types with the same value
compare equal, so one flat table would let one type's text overwrite another's."""


def meaning(member: enum.Enum) -> str:
    """The documented meaning of one enumeration member."""
    return MEANINGS[type(member)][member]


# Fault.value in words, for a host's message: (unit, raw → unit factor, decimals shown), per code.
FAULT_VALUE_UNITS: dict[FaultCode, tuple[str, float, int]] = {
    FaultCode.WATCHDOG: ("ms", 1.0, 0),
    FaultCode.OVERCURRENT: ("A", 0.001, 1),
    FaultCode.TRAVEL_LIMIT: ("mm", 0.01, 2),
    FaultCode.UNDERVOLTAGE: ("V", 0.001, 2),
    FaultCode.OVERVOLTAGE: ("V", 0.001, 2),
    FaultCode.STALL: ("mm", 0.01, 2),
    FaultCode.COMM: ("bad frames", 1.0, 0),
    FaultCode.ESTOP: ("", 0.0, 0),
    FaultCode.INTERNAL: ("(firmware code)", 1.0, 0),
    FaultCode.RESET: ("(reset cause)", 1.0, 0),
}


def describe_fault(code: FaultCode, servo: int, value: int) -> str:
    """A Fault in words, with its value in its unit: `over-current on servo 0: 10.0 A`."""
    where = "the device" if servo == 0xFF else f"servo {servo}"
    name = {FaultCode.OVERCURRENT: "over-current", FaultCode.ESTOP: "e-stop"}.get(
        code, code.name.lower().replace("_", " ")
    )
    unit, factor, decimals = FAULT_VALUE_UNITS[code]
    if not unit:
        return f"{name} on {where}"
    return f"{name} on {where}: {value * factor:.{decimals}f} {unit}"


def refusal_for(message_id: int, payload: bytes) -> Nack | None:
    """What a device answers to an intact frame it cannot act on (see "Answers to what a device does
    not expect" in the spec): an unknown or device → host id, or an acked command with a wrong length
    or a field out of range, which come first in the order of refusals. None where the spec says to
    drop it silently (a bad unacked message) or to act on it (an EStop of any length)."""
    seq = payload[0] if payload else 0
    cls = DECODERS.get(message_id)
    if cls is None or cls.DIRECTION is Direction.DEVICE_TO_HOST:
        return Nack(command_id=message_id & 0x7F, seq=seq, error=NackCode.UNKNOWN_COMMAND, detail=0)
    if not cls.ACKED:
        return None
    if len(payload) != cls.SIZE:
        return Nack(command_id=message_id, seq=seq, error=NackCode.BAD_VALUE, detail=0xFF)
    bad = cls.first_invalid_field(payload)
    if bad is None:
        return None  # it is valid: act on it
    return Nack(command_id=message_id, seq=seq, error=NackCode.BAD_VALUE, detail=bad)


def telemetry_rate_for(control_period_us: int, at_most: int) -> int:
    """The highest telemetry rate of at most `at_most` Hz that a device of this control period
    accepts: one whose samples are a whole number of periods apart (10⁶ / (r × dt) whole)."""
    for rate in range(min(at_most, 2000), 0, -1):
        if 1_000_000 % (rate * control_period_us) == 0:
            return rate
    raise ValueError(
        f"no telemetry rate of at most {at_most} Hz fits a control period of {control_period_us} µs"
    )


# --- safety: 0x00–0x07 -----------------------------------------------------------------------


@message(0x00, H2D)
class EStop(Message):
    """Immediate stop: motors unpowered at once, in every state; never refused, never answered.

    The device enters ESTOP, sets the ESTOP fault bit and sends `Fault ESTOP` (value 0) once per
    EStop that finds it not already e-stopped; it stays in ESTOP until an accepted ClearFault. Any
    intact frame of id 0x00 is an EStop, whatever its payload length.
    """


@message(0x01, D2H)
class Fault(Message):
    """A fault happened (sent once per occurrence; Status keeps the latched bit)."""

    code: FaultCode = wire(U8, enum=FaultCode, doc="what happened")
    servo: int = wire(U8, doc="servo concerned, or 0xFF for the whole device")
    value: int = wire(I32, doc="a measurement, in the unit FaultCode gives")


@message(0x02, H2D)
class Stop(Message):
    """Soft stop of every servo: amplitudes decay to zero at rate α, then the servos hold. Unacked.

    A Stop always stops every servo, whatever its mask (stopping one slider and leaving the other
    running is not offered). In every state it cancels a Start not yet committed. In DIRECT the servos
    hold their last command at once. In IDLE, FAULT and ESTOP it changes nothing else.
    """

    servo_mask: int = wire(
        U8, doc="0xFF (v1 defined a mask; since v2 a device stops every servo whatever it says)"
    )


@message(0x03, H2D, acked=True)
class ClearFault(Message):
    """Clear every latched fault bit (and an e-stop): from FAULT or ESTOP the device enters IDLE.

    Refused with `Nack FAULT_LATCHED` (detail = the FaultCode) while a cause persists (a current still
    above its limit, an e-stop input still asserted), and then nothing is cleared. Accepted in IDLE,
    RUNNING, STOPPING and DIRECT too: there it clears the bits (RESET, COMM) and nothing else changes
    (in BOOT it is refused like every acked command). An accepted ClearFault restarts the watchdog
    window.
    """

    seq: int = wire(U8, doc=SEQ_DOC)


# --- link upkeep: 0x08–0x0F ------------------------------------------------------------------


@message(0x08, H2D)
class Heartbeat(Message):
    """The host is alive: every Heartbeat restarts the device's watchdog window."""

    seq: int = wire(U8, doc="increments with every Heartbeat; echoed in Status")


@message(0x09, D2H)
class Status(Message):
    """The device's heartbeat, sent at the configured status rate (default 10 Hz)."""

    state: DeviceState = wire(U4, enum=DeviceState, doc="device state")
    faults: FaultFlags = wire(U12, enum=FaultFlags, doc="latched fault bits")
    bus_voltage_v: float = wire(U16, scale=0.001, unit="V", doc="supply voltage at the motor drivers")
    schema_hash: int = wire(U16, doc="the device's SCHEMA_HASH; a host refuses a mismatch")
    heartbeat_seq: int = wire(U8, doc="seq of the last Heartbeat received")
    seq: int = wire(U8, doc="increments with every Status, for loss counting")


@message(0x0A, D2H)
class Ack(Message):
    """An acked command was accepted."""

    command_id: int = wire(U8, hi=0x7F, doc="id of the accepted message")
    seq: int = wire(U8, doc="its seq")


@message(0x0B, D2H)
class Nack(Message):
    """An acked command was refused; nothing of it took effect."""

    command_id: int = wire(U8, hi=0x7F, doc="id of the refused message")
    seq: int = wire(U8, doc="its seq")
    error: NackCode = wire(U8, enum=NackCode, doc="why")
    detail: int = wire(U8, doc="more on why, as NackCode gives")


# --- real-time streams: 0x10–0x1F ------------------------------------------------------------


@message(0x10, H2D)
class Setpoint(Message):
    """Direct mode: the position one servo must go to now (unacked; stream at a fixed rate)."""

    servo: int = wire(U8, hi=3, doc=SERVO_DOC)
    seq: int = wire(U8, doc="increments per servo with every Setpoint, for loss counting")
    position_mm: float = wire(I16, scale=0.01, unit="mm", doc="slider position from the slide's centre")


@message(0x11, D2H)
class Telemetry(Message):
    """One servo's sample. Sample k of every servo is taken at the same device time (see SampleClock)."""

    seq: int = wire(U8, doc="sample index k mod 256 (the same for every servo's frame of one sample)")
    servo: int = wire(U2, doc=SERVO_DOC)
    flags: ServoFlags = wire(U6, enum=ServoFlags, doc="servo status bits")
    position_mm: float = wire(I16, scale=0.01, unit="mm", doc="measured slider position")
    command_mm: float = wire(I16, scale=0.01, unit="mm", doc="commanded slider position, after the limits")
    current_a: float = wire(I16, scale=0.001, unit="A", doc="motor current")


@message(0x12, D2H)
class SampleClock(Message):
    """Ties sample indices to device time: sample `sample_index` was taken at `device_time_us`.

    Sent when telemetry starts, then at least every 128 samples and once a second; sample k's time is
    device_time_us + (k − sample_index) × 10⁶ / rate_hz.
    """

    sample_index: int = wire(U32, doc="full sample index k")
    device_time_us: int = wire(U32, unit="µs", doc="device clock (wraps every 2³² µs)")


@message(0x13, D2H)
class Odometry(Message):
    """Distance the robot has travelled along the track, measured on the robot or at a sensor."""

    device_time_us: int = wire(U32, unit="µs", doc="device clock when measured")
    distance_mm: float = wire(
        I24,
        scale=0.1,
        unit="mm",
        doc="distance since the last Start from IDLE (a Start while RUNNING keeps it)",
    )
    event: OdometryEvent = wire(U8, enum=OdometryEvent, doc="why this was sent")


@message(0x14, H2D)
class TimeSyncRequest(Message):
    """Asks for the device clock; answered at once by TimeSyncResponse."""

    host_time_us: int = wire(U32, unit="µs", doc="host clock when sent (echoed back)")


@message(0x15, D2H)
class TimeSyncResponse(Message):
    """Both clocks: the request's host time and the device time at which the request was received."""

    host_time_us: int = wire(U32, unit="µs", doc="host_time_us of the request")
    device_time_us: int = wire(U32, unit="µs", doc="device clock on receipt of the request")


# --- configuration: 0x20–0x3F ----------------------------------------------------------------


@message(0x20, H2D)
class GetInfo(Message):
    """Asks who the device is: answered, in every state, by DeviceInfo, DeviceTiming, then one
    DeviceLimits per servo, in that order."""


@message(0x21, D2H)
class DeviceInfo(Message):
    """Who the device is; the host checks protocol_version and schema_hash before anything else."""

    firmware_major: int = wire(U8, doc="firmware version, major")
    firmware_minor: int = wire(U8, doc="firmware version, minor")
    firmware_patch: int = wire(U8, doc="firmware version, patch")
    protocol_version: int = wire(U8, doc="PROTOCOL_VERSION the firmware implements")
    schema_hash: int = wire(U16, doc="SCHEMA_HASH the firmware was built against")
    servo_count: int = wire(U8, lo=1, hi=4, doc="number of servos")
    capabilities: Capability = wire(U8, enum=Capability, doc="what the device can do")


@message(0x2A, D2H)
class DeviceTiming(Message):
    """The device's control period (sent after DeviceInfo, before the DeviceLimits).

    The oscillator, the servo loop, the limits and the watchdog run once per period. Telemetry may run
    at any rate r with 10⁶ / (r × control_period_us) a whole number of periods; 100 Hz always can.
    """

    control_period_us: int = wire(
        U16, lo=500, hi=2000, unit="µs", doc="dt: 500–2000 µs, a whole divisor of 10,000 µs"
    )


@message(0x29, D2H)
class DeviceLimits(Message):
    """One servo's maxima: what the firmware allows at most (sent after DeviceInfo, one per servo).

    They are also the limits in force after boot. Each is the firmware's maximum rounded toward zero
    (never above what it allows), and a ConfigureLimits of exactly these raw values is accepted.
    ConfigureLimits may lower them, never raise them (`Nack LIMIT`); a host applies the lower of what
    its user asked and these.
    """

    servo: int = wire(U8, hi=3, doc=SERVO_DOC)
    travel_mm: float = wire(U16, scale=0.01, unit="mm", hi=300.0, doc="largest allowed |position|")
    current_a: float = wire(U16, scale=0.001, unit="A", hi=30.0, doc="largest over-current threshold")
    speed_mm_s: float = wire(U16, scale=0.1, unit="mm/s", hi=5000.0, doc="largest commanded speed")


@message(0x22, H2D, acked=True)
class ConfigureLimits(Message):
    """One servo's limits, at most its DeviceLimits; the device clips commands to them and faults beyond.

    Accepted in IDLE, RUNNING, STOPPING and DIRECT; the new limits apply from the next control period.
    """

    seq: int = wire(U8, doc=SEQ_DOC)
    servo: int = wire(U8, hi=3, doc=SERVO_DOC)
    travel_mm: float = wire(U16, scale=0.01, unit="mm", hi=300.0, doc="allowed |position| from centre")
    current_a: float = wire(U16, scale=0.001, unit="A", hi=30.0, doc="over-current fault threshold")
    speed_mm_s: float = wire(U16, scale=0.1, unit="mm/s", hi=5000.0, doc="maximum commanded speed")


@message(0x23, H2D, acked=True)
class ConfigureTelemetry(Message):
    """Telemetry and Status rates; telemetry restarts at sample index 0 with a SampleClock.

    The Ack goes out before the first frame of the new stream, which begins with SampleClock(0): every
    Telemetry and SampleClock received before the Ack belongs to the previous configuration. Bits of
    servo_mask for servos the device lacks are ignored; a rate above 0 with a mask that selects none of
    its servos is refused with `Nack BAD_SERVO` (detail 0xFF); a rate that is not a whole number of
    control periods, with `Nack BAD_VALUE` (detail 1).
    """

    seq: int = wire(U8, doc=SEQ_DOC)
    rate_hz: int = wire(U16, hi=2000, unit="Hz", doc="Telemetry samples per second per servo (0 = off)")
    servo_mask: int = wire(U8, doc=MASK_DOC)
    status_rate_hz: int = wire(U8, lo=1, hi=100, unit="Hz", doc="Status messages per second")


@message(0x24, H2D, acked=True)
class ConfigureWatchdog(Message):
    """Watchdog timeout (500 ms from power-on until configured); accepting it restarts the window.

    While armed (RUNNING, STOPPING, DIRECT), a window longer than the timeout with no Heartbeat
    stops the servos where they are, sends `Fault WATCHDOG` and latches FAULT.
    """

    seq: int = wire(U8, doc=SEQ_DOC)
    timeout_ms: int = wire(U16, lo=10, hi=10000, unit="ms", doc="watchdog period")


@message(0x25, H2D, acked=True)
class StageWaveform(Message):
    """Stage one servo's oscillator targets (A_i, f, phase p_i); they take effect at Start.

    Accepted in IDLE, RUNNING, STOPPING and DIRECT. While running, a staged change takes effect at the
    next Start too, and the oscillator moves to it smoothly (amplitude at rate α, phase through the
    coupling). What is staged stays staged until replaced (a Start commits it, and a later Start
    commits it again); a reset forgets it.
    """

    seq: int = wire(U8, doc=SEQ_DOC)
    servo: int = wire(U8, hi=3, doc=SERVO_DOC)
    amplitude_mm: float = wire(U16, scale=0.01, unit="mm", hi=100.0, doc="target amplitude A_i")
    frequency_hz: float = wire(U16, scale=0.001, unit="Hz", hi=20.0, doc="oscillator frequency f")
    phase_deg: float = wire(U16, scale=0.01, unit="°", hi=359.99, doc="phase p_i; φ_ij = p_j − p_i")


@message(0x26, H2D, acked=True)
class StageShape(Message):
    """Stage one servo's offset, duty factor, coupling and α; they take effect at Start.

    There are no defaults: a servo is staged once it has accepted both a StageWaveform and a
    StageShape since boot. Accepted in the states StageWaveform is.
    """

    seq: int = wire(U8, doc=SEQ_DOC)
    servo: int = wire(U8, hi=3, doc=SERVO_DOC)
    offset_mm: float = wire(I16, scale=0.01, unit="mm", lo=-100.0, hi=100.0, doc="target offset O_i")
    duty: float = wire(U8, scale=0.004, lo=0.1, hi=0.9, doc="duty factor D (0.5 = pure sinusoid)")
    coupling_per_s: float = wire(U16, scale=0.01, unit="1/s", hi=200.0, doc="coupling gain k_ij")
    alpha_per_s: float = wire(U8, scale=0.2, unit="1/s", lo=0.2, hi=50.0, doc="amplitude/offset rate α")


@message(0x27, H2D, acked=True)
class Start(Message):
    """Commit every staged parameter of the selected servos at one device time (a deferred trigger).

    The staged values are read at the commit, not at the Ack. From IDLE the oscillators start with
    φ_i = p_i, a_i = 0 and o_i at the servo's *measured* position, so the phase difference is exact
    from the first cycle; while RUNNING the staged targets are adopted. "Past" is decided on the
    wrapping clock by the signed 32-bit difference d = (start_time_us − now) mod 2³² read as int32:
    d ≥ 0 commits at that time, −10⁶ ≤ d < 0 (up to 1 s late) commits at once, d < −10⁶ is refused
    with `Nack TIME_PAST`. start_time_us 0 means "on receipt": a host that means device time 0 sends 1.
    """

    seq: int = wire(U8, doc=SEQ_DOC)
    servo_mask: int = wire(U8, doc=MASK_DOC)
    start_time_us: int = wire(U32, unit="µs", doc="device time to commit at; 0 = on receipt (never a time)")


@message(0x28, H2D, acked=True)
class ResetPlant(Message):
    """Virtual devices only (Capability.PLANT_RESET): rebuild the simulated robot at the start, at rest.

    What an operator does by hand on a real robot: fit the spine and place the robot at the start line.
    It resets the simulated robot only (its pose, speeds, spine and scatter seed; the servos hold where
    it now stands; the distance restarts at 0); the state, the staged waveforms, the limits, the
    streams, the watchdog and the device clock are as they were. Only in IDLE (`Nack BAD_STATE`).
    """

    seq: int = wire(U8, doc=SEQ_DOC)
    seed: int = wire(U32, doc="seed of the repetition's scatter")
    stiffness_n_per_mm: float = wire(
        U24, scale=0.001, unit="N/mm", hi=10000.0, doc="spine spring stiffness; 0 = a rigid spine"
    )


MESSAGES: tuple[type[Message], ...] = (
    EStop,
    Fault,
    Stop,
    ClearFault,
    Heartbeat,
    Status,
    Ack,
    Nack,
    Setpoint,
    Telemetry,
    SampleClock,
    Odometry,
    TimeSyncRequest,
    TimeSyncResponse,
    GetInfo,
    DeviceInfo,
    DeviceTiming,
    DeviceLimits,
    ConfigureLimits,
    ConfigureTelemetry,
    ConfigureWatchdog,
    StageWaveform,
    StageShape,
    Start,
    ResetPlant,
)

DECODERS: dict[int, type[Message]] = {msg.ID: msg for msg in MESSAGES}
assert len(DECODERS) == len(MESSAGES), "message ids must be unique"
