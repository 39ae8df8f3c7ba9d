"""docs/schemas/: one JSON Schema per --json document, each a valid 2020-12 schema that accepts
what the commands print (every document the suite's commands print is checked against it:
tests/conftest.py, crawler/schemas.py) and refuses what breaks the contract."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest

from crawler.schemas import ENV, SCHEMA_DIR, SCHEMA_OF, schema


@pytest.mark.parametrize("name", sorted(p.stem for p in SCHEMA_DIR.glob("*.json")))
def test_each_schema_is_valid_json_schema(name: str) -> None:
    jsonschema.Draft202012Validator.check_schema(schema(name))


def test_every_command_named_has_its_schema() -> None:
    assert {*SCHEMA_OF.values(), "error"} == {p.stem for p in SCHEMA_DIR.glob("*.json")}


def _valid(name: str, doc: object) -> bool:
    return jsonschema.Draft202012Validator(schema(name)).is_valid(doc)


def test_a_trial_document_that_breaks_the_contract_is_refused(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "crawler", "trial", "--spine", "rigid", "--distance", "20", "--rerun", "off",
         "--out", str(tmp_path / "t"), "--json"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    assert _valid("trial", doc)
    for broken in (
        {k: v for k, v in doc.items() if k != "status"},  # a required key gone
        {**doc, "status": "done"},  # a status the contract does not have
        {**doc, "time_s": "fast"},  # a number that is not one
        {**doc, "spec": {**doc["spec"], "spine": "flexible"}},
    ):
        assert not _valid("trial", broken), broken
    assert _valid("error", {"status": "error", "error": {"kind": "UsageError", "message": "x"}})
    assert not _valid("error", {"status": "ok", "error": {"kind": "UsageError", "message": "x"}})


def test_the_check_logs_a_bad_document(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from crawler.schemas import check

    log = tmp_path / "checks.log"
    monkeypatch.setenv(ENV, str(log))
    check("drive", {"device": "sim"})  # no duration, samples, stroke or current
    check("drive", {"device": "sim", "duration_s": 1.0, "samples": 3, "stroke_mm": [1.0, 1.0],
                    "mean_abs_current_a": [0.1, 0.1]})  # fmt: skip
    lines = log.read_text().splitlines()
    assert lines[0].startswith("BAD drive: (the document): 'duration_s' is a required property")
    assert lines[1] == "ok drive"
    assert os.environ[ENV] == str(log)
