"""What every `crawler` command shares: exit codes, the two user-facing errors, `--set` and
`--config`, the one JSON document, and opening the robot a `--device` names.

Every other module of `crawler/` may import this one; it imports none of them but `crawler.wiring`
(lazily), so the package has no import circle (tests/test_layering.py checks it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = [
    "EXIT_BAD_INPUT",
    "EXIT_FAILED",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "SET_SECTIONS",
    "DeviceError",
    "UsageError",
    "config_trial",
    "emit",
    "error_document",
    "open_robot_for",
    "params",
    "set_overrides",
]

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


class UsageError(Exception):
    """Bad usage or bad input: reported on stderr, exit 2, before anything moves."""

    def __init__(self, message: str, *, out: Path | None = None) -> None:
        super().__init__(message)
        self.out = out  # a results folder that exists and holds what was done, if any


class DeviceError(Exception):
    """The device could not be reached, or a trial failed in a way that ends the command: exit 1."""

    def __init__(self, message: str, *, out: Path | None = None) -> None:
        super().__init__(message)
        self.out = out


# `--set SECTION.KEY=VALUE`: the sections and what each configures. A new table of settings (the
# device limits, say) is one more line here; its values reach the command as `set_overrides()[name]`.
SET_SECTIONS: dict[str, str] = {
    "sim": "a sim parameter, e.g. sim.mu_forward=0.06",
    "trial": "a trial field, e.g. trial.distance_mm=1000",
    "limits": "a servo limit asked of a device, e.g. limits.current_a=3",
}


def set_overrides(items: list[str]) -> dict[str, dict[str, str]]:
    """`--set SECTION.KEY=VALUE` items, grouped by section ({"sim": {KEY: VALUE}})."""
    out: dict[str, dict[str, str]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        section, dot, name = key.partition(".")
        if not sep or not dot or not name:
            raise UsageError(f"--set {item!r}: expected SECTION.KEY=VALUE, e.g. sim.mu_forward=0.06")
        if section not in SET_SECTIONS:
            raise UsageError(
                f"--set {item!r}: unknown section {section!r}; expected {' or '.join(SET_SECTIONS)}"
            )
        out.setdefault(section, {})[name] = value
    return out


def _config_doc(args: argparse.Namespace) -> dict[str, Any]:
    if not getattr(args, "config", None):
        return {}
    try:
        with open(args.config, "rb") as f:  # utf-8-sig: a byte-order mark is no TOML error
            doc = tomllib.loads(f.read().decode("utf-8-sig"))
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"--config {args.config}: {getattr(exc, 'strerror', None) or exc}") from exc
    unknown = sorted(set(doc) - set(SET_SECTIONS))
    if unknown:
        tables = " and ".join(f"[{s}]" for s in SET_SECTIONS)
        raise UsageError(f"--config {args.config}: unknown table(s) {unknown}; expected {tables}")
    return doc


def config_trial(args: argparse.Namespace) -> dict[str, Any]:
    """[trial] of --config, then --set trial.KEY=VALUE (values parsed as numbers where they are)."""
    values: dict[str, Any] = dict(_config_doc(args).get("trial", {}))
    for key, raw in set_overrides(args.set).get("trial", {}).items():
        try:
            values[key] = int(raw) if raw.lstrip("-").isdigit() else float(raw)
        except ValueError:
            values[key] = raw
    return values


def params(args: argparse.Namespace) -> Any:
    """The sim's parameters from --config [sim] and --set sim.KEY=VALUE (UsageError naming a bad one)."""
    from crawler.wiring import sim_params
    from sim import SimParamError

    config = Path(args.config) if getattr(args, "config", None) else None
    if config is not None:
        _config_doc(args)  # a clear error for an unreadable or non-UTF-8 file, before sim reads it
    try:
        return sim_params(config, set_overrides(args.set).get("sim"))
    except (SimParamError, OSError, UnicodeDecodeError) as exc:
        raise UsageError(str(exc)) from exc


def limit_overrides(args: argparse.Namespace) -> dict[str, str] | None:
    """The servo limits asked for: --config's [limits] table, then --set limits.KEY=VALUE over it."""
    table = _config_doc(args).get("limits", {})
    if not isinstance(table, dict):
        raise UsageError(
            f"--config {args.config}: [limits] must be a table of travel_mm, current_a, speed_mm_s"
        )
    asked = {str(k): str(v) for k, v in table.items()}
    asked.update(set_overrides(args.set).get("limits", {}))
    return asked or None


def open_robot_for(args: argparse.Namespace) -> Any:
    """The robot `--device` names, connected (UsageError for a bad URI, DeviceError if unreachable)."""
    from crawler.wiring import open_robot, servo_limits
    from hal.errors import DeviceUriError, HalError

    try:
        limits = servo_limits(limit_overrides(args))
        return open_robot(args.device, params=params(args), limits=limits, yes=getattr(args, "yes", False))
    except DeviceUriError as exc:
        raise UsageError(str(exc)) from exc
    except HalError as exc:
        raise DeviceError(str(exc)) from exc


def check_schema(command: str | None, doc: Any) -> None:
    """Validate a --json document against docs/schemas/ when the test suite asks (crawler.schemas)."""
    if os.environ.get("CRAWLER_CHECK_SCHEMAS"):
        from crawler.schemas import check

        check(command, doc)


def emit(args: argparse.Namespace, doc: dict[str, Any], as_text: Callable[[dict[str, Any]], str]) -> None:
    """Print `doc` as the one JSON document on stdout (--json) or as text. Marks `args` so that an
    error after this point does not print a second document. A stop signal that has come meanwhile
    is raised first: the command reports an interrupt, not a result it did not finish standing by."""
    from hal.signals import check_stop

    check_stop()
    if getattr(args, "json", False):
        if getattr(args, "emitted", False):
            return
        check_schema(getattr(args, "command", None), doc)
        json.dump(doc, sys.stdout, ensure_ascii=False)
        sys.stdout.write("\n")
        sys.stdout.flush()
    else:
        print(as_text(doc), flush=True)
    args.emitted = True


def error_document(status: str, kind: str, message: str, out: Path | None) -> dict[str, Any]:
    """The JSON document of a command that ended in an error (DESIGN.md's shapes, plus these keys)."""
    doc: dict[str, Any] = {"status": status, "error": {"kind": kind, "message": message}}
    if out is not None:
        doc["out"] = str(out)
    return doc
