"""Feetech STS/SMS control table and packet framing, from Feetech's own sources:

- [MT] the STS3215 memory table, Feetech's spreadsheet "ST3215 memory table" (as exported in the
  public st3215 crate's build.rs): address, size, initial value, area, access, range and unit of
  each item;
- [SDK] Feetech's SCServo SDK, `SMS_STS.h` / `sms_sts.py` (FTServo_Python, the `scservo_sdk` that
  feetech-servo-sdk packages): the baud-rate codes and the memory-table names, and
  `protocol_packet_handler.py` for the packets (header FF FF, ID, LENGTH, INSTRUCTION or ERROR,
  parameters, checksum = ~(ID + LENGTH + … ) & 0xFF; little-endian words, `SCS_END = 0`) and the
  status error bits.

The host uses feetech-servo-sdk for its packets; this module is what the emulator needs to be the
servo end, plus the addresses and units both sides share. No I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "ADDR",
    "BAUD_RATES",
    "FIELDS",
    "MODELS",
    "Field",
    "ModelSpec",
    "checksum",
    "from_sign_magnitude",
    "status_packet",
    "to_sign_magnitude",
]

# Addresses [MT]/[SDK] (SMS_STS_* in SMS_STS.h); sizes and units from [MT].
ADDR = {
    "firmware_major": 0,  # 1 B, R
    "firmware_minor": 1,  # 1 B, R
    "model_number": 3,  # 2 B, R ("servo main/sub version" 3–4: 777 = 0x0309 for the STS3215)
    "id": 5,
    "baud_rate": 6,  # code, BAUD_RATES
    "return_delay_time": 7,  # unit 2 µs, initial 0
    "response_status_level": 8,  # 0: answer Read and Ping only; 1: answer every instruction (initial)
    "min_angle_limit": 9,  # 2 B, steps, initial 0
    "max_angle_limit": 11,  # 2 B, steps, initial 4095
    "max_temperature_limit": 13,  # 1 B, °C, initial 70
    "max_voltage_limit": 14,  # 1 B, 0.1 V, initial 80
    "min_voltage_limit": 15,  # 1 B, 0.1 V, initial 40
    "max_torque": 16,  # 2 B, 0.1 % of stall torque, initial 1000
    "protection_current": 28,  # 2 B, 6.5 mA, initial 500 (3.25 A)
    "position_offset": 31,  # 2 B, steps, sign bit 11
    "operating_mode": 33,  # 0: position servo (initial), 1: constant speed, 2: PWM, 3: step
    "torque_enable": 40,  # 0 off, 1 on, 128: the present position becomes 2048
    "acceleration": 41,  # 100 steps/s², 0: the servo's own maximum
    "goal_position": 42,  # 2 B, steps, sign bit 15
    "goal_time": 44,  # 2 B, ms (0: the goal speed decides)
    "goal_speed": 46,  # 2 B, steps/s, 0: as fast as the servo can
    "torque_limit": 48,  # 2 B, 0.1 %, from max_torque at power-on
    "lock": 55,  # 0: EEPROM writes are kept through a power cycle; 1: not kept
    "present_position": 56,  # 2 B, steps, sign bit 15
    "present_speed": 58,  # 2 B, steps/s, sign bit 15
    "present_load": 60,  # 2 B, 0.1 % of the drive's duty cycle, sign bit 10
    "present_voltage": 62,  # 1 B, 0.1 V
    "present_temperature": 63,  # 1 B, °C
    "status": 65,  # 1 B, the error bits below
    "moving": 66,  # 1 B
    "present_current": 69,  # 2 B, 6.5 mA, sign bit 15 (SMS_STS.cpp ReadCurrent)
}

STEPS_PER_REV = 4096
CURRENT_A_PER_UNIT = 6.5e-3
VOLT_PER_UNIT = 0.1
RETURN_DELAY_S_PER_UNIT = 2e-6
ACCEL_STEPS_S2_PER_UNIT = 100

# Baud Rate (6) codes: SMS_STS_1M 0 … SMS_STS_38400 7 [SDK]. 76,800 is a servo code the Python
# SDK's PortHandler cannot open (its getCFlagBaud list): the host refuses it with that reason.
BAUD_RATES = {
    0: 1_000_000,
    1: 500_000,
    2: 250_000,
    3: 128_000,
    4: 115_200,
    5: 76_800,
    6: 57_600,
    7: 38_400,
}
SDK_BAUD_RATES = (38_400, 57_600, 115_200, 128_000, 250_000, 500_000, 1_000_000)

# Status packet error bits, also the Status item (65) [SDK ERRBIT_*; MT "servo status"].
ERR_VOLTAGE, ERR_ANGLE, ERR_OVERHEAT, ERR_OVERCURRENT, ERR_OVERLOAD = 1, 2, 4, 8, 32

INST = {"ping": 0x01, "read": 0x02, "write": 0x03, "reg_write": 0x04, "action": 0x05}
INST_SYNC_READ, INST_SYNC_WRITE = 0x82, 0x83
BROADCAST_ID = 0xFE
HEADER = b"\xff\xff"


@dataclass(frozen=True, slots=True)
class Field:
    """One item of the control table [MT]: EEPROM items are writable with torque off only (the
    emulator's rule; the servo itself saves them unless Lock is 1)."""

    name: str
    address: int
    size: int
    initial: int
    writable: bool = True
    eeprom: bool = False
    lo: int = 0
    hi: int = 0  # lo == hi == 0: any value of the size


def _fields() -> tuple[Field, ...]:
    a = ADDR
    e = dict(eeprom=True)
    ro = dict(writable=False)
    return (
        Field("firmware_major", a["firmware_major"], 1, 3, **ro, eeprom=True),
        Field("firmware_minor", a["firmware_minor"], 1, 6, **ro, eeprom=True),
        Field("model_number", a["model_number"], 2, 777, **ro, eeprom=True),
        Field("id", a["id"], 1, 1, lo=0, hi=253, **e),
        Field("baud_rate", a["baud_rate"], 1, 0, lo=0, hi=7, **e),
        Field("return_delay_time", a["return_delay_time"], 1, 0, lo=0, hi=254, **e),
        Field("response_status_level", a["response_status_level"], 1, 1, lo=0, hi=1, **e),
        Field("min_angle_limit", a["min_angle_limit"], 2, 0, lo=0, hi=4094, **e),
        Field("max_angle_limit", a["max_angle_limit"], 2, 4095, lo=1, hi=4095, **e),
        Field("max_temperature_limit", a["max_temperature_limit"], 1, 70, lo=0, hi=100, **e),
        Field("max_voltage_limit", a["max_voltage_limit"], 1, 80, lo=0, hi=254, **e),
        Field("min_voltage_limit", a["min_voltage_limit"], 1, 40, lo=0, hi=254, **e),
        Field("max_torque", a["max_torque"], 2, 1000, lo=0, hi=1000, **e),
        Field("protection_current", a["protection_current"], 2, 500, lo=0, hi=511, **e),
        Field("position_offset", a["position_offset"], 2, 0, **e),
        Field("operating_mode", a["operating_mode"], 1, 0, lo=0, hi=3, **e),
        Field("torque_enable", a["torque_enable"], 1, 0),
        Field("acceleration", a["acceleration"], 1, 0, lo=0, hi=254),
        Field("goal_position", a["goal_position"], 2, 0),
        Field("goal_time", a["goal_time"], 2, 0, lo=0, hi=1000),
        Field("goal_speed", a["goal_speed"], 2, 0),
        Field("torque_limit", a["torque_limit"], 2, 1000, lo=0, hi=1000),
        Field("lock", a["lock"], 1, 0, lo=0, hi=1),
        Field("present_position", a["present_position"], 2, 0, **ro),
        Field("present_speed", a["present_speed"], 2, 0, **ro),
        Field("present_load", a["present_load"], 2, 0, **ro),
        Field("present_voltage", a["present_voltage"], 1, 74, **ro),
        Field("present_temperature", a["present_temperature"], 1, 30, **ro),
        Field("status", a["status"], 1, 0, **ro),
        Field("moving", a["moving"], 1, 0, **ro),
        Field("present_current", a["present_current"], 2, 0, **ro),
    )


FIELDS = _fields()


@dataclass(frozen=True, slots=True)
class ModelSpec:
    name: str
    number: int  # Model Number (3): what Ping's follow-up read returns
    speed_rev_s: float  # rated no-load speed
    stall_torque_nm: float


# STS3215 (7.4 V): 19.5 kg·cm stall, 0.192 s/60° (52 rpm) no load at 7.4 V (Feetech/Waveshare ST3215
# datasheet). Model number 777 (LeRobot's MODEL_NUMBER_TABLE; 0x0309 in [MT] 3–4).
MODELS = {"STS3215": ModelSpec("STS3215", 777, 52 / 60, 19.5 * 0.0980665)}
MODEL_BY_NUMBER = {m.number: m for m in MODELS.values()}


def to_sign_magnitude(value: int, bit: int) -> int:
    """Feetech's signed items: the magnitude below `bit`, the sign in it (SCS_TOSCS)."""
    return (-value) | (1 << bit) if value < 0 else value


def from_sign_magnitude(raw: int, bit: int) -> int:
    """The inverse (SCS_TOHOST)."""
    return -(raw & ((1 << bit) - 1)) if raw & (1 << bit) else raw & ((1 << bit) - 1)


def checksum(body: bytes) -> int:
    """~(ID + LENGTH + INSTRUCTION/ERROR + parameters) & 0xFF."""
    return ~sum(body) & 0xFF


def status_packet(servo_id: int, error: int, params: bytes = b"") -> bytes:
    body = bytes([servo_id, len(params) + 2, error]) + params
    return HEADER + body + bytes([checksum(body)])
