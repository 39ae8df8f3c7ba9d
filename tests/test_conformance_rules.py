"""`crawler conformance --list`: every rule of the spec with the checks that judge it or why none
does, the same table in docs/conformance.md, every check of the suite behind some rule."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

from hal.conformance import check_names
from hal.conformance.rules import NO_CHECK_YET, RULES, UNTESTABLE, table_markdown

ROOT = Path(__file__).resolve().parents[1]


def test_each_rule_names_its_checks_or_why_there_is_none() -> None:
    names = [r.name for r in RULES]
    assert len(names) == len(set(names))
    checks = set(check_names())
    for r in RULES:
        assert bool(r.checks) != bool(r.why_not), r  # one or the other
        assert set(r.checks) <= checks, r
        assert not r.why_not or r.why_not.startswith((f"{NO_CHECK_YET}: ", f"{UNTESTABLE}: ")), r
    # and no check of the suite judges nothing the table names
    assert checks == {c for r in RULES for c in r.checks}, checks - {c for r in RULES for c in r.checks}


def test_the_docs_show_the_table_and_its_counts() -> None:
    doc = (ROOT / "docs" / "conformance.md").read_text(encoding="utf-8")
    shown = doc.split("<!-- rules -->\n", 1)[1].split("<!-- /rules -->", 1)[0]
    assert shown == table_markdown()
    counts = r"Of (\d+) rules, (\d+) are\s+judged by a check; (\d+) are not testable.*?\*\*(\d+) have no"
    m = re.search(counts, doc, re.S)
    assert m, "the counts' sentence"
    gaps = sum(1 for r in RULES if r.why_not.startswith(NO_CHECK_YET))
    untestable = sum(1 for r in RULES if r.why_not.startswith(UNTESTABLE))
    assert [int(x) for x in m.groups()] == [len(RULES), len(RULES) - gaps - untestable, untestable, gaps]


def test_the_command_lists_them_without_a_device() -> None:
    run = [sys.executable, "-m", "crawler", "conformance", "--list"]
    as_json = subprocess.run([*run, "--json"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert as_json.returncode == 0, as_json.stderr
    doc = json.loads(as_json.stdout)
    assert doc["status"] == "ok" and [r["name"] for r in doc["rules"]] == [r.name for r in RULES]
    assert doc["no_check_yet"] == sum(1 for r in RULES if r.why_not.startswith(NO_CHECK_YET))
    text = subprocess.run(run, capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert text.returncode == 0 and text.stdout.strip().splitlines()[-1].startswith(f"{len(RULES)} rules: ")
    assert "finish_line                    — not testable through the protocol: " in text.stdout
    bare = subprocess.run(run[:-1], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert bare.returncode == 2 and "--device URI is required (or --list" in bare.stderr
