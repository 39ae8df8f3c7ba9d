"""The `crawler` command line (its commands and JSON shapes are in DESIGN.md: a contract)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["EXIT_BAD_INPUT", "EXIT_FAILED", "EXIT_INTERRUPTED", "EXIT_OK", "UsageError", "main"]

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


class UsageError(Exception):
    """Bad usage or bad input: reported on stderr, exit 2, before anything moves."""


def _cmd_decode(args: argparse.Namespace) -> int:
    from crawler.decode import decode_can_log, decode_serial_capture, format_report

    path = Path(args.file)
    if not path.is_file():
        raise UsageError(f"{path}: no such file")
    try:
        report = decode_serial_capture(path) if args.kind == "serial" else decode_can_log(path)
    except (OSError, ValueError) as exc:  # python-can raises ValueError for a format it cannot read
        raise UsageError(f"{path}: cannot read as a {args.kind} capture: {exc}") from exc
    _emit(args, report, format_report)
    return EXIT_OK


EXPORTERS: dict[str, str] = {
    "dbc": "firmware_protocol.export.dbc:export_dbc",
    "c-header": "firmware_protocol.export.c_header:export_c_header",
    "vectors": "firmware_protocol.export.vectors:export_vectors",
    "spec": "firmware_protocol.export.spec:export_spec",
}


def _cmd_export(args: argparse.Namespace) -> int:
    import importlib

    module, func = EXPORTERS[args.what].split(":")
    exporter: Callable[..., str] = getattr(importlib.import_module(module), func)
    text = exporter(node=args.node) if args.what == "dbc" else exporter()
    if args.output:
        Path(args.output).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return EXIT_OK


def _set_overrides(items: list[str]) -> dict[str, dict[str, str]]:
    """`--set sim.KEY=VALUE` items, grouped by section ({"sim": {KEY: VALUE}})."""
    out: dict[str, dict[str, str]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        section, dot, name = key.partition(".")
        if not sep or not dot or not name:
            raise UsageError(f"--set {item!r}: expected SECTION.KEY=VALUE, e.g. sim.mu_forward=0.06")
        if section not in ("sim", "trial", "limits"):
            raise UsageError(f"--set {item!r}: unknown section {section!r}; expected sim, trial or limits")
        out.setdefault(section, {})[name] = value
    return out


def _params(args: argparse.Namespace) -> Any:
    from crawler.wiring import sim_params
    from sim import SimParamError

    try:
        return sim_params(Path(args.config) if args.config else None, _set_overrides(args.set).get("sim"))
    except (SimParamError, OSError) as exc:
        raise UsageError(str(exc)) from exc


def _open(args: argparse.Namespace) -> Any:
    from crawler.wiring import open_robot, servo_limits
    from hal.errors import DeviceUriError, HalError

    try:
        limits = servo_limits(_set_overrides(args.set).get("limits"))
        return open_robot(args.device, params=_params(args), limits=limits, yes=getattr(args, "yes", False))
    except DeviceUriError as exc:
        raise UsageError(str(exc)) from exc
    except HalError as exc:
        raise DeviceError(str(exc)) from exc


class DeviceError(Exception):
    """The device could not be reached or failed: exit 1."""


def _emit(args: argparse.Namespace, doc: dict[str, Any], as_text: Callable[[dict[str, Any]], str]) -> None:
    """Print `doc` as the one JSON document on stdout (--json) or as text."""
    if args.json:
        json.dump(doc, sys.stdout, ensure_ascii=False)
        sys.stdout.write("\n")
    else:
        print(as_text(doc))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="crawler", description=__doc__)
    from crawler import __version__

    parser.add_argument("--version", action="version", version=f"crawler {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--config", metavar="FILE", help="TOML configuration ([sim] and [trial] tables)")
    common.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one parameter, e.g. sim.mu_forward=0.06 (repeatable)",
    )
    common.add_argument("--json", action="store_true", help="one JSON document on stdout, nothing else")
    common.add_argument("--seed", type=int, default=None, help="seed of the repetition scatter")
    device = argparse.ArgumentParser(add_help=False, parents=[common])
    device.add_argument(
        "--device",
        default="sim",
        metavar="URI",
        help="sim | serial:PORT[?baudrate=N] | can:INTERFACE:CHANNEL[?bitrate=N&node=N]",
    )
    device.add_argument("--yes", action="store_true", help="skip operator prompts (scripted bench runs)")

    from crawler import devices
    from crawler.experiments import add_parsers

    add_parsers(sub, device)

    p = sub.add_parser(
        "emulate", parents=[common], help="run the virtual firmware on a pty, TCP port or CAN bus"
    )
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument(
        "--serial",
        nargs="?",
        const="",
        metavar="LINK",
        help="a pseudo-terminal (LINK: also a symlink to it); prints the URI first",
    )
    where.add_argument("--tcp", metavar="HOST:PORT", help="serial framing on a TCP port (use 127.0.0.1)")
    where.add_argument(
        "--can",
        metavar="SPEC",
        help="INTERFACE:CHANNEL[?opts] to join a python-can bus, or serve:HOST:PORT for a "
        "socketcand rawmode server other processes reach",
    )
    where.add_argument(
        "--dynamixel",
        nargs="?",
        const="",
        metavar="LINK[?opts]",
        help="two DYNAMIXEL X-series servos on a pty (LINK: also a symlink to it; opts: ids=1,2, "
        "baudrate=57600, model=XM430-W350|XL430-W250, mm_per_rev, dir, zero); prints the URI first",
    )
    where.add_argument(
        "--odrive",
        metavar="SPEC",
        help="two ODrive axes (CANSimple): serve:127.0.0.1:PORT (0: a free one) or INTERFACE:CHANNEL, "
        "[?nodes=0,1&bitrate=250000&mm_per_rev=40&watchdog_s=0.1]; prints the URI first",
    )
    p.add_argument("--speed", default="1", help="device time per wall second (default 1; 'max' = flat out)")
    p.add_argument(
        "--faults",
        default="",
        metavar="SPEC",
        help="drop=P,corrupt=P,delay=S,stall=S@T,die=T,reset=T,overcurrent=T (T: s after Start)",
    )
    p.add_argument("--events", metavar="FILE", help="append the firmware's events as JSON lines")
    p.add_argument("--no-odometry", action="store_true", help="a robot that does not measure its distance")
    p.add_argument(
        "--maxima",
        metavar="MM,A,MM_S",
        help="the firmware's own limits per servo: travel, current, speed (default 15,10,1000)",
    )
    p.add_argument(
        "--finish-line",
        type=float,
        metavar="MM",
        help="a finish-line sensor this far from where each run starts",
    )
    p.set_defaults(run=devices.cmd_emulate)

    p = sub.add_parser("info", parents=[device], help="who is on the other end, its state and link health")
    p.set_defaults(run=devices.cmd_info)

    p = sub.add_parser("drive", parents=[device], help="run both sliders in place for a while, then stop")
    p.add_argument("--phase", type=float, default=180.0, help="front minus rear phase, degrees")
    p.add_argument("--frequency", type=float, default=2.18, help="Hz")
    p.add_argument("--amplitude", type=float, default=11.0, help="mm")
    p.add_argument("--duty", type=float, default=0.5, help="duty factor D")
    p.add_argument("--duration", type=float, default=3.0, help="seconds of robot time")
    p.set_defaults(run=devices.cmd_drive)

    p = sub.add_parser("monitor", parents=[device], help="print state and telemetry without moving")
    p.add_argument("--duration", type=float, default=10.0, help="seconds (wall)")
    p.set_defaults(run=devices.cmd_monitor)

    p = sub.add_parser("decode", help="decode a captured serial byte stream or a CAN log")
    p.add_argument("kind", choices=["serial", "can"], help="serial: raw bytes; can: candump .log, .asc, .blf")
    p.add_argument("file")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    p.set_defaults(run=_cmd_decode)

    p = sub.add_parser("export", help="write the protocol spec, DBC, C header or test vectors")
    p.add_argument("what", choices=sorted(EXPORTERS))
    p.add_argument("-o", "--output", metavar="FILE", help="write to FILE instead of stdout")
    p.add_argument("--node", type=int, default=1, help="CAN node id the DBC file is written for (default 1)")
    p.set_defaults(run=_cmd_export)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from hal.errors import HalError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.run(args)
    except UsageError as exc:
        print(f"crawler: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except DeviceError as exc:
        print(f"crawler: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except HalError as exc:  # the robot was stopped on the way out; say why it had to be
        print(f"crawler: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("crawler: interrupted (servos stopped)", file=sys.stderr)
        return EXIT_INTERRUPTED
    return code
