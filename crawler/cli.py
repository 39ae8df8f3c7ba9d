"""The `crawler` command line: parse, wire a device to the robot, call `trials` or `hal`, print.

Commands and JSON shapes are a contract (README's command table; extend, never change meanings).
Exit codes: 0 done, 1 a trial failed or faulted, 2 bad usage or bad input, 130 interrupted.
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from crawler.common import (
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    DeviceError,
    UsageError,
    check_schema,
    error_document,
)
from crawler.common import emit as _emit

__all__ = [
    "EXIT_BAD_INPUT",
    "EXIT_FAILED",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "UsageError",
    "build_parser",
    "main",
]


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
    "cli": "crawler.cli_doc:export_cli_doc",  # docs/cli.md
}


def _cmd_export(args: argparse.Namespace) -> int:
    import importlib

    from firmware_protocol import LocalProtocolError

    module, func = EXPORTERS[args.what].split(":")
    exporter: Callable[..., str] = getattr(importlib.import_module(module), func)
    try:
        text = exporter(node=args.node) if args.what == "dbc" else exporter()
    except LocalProtocolError as exc:  # e.g. a CAN node id out of range
        raise UsageError(f"--node {args.node}: {exc}") from exc
    if args.output:
        path = Path(args.output)
        try:
            path.write_text(text, encoding="utf-8")
        except OSError as exc:
            raise UsageError(f"-o {path}: cannot write it: {exc.strerror or exc}") from exc
        _emit(args, {"status": "ok", "what": args.what, "path": str(path)}, lambda d: f"wrote {d['path']}")
    elif args.json:
        _emit(args, {"status": "ok", "what": args.what, "text": text}, lambda d: d["text"])
    else:
        sys.stdout.write(text)
    return EXIT_OK


class _ArgError(Exception):
    """argparse's complaint about the command line, raised instead of exiting (so --json reports it)."""

    def __init__(self, parser: argparse.ArgumentParser, message: str) -> None:
        super().__init__(message)
        self.parser = parser


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Help as argparse writes it, and `--device` listing the servo families installed now
    (plugins included): looked up only when help is printed, not on every start."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help
        if text and "{families}" in text:
            from hal.servo.registry import backend_kinds

            text = text.replace("{families}", " | ".join(f"{k}:…" for k in backend_kinds()))
        return text


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        raise _ArgError(self, message)


DESCRIPTION = """\
Run crawl trials of the two-body wedge-slider crawler on the built-in sim or a real robot: the
paper's Table 3, campaigns of your own, phase sweeps and searches; talk to a device (info, drive,
monitor), emulate one, decode captures, export the protocol.

Exit codes: 0 done, 1 a trial failed or faulted, 2 bad usage or bad input, 130 interrupted (servos
stopped first). `crawler COMMAND --help` lists a command's options; README.md has the whole table,
docs/ the protocol, the hardware, the sim and the results folder."""


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="crawler", description=DESCRIPTION)
    from crawler import __version__

    parser.add_argument("--version", action="version", version=f"crawler {__version__}")
    sub: Any = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")  # of _Parser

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
        help="sim | serial:PORT[?baudrate=N] | can:INTERFACE:CHANNEL[?bitrate=N&node=N] | {families} "
        "(the servo families installed; docs/servos.md); default sim",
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
        "[?nodes=0,1&bitrate=250000&mm_per_rev=40&watchdog_s=0.5]; prints the URI first",
    )
    where.add_argument(
        "--kind",
        nargs="+",
        metavar=("KIND", "SPEC"),
        help="the emulator of any installed servo family, plugins included (`crawler emulate --kind "
        "dynamixel` is --dynamixel; SPEC as that family documents it); prints the URI first",
    )
    p.add_argument("--speed", default="1", help="device time per wall second (default 1; 'max' = flat out)")
    p.add_argument(
        "--faults",
        default="",
        metavar="SPEC",
        help="drop=P,corrupt=P,delay=S,latency=MS,stall=S@T,die=T,reset=T,overcurrent=T (T: s after "
        "Start),odometry_noise=MM (sd of each Odometry reading's error)",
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

    p = sub.add_parser(
        "export", help="write the protocol spec, DBC, C header, test vectors or the command-line reference"
    )
    p.add_argument("what", choices=sorted(EXPORTERS), help="what to write: %(choices)s")
    p.add_argument("-o", "--output", metavar="FILE", help="write to FILE instead of stdout")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout (the text, or the file)")
    p.add_argument("--node", type=int, default=1, help="CAN node id the DBC file is written for (default 1)")
    p.set_defaults(run=_cmd_export)
    from crawler import conformance_cmd

    conformance_cmd.add_parser(sub, common)
    return parser


def _one_line_warning(
    message: Warning | str, category: type[Warning], filename: str, lineno: int, line: str | None = None
) -> str:
    return f"crawler: warning: {message}\n"  # not the source line a warning points at: users see this


def _interrupted(exc: BaseException) -> bool:
    """An exception raised while handling a Ctrl-C (e.g. cleanup that failed half-way): an interrupt."""
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        if isinstance(cur, KeyboardInterrupt):
            return True
        seen.add(id(cur))
        cur = cur.__cause__ or cur.__context__
    return False


def _quiet_stdout() -> None:
    """stdout's reader went away (`| head`): point stdout at /dev/null so exiting does not complain."""
    import os

    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    finally:
        os.close(devnull)


STATUS_OF_EXIT = {
    EXIT_OK: "ok",
    EXIT_FAILED: "failed",
    EXIT_BAD_INPUT: "error",
    EXIT_INTERRUPTED: "interrupted",
}


def run() -> int:
    """The `crawler` command (and `python -m crawler`): `main()` on the process's arguments, for a
    process that ends next. Its objects are frozen out of the garbage collector first, so that the
    interpreter's teardown does not collect, one by one, everything the command made (about 0.1 s
    after a campaign, for memory the process is about to give back anyway)."""
    code = main()
    gc.freeze()
    return code


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; its exit code. With --json, exactly one JSON document reaches stdout on every
    exit path: the command's own, or {"status", "error": {"kind", "message"}, "out"} when it ended
    in an error before printing one. (A command that prints its own JSON calls `emit`, or sets
    `args.emitted`.) Ctrl-C, SIGTERM and SIGHUP are stop requests for the whole command
    (`hal.signals`): an interrupt, exit 130, whatever the command was doing when one came."""
    from hal.signals import stop_on_signals

    try:
        with stop_on_signals():
            return _main(argv)
    except KeyboardInterrupt:  # one that came after the command's last safe point: it is done
        print("crawler: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _main(argv: Sequence[str] | None) -> int:
    from hal.errors import HalError

    argv = list(sys.argv[1:] if argv is None else argv)
    warnings.formatwarning = _one_line_warning
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except _ArgError as exc:
        if "--json" in argv:
            doc = error_document("error", "UsageError", str(exc), None)
            check_schema(next((a for a in argv if not a.startswith("-")), None), doc)
            json.dump(doc, sys.stdout)
            sys.stdout.write("\n")
        exc.parser.print_usage(sys.stderr)
        print(f"{exc.parser.prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    wants_json = bool(getattr(args, "json", False))
    code: int
    failure: tuple[str, str, Path | None] | None = None  # (kind, message, results folder)
    try:
        code = args.run(args)
    except UsageError as exc:
        print(f"crawler: error: {exc}", file=sys.stderr)
        code, failure = EXIT_BAD_INPUT, ("UsageError", str(exc), exc.out)
    except DeviceError as exc:
        print(f"crawler: {exc}", file=sys.stderr)
        kind = type(exc.__cause__).__name__ if exc.__cause__ is not None else "DeviceError"
        code, failure = EXIT_FAILED, (kind, str(exc), exc.out)
    except HalError as exc:  # the robot was stopped on the way out; say why it had to be
        print(f"crawler: {type(exc).__name__}: {exc}", file=sys.stderr)
        code, failure = EXIT_FAILED, (type(exc).__name__, str(exc), None)
    except KeyboardInterrupt as exc:
        print("crawler: interrupted (servos stopped)", file=sys.stderr)
        reason = str(exc) or "Ctrl-C"
        code, failure = (
            EXIT_INTERRUPTED,
            ("KeyboardInterrupt", reason, getattr(args, "interrupted_out", None)),
        )
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_FAILED
    except Exception as exc:
        if not _interrupted(exc):
            raise
        print("crawler: interrupted (servos stopped)", file=sys.stderr)
        code, failure = (
            EXIT_INTERRUPTED,
            ("KeyboardInterrupt", "Ctrl-C", getattr(args, "interrupted_out", None)),
        )
    finally:
        from crawler.run import close_report_worker

        close_report_worker(args)  # one no report was asked of
    # A command that ended well printed its own output (its document, or emulate's URI line); one
    # that failed before printing its document gets this one.
    if wants_json and not getattr(args, "emitted", False) and (failure is not None or code != EXIT_OK):
        doc = (
            error_document(STATUS_OF_EXIT.get(code, "failed"), *failure)
            if failure is not None
            else {"status": STATUS_OF_EXIT.get(code, "failed"), "exit_code": code}
        )
        check_schema(getattr(args, "command", None), doc)
        try:
            json.dump(doc, sys.stdout, ensure_ascii=False)
            sys.stdout.write("\n")
            sys.stdout.flush()
        except BrokenPipeError:
            _quiet_stdout()
    return code
