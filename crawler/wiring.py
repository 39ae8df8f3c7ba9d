"""Wiring device URIs to backends: the only place that knows both `hal` and `sim`.

What a device needs (python-can, our firmware's links and session, the device ports) is imported
where a device is opened or emulated: a command on the sim never loads it (a tenth of a second).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hal.errors import DeviceUriError
from hal.plant import Plant
from hal.robot import Robot, ServoLimits, Spine
from hal.sim_robot import SimRobot
from hal.uri import parse_device_uri
from sim import SimParams, load_params, make_plant

if TYPE_CHECKING:
    from hal.firmware.device_ports import DevicePort, FaultPlan
    from hal.firmware.session import SessionConfig

__all__ = [
    "make_device_port",
    "make_servo_emulator",
    "open_robot",
    "open_servo_robot",
    "plant_factory",
    "run_servo_emulator",
    "servo_limits",
    "sim_params",
]


def sim_params(config: Path | None = None, overrides: Mapping[str, Any] | None = None) -> SimParams:
    """The sim's parameters: defaults, a TOML file, then `--set sim.KEY=VALUE` overrides."""
    return load_params(config, overrides)


def plant_factory(params: SimParams) -> Callable[[Spine], Plant]:
    def make(spine: Spine) -> Plant:
        return make_plant(params, spine=spine.kind, stiffness_n_per_mm=spine.stiffness_n_per_mm)

    return make


def stiffness_plant_factory(params: SimParams) -> Callable[[float | None], Plant]:
    """For the virtual firmware: stiffness in N/mm (None = rigid) to a plant."""
    make = plant_factory(params)
    return lambda k: make(Spine("rigid") if k is None else Spine("spring", k))


def _operator_prompt(yes: bool) -> Callable[[str], None]:
    def prompt(text: str) -> None:
        if yes:
            print(f"[--yes] {text}", file=sys.stderr)
            return
        print(text, file=sys.stderr, end=" ")
        try:
            answer = input()
        except EOFError:
            raise KeyboardInterrupt("no operator at the prompt") from None
        if answer.strip().lower() in ("a", "abort", "q", "quit"):
            raise KeyboardInterrupt("operator aborted")

    return prompt


def open_robot(
    device: str,
    *,
    params: SimParams | None = None,
    limits: tuple[ServoLimits, ...] | None = None,
    session_config: SessionConfig | None = None,
    yes: bool = False,
    can_log: Path | None = None,
    direct_rate_hz: float | None = None,
) -> Robot:
    """The robot a device URI names, connected and configured."""
    uri = parse_device_uri(device)
    if uri.kind == "sim":
        return SimRobot(plant_factory(params or SimParams()), limits)
    if uri.kind not in ("serial", "can"):
        return open_servo_robot(uri.text, limits=limits, yes=yes)
    from hal.firmware.links import open_link
    from hal.firmware.robot import DeviceRobot
    from hal.firmware.session import DeviceSession

    if uri.log and can_log is None:
        can_log = Path(uri.log)
    link = open_link(uri, can_log=can_log)
    session = DeviceSession(link, session_config)
    try:
        session.open()
        return DeviceRobot(
            session, uri.text, limits, operator=_operator_prompt(yes), direct_rate_hz=direct_rate_hz
        )
    except BaseException:
        session.estop()
        session.close()
        raise


def open_servo_robot(
    device: str, *, limits: tuple[ServoLimits, ...] | None = None, yes: bool = False
) -> Robot:
    """Off-the-shelf servos (by URI kind: dynamixel:, odrive:, a plugin's), connected and still."""
    from hal.servo.registry import backend_for

    kind = device.partition(":")[0]
    backend = backend_for(kind)
    if backend is None:
        raise DeviceUriError(f"device {device!r}: no servo family {kind!r}")
    robot: Robot = backend.open_robot(device, limits, operator=_operator_prompt(yes))
    return robot


def make_servo_emulator(kind: str, spec: str, params: SimParams, *, speed: float, events: Any) -> Any:
    """`crawler emulate --dynamixel/--odrive SPEC`: the family's emulator over the sim crawler."""
    from hal.servo.registry import emulator_for

    return emulator_for(kind, spec, stiffness_plant_factory(params), speed=speed, events=events)


def run_servo_emulator(kind: str, spec: str, params: SimParams, *, speed: float, events: Any) -> int:
    """Run a servo emulator until Ctrl-C/SIGTERM (exit 130), its device URI first on stdout."""
    import threading

    from hal.signals import stop_on_signals

    emulator = make_servo_emulator(kind, spec, params, speed=speed, events=events)
    try:
        with stop_on_signals():  # from before the URI is printed (see cmd_emulate)
            print(emulator.describe(), flush=True)
            emulator.run(threading.Event())
    except KeyboardInterrupt:
        print("crawler: emulator stopped", file=sys.stderr)
        return 130
    finally:
        emulator.close()
    return 0


LIMIT_KEYS = {"travel_mm": "±mm from centre", "current_a": "A", "speed_mm_s": "mm/s"}


def servo_limits(overrides: Mapping[str, str] | None, n_servos: int = 2) -> tuple[ServoLimits, ...] | None:
    """`--set limits.KEY=VALUE` (travel_mm, current_a, speed_mm_s) as the limits asked of every servo;
    a device applies the lower of these and its own maxima. None when nothing was asked."""
    if not overrides:
        return None
    values: dict[str, float] = {}
    for key, text in overrides.items():
        if key not in LIMIT_KEYS:
            raise DeviceUriError(
                f"--set limits.{key}: unknown limit; expected one of {', '.join(LIMIT_KEYS)}"
            )
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and value > 0):
            raise DeviceUriError(f"--set limits.{key}={text}: expected a positive number ({LIMIT_KEYS[key]})")
        values[key] = value
    return tuple(ServoLimits(**{**dataclasses.asdict(ServoLimits()), **values}) for _ in range(n_servos))


def make_device_port(
    *, serial: str | None = None, tcp: str | None = None, can_spec: str | None = None, faults: FaultPlan
) -> DevicePort:
    """The device end `crawler emulate` serves: a pty (LINK symlink optional), TCP, or CAN."""
    from hal.firmware.device_ports import CanDevicePort, PtyPort, SocketcandServerPort, TcpSerialPort

    if serial is not None:
        return PtyPort(faults, link=serial or None)
    if tcp is not None:
        host, _, port = tcp.rpartition(":")
        if not port.isdigit():
            raise DeviceUriError(f"--tcp {tcp!r}: expected HOST:PORT, e.g. 127.0.0.1:7000")
        return TcpSerialPort(host or "127.0.0.1", int(port), faults)
    if can_spec is not None:
        if can_spec.startswith("serve"):
            # serve[:HOST]:PORT[/CHANNEL] — a socketcand rawmode server for hosts in other processes
            rest = can_spec[len("serve") :].lstrip(":")
            rest, _, channel = rest.partition("/")
            host, _, port = rest.rpartition(":")
            if not port.isdigit():
                raise DeviceUriError(
                    f"--can {can_spec!r}: expected serve:HOST:PORT, e.g. serve:127.0.0.1:29536"
                )
            return SocketcandServerPort(host or "127.0.0.1", int(port), channel or "vcan0", faults=faults)
        import can

        uri = parse_device_uri(f"can:{can_spec}")
        try:
            bus = can.Bus(interface=uri.interface, channel=uri.channel, **uri.options)
        except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
            raise DeviceUriError(f"--can {can_spec}: {exc}") from exc
        return CanDevicePort(bus, uri.node, faults, uri=uri.text)
    raise DeviceUriError("emulate needs one of --serial, --tcp or --can")
