"""Two emulated Feetech STS3215 servos on a pseudo-terminal, moving the plant's sliders.

Each servo has the control table of Feetech's memory table (hal.feetech.table) and answers the
STS/SMS protocol as the servo does: Ping, Read, Write, Sync Read (each servo answers with its own
status packet, in the order asked), Sync Write; the Response Status Level (8); range checks on the
items with a documented range (a value out of range is not written); the error byte of every
status packet is the servo's Status (65). Every answer reaches the host when its last byte would
have at the configured baud rate (Baud Rate, address 6): the instruction's wire time, the Return
Delay Time (7, 2 µs units), then the status packet's own wire time, one servo after another.

Position servo mode only: each servo drives its slider toward Goal Position at Goal Speed (steps/s;
0: as fast as the plant's servo can). **No watchdog**, as on the STS3215: a host that falls silent
leaves both servos torqued, holding their last goals. The plant is made anew on a thread of its own
when the host resets it: the servos answer throughout.

Not emulated: Reg Write/Action, Acceleration (41), Goal Time (44), the constant-speed, PWM and step
modes, Torque Enable 128 (centre calibration), the protections (overload, overcurrent,
overheat: Status stays 0) and the Lock's flash persistence.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import IO

import numpy as np

from hal.errors import DeviceUriError
from hal.feetech.bus import DEFAULT_BAUDRATE, mapping_from, mapping_query, parse_ids
from hal.feetech.table import (
    ADDR,
    BAUD_RATES,
    BROADCAST_ID,
    CURRENT_A_PER_UNIT,
    FIELDS,
    HEADER,
    INST,
    INST_SYNC_READ,
    INST_SYNC_WRITE,
    MODELS,
    RETURN_DELAY_S_PER_UNIT,
    STEPS_PER_REV,
    Field,
    ModelSpec,
    checksum,
    from_sign_magnitude,
    status_packet,
    to_sign_magnitude,
)
from hal.plant import PlantBlock
from hal.servo.bus import FloatArray
from hal.servo.emulator import PlantFactory, SerialServoEmulator
from hal.servo.emulator import parse_emulator_spec as shared_parse_spec

__all__ = ["EmulatedServo", "FeetechEmulator", "parse_emulator_spec"]

SIGN_BITS = {
    "goal_position": 15,
    "present_position": 15,
    "present_speed": 15,
    "present_load": 10,
    "present_current": 15,
}


class EmulatedServo:
    """One servo's control table and the rules for writing it."""

    def __init__(self, model: ModelSpec, servo_id: int) -> None:
        self.model = model
        self.table = bytearray(256)
        self._by_name = {f.name: f for f in FIELDS}
        for f in FIELDS:
            self._put(f, f.initial)
        self.set("id", servo_id)
        self.set("goal_position", 2048)
        self.set("present_position", 2048)

    def _put(self, f: Field, value: int) -> None:
        raw = value & ((1 << (8 * f.size)) - 1)
        self.table[f.address : f.address + f.size] = raw.to_bytes(f.size, "little")

    def raw(self, name: str) -> int:
        f = self._by_name[name]
        return int.from_bytes(self.table[f.address : f.address + f.size], "little")

    def get(self, name: str) -> int:
        """The item's value, sign-magnitude items decoded."""
        raw = self.raw(name)
        return from_sign_magnitude(raw, SIGN_BITS[name]) if name in SIGN_BITS else raw

    def set(self, name: str, value: int) -> None:
        f = self._by_name[name]
        self._put(f, to_sign_magnitude(int(value), SIGN_BITS[name]) if name in SIGN_BITS else int(value))

    @property
    def servo_id(self) -> int:
        return self.table[ADDR["id"]]

    @property
    def torque(self) -> bool:
        return self.table[ADDR["torque_enable"]] == 1

    def write(self, address: int, data: bytes) -> bool:
        """Write the items `data` covers, all or nothing: each must exist, be writable and be in its
        documented range. True if written."""
        end = address + len(data)
        touched = [f for f in FIELDS if f.address < end and address < f.address + f.size]
        if not touched or any(f.address < address or f.address + f.size > end for f in touched):
            return False
        for f in touched:
            if not f.writable:
                return False
            value = int.from_bytes(data[f.address - address : f.address - address + f.size], "little")
            if (f.lo or f.hi) and not f.lo <= value <= f.hi:
                return False
        self.table[address:end] = data
        return True


def parse_emulator_spec(spec: str) -> tuple[str, dict[str, str]]:
    """`[LINK][?ids=1,2&baudrate=N&mm_per_rev=…&dir=…&zero=…]`."""
    return shared_parse_spec(
        spec, "--kind feetech", {"ids", "baudrate", "model", "mm_per_rev", "dir", "zero"}
    )


class FeetechEmulator(SerialServoEmulator):
    """`crawler emulate --kind feetech [LINK][?ids=1,2&baudrate=1000000]`."""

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
        where = f"--kind feetech {spec!r}"
        ids = parse_ids(opts, where)
        model_name = opts.get("model", "STS3215").upper()
        if model_name not in MODELS:
            raise DeviceUriError(f"{where}: model must be one of {', '.join(MODELS)}")
        baud = opts.get("baudrate", str(DEFAULT_BAUDRATE))
        by_rate = {v: k for k, v in BAUD_RATES.items()}
        if not baud.isdigit() or int(baud) not in by_rate:
            rates = ", ".join(map(str, BAUD_RATES.values()))
            raise DeviceUriError(f"{where}: baudrate must be one the servos support: {rates}")
        self.mapping = mapping_from(opts, where)
        if link and os.path.dirname(link) and not os.path.isdir(os.path.dirname(link)):
            raise DeviceUriError(f"{where}: no folder {os.path.dirname(link)}")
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
            "feetech", f"ids={ids}", f"baudrate={self.baudrate}", mapping_query(self.mapping)
        )

    # ------------------------------------------------------------------ the plant
    def _steps(self, position_m: FloatArray) -> FloatArray:
        return np.asarray(self.mapping.to_rev(position_m)) * STEPS_PER_REV

    def on_reset(self) -> None:
        here = self._steps(self.plant.state().position_m)
        for s, t in zip(self.servos, here, strict=True):
            s.set("present_position", round(float(t)))
            s.set("goal_position", round(float(t)))
        self._prev_pos = self.plant.state().position_m.copy()

    def targets(self) -> tuple[FloatArray, FloatArray]:
        goal_rev = np.array([s.get("goal_position") / STEPS_PER_REV for s in self.servos])
        target = self.mapping.to_m(goal_rev)
        vmax = np.full(2, np.inf)
        for i, s in enumerate(self.servos):
            self.limp[i] = not s.torque
            speed = s.raw("goal_speed")
            if speed > 0:  # steps/s; 0 is the servo's own top speed
                vmax[i] = speed / STEPS_PER_REV * self.mapping.mm_per_rev[i] * 1e-3
        return target, vmax

    def after_block(self, blk: PlantBlock) -> None:
        pos = np.asarray(blk.position_m)[-1]
        cur = np.asarray(blk.current_a)[-1]
        force = np.asarray(blk.force_n)[-1]
        n = len(blk.time_s)
        vel_m_s = (pos - self._prev_pos) / (n * self.dt)
        self._prev_pos = pos.copy()
        steps = self._steps(pos)
        for i, s in enumerate(self.servos):
            s.set("present_position", max(-32767, min(32767, round(float(steps[i])))))
            rate = vel_m_s[i] * 1e3 / self.mapping.mm_per_rev[i] * STEPS_PER_REV * self.mapping.direction[i]
            s.set("present_speed", max(-32767, min(32767, round(rate))))
            s.set("present_current", max(-32767, min(32767, round(float(cur[i]) / CURRENT_A_PER_UNIT))))
            radius_m = self.mapping.mm_per_rev[i] * 1e-3 / (2 * math.pi)
            load = float(force[i]) * radius_m / self.model.stall_torque_nm * 1000
            s.set("present_load", max(-1000, min(1000, round(load))))
            s.set("moving", int(abs(rate) > 4))

    # ------------------------------------------------------------------ the wire
    def parse(self, arrived: float) -> None:
        buf = self.rx
        while True:
            start = buf.find(HEADER)
            if start < 0:
                del buf[: max(0, len(buf) - 1)]
                return
            del buf[:start]
            if len(buf) < 4:
                return
            length = buf[3]
            if length < 2 or buf[2] == 0xFF:
                del buf[:1]
                continue
            total = 4 + length
            if len(buf) < total:
                return
            packet = bytes(buf[:total])
            del buf[:total]
            end = self.receive(arrived, total)  # its last byte reaches the servos
            if checksum(packet[2:-1]) != packet[-1]:
                continue  # a corrupt instruction gets no answer
            self._handle(packet[2], packet[4], packet[5:-1], end)

    def _by_id(self, servo_id: int) -> EmulatedServo | None:
        return next((s for s in self.servos if s.servo_id == servo_id), None)

    def _reply(self, servo: EmulatedServo, params: bytes, end: float, *, is_read: bool = False) -> float:
        """Queue a status packet (if the Response Status Level allows it); returns when it ends."""
        if servo.table[ADDR["response_status_level"]] == 0 and not is_read:
            return end
        packet = status_packet(servo.servo_id, servo.table[ADDR["status"]], params)
        return self.send(packet, end, servo.table[ADDR["return_delay_time"]] * RETURN_DELAY_S_PER_UNIT)

    def _handle(self, servo_id: int, inst: int, params: bytes, end: float) -> None:
        self.packets_in += 1
        if servo_id == BROADCAST_ID:
            if inst == INST_SYNC_WRITE and len(params) >= 2:
                address, size = params[0], params[1]
                rest = params[2:]
                for k in range(0, len(rest) - size, size + 1):
                    member = self._by_id(rest[k])
                    if member is not None:
                        self._write(member, address, rest[k + 1 : k + 1 + size])
            elif inst == INST_SYNC_READ and len(params) >= 2:
                address, size = params[0], params[1]
                for sid in params[2:]:
                    member = self._by_id(sid)
                    if member is not None:
                        data = bytes(member.table[address : address + size])
                        end = self._reply(member, data, end, is_read=True)
            elif inst == INST["write"] and len(params) >= 2:
                for s in self.servos:
                    self._write(s, params[0], params[1:])
            return  # a broadcast gets no other answer
        servo = self._by_id(servo_id)
        if servo is None:
            return
        if inst == INST["ping"]:
            self._reply(servo, b"", end, is_read=True)
        elif inst == INST["read"] and len(params) == 2:
            address, size = params
            self._reply(servo, bytes(servo.table[address : address + size]), end, is_read=True)
        elif inst == INST["write"] and len(params) >= 2:
            self._write(servo, params[0], params[1:])
            self._reply(servo, b"", end)

    def _write(self, servo: EmulatedServo, address: int, data: bytes) -> None:
        was_on = servo.torque
        if not servo.write(address, data):
            self.log("write_refused", id=servo.servo_id, address=address, size=len(data))
            return
        if servo.torque and not was_on:
            self.log("torque_on", id=servo.servo_id)
        elif was_on and not servo.torque:
            self.log("torque_off", id=servo.servo_id)
