"""`crawler conformance` against the C reference firmware's POSIX build (a firmware we did not write in
Python): it conforms, and builds broken on purpose (`--fault`) fail the check that covers them."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

RUN = Path(__file__).resolve().parents[1] / "firmware" / "run"

pytestmark = pytest.mark.skipif(
    shutil.which("make") is None or shutil.which("cc") is None,
    reason="needs make and a C compiler (Debian: build-essential)",
)


@contextmanager
def c_firmware(*options: str) -> Iterator[str]:
    proc = subprocess.Popen(
        [str(RUN), "posix", *options], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        uri = proc.stdout.readline().strip()
        assert uri.startswith("serial:"), proc.stderr.read() if proc.stderr else ""
        yield uri
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


def conformance(uri: str, *args: str) -> tuple[int, dict[str, Any]]:
    proc = subprocess.run(
        [sys.executable, "-m", "crawler", "conformance", "--device", uri, "--json", *args],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.stdout.strip(), proc.stderr
    return proc.returncode, json.loads(proc.stdout)


def test_the_c_firmware_conforms() -> None:
    with c_firmware() as uri:
        code, doc = conformance(uri, "--soak", "1", "--host-allowance", "40")
    failed = [c for c in doc["checks"] if not c["passed"]]
    assert code == 0 and doc["passed"], failed
    assert {c["name"] for c in doc["checks"] if c.get("skipped")} == {"reset_plant"}  # no PLANT_RESET


@pytest.mark.parametrize(
    ("fault", "check"),
    [
        ("retry-twice", "retry_answered_once"),
        ("phase-error=2", "phase_first_cycle"),
        ("ignore-limits", "limits_refused"),
        ("silent-unknown", "garbage_and_unknown_ids"),
    ],
)
def test_a_broken_c_firmware_fails_the_check_that_covers_it(fault: str, check: str) -> None:
    with c_firmware("--fault", fault) as uri:
        code, doc = conformance(uri, "--only", check, "--soak", "1", "--host-allowance", "40")
    assert code == 1
    assert [c["name"] for c in doc["checks"] if not c["passed"]] == [check]
