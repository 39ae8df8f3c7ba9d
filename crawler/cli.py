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
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.run(args)
    except UsageError as exc:
        print(f"crawler: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("crawler: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    return code
