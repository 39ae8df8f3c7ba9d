"""docs/cli.md, written from the parser itself (`crawler export cli`): every command, option, unit,
default and exit code, so the reference cannot drift from the tool (tests/test_cli_doc.py keeps
the file equal to this output)."""

from __future__ import annotations

import argparse
from typing import Any

__all__ = ["export_cli_doc"]

HEAD = """\
# The command line

Written by `crawler export cli -o docs/cli.md` from the parser itself; a test keeps this file equal
to it. `crawler COMMAND --help` says the same, with the servo families installed on your computer
in `--device`.

## Exit codes

| code | meaning |
|---|---|
| 0 | done |
| 1 | a trial failed (timeout) or faulted, or a device could not be reached (`find-phase`: below) |
| 2 | bad usage or bad input: refused before anything moves, one line on stderr saying what is wrong |
| 130 | interrupted (Ctrl-C, SIGTERM, SIGHUP): the robot stopped first, what finished kept |

`find-phase` exits 1 when no best phase could be fitted or a trial faulted; a trial that timed out
there is a phase slower than the timeout, and the search goes on without it (`search` and
`timed_out` in its JSON say what happened).

With `--json`, stdout holds exactly one JSON document on every path, its `status` agreeing with the
code (`ok`, `failed`, `error`, `interrupted`); `monitor --json` and `emulate --json` print JSON
lines instead (one reading, one event a line). The documents' shapes: `docs/schemas/`. With
`--json`, a command that fails also says why on stderr, in a line starting `crawler:`.

Units: mm, N/mm, degrees, Hz, seconds, amperes. Trial options default to the built-in sim's
operating point (docs/sim.md); a campaign file's or `--config`'s `[trial]` table changes the
default, and the option on the command line wins over both.
"""

# In the file: the families this project ships; `--help` lists what is installed (plugins too).
FAMILIES_IN_DOC = "dynamixel:… | odrive:… | a plugin family's KIND:…"


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|")


def _help(action: argparse.Action, prog: str) -> str:
    text = action.help or ""
    if text == argparse.SUPPRESS:
        return ""
    text = text.replace("{families}", FAMILIES_IN_DOC)
    params: dict[str, Any] = dict(vars(action), prog=prog)
    if params.get("choices") is not None:
        params["choices"] = ", ".join(str(c) for c in params["choices"])
    return text % params


def _name(action: argparse.Action) -> str:
    if not action.option_strings:
        return str(action.metavar or action.dest).upper() if action.metavar is None else str(action.metavar)
    flags = ", ".join(action.option_strings)
    if action.nargs == 0:
        return flags
    if action.metavar is not None:
        metavar = str(action.metavar)
    elif action.choices is not None:
        metavar = "{" + ",".join(str(c) for c in action.choices) + "}"
    else:
        metavar = action.dest.upper()
    return f"{flags} [{metavar}]" if action.nargs == "?" else f"{flags} {metavar}"


def _default(action: argparse.Action) -> str:
    d = action.default
    if action.nargs == 0 or d is None or d is argparse.SUPPRESS or d in ([], ""):
        return ""
    return f"`{d}`"


def _command(name: str, summary: str, parser: argparse.ArgumentParser) -> list[str]:
    wide = argparse.HelpFormatter(parser.prog, width=100_000)  # one line, whatever the terminal
    wide.add_usage(parser.usage, parser._actions, parser._mutually_exclusive_groups, prefix="")
    usage = " ".join(wide.format_help().split())
    out = [f"## crawler {name}", "", summary[:1].upper() + summary[1:] + ".", "", "```", usage, "```", ""]
    rows = []
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        required = "yes" if (action.required or not action.option_strings) else ""
        meaning = _cell(_help(action, parser.prog))
        rows.append(f"| `{_cell(_name(action))}` | {meaning} | {_default(action)} | {required} |")
    groups = [g for g in parser._mutually_exclusive_groups if g.required]
    if rows:
        out += ["| option | meaning | default | required |", "|---|---|---|---|", *rows, ""]
    for g in groups:
        names = ", ".join(f"`{a.option_strings[0]}`" for a in g._group_actions)
        out += [f"Exactly one of {names}.", ""]
    return out


def export_cli_doc() -> str:
    """The whole reference as Markdown."""
    from crawler.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    summaries = {a.dest: a.help or "" for a in sub._choices_actions}
    lines = [HEAD, "## Commands", ""]
    lines += [f"- [`{n}`](#crawler-{n}): {summaries.get(n, '')}" for n in sub.choices]
    lines.append("")
    for name, command in sub.choices.items():
        lines += _command(name, summaries.get(name, ""), command)
    return "\n".join(lines).rstrip() + "\n"
