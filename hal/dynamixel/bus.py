"""ROBOTIS DYNAMIXEL X-series on one serial bus (Protocol 2.0), through the official dynamixel-sdk.

    dynamixel:PORT?ids=1,2[&baudrate=57600][&mm_per_rev=250][&dir=1,-1][&zero=2048,2048]
              [&rate=HZ][&fast=1][&watchdog_ms=100][&finish=PORT][&config=FILE]

PORT is what pyserial opens (/dev/ttyUSB0 for a U2D2, COM3). Per period one Sync Write carries both
Goal Positions (so both servos act on the same packet) and one Fast Sync Read (or Sync Read with
`fast=0`, for firmware older than v45) brings back Present Current, Velocity and Position
(126–135). On connect, with torque off: Operating Mode 3 (position), Return Delay Time 0,
Profile Acceleration 0; before the first motion Goal Position = where each servo is, Torque
Enable 1, and the servo's own Bus Watchdog (98) at `watchdog_ms` (20 ms units), so a silent host
stops the servos. Each period's Sync Write carries Profile Velocity and Goal Position (112–119):
the goal is the oscillator 2.5 periods (at least 30 ms) ahead and the speed reaches it from where the slider
should be now just then, so the servo's velocity profile ramps through the host's samples, and
through a late one (a staircase of goals makes the crawler ratchet differently: 5 ms steps
made a 400 mm trial 18 % faster in the sim). Torque off on every exit.

The XM430 reports current (2.69 mA units); an XL430 reports Present Load at the same address
(0.1 % of its maximum torque): its current is NaN and the load goes to `ServoRobot.load_pct`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

import firmware_protocol as fp
from hal.dynamixel.table import (
    ADDR,
    BAUD_RATES,
    CURRENT_A_PER_UNIT,
    MODEL_BY_NUMBER,
    PULSES_PER_REV,
    RPM_PER_UNIT,
    WATCHDOG_S_PER_UNIT,
    ModelSpec,
)
from hal.errors import DeviceUriError, LinkError
from hal.robot import ServoLimits
from hal.servo.bus import (
    BusFacts,
    Feedback,
    FloatArray,
    ServoBus,
    SliderMapping,
    Watchdog,
    encoder_mapping,
    encoder_mapping_query,
    floats,
    parse_query,
    two_ids,
)
from hal.servo.robot import ServoRobot, connect

__all__ = ["DEFAULT_MM_PER_REV", "DynamixelBus", "default_rate_hz", "open_robot", "parse_uri"]

DEFAULT_BAUDRATE = 57600  # the X-series factory setting (Baud Rate 1)
DEFAULT_MM_PER_REV = 250.0
CENTRE_PULSES = 2048
OPTIONS = {
    "ids": "two servo ids, default 1,2",
    "baudrate": "bus baud rate, default 57600",
    "mm_per_rev": "slider mm per servo revolution",
    "dir": "1 or -1 per servo",
    "zero": "pulses at the slider's centre, default 2048",
    "rate": "streaming rate, Hz",
    "fast": "1: Fast Sync Read (default), 0: Sync Read",
    "watchdog_ms": "Bus Watchdog, 20..2540 ms, default 250",
    "finish": "a finish-line device's serial port",
    "plant": "an emulator's plant channel (virtual only)",
    "speed": "an emulator's time scale (virtual only)",
    "config": "a TOML file with these keys",
}
FEEDBACK_ADDR, FEEDBACK_LEN = ADDR["present_current"], 10  # current 2 B, velocity 4 B, position 4 B
TRIES = 3  # attempts at a configuration transaction whose status packet was lost
WATCHDOG_CHECK_EVERY = 20  # cycles between reads of Bus Watchdog (98), to see a trip


def wire_cycle_s(baudrate: int, n: int = 2, fast: bool = True) -> float:
    """Bytes on the wire per period: Sync Write of n goals, the read instruction, the answers."""
    sync_write = 14 + n * 5
    read_inst = 14 + n
    answers = 11 + n * (FEEDBACK_LEN + 4) if fast else n * (11 + FEEDBACK_LEN)
    return (sync_write + read_inst + answers) * 10 / baudrate


def default_rate_hz(baudrate: int) -> float:
    """The default stream rate: 60 % of what the wire allows, in steps of 10 Hz, at most 200 Hz."""
    return float(max(10, min(200, int(0.6 / wire_cycle_s(baudrate) / 10) * 10)))


def _signed(value: int, bits: int) -> int:
    return value - (1 << bits) if value & (1 << (bits - 1)) else value


class DynamixelBus(ServoBus):
    def __init__(
        self, port: str, ids: tuple[int, ...], baudrate: int, *, fast: bool, watchdog_ms: float
    ) -> None:
        self.port_name = port
        self.ids = ids
        self.n_servos = len(ids)
        self.baudrate = baudrate
        self.fast = fast
        self.watchdog_units = max(1, min(127, round(watchdog_ms * 1e-3 / WATCHDOG_S_PER_UNIT)))
        self.name = f"dynamixel:{port}"
        self.model: ModelSpec | None = None
        self._cycles = 0
        self._failures_in_a_row = 0
        self._last: Feedback | None = None
        self.period_s = 0.01  # device seconds between goals; the robot sets it from its rate
        self._port: Any = None

    # -------------------------------------------------------------- sdk calls, errors mapped
    def _sdk(self) -> Any:
        try:
            import dynamixel_sdk
        except ImportError as exc:  # pragma: no cover - a dependency of the package
            raise DeviceUriError(
                "dynamixel: devices need the dynamixel-sdk package (pip install dynamixel-sdk)"
            ) from exc
        return dynamixel_sdk

    def _check(self, what: str, result: int, error: int = 0) -> None:
        sdk = self._sdk()
        if result != sdk.COMM_SUCCESS:
            raise LinkError(f"{self.name}: {what}: {self._ph.getTxRxResult(result)}")
        if error & 0x7F:
            raise LinkError(f"{self.name}: {what}: {self._ph.getRxPacketError(error)}")

    def _txrx(self, what: str, call: Any) -> tuple[int, int, int]:
        """(value, result, error) of one transaction, tried again after a lost status packet: a
        busy host (or bus noise) loses one now and then; a missing servo loses all three."""
        sdk = self._sdk()
        for _attempt in range(TRIES):
            try:
                out = call()
            except (OSError, ValueError, TypeError) as exc:
                raise LinkError(f"{self.name}: {what}: {exc}") from exc
            value, result, error = out if len(out) == 3 else (0, *out)
            if result not in (sdk.COMM_RX_TIMEOUT, sdk.COMM_RX_CORRUPT):
                break
        return int(value), int(result), int(error)

    def _write(self, sid: int, name: str, value: int, size: int) -> None:
        fn = {1: self._ph.write1ByteTxRx, 2: self._ph.write2ByteTxRx, 4: self._ph.write4ByteTxRx}[size]
        raw = value & ((1 << (8 * size)) - 1)
        _, result, error = self._txrx(f"write {name}", lambda: fn(self._port, sid, ADDR[name], raw))
        self._check(f"id {sid}: write {name}={value}", result, error)

    def _read(self, sid: int, name: str, size: int) -> int:
        fn = {1: self._ph.read1ByteTxRx, 2: self._ph.read2ByteTxRx, 4: self._ph.read4ByteTxRx}[size]
        value, result, error = self._txrx(f"read {name}", lambda: fn(self._port, sid, ADDR[name]))
        self._check(f"id {sid}: read {name}", result, error)
        return value

    # -------------------------------------------------------------- ServoBus
    def open(self) -> BusFacts:
        sdk = self._sdk()
        import serial

        self._port = sdk.PortHandler(self.port_name)
        self._ph = sdk.PacketHandler(2.0)
        try:
            ok = self._port.setBaudRate(self.baudrate)  # opens the port
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkError(f"{self.name}: {exc}") from exc
        if not ok:
            raise DeviceUriError(f"{self.name}: baudrate {self.baudrate} is not one dynamixel-sdk supports")
        # The SDK polls a non-blocking port in a loop; a short read timeout lets it wait in the
        # kernel for the bytes it asks for instead (same packets, a fraction of the CPU).
        self._port.ser.timeout = 0.002
        models = []
        for sid in self.ids:
            number, result, _error = self._txrx(
                f"ping id {sid}", lambda sid=sid: self._ph.ping(self._port, sid)
            )
            if result != sdk.COMM_SUCCESS:
                raise LinkError(
                    f"{self.name}: no servo answers as id {sid} at {self.baudrate} baud "
                    f"({self._ph.getTxRxResult(result)}); check ids=, baudrate= and the power"
                )
            model = MODEL_BY_NUMBER.get(int(number))
            if model is None:
                known = ", ".join(f"{m.name} ({m.number})" for m in MODEL_BY_NUMBER.values())
                raise DeviceUriError(f"{self.name}: id {sid} is model number {number}; supported: {known}")
            models.append(model)
        if len({m.name for m in models}) != 1:
            raise DeviceUriError(f"{self.name}: the servos are different models: {[m.name for m in models]}")
        self.model = models[0]
        ranges, vlim, ilim = [], [], []
        fw = 0
        for sid in self.ids:
            self._write(sid, "torque_enable", 0, 1)
            self._write(sid, "bus_watchdog", 0, 1)  # clears a trip left from before
            if self._read(sid, "operating_mode", 1) != 3:
                self._write(sid, "operating_mode", 3, 1)
            self._write(sid, "return_delay_time", 0, 1)
            self._write(sid, "profile_acceleration", 0, 4)
            self._write(sid, "profile_velocity", 0, 4)
            fw = self._read(sid, "firmware_version", 1)
            lo = _signed(self._read(sid, "min_position_limit", 4), 32) / PULSES_PER_REV
            hi = _signed(self._read(sid, "max_position_limit", 4), 32) / PULSES_PER_REV
            ranges.append((lo, hi))
            vlim.append(self._read(sid, "velocity_limit", 4) * RPM_PER_UNIT / 60)
            ilim.append(
                self._read(sid, "current_limit", 2) * CURRENT_A_PER_UNIT
                if self.model.senses_current
                else math.inf
            )
        # Profile Velocity (112) and Goal Position (116) in one Sync Write: each goal comes with the
        # speed that reaches it one period later, so the servo's own velocity profile turns the
        # host's samples into a continuous ramp instead of a staircase.
        sw = sdk.GroupSyncWrite(self._port, self._ph, ADDR["profile_velocity"], 8)
        sr = sdk.GroupSyncRead(self._port, self._ph, FEEDBACK_ADDR, FEEDBACK_LEN)
        wd = sdk.GroupSyncRead(self._port, self._ph, ADDR["bus_watchdog"], 1)
        for sid in self.ids:
            sr.addParam(sid)
            wd.addParam(sid)
        self._sync_write, self._sync_read, self._wd_read = sw, sr, wd
        return BusFacts(
            firmware=f"{self.model.name} fw {fw}",
            position_range_rev=tuple(ranges),
            velocity_limit_rev_s=tuple(vlim),
            current_limit_a=tuple(ilim),
            senses_current=self.model.senses_current,
            watchdog=Watchdog(
                self.watchdog_units * WATCHDOG_S_PER_UNIT
            ),  # Bus Watchdog (98), armed in enable()
        )

    def enable(self, hold_rev: FloatArray) -> None:
        for sid, rev in zip(self.ids, hold_rev, strict=True):
            self._write(sid, "goal_position", round(float(rev) * PULSES_PER_REV), 4)
            self._write(sid, "torque_enable", 1, 1)
            self._write(sid, "bus_watchdog", self.watchdog_units, 1)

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
                    ticks = round(float(rev) * PULSES_PER_REV) & 0xFFFFFFFF
                    rpm = abs(float(rev) - float(before)) / reach * 60
                    profile = max(1, min(32767, math.ceil(rpm / RPM_PER_UNIT)))
                    data = profile.to_bytes(4, "little") + ticks.to_bytes(4, "little")
                    self._sync_write.addParam(sid, list(data))
                result = self._sync_write.txPacket()
                if result != sdk.COMM_SUCCESS:
                    raise LinkError(f"{self.name}: sync write: {self._ph.getTxRxResult(result)}")
            sr = self._sync_read
            try:
                result = sr.fastSyncRead() if self.fast else sr.txRxPacket()
            except IndexError:  # the SDK indexes a stray late status packet as if it were ours
                result = sdk.COMM_RX_CORRUPT
            faults = fp.FaultFlags(0)
            self._cycles += 1
            check = result == sdk.COMM_SUCCESS and self._cycles % WATCHDOG_CHECK_EVERY == 0
            if check and self._wd_read.txRxPacket() == sdk.COMM_SUCCESS:
                tripped = [self._wd_read.getData(sid, ADDR["bus_watchdog"], 1) == 0xFF for sid in self.ids]
                if any(tripped):
                    faults |= fp.FaultFlags.WATCHDOG
        except (OSError, serial.SerialException, TypeError) as exc:
            raise LinkError(f"{self.name}: {exc}") from exc
        if result != sdk.COMM_SUCCESS:
            self._failures_in_a_row += 1
            if self._failures_in_a_row >= 10 or self._last is None:
                raise LinkError(
                    f"{self.name}: no feedback for {self._failures_in_a_row} cycles "
                    f"({self._ph.getTxRxResult(result)})"
                )
            stale = self._last
            return Feedback(
                stale.position_rev, stale.current_a, stale.load_pct, faults, stale.bus_voltage_v, fresh=False
            )
        self._failures_in_a_row = 0
        pos, cur, load = [], [], []
        for sid in self.ids:
            pos.append(_signed(sr.getData(sid, ADDR["present_position"], 4), 32) / PULSES_PER_REV)
            raw = _signed(sr.getData(sid, ADDR["present_current"], 2), 16)
            assert self.model is not None
            if self.model.senses_current:
                cur.append(raw * CURRENT_A_PER_UNIT)
                load.append(math.nan)
            else:
                cur.append(math.nan)
                load.append(raw * 0.1)
        fb = Feedback(np.array(pos), np.array(cur), np.array(load), faults)
        self._last = fb
        return fb

    def disable(self) -> None:
        if self._port is None or not self._port.is_open:
            return
        for sid in self.ids:
            try:
                self._write(sid, "torque_enable", 0, 1)
            except Exception:  # the bus is gone: the servos' watchdog stops them
                pass

    def clear_faults(self) -> bool:
        try:
            for sid in self.ids:
                self._write(sid, "bus_watchdog", 0, 1)
            return True
        except LinkError:
            return False

    def close(self) -> None:
        if self._port is not None and self._port.is_open:
            self._port.closePort()


def parse_ids(opts: dict[str, str], where: str) -> tuple[int, int]:
    """`ids=REAR,FRONT` (default 1,2): two different servo ids 0..252."""
    return two_ids(opts, "ids", "1,2", 252, "ids", where)


def mapping_from(opts: dict[str, str], text: str) -> SliderMapping:
    """mm_per_rev, dir, and zero in pulses (4096 a revolution; 2048 is the middle of the range)."""
    return encoder_mapping(
        opts,
        text,
        counts_per_rev=PULSES_PER_REV,
        centre=CENTRE_PULSES,
        unit="pulses",
        mm_per_rev=DEFAULT_MM_PER_REV,
    )


def mapping_query(mapping: SliderMapping) -> str:
    return encoder_mapping_query(mapping, counts_per_rev=PULSES_PER_REV, centre=CENTRE_PULSES)


def parse_uri(text: str) -> dict[str, Any]:
    """Check a dynamixel: URI; the settings it names. DeviceUriError naming what is wrong."""
    port, opts = parse_query(text, "dynamixel", OPTIONS)
    if not port:
        raise DeviceUriError(
            f"device {text!r}: expected dynamixel:PORT?ids=1,2, e.g. dynamixel:/dev/ttyUSB0?ids=1,2"
        )
    ids = parse_ids(opts, f"device {text!r}")
    baud_text = opts.get("baudrate", str(DEFAULT_BAUDRATE))
    if not baud_text.isdigit() or int(baud_text) not in BAUD_RATES.values():
        raise DeviceUriError(
            f"device {text!r}: baudrate must be one the X-series supports: "
            f"{', '.join(str(b) for b in BAUD_RATES.values())}"
        )
    baud = int(baud_text)
    mapping = mapping_from(opts, text)
    rate = floats(opts.get("rate", str(default_rate_hz(baud))), "rate", 1, text)[0]
    speed = floats(opts.get("speed", "1"), "speed", 1, text)[0]
    watchdog_ms = floats(opts.get("watchdog_ms", "250"), "watchdog_ms", 1, text)[0]
    if not 20 <= watchdog_ms <= 2540:
        raise DeviceUriError(f"device {text!r}: watchdog_ms must be 20..2540 (the Bus Watchdog's range)")
    if not speed > 0:
        raise DeviceUriError(f"device {text!r}: speed must be positive")
    return {
        "port": port,
        "ids": ids,
        "baudrate": baud,
        "mapping": mapping,
        "rate_hz": rate,
        "speed": speed,
        "fast": opts.get("fast", "1") not in ("0", "false", "no"),
        "watchdog_ms": watchdog_ms,
        "plant": opts.get("plant"),
        "finish": opts.get("finish"),
    }


def open_robot(text: str, limits: tuple[ServoLimits, ...] | None = None, **robot_options: Any) -> ServoRobot:
    """The robot a dynamixel: URI names, connected, configured and holding still."""
    cfg = parse_uri(text)
    bus = DynamixelBus(
        cfg["port"], cfg["ids"], cfg["baudrate"], fast=cfg["fast"], watchdog_ms=cfg["watchdog_ms"]
    )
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
