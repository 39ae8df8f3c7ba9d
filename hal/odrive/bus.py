"""ODrive axes over CANSimple (classic CAN) through any python-can interface.

    odrive:INTERFACE:CHANNEL?nodes=0,1[&mm_per_rev=40][&dir=1,-1][&zero=0,0][&rate=HZ]
           [&log=FILE][&finish=PORT][&config=FILE][&…any other key goes to can.Bus, e.g. bitrate=]

`nodes` are the two axes' `axis.config.can.node_id` (rear, front); `zero` is in turns. Per period
the host sends each axis Set_Traj_Vel_Limit and Set_Input_Pos — the goal is the oscillator a
lookahead ahead and the speed reaches it from where the slider should be now just then, so the
ODrive's trajectory planner ramps through the host's samples (the same scheme as a DYNAMIXEL's
profile velocity; a staircase of goals changes how the crawler ratchets) — and reads what the
ODrives send cyclically: Get_Encoder_Estimates, Get_Iq, Heartbeat (rates are the ODrive's own
`axis.config.can.encoder_msg_rate_ms`, `iq_msg_rate_ms`, `heartbeat_msg_rate_ms`: set them with
odrivetool — 10, 10 and 100 ms are what this backend expects). On connect: both Heartbeats seen;
Clear_Errors, Set_Controller_Mode (POSITION_CONTROL, TRAP_TRAJ), Set_Traj_Accel_Limits (high),
Set_Limits from the host's
limits, Set_Input_Pos where each axis is, Set_Axis_State CLOSED_LOOP_CONTROL, and closed loop
confirmed by Heartbeat. Every frame to an axis feeds its watchdog (`axis.config.enable_watchdog`,
`watchdog_timeout`, set with odrivetool): the host keeps sending Set_Input_Pos while it holds, so a
silent host puts the axes in IDLE with WATCHDOG_TIMER_EXPIRED. IDLE on every exit; Estop on e-stop.
`log=FILE` records every frame sent and received (.log candump, .asc, .blf by suffix).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl

import can
import numpy as np

import firmware_protocol as fp
from hal.can_bus import FrameLog, open_can_bus
from hal.errors import DeviceUriError, LinkError
from hal.odrive.messages import (
    AxisError,
    AxisState,
    ControlMode,
    InputMode,
    arbitration_id,
    decode,
    encode,
)
from hal.robot import ServoLimits
from hal.servo.bus import (
    BusFacts,
    Feedback,
    FloatArray,
    ServoBus,
    SliderMapping,
    Watchdog,
    floats,
    parse_query,
    two_ids,
)
from hal.servo.robot import ServoRobot, connect

__all__ = ["DEFAULT_MM_PER_REV", "OdriveBus", "open_robot", "parse_uri"]

DEFAULT_MM_PER_REV = 40.0  # a GT2 belt on a 20-tooth pulley
DEFAULT_RATE_HZ = 100.0  # four 8-byte frames a period: 18 % of a 250 kbit/s bus, the cyclic ones besides
HEARTBEAT_TIMEOUT_S = 1.0
IDLE_CONFIRM_S = 0.35  # 3.5 Heartbeat periods at the 100 ms this backend expects
TRAJ_ACCEL = 1000.0  # turns/s²: the trapezoid's ramps, far beyond what the wave needs
MIN_TRAJ_VEL = 1e-3  # turns/s: a zero limit would stop the axis
OUR_KEYS = {
    "nodes": "two axis node ids, default 0,1",
    "mm_per_rev": "slider mm per motor turn",
    "dir": "1 or -1 per axis",
    "zero": "turns at the slider's centre",
    "rate": "streaming rate, Hz",
    "log": "record the bus traffic (.log, .asc, .blf)",
    "finish": "a finish-line device's serial port",
    "plant": "an emulator's plant channel (virtual only)",
    "speed": "an emulator's time scale (virtual only)",
    "config": "a TOML file with these keys",
}


def _number(value: str) -> Any:
    if value.lower() in ("true", "false"):
        return value.lower() == "true"
    for kind in (int, float):
        try:
            return kind(value)
        except ValueError:
            pass
    return value


class OdriveBus(ServoBus):
    def __init__(
        self,
        interface: str,
        channel: str,
        nodes: tuple[int, ...],
        bus_options: dict[str, Any],
        log: Path | None,
    ) -> None:
        self.interface, self.channel, self.nodes = interface, channel, nodes
        self.n_servos = len(nodes)
        self.bus_options = bus_options
        self.log_path = log
        self.name = f"odrive:{interface}:{channel}"
        self._bus: can.BusABC | None = None
        self._logger: FrameLog | None = None
        n = len(nodes)
        self.pos = np.full(n, math.nan)
        self.iq = np.full(n, math.nan)
        self.state = [AxisState.UNDEFINED] * n
        self.errors = [0] * n
        self.heard_at = np.full(n, -math.inf)
        self.bus_voltage_v = math.nan
        self._goal: FloatArray | None = None
        self._closed_loop = False
        self.vel_limit_rev_s = math.inf
        self.current_limit_a = math.inf

    # -------------------------------------------------------------- frames
    def _send(self, node: int, name: str, **values: float) -> None:
        assert self._bus is not None
        cmd, data = encode(name, **values)
        msg = can.Message(
            timestamp=time.time(), arbitration_id=arbitration_id(node, cmd), data=data, is_extended_id=False
        )
        try:
            self._bus.send(msg, timeout=0.2)
        except (can.CanError, OSError) as exc:
            raise LinkError(f"{self.name}: send {name} to node {node}: {exc}") from exc
        if self._logger is not None:
            self._logger(msg)

    def _drain(self, timeout_s: float = 0.0) -> None:
        assert self._bus is not None
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                raw = self._bus.recv(timeout=max(0.0, deadline - time.monotonic()))
            except (can.CanError, OSError, ValueError) as exc:
                raise LinkError(f"{self.name}: receive failed: {exc}") from exc
            if raw is None:
                return
            if self._logger is not None:
                self._logger(raw)
            if raw.is_error_frame or raw.is_remote_frame or raw.is_extended_id:
                continue
            node, cmd = raw.arbitration_id >> 5, raw.arbitration_id & 0x1F
            if node not in self.nodes:
                continue
            got = decode(cmd, bytes(raw.data))
            if got is None:
                continue
            i = self.nodes.index(node)
            name, sig = got
            if name == "Get_Encoder_Estimates":
                self.pos[i] = sig["Pos_Estimate"]
            elif name == "Get_Iq":
                self.iq[i] = sig["Iq_Measured"]
            elif name == "Heartbeat":
                try:
                    self.state[i] = AxisState(int(sig["Axis_State"]))
                except ValueError:  # a calibration state we do not name
                    self.state[i] = AxisState.UNDEFINED
                self.errors[i] = int(sig["Axis_Error"])
                self.heard_at[i] = time.monotonic()
            elif name == "Get_Bus_Voltage_Current":
                self.bus_voltage_v = sig["Bus_Voltage"]

    def _wait(self, what: str, ok: Any, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not ok():
            if time.monotonic() > deadline:
                raise LinkError(f"{self.name}: {what} within {timeout_s:g} s")
            self._feed()  # an axis in closed loop must keep hearing from us, or its watchdog trips
            self._drain(0.01)

    def _feed(self) -> None:
        if self._closed_loop and self._goal is not None:
            for node, rev in zip(self.nodes, self._goal, strict=True):
                self._send(node, "Set_Input_Pos", Input_Pos=float(rev))

    # -------------------------------------------------------------- ServoBus
    def open(self) -> BusFacts:
        opts = {**self.bus_options, "interface": self.interface, "channel": self.channel}
        self._bus = open_can_bus(opts, self.name)
        if self.log_path is not None:
            self._logger = FrameLog(self.log_path)
        self._wait(
            f"no Heartbeat from node(s) {self.nodes} (check nodes=, the bit rate and heartbeat_msg_rate_ms)",
            lambda: bool(np.all(np.isfinite(self.heard_at))),
            HEARTBEAT_TIMEOUT_S * 2,
        )
        self._wait(
            "no Get_Encoder_Estimates (set axis.config.can.encoder_msg_rate_ms = 10)",
            lambda: bool(np.all(np.isfinite(self.pos))),
            1.0,
        )
        n = self.n_servos
        return BusFacts(
            firmware="ODrive CANSimple",
            position_range_rev=tuple((-math.inf, math.inf) for _ in range(n)),
            velocity_limit_rev_s=tuple(math.inf for _ in range(n)),
            current_limit_a=tuple(math.inf for _ in range(n)),
            senses_current=True,
            watchdog=Watchdog(
                None,
                "on each axis, axis.config.enable_watchdog = True and watchdog_timeout (s), with "
                "odrivetool (off by default); a trip shows as WATCHDOG_TIMER_EXPIRED",
            ),
        )

    def configure_limits(self, velocity_rev_s: FloatArray, current_a: FloatArray) -> None:
        """Set_Limits: the ODrive's own velocity and current limits at the host's (with a margin on
        velocity, so the oscillator's peak is not clipped by the controller)."""
        for node, v, c in zip(self.nodes, velocity_rev_s, current_a, strict=True):
            self._send(node, "Set_Limits", Velocity_Limit=float(v), Current_Limit=float(c))

    def enable(self, hold_rev: FloatArray) -> None:
        for node, rev in zip(self.nodes, hold_rev, strict=True):
            self._send(node, "Clear_Errors", Identify=0)
            self._send(
                node,
                "Set_Controller_Mode",
                Control_Mode=int(ControlMode.POSITION_CONTROL),
                Input_Mode=int(InputMode.TRAP_TRAJ),
            )
            # Accelerations high enough never to bind: each goal is a constant-speed ramp.
            self._send(
                node, "Set_Traj_Accel_Limits", Traj_Accel_Limit=TRAJ_ACCEL, Traj_Decel_Limit=TRAJ_ACCEL
            )
            self._send(node, "Set_Input_Pos", Input_Pos=float(rev))
            self._send(node, "Set_Axis_State", Axis_Requested_State=int(AxisState.CLOSED_LOOP_CONTROL))
        self._goal = np.array(hold_rev, dtype=float)
        self._closed_loop = True
        since = time.monotonic()
        try:
            self._wait(
                "the axes did not enter CLOSED_LOOP_CONTROL",
                lambda: (
                    all(s == AxisState.CLOSED_LOOP_CONTROL for s in self.state)
                    and bool(np.all(self.heard_at > since))
                ),
                1.5,
            )
        except LinkError:
            self._idle()
            raise

    def cycle(
        self, goal_rev: FloatArray | None, now_rev: FloatArray | None = None, reach_s: float = 0.0
    ) -> Feedback:
        if goal_rev is not None:
            here = now_rev if now_rev is not None else goal_rev
            reach = reach_s if reach_s > 0 else self.period_s
            for node, rev, before in zip(self.nodes, goal_rev, here, strict=True):
                speed = max(MIN_TRAJ_VEL, abs(float(rev) - float(before)) / reach)
                self._send(node, "Set_Traj_Vel_Limit", Traj_Vel_Limit=speed)
            self._goal = np.array(goal_rev, dtype=float)
        self._feed()  # also while holding: every frame feeds the axis's watchdog
        self._drain(0.0)
        quiet = time.monotonic() - self.heard_at
        if np.any(quiet > HEARTBEAT_TIMEOUT_S):
            raise LinkError(f"{self.name}: no Heartbeat for {float(np.max(quiet)):.1f} s")
        faults = fp.FaultFlags(0)
        # Errors latched before we enabled the axes (a previous host's watchdog trip) are not this
        # session's: enable() clears them and confirms closed loop by a newer Heartbeat.
        for i, err in enumerate(self.errors if self._closed_loop else []):
            if err & AxisError.WATCHDOG_TIMER_EXPIRED:
                faults |= fp.FaultFlags.WATCHDOG
            if err & AxisError.ESTOP_REQUESTED:
                faults |= fp.FaultFlags.ESTOP
            if err & (AxisError.CURRENT_LIMIT_VIOLATION | AxisError.DC_BUS_OVER_CURRENT):
                faults |= fp.FaultFlags.OVERCURRENT
            if self._closed_loop and self.state[i] == AxisState.IDLE and not faults:
                faults |= fp.FaultFlags.INTERNAL  # dropped out of closed loop for a reason of its own
        return Feedback(
            self.pos.copy(), self.iq.copy(), np.full(self.n_servos, math.nan), faults, self.bus_voltage_v
        )

    def _idle(self) -> None:
        """Set_Axis_State IDLE to every axis, confirmed by a Heartbeat from each that says IDLE, and
        sent once more where none came within IDLE_CONFIRM_S: a frame lost on the way (in CI, one
        axis of two now and then logged no IDLE from a host that had sent it) leaves that axis
        holding in closed loop until its own watchdog. A bus that is gone ends the wait at once."""
        self._closed_loop = False
        for _ in range(2):
            asked = time.monotonic()
            for node in self.nodes:
                try:
                    self._send(node, "Set_Axis_State", Axis_Requested_State=int(AxisState.IDLE))
                except LinkError:
                    pass
            if self._heard_idle_since(asked):
                return

    def _heard_idle_since(self, since: float) -> bool:
        deadline = since + IDLE_CONFIRM_S
        while time.monotonic() < deadline:
            try:
                self._drain(0.02)
            except LinkError:
                return False
            if all(st == AxisState.IDLE for st in self.state) and bool(np.all(self.heard_at > since)):
                return True
        return False

    def disable(self) -> None:
        if self._bus is not None:
            self._idle()

    def estop(self) -> None:
        if self._bus is None:
            return
        self._closed_loop = False
        for node in self.nodes:
            try:
                self._send(node, "Estop")
            except LinkError:
                pass

    def clear_faults(self) -> bool:
        try:
            for node in self.nodes:
                self._send(node, "Clear_Errors", Identify=0)
            self._drain(0.25)
            return not any(self.errors)
        except LinkError:
            return False

    def close(self) -> None:
        if self._logger is not None:
            self._logger.stop()
            self._logger = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None


def parse_nodes(opts: dict[str, str], where: str) -> tuple[int, int]:
    """`nodes=REAR,FRONT` (default 0,1): two different CANSimple node ids 0..63."""
    return two_ids(opts, "nodes", "0,1", 63, "node ids", where)


def parse_uri(text: str) -> dict[str, Any]:
    """Check an odrive: URI; the settings it names (DeviceUriError naming what is wrong)."""
    if not text.startswith("odrive:"):
        raise DeviceUriError(f"device {text!r}: expected odrive:INTERFACE:CHANNEL?nodes=0,1")
    base, _, query = text[len("odrive:") :].partition("?")
    try:
        everything = dict(parse_qsl(query, strict_parsing=bool(query)))
    except ValueError as exc:
        raise DeviceUriError(f"device {text!r}: bad query {query!r}") from exc
    ours = "&".join(f"{k}={v}" for k, v in everything.items() if k in OUR_KEYS)
    _, opts = parse_query(f"odrive:{base}?{ours}" if ours else f"odrive:{base}", "odrive", OUR_KEYS)
    bus_options = {k: _number(v) for k, v in everything.items() if k not in OUR_KEYS}
    interface, sep, channel = base.partition(":")
    if not interface or not sep or not channel:
        raise DeviceUriError(
            f"device {text!r}: expected odrive:INTERFACE:CHANNEL, e.g. odrive:socketcan:can0?nodes=0,1"
        )
    nodes = parse_nodes(opts, f"device {text!r}")
    mapping = SliderMapping(
        floats(opts.get("mm_per_rev", str(DEFAULT_MM_PER_REV)), "mm_per_rev", 2, text),
        floats(opts.get("dir", "1"), "dir", 2, text),
        floats(opts.get("zero", "0"), "zero", 2, text),
    )
    log = opts.get("log")
    if log and Path(log).suffix.lower() not in (".log", ".asc", ".blf"):
        raise DeviceUriError(f"device {text!r}: log={log}: the suffix must be .log (candump), .asc or .blf")
    speed = floats(opts.get("speed", "1"), "speed", 1, text)[0]
    if not speed > 0:
        raise DeviceUriError(f"device {text!r}: speed must be positive")
    return {
        "interface": interface,
        "channel": channel,
        "nodes": nodes,
        "mapping": mapping,
        "rate_hz": floats(opts.get("rate", str(DEFAULT_RATE_HZ)), "rate", 1, text)[0],
        "speed": speed,
        "log": Path(log) if log else None,
        "plant": opts.get("plant"),
        "finish": opts.get("finish"),
        "bus_options": bus_options,
    }


def open_robot(text: str, limits: tuple[ServoLimits, ...] | None = None, **robot_options: Any) -> ServoRobot:
    """The robot an odrive: URI names: both axes in closed loop, holding where they are."""
    cfg = parse_uri(text)
    bus = OdriveBus(cfg["interface"], cfg["channel"], cfg["nodes"], cfg["bus_options"], cfg["log"])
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
