"""The JSON Schemas of the `--json` documents (docs/schemas/), and the check the test suite turns
on: with CRAWLER_CHECK_SCHEMAS=FILE in the environment, every document a command prints is
validated (by the `jsonschema` library) against its command's schema, or the error schema, and the
outcome appended to FILE as one line ("ok NAME" or "BAD NAME: why"). tests/conftest.py sets it
for the whole suite and fails the run on any BAD line. Without it, nothing is imported or checked.
"""

from __future__ import annotations

import json
import os
from functools import cache
from pathlib import Path
from typing import Any

__all__ = ["ENV", "SCHEMA_DIR", "SCHEMA_OF", "check", "schema"]

ENV = "CRAWLER_CHECK_SCHEMAS"
SCHEMA_DIR = Path(__file__).resolve().parents[1] / "docs" / "schemas"
# command → its document's schema (commands not named here have none: emulate, view, conformance)
SCHEMA_OF = {
    "trial": "trial",
    "table3": "table3",
    "campaign": "table3",
    "sweep-phase": "sweep-phase",
    "find-phase": "find-phase",
    "seek-phase": "seek-phase",
    "report": "report",
    "compare": "compare",
    "drive": "drive",
    "info": "info",
    "monitor": "monitor",
    "export": "export",
    "decode": "decode",
}


@cache
def schema(name: str) -> dict[str, Any]:
    return dict(json.loads((SCHEMA_DIR / f"{name}.json").read_text(encoding="utf-8")))


def _problem(name: str, doc: Any) -> str | None:
    import jsonschema

    try:
        jsonschema.validate(doc, schema(name), cls=jsonschema.Draft202012Validator)
    except jsonschema.ValidationError as exc:
        where = "/".join(str(p) for p in exc.absolute_path) or "(the document)"
        return f"{where}: {exc.message}"
    return None


def check(command: str | None, doc: Any) -> None:
    """Validate `doc`, printed by `command`, when the environment asks for it (see the module)."""
    log = os.environ.get(ENV)
    if not log or command not in SCHEMA_OF or not SCHEMA_DIR.is_dir():
        return
    name = SCHEMA_OF[command]
    problem = _problem(name, doc)
    if problem is not None and _problem("error", doc) is None:
        name, problem = "error", None
    line = f"ok {name}\n" if problem is None else f"BAD {name}: {problem} in {json.dumps(doc)[:300]}\n"
    fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)  # one write: lines never interleave
    try:
        os.write(fd, line.encode())
    finally:
        os.close(fd)
