"""Device URIs: `sim`, `serial:PORT[?baudrate=N]`, `can:INTERFACE:CHANNEL[?bitrate=N&node=N&log=FILE&…]`,
and the kinds of the servo families (`hal.servo.registry`: `dynamixel:…`, `odrive:…`, plugins)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any
from urllib.parse import parse_qsl

from hal.errors import DeviceUriError

__all__ = ["DeviceUri", "parse_device_uri"]

DEFAULT_BAUDRATE = 1_000_000
DEFAULT_NODE = 1


@dataclass(frozen=True, slots=True)
class DeviceUri:
    """A parsed device URI. For CAN, `options` are extra keyword arguments for `can.Bus`."""

    kind: str  # "sim" | "serial" | "can" | a servo family's kind (hal.servo.registry)
    text: str
    port: str = ""  # serial: anything pyserial opens (a path, COM3, socket://…, rfc2217://…)
    baudrate: int = DEFAULT_BAUDRATE
    interface: str = ""  # can: the python-can interface name
    channel: str = ""  # can: its channel
    node: int = DEFAULT_NODE
    options: dict[str, Any] = field(default_factory=dict)
    log: str = ""  # can: record the run's raw bus traffic here (.log candump, .asc, .blf by suffix)


LOG_SUFFIXES = (".log", ".asc", ".blf")


def _log_option(params: dict[str, str], text: str) -> str:
    log = params.pop("log", "")
    if log and not log.lower().endswith(LOG_SUFFIXES):
        raise DeviceUriError(f"device {text!r}: log={log}: the suffix must be .log (candump), .asc or .blf")
    return log


def _number(key: str, value: str, uri: str) -> int | float | bool | str:
    if value.lower() in ("true", "false"):
        return value.lower() == "true"
    for kind in (int, float):
        try:
            return kind(value)
        except ValueError:
            pass
    return value


def parse_device_uri(text: str) -> DeviceUri:
    """Parse a device URI; DeviceUriError naming what is wrong."""
    if text == "sim":
        return DeviceUri("sim", text)
    kind, sep, rest = text.partition(":")
    if not sep or not rest:
        raise DeviceUriError(f"device {text!r}: expected 'sim', 'serial:PORT' or 'can:INTERFACE:CHANNEL'")
    # The query is ours; a socket:// port keeps its own "//" but never a "?".
    base, _, query = rest.partition("?")
    try:
        params = dict(parse_qsl(query, keep_blank_values=False, strict_parsing=bool(query)))
    except ValueError as exc:
        raise DeviceUriError(f"device {text!r}: bad query {query!r}") from exc
    if kind == "serial":
        baud = params.pop("baudrate", str(DEFAULT_BAUDRATE))
        if params:
            raise DeviceUriError(f"device {text!r}: unknown serial option(s) {sorted(params)}; only baudrate")
        if not baud.isdigit() or int(baud) <= 0:
            raise DeviceUriError(f"device {text!r}: baudrate must be a positive integer, not {baud!r}")
        return DeviceUri("serial", text, port=base, baudrate=int(baud))
    if kind == "can" and (base == "config" or base.startswith("config:")):
        # Interface, channel and bitrate from python-can's own configuration (~/.canrc, can.ini,
        # CAN_INTERFACE/CAN_CHANNEL/CAN_BITRATE), optionally one named section of it.
        node_text = params.pop("node", str(DEFAULT_NODE))
        if not node_text.isdigit() or not 1 <= int(node_text) <= 15:
            raise DeviceUriError(f"device {text!r}: node must be 1..15, not {node_text!r}")
        log = _log_option(params, text)
        options = {k: _number(k, v, text) for k, v in params.items()}
        context = base.partition(":")[2]
        if context:
            options["context"] = context
        return DeviceUri("can", text, node=int(node_text), options=options, log=log)
    if kind == "can":
        interface, sep, channel = base.partition(":")
        if not interface or not sep or not channel:
            raise DeviceUriError(f"device {text!r}: expected can:INTERFACE:CHANNEL, e.g. can:socketcan:can0")
        node_text = params.pop("node", str(DEFAULT_NODE))
        if not node_text.isdigit() or not 1 <= int(node_text) <= 15:
            raise DeviceUriError(f"device {text!r}: node must be 1..15, not {node_text!r}")
        log = _log_option(params, text)
        options = {k: _number(k, v, text) for k, v in params.items()}
        return DeviceUri(
            "can", text, interface=interface, channel=channel, node=int(node_text), options=options, log=log
        )
    from hal.servo.registry import backend_for, backend_kinds

    backend = backend_for(kind)
    if backend is not None:
        backend.parse_uri(text)  # DeviceUriError naming what is wrong, before anything opens
        return DeviceUri(kind, text, port=base)
    raise DeviceUriError(
        f"device {text!r}: unknown kind {kind!r}; expected sim, serial, can or {', '.join(backend_kinds())}"
    )
