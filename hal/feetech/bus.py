"""Feetech STS/SMS serial-bus servos (the STS3215 of the LeRobot SO-100/SO-101 arms), through
Feetech's official SDK (feetech-servo-sdk, module `scservo_sdk`).

    feetech:PORT?ids=1,2[&baudrate=1000000][&mm_per_rev=250][&dir=1,-1][&zero=2048,2048]
            [&rate=HZ][&finish=PORT][&config=FILE]

PORT is what pyserial opens (/dev/ttyACM0 for Feetech's URT-1 or a LeRobot bus board, COM3). Per
period one Sync Write carries, for both servos, Acceleration, Goal Position, Goal Time and Goal
Speed (41–47: Feetech's SyncWritePosEx layout) so both act on the same packet, and one Sync Read
brings back 56–70 (Present Position, Speed, Load, Voltage, Temperature, Status, Moving, Current).
The goal is the oscillator 2.5 periods ahead (as for DYNAMIXEL) and the speed the one that reaches
it from where the slider should be now, so the servo's own profile ramps between the host's samples.

On connect, with torque off: Operating Mode 0 (position servo), Return Delay Time 0 (each written
only where it differs: EEPROM items are saved to flash), the travel from the angle limits (9, 11)
and the current limit from Protection Current (28). Before the first motion Goal Position = where
each servo is, then Torque Enable 1. Torque off on every exit.

**These servos have no watchdog.** Nothing on the servo stops it when the host falls silent: a
host that dies mid-run leaves both torqued, holding (or still running to) their last goal.
`BusFacts.watchdog` is None and every device command says so (docs/servos.md, "Servos without a
watchdog").

Each status packet's error byte and the Status item (65) carry the servo's protections:
overcurrent → OVERCURRENT, overload (stall protection) → STALL, input voltage out of range →
UNDERVOLTAGE or OVERVOLTAGE (OVER where Present Voltage reaches Max Voltage Limit 14), overheat and
angle-sensor faults → INTERNAL.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

import firmware_protocol as fp
from hal.errors import DeviceUriError, LinkError
from hal.feetech.table import (
    ADDR,
    BAUD_RATES,
    CURRENT_A_PER_UNIT,
    ERR_ANGLE,
    ERR_OVERCURRENT,
    ERR_OVERHEAT,
    ERR_OVERLOAD,
    ERR_VOLTAGE,
    MODEL_BY_NUMBER,
    SDK_BAUD_RATES,
    STEPS_PER_REV,
    VOLT_PER_UNIT,
    ModelSpec,
    from_sign_magnitude,
    to_sign_magnitude,
)
from hal.robot import ServoLimits
from hal.servo.bus import (
    BusFacts,
    Feedback,
    FloatArray,
    ServoBus,
    SliderMapping,
    drop_waiting,
    encoder_mapping,
    encoder_mapping_query,
    floats,
    parse_query,
    two_ids,
)
from hal.servo.robot import ServoRobot, connect

__all__ = ["DEFAULT_BAUDRATE", "FeetechBus", "open_robot", "parse_uri", "wire_cycle_s"]

DEFAULT_BAUDRATE = 1_000_000  # the STS factory setting (Baud Rate 0)
DEFAULT_MM_PER_REV = 250.0
CENTRE_STEPS = 2048
OPTIONS = {
    "ids": "two servo ids, default 1,2",
    "baudrate": "bus baud rate, default 1000000",
    "mm_per_rev": "slider mm per servo revolution",
    "dir": "1 or -1 per servo",
    "zero": "steps at the slider's centre, default 2048",
    "rate": "streaming rate, Hz",
    "finish": "a finish-line device's serial port",
    "plant": "an emulator's plant channel (virtual only)",
    "speed": "an emulator's time scale (virtual only)",
    "config": "a TOML file with these keys",
}
GOAL_ADDR, GOAL_LEN = ADDR["acceleration"], 7  # acceleration 1 B, position 2, time 2, speed 2
FEEDBACK_ADDR, FEEDBACK_LEN = ADDR["present_position"], 15  # 56..70
TRIES = 3  # attempts at a configuration transaction whose answer was lost
SDK_READ_TIMEOUT_S = 0.002  # the SDK polls a port with timeout 0; a blocking 2 ms read waits in the kernel


def wire_cycle_s(baudrate: int, n: int = 2) -> float:
    """Bytes on the wire per period: the Sync Write, the Sync Read instruction, one answer a servo."""
    sync_write = 8 + n * (1 + GOAL_LEN)
    read_inst = 8 + n
    answers = n * (6 + FEEDBACK_LEN)
    return (sync_write + read_inst + answers) * 10 / baudrate


def default_rate_hz(baudrate: int) -> float:
    """60 % of what the wire allows, in steps of 10 Hz, at most 200 Hz (as for DYNAMIXEL)."""
    return float(max(10, min(200, int(0.6 / wire_cycle_s(baudrate) / 10) * 10)))


def faults_of(status: int, voltage_v: float, max_voltage_v: float) -> fp.FaultFlags:
    """The host's fault flags from a servo's error bits (its status byte or Status item)."""
    faults = fp.FaultFlags(0)
    if status & ERR_OVERCURRENT:
        faults |= fp.FaultFlags.OVERCURRENT
    if status & ERR_OVERLOAD:
        faults |= fp.FaultFlags.STALL
    if status & ERR_VOLTAGE:
        faults |= fp.FaultFlags.OVERVOLTAGE if voltage_v >= max_voltage_v else fp.FaultFlags.UNDERVOLTAGE
    if status & (ERR_OVERHEAT | ERR_ANGLE):
        faults |= fp.FaultFlags.INTERNAL
    return faults


class FeetechBus(ServoBus):
    def __init__(self, port: str, ids: tuple[int, ...], baudrate: int) -> None:
        self.port_name = port
        self.ids = ids
        self.n_servos = len(ids)
        self.baudrate = baudrate
        self.name = f"feetech:{port}"
        self.model: ModelSpec | None = None
        self._failures_in_a_row = 0
        self._last: Feedback | None = None
        self.late_bytes = 0  # answers that came after their cycle gave up on them, dropped
        self.period_s = 0.01
        self._port: Any = None
        self._max_voltage_v: list[float] = []  # Max Voltage Limit (14): above it, OVERVOLTAGE

    # -------------------------------------------------------------- sdk calls, errors mapped
    def _sdk(self) -> Any:
        try:
            import scservo_sdk
        except ImportError as exc:  # pragma: no cover - a dependency of the package
            raise DeviceUriError(
                "feetech: devices need the feetech-servo-sdk package (pip install feetech-servo-sdk)"
            ) from exc
        return scservo_sdk

    def _txrx(self, what: str, call: Any) -> tuple[int, int]:
        """(value, error) of one transaction, tried again after a lost answer; LinkError after
        TRIES or on an error bit."""
        sdk = self._sdk()
        result = sdk.COMM_RX_TIMEOUT
        for _attempt in range(TRIES):
            self._drop_late()
            try:
                out = call()
            except (OSError, ValueError, TypeError, IndexError) as exc:
                raise LinkError(f"{self.name}: {what}: {exc}") from exc
            value, result, error = out if len(out) == 3 else (0, *out)
            if result == sdk.COMM_SUCCESS:
                return int(value), int(error)
            if result not in (sdk.COMM_RX_TIMEOUT, sdk.COMM_RX_CORRUPT):
                break
        raise LinkError(f"{self.name}: {what}: {self._ph.getTxRxResult(result)}")

    def _write(self, sid: int, name: str, value: int, size: int) -> None:
        fn = {1: self._ph.write1ByteTxRx, 2: self._ph.write2ByteTxRx}[size]
        # the answer's error byte is the servo's Status (its protections), read each cycle
        self._txrx(f"id {sid}: write {name}={value}", lambda: fn(self._port, sid, ADDR[name], value))

    def _read(self, sid: int, name: str, size: int) -> int:
        fn = {1: self._ph.read1ByteTxRx, 2: self._ph.read2ByteTxRx}[size]
        value, _error = self._txrx(f"id {sid}: read {name}", lambda: fn(self._port, sid, ADDR[name]))
        return value

    def _drop_late(self) -> None:
        self.late_bytes += drop_waiting(self._port.ser)

    # -------------------------------------------------------------- ServoBus
    def open(self) -> BusFacts:
        sdk = self._sdk()
        import serial

        self._port = sdk.PortHandler(self.port_name)
        self._ph = sdk.PacketHandler(0)  # STS/SMS: little-endian words (SCS_END = 0)
        try:
            ok = self._port.setBaudRate(self.baudrate)  # opens the port
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkError(f"{self.name}: {exc}") from exc
        if not ok:
            raise DeviceUriError(f"{self.name}: baudrate {self.baudrate} is not one feetech-servo-sdk opens")
        # Feetech's SDK polls a port opened with timeout 0 in a loop: under the bus thread that made
        # 8 ms cycles (docs/servos.md); a 2 ms blocking read waits in the kernel instead.
        self._port.ser.timeout = SDK_READ_TIMEOUT_S
        models = []
        for sid in self.ids:
            try:
                number, _ = self._txrx(f"ping id {sid}", lambda sid=sid: self._ph.ping(self._port, sid))
            except LinkError:
                raise LinkError(
                    f"{self.name}: no servo answers as id {sid} at {self.baudrate} baud; "
                    "check ids=, baudrate= and the power"
                ) from None
            model = MODEL_BY_NUMBER.get(number)
            if model is None:
                known = ", ".join(f"{m.name} ({m.number})" for m in MODEL_BY_NUMBER.values())
                raise DeviceUriError(f"{self.name}: id {sid} is model number {number}; supported: {known}")
            models.append(model)
        self.model = models[0]
        ranges, ilim = [], []
        fw = ""
        for sid in self.ids:
            self._write(sid, "torque_enable", 0, 1)
            if self._read(sid, "operating_mode", 1) != 0:
                self._write(sid, "operating_mode", 0, 1)
            if self._read(sid, "return_delay_time", 1) != 0:
                self._write(sid, "return_delay_time", 0, 1)
            fw = f"{self._read(sid, 'firmware_major', 1)}.{self._read(sid, 'firmware_minor', 1)}"
            lo, hi = self._read(sid, "min_angle_limit", 2), self._read(sid, "max_angle_limit", 2)
            # both 0: multi-turn (no angle limits) on the STS
            ranges.append(
                (-math.inf, math.inf) if lo == hi == 0 else (lo / STEPS_PER_REV, hi / STEPS_PER_REV)
            )
            ilim.append(self._read(sid, "protection_current", 2) * CURRENT_A_PER_UNIT)
            self._max_voltage_v.append(self._read(sid, "max_voltage_limit", 1) * VOLT_PER_UNIT)
        self._sync_write = sdk.GroupSyncWrite(self._port, self._ph, GOAL_ADDR, GOAL_LEN)
        self._sync_read = sdk.GroupSyncRead(self._port, self._ph, FEEDBACK_ADDR, FEEDBACK_LEN)
        for sid in self.ids:
            self._sync_read.addParam(sid)
        return BusFacts(
            firmware=f"{self.model.name} fw {fw}",
            position_range_rev=tuple(ranges),
            velocity_limit_rev_s=tuple(self.model.speed_rev_s for _ in self.ids),
            current_limit_a=tuple(ilim),
            senses_current=True,
            watchdog=None,  # the STS has none (module docstring)
        )

    def enable(self, hold_rev: FloatArray) -> None:
        for sid, rev in zip(self.ids, hold_rev, strict=True):
            self._write(sid, "goal_position", to_sign_magnitude(round(float(rev) * STEPS_PER_REV), 15), 2)
            self._write(sid, "torque_enable", 1, 1)

    def cycle(
        self, goal_rev: FloatArray | None, now_rev: FloatArray | None = None, reach_s: float = 0.0
    ) -> Feedback:
        sdk = self._sdk()
        import serial

        try:
            if goal_rev is not None:
                self._sync_write.clearParam()
                here = now_rev if now_rev is not None else goal_rev
                reach = reach_s if reach_s > 0 else self.period_s
                for sid, rev, before in zip(self.ids, goal_rev, here, strict=True):
                    steps = to_sign_magnitude(round(float(rev) * STEPS_PER_REV), 15)
                    speed = abs(float(rev) - float(before)) * STEPS_PER_REV / reach
                    goal_speed = max(1, min(32766, math.ceil(speed)))  # 0 would be "flat out"
                    data = [0, steps & 0xFF, steps >> 8, 0, 0, goal_speed & 0xFF, goal_speed >> 8]
                    self._sync_write.addParam(sid, data)
                result = self._sync_write.txPacket()
                if result != sdk.COMM_SUCCESS:
                    raise LinkError(f"{self.name}: sync write: {self._ph.getTxRxResult(result)}")
            self._drop_late()
            result = self._sync_read.txRxPacket()
        except (OSError, serial.SerialException, TypeError, IndexError) as exc:
            raise LinkError(f"{self.name}: {exc}") from exc
        sr = self._sync_read
        complete = result == sdk.COMM_SUCCESS and all(
            sr.isAvailable(sid, FEEDBACK_ADDR, FEEDBACK_LEN) for sid in self.ids
        )
        if not complete:  # lost, corrupt or short: the last good readings stand, marked stale
            self._failures_in_a_row += 1
            if self._failures_in_a_row >= 10 or self._last is None:
                raise LinkError(
                    f"{self.name}: no feedback for {self._failures_in_a_row} cycles "
                    f"({self._ph.getTxRxResult(result)})"
                )
            return dataclasses.replace(self._last, fresh=False)
        self._failures_in_a_row = 0
        pos, cur, volts = [], [], []
        faults = fp.FaultFlags(0)
        for i, sid in enumerate(self.ids):
            pos.append(from_sign_magnitude(sr.getData(sid, ADDR["present_position"], 2), 15) / STEPS_PER_REV)
            cur.append(
                from_sign_magnitude(sr.getData(sid, ADDR["present_current"], 2), 15) * CURRENT_A_PER_UNIT
            )
            volt = sr.getData(sid, ADDR["present_voltage"], 1) * VOLT_PER_UNIT
            volts.append(volt)
            faults |= faults_of(sr.getData(sid, ADDR["status"], 1), volt, self._max_voltage_v[i])
        nan = np.full(self.n_servos, math.nan)
        fb = Feedback(np.array(pos), np.array(cur), nan, faults, float(min(volts)))
        self._last = fb
        return fb

    def disable(self) -> None:
        if self._port is None or not self._port.is_open:
            return
        for sid in self.ids:
            try:
                self._write(sid, "torque_enable", 0, 1)
            except Exception:  # the bus is gone: nothing on the servo stops it (no watchdog)
                pass

    def close(self) -> None:
        if self._port is not None and self._port.is_open:
            self._port.closePort()


def parse_ids(opts: dict[str, str], where: str) -> tuple[int, int]:
    """`ids=REAR,FRONT` (default 1,2): two different servo ids 0..253."""
    return two_ids(opts, "ids", "1,2", 253, "ids", where)


def mapping_from(opts: dict[str, str], text: str) -> SliderMapping:
    """mm_per_rev, dir, and zero in steps (4096 a revolution; 2048 is the middle of the range)."""
    return encoder_mapping(
        opts,
        text,
        counts_per_rev=STEPS_PER_REV,
        centre=CENTRE_STEPS,
        unit="steps",
        mm_per_rev=DEFAULT_MM_PER_REV,
    )


def mapping_query(mapping: SliderMapping) -> str:
    return encoder_mapping_query(mapping, counts_per_rev=STEPS_PER_REV, centre=CENTRE_STEPS)


def parse_uri(text: str) -> dict[str, Any]:
    """Check a feetech: URI; the settings it names. DeviceUriError naming what is wrong."""
    port, opts = parse_query(text, "feetech", OPTIONS)
    if not port:
        raise DeviceUriError(
            f"device {text!r}: expected feetech:PORT?ids=1,2, e.g. feetech:/dev/ttyACM0?ids=1,2"
        )
    ids = parse_ids(opts, f"device {text!r}")
    baud_text = opts.get("baudrate", str(DEFAULT_BAUDRATE))
    if not baud_text.isdigit() or int(baud_text) not in SDK_BAUD_RATES:
        servo_only = sorted(set(BAUD_RATES.values()) - set(SDK_BAUD_RATES))
        raise DeviceUriError(
            f"device {text!r}: baudrate must be one the STS and feetech-servo-sdk both support: "
            f"{', '.join(str(b) for b in SDK_BAUD_RATES)} ({', '.join(map(str, servo_only))}: the "
            "servo has it, the SDK cannot open it)"
        )
    baud = int(baud_text)
    rate = floats(opts.get("rate", str(default_rate_hz(baud))), "rate", 1, text)[0]
    speed = floats(opts.get("speed", "1"), "speed", 1, text)[0]
    if not speed > 0:
        raise DeviceUriError(f"device {text!r}: speed must be positive")
    return {
        "port": port,
        "ids": ids,
        "baudrate": baud,
        "mapping": mapping_from(opts, text),
        "rate_hz": rate,
        "speed": speed,
        "plant": opts.get("plant"),
        "finish": opts.get("finish"),
    }


def open_robot(text: str, limits: tuple[ServoLimits, ...] | None = None, **robot_options: Any) -> ServoRobot:
    """The robot a feetech: URI names, connected, configured and holding still."""
    cfg = parse_uri(text)
    bus = FeetechBus(cfg["port"], cfg["ids"], cfg["baudrate"])
    return connect(
        bus,
        text,
        cfg["mapping"],
        limits,
        plant=cfg["plant"],
        speed=cfg["speed"],
        rate_hz=cfg["rate_hz"],
        finish=cfg["finish"],
        **robot_options,
    )
