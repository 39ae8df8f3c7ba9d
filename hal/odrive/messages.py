"""ODrive CANSimple messages, written from ODrive's CAN protocol documentation
(https://docs.odriverobotics.com/v/latest/manual/can-protocol.html, firmware 0.6, and its DBC):
standard 11-bit ids `(node_id << 5) | cmd_id`, node ids 0..63, little-endian, IEEE 754 floats.
`Get_*` messages come from the ODrive, cyclically (rates set in its `axis.config.can.*_msg_rate_ms`)
or on request (an RTR frame with the same id). No I/O; `export_dbc()` writes the same table as a DBC
file (hal/odrive/odrive.dbc is its output for nodes 0 and 1).
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

__all__ = [
    "BY_ID",
    "BY_NAME",
    "AxisError",
    "AxisState",
    "ControlMode",
    "InputMode",
    "OdriveMessage",
    "Signal",
    "arbitration_id",
    "decode",
    "encode",
    "export_dbc",
    "split_id",
]


class AxisState(enum.IntEnum):
    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8


class ControlMode(enum.IntEnum):
    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(enum.IntEnum):
    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3
    TRAP_TRAJ = 5


class AxisError(enum.IntFlag):
    """ODrive 0.6 ODriveError bits (the Heartbeat's Axis_Error, Get_Error's Active_Errors)."""

    INITIALIZING = 0x1
    SYSTEM_LEVEL = 0x2
    TIMING_ERROR = 0x4
    MISSING_ESTIMATE = 0x8
    BAD_CONFIG = 0x10
    DRV_FAULT = 0x20
    MISSING_INPUT = 0x40
    DC_BUS_OVER_VOLTAGE = 0x100
    DC_BUS_UNDER_VOLTAGE = 0x200
    DC_BUS_OVER_CURRENT = 0x400
    DC_BUS_OVER_REGEN_CURRENT = 0x800
    CURRENT_LIMIT_VIOLATION = 0x1000
    MOTOR_OVER_TEMP = 0x2000
    INVERTER_OVER_TEMP = 0x4000
    VELOCITY_LIMIT_VIOLATION = 0x8000
    POSITION_LIMIT_VIOLATION = 0x10000
    WATCHDOG_TIMER_EXPIRED = 0x1000000
    ESTOP_REQUESTED = 0x2000000
    SPINOUT_DETECTED = 0x4000000


@dataclass(frozen=True, slots=True)
class Signal:
    """One field: struct code ('f' float32, 'I'/'i' 32-bit, 'H'/'h' 16-bit, 'B' 8-bit), a factor."""

    name: str
    code: str
    factor: float = 1.0
    unit: str = ""

    @property
    def bits(self) -> int:
        return struct.calcsize("<" + self.code) * 8


@dataclass(frozen=True, slots=True)
class OdriveMessage:
    cmd_id: int
    name: str
    sender: str  # "ODrive" or "Host"
    signals: tuple[Signal, ...]
    dlc: int = 8

    @property
    def layout(self) -> str:
        return "<" + "".join(s.code for s in self.signals)


_S = Signal
MESSAGES = (
    OdriveMessage(
        0x01,
        "Heartbeat",
        "ODrive",
        (
            _S("Axis_Error", "I"),
            _S("Axis_State", "B"),
            _S("Procedure_Result", "B"),
            _S("Trajectory_Done_Flag", "B"),
        ),
    ),
    OdriveMessage(0x02, "Estop", "Host", (), dlc=0),
    OdriveMessage(0x03, "Get_Error", "ODrive", (_S("Active_Errors", "I"), _S("Disarm_Reason", "I"))),
    OdriveMessage(0x07, "Set_Axis_State", "Host", (_S("Axis_Requested_State", "I"),)),
    OdriveMessage(
        0x09,
        "Get_Encoder_Estimates",
        "ODrive",
        (_S("Pos_Estimate", "f", 1, "rev"), _S("Vel_Estimate", "f", 1, "rev/s")),
    ),
    OdriveMessage(0x0B, "Set_Controller_Mode", "Host", (_S("Control_Mode", "I"), _S("Input_Mode", "I"))),
    OdriveMessage(
        0x0C,
        "Set_Input_Pos",
        "Host",
        (
            _S("Input_Pos", "f", 1, "rev"),
            _S("Vel_FF", "h", 0.001, "rev/s"),
            _S("Torque_FF", "h", 0.001, "Nm"),
        ),
    ),
    OdriveMessage(
        0x0D, "Set_Input_Vel", "Host", (_S("Input_Vel", "f", 1, "rev/s"), _S("Input_Torque_FF", "f", 1, "Nm"))
    ),
    OdriveMessage(
        0x0F, "Set_Limits", "Host", (_S("Velocity_Limit", "f", 1, "rev/s"), _S("Current_Limit", "f", 1, "A"))
    ),
    OdriveMessage(
        0x11, "Set_Traj_Vel_Limit", "Host", (_S("Traj_Vel_Limit", "f", 1, "rev/s"), _S("Reserved", "I"))
    ),
    OdriveMessage(
        0x12,
        "Set_Traj_Accel_Limits",
        "Host",
        (_S("Traj_Accel_Limit", "f", 1, "rev/s^2"), _S("Traj_Decel_Limit", "f", 1, "rev/s^2")),
    ),
    OdriveMessage(0x14, "Get_Iq", "ODrive", (_S("Iq_Setpoint", "f", 1, "A"), _S("Iq_Measured", "f", 1, "A"))),
    OdriveMessage(
        0x17,
        "Get_Bus_Voltage_Current",
        "ODrive",
        (_S("Bus_Voltage", "f", 1, "V"), _S("Bus_Current", "f", 1, "A")),
    ),
    OdriveMessage(0x18, "Clear_Errors", "Host", (_S("Identify", "B"),), dlc=1),
)
BY_ID = {m.cmd_id: m for m in MESSAGES}
BY_NAME = {m.name: m for m in MESSAGES}


def arbitration_id(node_id: int, cmd_id: int) -> int:
    if not 0 <= node_id <= 0x3F:
        raise ValueError(f"an ODrive node id is 0..63, not {node_id}")
    return (node_id << 5) | cmd_id


def split_id(arbitration: int) -> tuple[int, int]:
    """(node_id, cmd_id)"""
    return arbitration >> 5, arbitration & 0x1F


def encode(name: str, **values: float) -> tuple[int, bytes]:
    """(cmd_id, payload) with the signals in physical units (divided by their factor)."""
    msg = BY_NAME[name]
    raw = []
    for s in msg.signals:
        v = values.get(s.name, 0)
        raw.append(float(v) if s.code == "f" else round(float(v) / s.factor))
    data = struct.pack(msg.layout, *raw) if msg.signals else b""
    return msg.cmd_id, data + bytes(msg.dlc - len(data))


def decode(cmd_id: int, data: bytes) -> tuple[str, dict[str, float]] | None:
    """(name, signals in physical units), or None for a message not in the table / too short."""
    msg = BY_ID.get(cmd_id)
    if msg is None:
        return None
    size = struct.calcsize(msg.layout) if msg.signals else 0
    if len(data) < size:
        return None
    raw = struct.unpack_from(msg.layout, data) if msg.signals else ()
    return msg.name, {
        s.name: (r if s.code == "f" else r * s.factor) for s, r in zip(msg.signals, raw, strict=True)
    }


def export_dbc(nodes: tuple[int, ...] = (0, 1)) -> str:
    """The table as a DBC file: one message per node and command (`Axis<N>_<Name>`)."""
    lines = ['VERSION ""', "", "NS_ :", "", "BS_:", ""]
    lines.append("BU_: Host " + " ".join(f"ODrive_Axis{n}" for n in nodes))
    lines.append("")
    valtypes = []
    for n in nodes:
        for m in MESSAGES:
            fid = arbitration_id(n, m.cmd_id)
            sender = f"ODrive_Axis{n}" if m.sender == "ODrive" else "Host"
            receiver = "Host" if m.sender == "ODrive" else f"ODrive_Axis{n}"
            lines.append(f"BO_ {fid} Axis{n}_{m.name}: {m.dlc} {sender}")
            start = 0
            for s in m.signals:
                sign = "+" if s.code in "IHB" else "-"
                lines.append(
                    f' SG_ {s.name} : {start}|{s.bits}@1{sign} ({s.factor:g},0) [0|0] "{s.unit}" {receiver}'
                )
                if s.code == "f":
                    valtypes.append(f"SIG_VALTYPE_ {fid} {s.name} : 1;")
                start += s.bits
            lines.append("")
    lines += valtypes
    lines.append("")
    return "\n".join(lines)
