"""Two emulated ODrive axes speaking CANSimple on a python-can bus, moving the plant's sliders.

    crawler emulate --odrive serve[:HOST]:PORT[/CHANNEL][?opts]   a socketcand rawmode server on
                                                                  127.0.0.1 (port 0 picks a free one)
    crawler emulate --odrive INTERFACE:CHANNEL[?opts]             join a python-can bus
    opts: nodes=0,1  bitrate=250000  mm_per_rev=40  dir=…  zero=…  watchdog_s=0.5 (0: off)
          encoder_ms=10  iq_ms=10  heartbeat_ms=100

Each axis does what ODrive's CAN protocol page says of it: Set_Axis_State (IDLE ↔
CLOSED_LOOP_CONTROL, refused while errors are active; entering closed loop takes the present
position as input), Set_Controller_Mode, Set_Input_Pos (position control: PASSTHROUGH, the motion
capped at the velocity limit; TRAP_TRAJ, a ramp at Set_Traj_Vel_Limit's speed, the acceleration
limits not modelled; or POS_FILTER, the input through the critically damped 2nd-order filter of
`filter_hz` bandwidth, default 30), Set_Limits, Clear_Errors, Estop (IDLE with ESTOP_REQUESTED), the
cyclic Heartbeat, Get_Encoder_Estimates and Get_Iq, RTR requests of any Get_ message (on buses
that carry RTR frames), and the axis watchdog: fed by every frame addressed to the axis; in closed
loop, silence beyond `watchdog_s` puts the axis in IDLE with WATCHDOG_TIMER_EXPIRED. Frames leave
when the bus would have carried them at `bitrate` (47 + 8·DLC bits a classic frame, stuff bits
not counted: up to 20 % more on a real bus), host frames occupying the bus too.
"""

from __future__ import annotations

import time
from typing import IO
from urllib.parse import parse_qsl

import can
import numpy as np

from firmware_protocol import CanFrame
from hal.device_io import SocketcandServer
from hal.errors import DeviceUriError
from hal.odrive.bus import DEFAULT_MM_PER_REV, parse_nodes
from hal.odrive.messages import (
    BY_ID,
    AxisError,
    AxisState,
    ControlMode,
    InputMode,
    arbitration_id,
    decode,
    encode,
)
from hal.plant import PlantBlock
from hal.servo.bus import FloatArray, SliderMapping, floats
from hal.servo.emulator import PlantFactory, ServoEmulator

__all__ = ["OdriveEmulator"]

DEFAULT_BITRATE = 250_000  # the ODrive's factory CAN baud rate


class _Axis:
    def __init__(self, node: int) -> None:
        self.node = node
        self.state = AxisState.IDLE
        self.errors = 0
        self.control_mode = ControlMode.POSITION_CONTROL
        self.input_mode = InputMode.PASSTHROUGH
        self.input_pos = 0.0
        self.vel_limit = 2.0  # turns/s: the ODrive's default controller.config.vel_limit
        self.current_limit = 10.0
        self.heard_s = 0.0
        self.pos = 0.0
        self.vel = 0.0
        self.iq = 0.0
        self.traj_vel_limit = 2.0  # turns/s (TRAP_TRAJ)
        self.filter_pos = 0.0  # POS_FILTER state, in turns
        self.filter_vel = 0.0


def _parse_spec(spec: str) -> tuple[str, dict[str, str]]:
    where, _, query = spec.partition("?")
    try:
        opts = dict(parse_qsl(query, strict_parsing=bool(query)))
    except ValueError:
        raise DeviceUriError(f"--odrive {spec!r}: bad options {query!r}") from None
    known = {
        "filter_hz",
        "nodes",
        "bitrate",
        "mm_per_rev",
        "dir",
        "zero",
        "watchdog_s",
        "encoder_ms",
        "iq_ms",
        "heartbeat_ms",
    }
    if set(opts) - known:
        raise DeviceUriError(
            f"--odrive {spec!r}: unknown option(s) {sorted(set(opts) - known)}; known: {sorted(known)}"
        )
    return where, opts


class OdriveEmulator(ServoEmulator):
    def __init__(
        self, spec: str, make_plant: PlantFactory, *, speed: float = 1.0, events: IO[str] | None = None
    ) -> None:
        where, opts = _parse_spec(spec)
        label = f"--odrive {spec}"
        nodes = parse_nodes(opts, label)
        self.bitrate = int(floats(opts.get("bitrate", str(DEFAULT_BITRATE)), "bitrate", 1, label)[0])
        if self.bitrate not in (125_000, 250_000, 500_000, 1_000_000):
            raise DeviceUriError(
                f"{label}: bitrate must be one the ODrive supports: 125000, 250000, 500000, 1000000"
            )
        self.mapping = SliderMapping(
            floats(opts.get("mm_per_rev", str(DEFAULT_MM_PER_REV)), "mm_per_rev", 2, label),
            floats(opts.get("dir", "1"), "dir", 2, label),
            floats(opts.get("zero", "0"), "zero", 2, label),
        )
        self.filter_hz = floats(opts.get("filter_hz", "30"), "filter_hz", 1, label)[0]
        if not self.filter_hz > 0:
            raise DeviceUriError(f"{label}: filter_hz must be positive")
        self.watchdog_s = floats(opts.get("watchdog_s", "0.5"), "watchdog_s", 1, label)[0]
        if self.watchdog_s < 0:
            raise DeviceUriError(f"{label}: watchdog_s={self.watchdog_s:g}: seconds, 0 or more (0: off)")
        self.periods_s = {}
        for message, key, default_ms in (
            ("Get_Encoder_Estimates", "encoder_ms", "10"),
            ("Get_Iq", "iq_ms", "10"),
            ("Heartbeat", "heartbeat_ms", "100"),
        ):
            period_ms = floats(opts.get(key, default_ms), key, 1, label)[0]
            if not period_ms > 0:  # 0 would send it without pause, the bus flooded
                raise DeviceUriError(f"{label}: {key}={period_ms:g}: a period in ms, more than 0")
            self.periods_s[message] = period_ms * 1e-3
        self._server: SocketcandServer | None = None
        self._bus: can.BusABC | None = None
        if where.startswith("serve"):
            rest = where[len("serve") :].lstrip(":")
            rest, _, channel = rest.partition("/")
            host, _, port = rest.rpartition(":")
            if not port.isdigit() or not 0 <= int(port) <= 65535:
                raise DeviceUriError(f"{label}: expected serve:127.0.0.1:PORT (0 picks a free port)")
            self._server = SocketcandServer(host or "127.0.0.1", int(port), channel or "vcan0")
            host, port_no = self._server.address
            self._uri_base = f"odrive:socketcand:{self._server.channel}?host={host}&port={port_no}"
        else:
            interface, sep, channel = where.partition(":")
            if not interface or not sep or not channel:
                raise DeviceUriError(f"{label}: expected serve:HOST:PORT or INTERFACE:CHANNEL")
            try:
                self._bus = can.Bus(interface=interface, channel=channel)
            except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
                raise DeviceUriError(f"{label}: {exc}") from exc
            self._uri_base = f"odrive:{interface}:{channel}?"
        super().__init__(make_plant, n_servos=2, speed=speed, events=events)
        self.axes = [_Axis(n) for n in nodes]
        self._next_due = {name: 0.0 for name in self.periods_s}
        self._out: list[tuple[float, CanFrame]] = []
        self._bus_free = 0.0
        self.frames_in = 0
        self.on_reset()

    def describe(self) -> str:
        nodes = ",".join(str(a.node) for a in self.axes)
        m = self.mapping
        parts = [
            f"nodes={nodes}",
            f"mm_per_rev={m.mm_per_rev[0]:g}"
            if len(set(m.mm_per_rev)) == 1
            else "mm_per_rev=" + ",".join(f"{v:g}" for v in m.mm_per_rev),
        ]
        if any(d != 1 for d in m.direction):
            parts.append("dir=" + ",".join(f"{v:g}" for v in m.direction))
        if any(z != 0 for z in m.zero_rev):
            parts.append("zero=" + ",".join(f"{v:g}" for v in m.zero_rev))
        parts.append(f"plant={self.channel.describe()}")
        if self.speed != 1.0:
            parts.append(f"speed={self.speed:g}")
        sep = "&" if not self._uri_base.endswith("?") else ""
        return self._uri_base + sep + "&".join(parts)

    # ------------------------------------------------------------------ the plant
    def on_reset(self) -> None:
        turns = self.mapping.to_rev(self.plant.state().position_m)
        for axis, t in zip(self.axes, turns, strict=True):
            axis.pos = float(t)
            axis.input_pos = float(t)
            axis.vel = 0.0
            axis.filter_pos, axis.filter_vel = float(t), 0.0

    def targets(self) -> tuple[FloatArray, FloatArray]:
        vmax = np.array(
            [
                (min(a.vel_limit, a.traj_vel_limit) if a.input_mode == InputMode.TRAP_TRAJ else a.vel_limit)
                * mm
                * 1e-3
                for a, mm in zip(self.axes, self.mapping.mm_per_rev, strict=True)
            ]
        )
        for i, a in enumerate(self.axes):
            self.limp[i] = a.state != AxisState.CLOSED_LOOP_CONTROL
        return self.mapping.to_m(np.array([a.input_pos for a in self.axes])), vmax

    def command(self, n: int) -> FloatArray:
        """POS_FILTER axes: the input through ODrive's critically damped 2nd-order filter (bandwidth
        `filter_hz`), one plant step at a time, its velocity within the velocity limit; the rest
        as the base class moves them."""
        out = np.array(super().command(n), dtype=float)
        w = 2 * np.pi * self.filter_hz
        for i, a in enumerate(self.axes):
            if self.limp[i] or a.input_mode != InputMode.POS_FILTER:
                continue
            col = np.empty(n)
            for k in range(n):
                acc = w * w * (a.input_pos - a.filter_pos) - 2 * w * a.filter_vel
                a.filter_vel = float(np.clip(a.filter_vel + acc * self.dt, -a.vel_limit, a.vel_limit))
                a.filter_pos += a.filter_vel * self.dt
                col[k] = a.filter_pos
            m = self.mapping
            out[:, i] = m.direction[i] * (col - m.zero_rev[i]) * m.mm_per_rev[i] * 1e-3
        return out

    def after_block(self, blk: PlantBlock) -> None:
        pos = np.asarray(blk.position_m)[-1]
        turns = self.mapping.to_rev(pos)
        dt = len(blk.time_s) * self.dt
        cur = np.asarray(blk.current_a)[-1]
        for i, a in enumerate(self.axes):
            a.vel = (float(turns[i]) - a.pos) / dt
            a.pos = float(turns[i])
            a.iq = (
                float(cur[i]) * self.mapping.direction[i] if a.state == AxisState.CLOSED_LOOP_CONTROL else 0.0
            )
            if (
                self.watchdog_s > 0
                and a.state == AxisState.CLOSED_LOOP_CONTROL
                and self.now_s - a.heard_s > self.watchdog_s
            ):
                quiet_ms = round((self.now_s - a.heard_s) * 1000, 1)
                a.errors |= AxisError.WATCHDOG_TIMER_EXPIRED
                a.state = AxisState.IDLE
                self.log("watchdog_trip", node=a.node, quiet_ms=quiet_ms)
                self.log("servos_stopped", node=a.node)
        for name, period in self.periods_s.items():
            if period > 0 and self.now_s >= self._next_due[name]:
                self._next_due[name] = self.now_s + period
                for a in self.axes:
                    self._queue(a.node, name, self._payload(a, name))

    def _payload(self, a: _Axis, name: str) -> dict[str, float]:
        if name == "Heartbeat":
            return {
                "Axis_Error": a.errors,
                "Axis_State": int(a.state),
                "Procedure_Result": 0,
                "Trajectory_Done_Flag": 1,
            }
        if name == "Get_Encoder_Estimates":
            return {"Pos_Estimate": a.pos, "Vel_Estimate": a.vel}
        if name == "Get_Iq":
            return {"Iq_Setpoint": a.iq, "Iq_Measured": a.iq}
        if name == "Get_Error":
            return {"Active_Errors": a.errors, "Disarm_Reason": a.errors}
        if name == "Get_Bus_Voltage_Current":
            return {"Bus_Voltage": 24.0, "Bus_Current": 0.0}
        return {}

    # ------------------------------------------------------------------ the bus
    def _frame_s(self, dlc: int) -> float:
        return (47 + 8 * dlc) / self.bitrate

    def _queue(self, node: int, name: str, values: dict[str, float]) -> None:
        cmd, data = encode(name, **values)
        start = max(time.monotonic(), self._bus_free)
        self._bus_free = start + self._frame_s(len(data))
        self._out.append((self._bus_free, CanFrame(arbitration_id(node, cmd), data)))

    def _flush(self) -> None:
        now = time.monotonic()
        due = []
        while self._out and self._out[0][0] <= now:
            due.append(self._out.pop(0)[1])
        if not due:
            return
        if self._server is not None:
            self._server.send(due)
        elif self._bus is not None:
            for f in due:
                try:
                    self._bus.send(
                        can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False),
                        timeout=0.1,
                    )
                except can.CanError:
                    pass

    def service(self, timeout_s: float) -> None:
        self._flush()
        wait = timeout_s if not self._out else max(0.0, min(timeout_s, self._out[0][0] - time.monotonic()))
        frames: list[tuple[CanFrame, bool]] = []
        if self._server is not None:
            frames = [(f, False) for f in self._server.receive(wait)]
        elif self._bus is not None:
            raw = self._bus.recv(timeout=wait)
            while raw is not None:
                if not raw.is_error_frame and not raw.is_extended_id:
                    frames.append((CanFrame(raw.arbitration_id, bytes(raw.data)), raw.is_remote_frame))
                raw = self._bus.recv(timeout=0.0)
        for frame, rtr in frames:
            self._bus_free = max(self._bus_free, time.monotonic()) + self._frame_s(len(frame.data))
            self._handle(frame, rtr)
        self._flush()

    def _handle(self, frame: CanFrame, rtr: bool) -> None:
        node, cmd = frame.arbitration_id >> 5, frame.arbitration_id & 0x1F
        axis = next((a for a in self.axes if a.node == node), None)
        if axis is None:
            return
        self.frames_in += 1
        axis.heard_s = self.now_s  # every frame to the axis feeds its watchdog
        msg = BY_ID.get(cmd)
        if msg is None:
            return
        if rtr or (msg.sender == "ODrive" and not frame.data):
            self._queue(node, msg.name, self._payload(axis, msg.name))
            return
        got = decode(cmd, frame.data)
        if got is None:
            return
        name, sig = got
        if name == "Set_Input_Pos":
            axis.input_pos = float(sig["Input_Pos"])
        elif name == "Set_Axis_State":
            self._set_state(axis, int(sig["Axis_Requested_State"]))
        elif name == "Set_Controller_Mode":
            axis.control_mode = (
                ControlMode(int(sig["Control_Mode"]))
                if int(sig["Control_Mode"]) in range(4)
                else axis.control_mode
            )
            mode = int(sig["Input_Mode"])
            if mode in (InputMode.PASSTHROUGH, InputMode.POS_FILTER, InputMode.TRAP_TRAJ):
                axis.input_mode = InputMode(mode)
            self.log(
                "controller_mode",
                node=node,
                control_mode=int(sig["Control_Mode"]),
                input_mode=int(sig["Input_Mode"]),
            )
        elif name == "Set_Limits":
            axis.vel_limit = float(sig["Velocity_Limit"])
            axis.current_limit = float(sig["Current_Limit"])
            self.log(
                "limits",
                node=node,
                velocity_limit=round(axis.vel_limit, 4),
                current_limit=round(axis.current_limit, 4),
            )
        elif name == "Set_Traj_Vel_Limit":
            axis.traj_vel_limit = float(sig["Traj_Vel_Limit"])
        elif name == "Clear_Errors":
            axis.errors = 0
            self.log("clear_errors", node=node)
        elif name == "Estop":
            axis.errors |= AxisError.ESTOP_REQUESTED
            if axis.state != AxisState.IDLE:
                axis.state = AxisState.IDLE
                self.log("estop", node=node)
                self.log("servos_stopped", node=node)

    def _set_state(self, axis: _Axis, requested: int) -> None:
        if requested == AxisState.CLOSED_LOOP_CONTROL:
            if axis.errors:
                self.log("refused_closed_loop", node=axis.node, errors=axis.errors)
                return
            axis.input_pos = axis.pos  # entering closed loop holds where it is
            axis.filter_pos, axis.filter_vel = axis.pos, 0.0
            axis.state = AxisState.CLOSED_LOOP_CONTROL
            axis.heard_s = self.now_s
            self.log("closed_loop", node=axis.node)
        elif requested == AxisState.IDLE and axis.state != AxisState.IDLE:
            axis.state = AxisState.IDLE
            self.log("idle", node=axis.node)
            self.log("servos_stopped", node=axis.node)

    def close(self) -> None:
        super().close()
        if self._server is not None:
            self._server.close()
        if self._bus is not None:
            self._bus.shutdown()
