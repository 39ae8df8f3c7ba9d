"""DYNAMIXEL X-series control tables and Protocol 2.0 packet framing, written from ROBOTIS's e-manual
(https://emanual.robotis.com/docs/en/dxl/x/xm430-w350/ and …/xl430-w250/, and
https://emanual.robotis.com/docs/en/dxl/protocol2/). The host uses the official dynamixel-sdk for
its packets; this module is what the emulator needs to be the servo end, plus the addresses and
units both sides share. No I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "ADDR",
    "MODELS",
    "Field",
    "ModelSpec",
    "crc16",
    "status_packet",
    "stuff",
    "unstuff",
]

# Control table addresses shared by the X-series (e-manual, "Control Table of EEPROM/RAM Area").
ADDR = {
    "model_number": 0,  # 2 B, R
    "firmware_version": 6,  # 1 B, R
    "id": 7,
    "baud_rate": 8,  # 0: 9600, 1: 57600 (factory), 2: 115200, 3: 1M, 4: 2M, 5: 3M, 6: 4M, 7: 4.5M
    "return_delay_time": 9,  # unit 2 µs, factory 250 (500 µs)
    "drive_mode": 10,
    "operating_mode": 11,  # 3: position control (factory)
    "current_limit": 38,  # 2 B, unit 2.69 mA (XM430; absent on XL430)
    "velocity_limit": 44,  # 4 B, unit 0.229 rev/min
    "max_position_limit": 48,  # 4 B, pulses (4096/rev)
    "min_position_limit": 52,
    "torque_enable": 64,
    "led": 65,
    "status_return_level": 68,  # 0: ping only, 1: ping and read, 2: all (factory)
    "hardware_error_status": 70,
    "bus_watchdog": 98,  # 1 B, unit 20 ms; 0 off; -1 (0xFF) when it tripped
    "goal_current": 102,
    "goal_velocity": 104,
    "profile_acceleration": 108,  # 4 B, unit 214.577 rev/min² (velocity-based profile)
    "profile_velocity": 112,  # 4 B, unit 0.229 rev/min; 0 = as fast as it can
    "goal_position": 116,  # 4 B, pulses
    "realtime_tick": 120,  # 2 B, ms, wraps at 32767
    "moving": 122,
    "present_current": 126,  # 2 B signed, 2.69 mA (XM430) — Present Load, 0.1 % (XL430)
    "present_velocity": 128,  # 4 B signed, 0.229 rev/min
    "present_position": 132,  # 4 B signed, pulses
    "present_input_voltage": 144,  # 2 B, 0.1 V
    "present_temperature": 146,
}
PULSES_PER_REV = 4096
RPM_PER_UNIT = 0.229
CURRENT_A_PER_UNIT = 2.69e-3
WATCHDOG_S_PER_UNIT = 0.020
RETURN_DELAY_S_PER_UNIT = 2e-6
BAUD_RATES = {
    0: 9600,
    1: 57600,
    2: 115200,
    3: 1_000_000,
    4: 2_000_000,
    5: 3_000_000,
    6: 4_000_000,
    7: 4_500_000,
}

# Status packet error numbers (e-manual, Protocol 2.0, "Status Packet" → Error).
ERR_RESULT_FAIL, ERR_INSTRUCTION, ERR_CRC, ERR_DATA_RANGE, ERR_DATA_LENGTH, ERR_DATA_LIMIT, ERR_ACCESS = (
    range(1, 8)
)

INST = {
    "ping": 0x01,
    "read": 0x02,
    "write": 0x03,
    "reboot": 0x08,
    "status": 0x55,
    "sync_read": 0x82,
    "sync_write": 0x83,
    "fast_sync_read": 0x8A,
}
BROADCAST_ID = 0xFE


@dataclass(frozen=True, slots=True)
class Field:
    """One control-table item: where, how wide, who may write it, its range and initial value."""

    name: str
    address: int
    size: int
    writable: bool
    initial: int
    lo: int = 0
    hi: int = 0  # lo == hi == 0: no range check

    @property
    def eeprom(self) -> bool:
        return self.address < 64  # the EEPROM area can only be written with torque off


def _xm430_w350() -> tuple[Field, ...]:
    F = Field
    return (
        F("model_number", 0, 2, False, 1020),
        F("model_information", 2, 4, False, 0),
        F("firmware_version", 6, 1, False, 52),
        F("id", 7, 1, True, 1, 0, 252),
        F("baud_rate", 8, 1, True, 1, 0, 7),
        F("return_delay_time", 9, 1, True, 250, 0, 254),
        F("drive_mode", 10, 1, True, 0, 0, 13),
        F("operating_mode", 11, 1, True, 3, 0, 16),
        F("secondary_id", 12, 1, True, 255, 0, 255),
        F("protocol_type", 13, 1, True, 2, 1, 2),
        F("homing_offset", 20, 4, True, 0, -1_044_479, 1_044_479),
        F("moving_threshold", 24, 4, True, 10, 0, 1023),
        F("temperature_limit", 31, 1, True, 80, 0, 100),
        F("max_voltage_limit", 32, 2, True, 160, 60, 160),
        F("min_voltage_limit", 34, 2, True, 95, 60, 160),
        F("pwm_limit", 36, 2, True, 885, 0, 885),
        F("current_limit", 38, 2, True, 1193, 0, 1193),
        F("velocity_limit", 44, 4, True, 200, 0, 1023),
        F("max_position_limit", 48, 4, True, 4095, 0, 4095),
        F("min_position_limit", 52, 4, True, 0, 0, 4095),
        F("shutdown", 63, 1, True, 52, 0, 255),
        F("torque_enable", 64, 1, True, 0, 0, 1),
        F("led", 65, 1, True, 0, 0, 1),
        F("status_return_level", 68, 1, True, 2, 0, 2),
        F("registered_instruction", 69, 1, False, 0),
        F("hardware_error_status", 70, 1, False, 0),
        F("velocity_i_gain", 76, 2, True, 1920, 0, 16383),
        F("velocity_p_gain", 78, 2, True, 100, 0, 16383),
        F("position_d_gain", 80, 2, True, 0, 0, 16383),
        F("position_i_gain", 82, 2, True, 0, 0, 16383),
        F("position_p_gain", 84, 2, True, 800, 0, 16383),
        F("feedforward_2nd_gain", 88, 2, True, 0, 0, 16383),
        F("feedforward_1st_gain", 90, 2, True, 0, 0, 16383),
        F("bus_watchdog", 98, 1, True, 0, 0, 127),
        F("goal_pwm", 100, 2, True, 0, -885, 885),
        F("goal_current", 102, 2, True, 0, -1193, 1193),
        F("goal_velocity", 104, 4, True, 0, -200, 200),
        F("profile_acceleration", 108, 4, True, 0, 0, 32767),
        F("profile_velocity", 112, 4, True, 0, 0, 32767),
        F("goal_position", 116, 4, True, 0, 0, 4095),
        F("realtime_tick", 120, 2, False, 0),
        F("moving", 122, 1, False, 0),
        F("moving_status", 123, 1, False, 0),
        F("present_pwm", 124, 2, False, 0),
        F("present_current", 126, 2, False, 0),
        F("present_velocity", 128, 4, False, 0),
        F("present_position", 132, 4, False, 0),
        F("velocity_trajectory", 136, 4, False, 0),
        F("position_trajectory", 140, 4, False, 0),
        F("present_input_voltage", 144, 2, False, 120),
        F("present_temperature", 146, 1, False, 35),
    )


def _xl430_w250() -> tuple[Field, ...]:
    """The XL430-W250: the same layout without current sensing (no Current Limit, no Goal Current;
    address 126 is Present Load in 0.1 % of the maximum torque), model 1060, Velocity Limit 265."""
    out = []
    for f in _xm430_w350():
        if f.name in ("current_limit", "goal_current"):
            continue
        if f.name == "model_number":
            f = Field("model_number", 0, 2, False, 1060)
        elif f.name == "velocity_limit":
            f = Field("velocity_limit", 44, 4, True, 265, 0, 1023)
        elif f.name == "present_current":
            f = Field("present_load", 126, 2, False, 0)
        elif f.name == "max_voltage_limit":
            f = Field("max_voltage_limit", 32, 2, True, 140, 60, 140)
        elif f.name == "goal_velocity":
            f = Field("goal_velocity", 104, 4, True, 0, -265, 265)
        out.append(f)
    return tuple(out)


@dataclass(frozen=True, slots=True)
class ModelSpec:
    name: str
    number: int
    fields: tuple[Field, ...]
    senses_current: bool  # False: 126 is Present Load
    stall_torque_nm: float  # at the recommended voltage (e-manual, Specifications)
    no_load_rpm: float


MODELS = {
    "XM430-W350": ModelSpec("XM430-W350", 1020, _xm430_w350(), True, 4.1, 46.0),  # at 12.0 V
    "XL430-W250": ModelSpec("XL430-W250", 1060, _xl430_w250(), False, 1.4, 57.0),  # at 11.1 V
}
MODEL_BY_NUMBER = {m.number: m for m in MODELS.values()}


# ------------------------------------------------------------------------------- framing


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray) -> int:
    """Protocol 2.0's CRC-16: polynomial 0x8005, initial 0, not reflected (e-manual, "CRC")."""
    crc = 0
    for b in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(payload: bytes) -> bytes:
    """Byte stuffing from the instruction on: FF FF FD → FF FF FD FD, so no header appears inside."""
    out = bytearray()
    for b in payload:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(payload: bytes) -> bytes:
    out = bytearray()
    i = 0
    while i < len(payload):
        b = payload[i]
        out.append(b)
        header = b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF
        if header and i + 1 < len(payload) and payload[i + 1] == 0xFD:
            i += 1  # the stuffed byte
        i += 1
    return bytes(out)


HEADER = b"\xff\xff\xfd\x00"


def status_packet(servo_id: int, error: int, params: bytes) -> bytes:
    """FF FF FD 00 ID LEN_L LEN_H 0x55 ERR PARAMS CRC_L CRC_H (params stuffed)."""
    body = stuff(bytes([INST["status"], error]) + params)
    length = len(body) + 2
    head = HEADER + bytes([servo_id, length & 0xFF, length >> 8])
    crc = crc16(head + body)
    return head + body + bytes([crc & 0xFF, crc >> 8])


def instruction_packet(servo_id: int, instruction: int, params: bytes) -> bytes:
    """The host's side of the framing (tests and the bench build raw packets with it)."""
    body = stuff(bytes([instruction]) + params)
    length = len(body) + 2
    head = HEADER + bytes([servo_id, length & 0xFF, length >> 8])
    crc = crc16(head + body)
    return head + body + bytes([crc & 0xFF, crc >> 8])
