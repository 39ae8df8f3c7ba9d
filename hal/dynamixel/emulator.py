"""Two emulated DYNAMIXEL X-series servos on a pseudo-terminal, moving the plant's sliders.

Each servo has the model's control table (hal.dynamixel.table, from ROBOTIS's e-manual)
and answers Protocol 2.0 as the servo does: Ping, Read, Write, Reboot, Sync Read, Fast Sync Read,
Sync Write; EEPROM writable only with torque off; range checks; Status Return Level; the Bus
Watchdog (98, 20 ms units, armed while torque is on; when it trips the servo stops where it is,
98 reads −1 and goal writes are refused until 98 is written 0). Every answer reaches the host when
its last byte would have at the configured baud rate (Baud Rate, address 8): the instruction's wire
time, the Return Delay Time, then the status packet's own wire time, one servo after another.

Not emulated: Bulk Read/Write, Reg Write/Action, the torque–speed curve of the real motor (the
sliders move as the plant's servos do), and current in any mode but position control.
"""

from __future__ import annotations

import math
import os
import struct
from collections.abc import Callable
from typing import IO

import numpy as np

from hal.dynamixel.bus import mapping_from, mapping_query, parse_ids
from hal.dynamixel.table import (
    ADDR,
    BAUD_RATES,
    BROADCAST_ID,
    CURRENT_A_PER_UNIT,
    ERR_ACCESS,
    ERR_CRC,
    ERR_DATA_LENGTH,
    ERR_DATA_RANGE,
    ERR_INSTRUCTION,
    HEADER,
    INST,
    MODELS,
    PULSES_PER_REV,
    RETURN_DELAY_S_PER_UNIT,
    RPM_PER_UNIT,
    WATCHDOG_S_PER_UNIT,
    Field,
    ModelSpec,
    crc16,
    status_packet,
    unstuff,
)
from hal.errors import DeviceUriError
from hal.plant import PlantBlock
from hal.servo.bus import FloatArray
from hal.servo.emulator import PlantFactory, SerialServoEmulator
from hal.servo.emulator import parse_emulator_spec as shared_parse_spec

__all__ = ["DynamixelEmulator", "EmulatedServo", "parse_emulator_spec"]


class EmulatedServo:
    """One servo's control table and the rules for writing it."""

    def __init__(self, model: ModelSpec, servo_id: int) -> None:
        self.model = model
        self.table = bytearray(256)
        for f in model.fields:
            self._put(f, f.initial)
        self.set("id", servo_id)
        self.set("goal_position", 2048)
        self.set("present_position", 2048)
        self.watchdog_tripped = False
        self.last_heard_s = 0.0

    def reboot(self) -> None:
        """The RAM area back to its initial values (torque off); the EEPROM area is kept."""
        for f in self.model.fields:
            if not f.eeprom and f.name not in ("present_position", "present_velocity"):
                self._put(f, f.initial)
        self.watchdog_tripped = False

    def _put(self, f: Field, value: int) -> None:
        self.table[f.address : f.address + f.size] = (value & ((1 << (8 * f.size)) - 1)).to_bytes(
            f.size, "little"
        )

    def get(self, name: str, signed: bool = True) -> int:
        f = next(f for f in self.model.fields if f.name == name or f.address == ADDR.get(name, -1))
        return int.from_bytes(self.table[f.address : f.address + f.size], "little", signed=signed)

    def set(self, name: str, value: int) -> None:
        f = next(f for f in self.model.fields if f.name == name or f.address == ADDR.get(name, -1))
        self._put(f, int(value))

    @property
    def servo_id(self) -> int:
        return self.table[ADDR["id"]]

    @property
    def torque(self) -> bool:
        return self.table[ADDR["torque_enable"]] == 1

    def write(self, address: int, data: bytes) -> int:
        """Write as the servo does: every item touched must exist and be writable (EEPROM only with
        torque off; goal values not while the bus watchdog has tripped) and within range; then all
        or nothing. Returns the status error number (0: done)."""
        end = address + len(data)
        touched = [f for f in self.model.fields if f.address < end and address < f.address + f.size]
        if not touched or any(f.address < address or f.address + f.size > end for f in touched):
            return ERR_DATA_LENGTH  # partial items are refused
        for f in touched:
            if not f.writable or (f.eeprom and self.torque and f.name != "torque_enable"):
                return ERR_ACCESS
            if self.watchdog_tripped and f.name.startswith("goal_"):
                return ERR_ACCESS
            raw = bytes(data[f.address - address : f.address - address + f.size])
            value = int.from_bytes(raw, "little", signed=f.lo < 0)
            if f.name == "bus_watchdog" and value == 0:
                continue
            if (f.lo or f.hi) and not f.lo <= value <= f.hi:
                return ERR_DATA_RANGE
        for f in touched:
            raw = bytes(data[f.address - address : f.address - address + f.size])
            self.table[f.address : f.address + f.size] = raw
            if f.name == "bus_watchdog" and raw[0] == 0:
                self.watchdog_tripped = False  # 0 clears the Bus Watchdog Error
        return 0


def parse_emulator_spec(spec: str) -> tuple[str, dict[str, str]]:
    """`[LINK][?ids=1,2&baudrate=N&model=XM430-W350&mm_per_rev=…&dir=…&zero=…]`."""
    known = {"ids", "baudrate", "model", "mm_per_rev", "dir", "zero"}
    return shared_parse_spec(spec, "--dynamixel", known)


class DynamixelEmulator(SerialServoEmulator):
    """`crawler emulate --dynamixel [LINK][?ids=1,2&baudrate=57600&model=XM430-W350]`."""

    def __init__(
        self,
        spec: str,
        make_plant: PlantFactory,
        *,
        speed: float = 1.0,
        events: IO[str] | None = None,
        on_die: Callable[[], None] | None = None,
    ) -> None:
        link, opts = parse_emulator_spec(spec)
        ids = parse_ids(opts, f"--dynamixel {spec!r}")
        model_name = opts.get("model", "XM430-W350").upper()
        if model_name not in MODELS:
            raise DeviceUriError(f"--dynamixel {spec!r}: model must be one of {', '.join(MODELS)}")
        baud = opts.get("baudrate", "57600")
        by_rate = {v: k for k, v in BAUD_RATES.items()}
        if not baud.isdigit() or int(baud) not in by_rate:
            raise DeviceUriError(
                f"--dynamixel {spec!r}: baudrate must be one the servos support: "
                f"{', '.join(str(b) for b in BAUD_RATES.values())}"
            )
        self.mapping = mapping_from(opts, f"--dynamixel {spec}")
        if link and os.path.dirname(link) and not os.path.isdir(os.path.dirname(link)):
            raise DeviceUriError(f"--dynamixel {link}: no folder {os.path.dirname(link)}")
        super().__init__(make_plant, link=link, n_servos=2, speed=speed, events=events)
        self.model = MODELS[model_name]
        self.servos = [EmulatedServo(self.model, i) for i in ids]
        for s in self.servos:
            s.set("baud_rate", by_rate[int(baud)])
        self._on_die = on_die
        self.packets_in = 0
        self._prev_pos = self.plant.state().position_m.copy()
        self.on_reset()

    @property
    def baudrate(self) -> int:
        return BAUD_RATES[self.servos[0].table[ADDR["baud_rate"]]]

    def describe(self) -> str:
        ids = ",".join(str(s.servo_id) for s in self.servos)
        return self.device_uri(
            "dynamixel", f"ids={ids}", f"baudrate={self.baudrate}", mapping_query(self.mapping)
        )

    # ------------------------------------------------------------------ mapping
    def _ticks(self, position_m: FloatArray) -> FloatArray:
        return np.asarray(self.mapping.to_rev(position_m)) * PULSES_PER_REV

    def on_reset(self) -> None:
        here = self._ticks(self.plant.state().position_m)
        for s, t in zip(self.servos, here, strict=True):
            s.set("present_position", round(float(t)))
            s.set("goal_position", round(float(t)))
        self._prev_pos = self.plant.state().position_m.copy()

    def targets(self) -> tuple[FloatArray, FloatArray]:
        goal_rev = np.array([s.get("goal_position") / PULSES_PER_REV for s in self.servos])
        target = self.mapping.to_m(goal_rev)
        vmax = np.full(2, np.inf)
        for i, s in enumerate(self.servos):
            self.limp[i] = not s.torque
            pv = s.get("profile_velocity")
            if pv > 0:  # a velocity profile: the goal is approached no faster than this
                vmax[i] = pv * RPM_PER_UNIT / 60 * self.mapping.mm_per_rev[i] * 1e-3
        return target, vmax

    def after_block(self, blk: PlantBlock) -> None:
        pos = np.asarray(blk.position_m)[-1]
        cur = np.asarray(blk.current_a)[-1]
        force = np.asarray(blk.force_n)[-1]
        n = len(blk.time_s)
        vel_m_s = (pos - self._prev_pos) / (n * self.dt)
        self._prev_pos = pos.copy()
        ticks = self._ticks(pos)
        for i, s in enumerate(self.servos):
            s.set("present_position", round(float(ticks[i])))
            rpm = vel_m_s[i] * 1e3 / self.mapping.mm_per_rev[i] * 60 * self.mapping.direction[i]
            s.set("present_velocity", round(rpm / RPM_PER_UNIT))
            if self.model.senses_current:
                s.set("present_current", max(-32768, min(32767, round(float(cur[i]) / CURRENT_A_PER_UNIT))))
            else:  # Present Load: 0.1 % of the stall torque, from the slider force through the pulley
                radius_m = self.mapping.mm_per_rev[i] * 1e-3 / (2 * math.pi)
                load = float(force[i]) * radius_m / self.model.stall_torque_nm * 1000
                s.set("present_current", max(-1000, min(1000, round(load))))
            s.set("realtime_tick", round(self.now_s * 1000) % 32768)
            s.set("moving", int(abs(rpm) > 0.5))
            wd = s.table[ADDR["bus_watchdog"]]
            if s.torque and 1 <= wd <= 127 and not s.watchdog_tripped:
                quiet = self.now_s - s.last_heard_s
                if quiet > wd * WATCHDOG_S_PER_UNIT:
                    s.watchdog_tripped = True
                    s.table[ADDR["bus_watchdog"]] = 0xFF
                    s.set("goal_position", round(float(ticks[i])))  # stops where it is
                    self.log("watchdog_trip", id=s.servo_id, quiet_ms=round(quiet * 1000, 1))
                    self.log("servos_stopped", id=s.servo_id)

    # ------------------------------------------------------------------ the wire
    def parse(self, arrived: float) -> None:
        buf = self.rx
        while True:
            start = buf.find(HEADER)
            if start < 0:
                del buf[: max(0, len(buf) - 3)]
                return
            del buf[:start]
            if len(buf) < 7:
                return
            length = buf[5] | (buf[6] << 8)
            if length < 3 or length > 1024:
                del buf[:1]
                continue
            total = 7 + length
            if len(buf) < total:
                return
            packet = bytes(buf[:total])
            del buf[:total]
            # The instruction's last byte reaches the servos this long after the host wrote it.
            end = self.receive(arrived, total)  # its last byte reaches the servos
            crc = packet[-2] | (packet[-1] << 8)
            if crc16(packet[:-2]) != crc:
                self._answer_crc_error(packet, end)
                continue
            body = unstuff(packet[7:-2])
            self._handle(packet[4], body[0], body[1:], end)

    def _answer_crc_error(self, packet: bytes, end: float) -> None:
        servo = self._by_id(packet[4])
        if servo is not None:
            self._reply(servo, ERR_CRC, b"", end)

    def _by_id(self, servo_id: int) -> EmulatedServo | None:
        return next((s for s in self.servos if s.servo_id == servo_id), None)

    def _reply(
        self, servo: EmulatedServo, error: int, params: bytes, end: float, *, is_read: bool = False
    ) -> float:
        """Queue a status packet (if the Status Return Level allows it); returns when it ends."""
        level = servo.table[ADDR["status_return_level"]]
        if level == 0 or (level == 1 and not is_read):
            return end
        packet = status_packet(servo.servo_id, error, params)
        return self._queue(servo, packet, end)

    def _queue(self, servo: EmulatedServo, packet: bytes, end: float) -> float:
        return self.send(packet, end, servo.table[ADDR["return_delay_time"]] * RETURN_DELAY_S_PER_UNIT)

    def _heard(self, servo_id: int) -> None:
        for s in self.servos:
            if servo_id in (s.servo_id, BROADCAST_ID):
                s.last_heard_s = self.now_s

    def _handle(self, servo_id: int, inst: int, params: bytes, end: float) -> None:
        self.packets_in += 1
        self._heard(servo_id)
        if inst == INST["ping"]:
            targets = (
                self.servos
                if servo_id == BROADCAST_ID
                else [s for s in self.servos if s.servo_id == servo_id]
            )
            for s in sorted(targets, key=lambda s: s.servo_id):
                fw = s.table[ADDR["firmware_version"]]
                end = self._reply(s, 0, struct.pack("<HB", self.model.number, fw), end, is_read=True)
            return
        if inst in (INST["sync_read"], INST["fast_sync_read"], INST["sync_write"]):
            if servo_id == BROADCAST_ID and len(params) >= 4:
                address, size = struct.unpack_from("<HH", params)
                if inst == INST["sync_write"]:
                    self._sync_write(address, size, params[4:])
                elif inst == INST["sync_read"]:
                    for sid in params[4:]:
                        member = self._by_id(sid)
                        if member is not None:
                            data = bytes(member.table[address : address + size])
                            end = self._reply(member, 0, data, end, is_read=True)
                else:
                    self._fast_sync_read(address, size, list(params[4:]), end)
            return
        servo = self._by_id(servo_id)
        if servo is None:
            return
        if inst == INST["read"]:
            if len(params) != 4:
                self._reply(servo, ERR_DATA_LENGTH, b"", end)
                return
            address, size = struct.unpack("<HH", params)
            if address + size > len(servo.table):
                self._reply(servo, ERR_DATA_LENGTH, b"", end, is_read=True)
                return
            self._reply(servo, 0, bytes(servo.table[address : address + size]), end, is_read=True)
        elif inst == INST["write"]:
            if len(params) < 3:
                self._reply(servo, ERR_DATA_LENGTH, b"", end)
                return
            address = params[0] | (params[1] << 8)
            error = self._write(servo, address, params[2:])
            self._reply(servo, error, b"", end)
        elif inst == INST["reboot"]:
            self._reply(servo, 0, b"", end)
            servo.reboot()
            here = self._ticks(self.plant.state().position_m)[self.servos.index(servo)]
            servo.set("goal_position", round(float(here)))
            self.log("reboot", id=servo.servo_id)
        else:
            self._reply(servo, ERR_INSTRUCTION, b"", end)

    def _write(self, servo: EmulatedServo, address: int, data: bytes) -> int:
        was_on = servo.torque
        error = servo.write(address, data)
        if error == 0:
            if servo.torque and not was_on:
                servo.last_heard_s = self.now_s  # the watchdog's window starts with torque on
                self.log("torque_on", id=servo.servo_id)
            elif was_on and not servo.torque:
                self.log("torque_off", id=servo.servo_id)
            if ADDR["goal_position"] in range(address, address + len(data)):
                self.log_goal(servo)
        return error

    def log_goal(self, servo: EmulatedServo) -> None:
        """Goals are not logged one by one (hundreds a second); count them."""

    def _sync_write(self, address: int, size: int, rest: bytes) -> None:
        for k in range(0, len(rest) - size, size + 1):
            s = self._by_id(rest[k])
            if s is not None:
                self._write(s, address, rest[k + 1 : k + 1 + size])

    def _fast_sync_read(self, address: int, size: int, ids: list[int], end: float) -> None:
        """One status packet all the servos build together, in the order asked: after a common header
        each appends ERR ID DATA and a CRC over the packet so far; the last CRC ends the packet."""
        servos = [s for sid in ids if (s := self._by_id(sid)) is not None]
        if len(servos) != len(ids) or not servos:
            return  # a missing servo leaves a hole the others cannot fill: no answer
        length = 1 + len(servos) * (size + 4)
        packet = bytearray(HEADER + bytes([BROADCAST_ID, length & 0xFF, length >> 8, INST["status"]]))
        for s in servos:
            packet += bytes([0, s.servo_id]) + bytes(s.table[address : address + size])
            crc = crc16(packet)
            packet += bytes([crc & 0xFF, crc >> 8])
        self._queue(servos[0], bytes(packet), end)
