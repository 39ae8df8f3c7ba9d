"""docs/cli.md is the parser's own reference (`crawler export cli`), and `--help` carries units and
defaults for every trial option and every installed device kind."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from crawler.cli_doc import export_cli_doc
from crawler.experiments import TRIAL_FLAGS
from hal.servo.registry import backend_kinds

ROOT = Path(__file__).resolve().parents[1]


def test_docs_cli_md_is_what_the_parser_says() -> None:
    written = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    assert written == export_cli_doc(), "docs/cli.md is stale: run `crawler export cli -o docs/cli.md`"


def test_every_command_and_option_is_in_the_reference() -> None:
    from crawler.cli import build_parser

    doc = export_cli_doc()
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, command in sub.choices.items():
        assert f"## crawler {name}\n" in doc
        section = doc.split(f"## crawler {name}\n", 1)[1].split("\n## crawler ", 1)[0]
        for action in command._actions:
            for flag in action.option_strings:
                if flag not in ("-h", "--help"):
                    assert f"`{flag}" in section or f", {flag}" in section, (name, flag)


def _help(*argv: str) -> str:
    done = subprocess.run([sys.executable, "-m", "crawler", *argv, "--help"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return " ".join(done.stdout.split())


def test_trial_options_say_their_unit_range_and_default() -> None:
    text = _help("trial")
    for flag, _, metavar in (*TRIAL_FLAGS, ("--phase", "phase_deg", "DEG")):
        found = re.search(rf"{flag} {metavar} (.*?)(?= --|$)", text)
        assert found, flag
        assert re.search(r"\(\S+\.\.\S+; default \S+\)", found.group(1)), (flag, found.group(1))
    assert "drive frequency, Hz (0.05..20; default 2.18)" in text
    assert "course length, from where the trial starts, mm (1..1e+06; default 2300)" in text


def test_device_help_lists_every_installed_family() -> None:
    text = _help("info")
    for kind in backend_kinds():
        assert f"{kind}:…" in text, kind


def test_docs_campaigns_md_gives_every_trial_field_its_unit_range_and_default() -> None:
    import dataclasses

    from trials.spec import TrialSpec

    text = (ROOT / "docs" / "campaigns.md").read_text(encoding="utf-8")
    for f in dataclasses.fields(TrialSpec):
        if "range" not in f.metadata or f.name in ("repetition", "seed"):  # set by the campaign
            continue
        lo, hi = f.metadata["range"]
        row = f"| `{f.name}` | number | {f.metadata['unit'] or '–'} | {lo:g} to {hi:g} | {f.default:g} |"
        assert row in text, row
    for key in ("name", "kind", "description", "reps", "base_seed", "fit_order"):
        assert f"| `{key}` |" in text, key
