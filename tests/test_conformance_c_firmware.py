"""`crawler conformance` against the C reference firmware's POSIX build (a firmware we did not write in
Python): it conforms, and builds broken on purpose (`--fault`) fail the check that covers them."""

from __future__ import annotations

import shutil

import pytest

from tests.c_firmware import firmware
from tests.test_conformance import conformance

pytestmark = pytest.mark.skipif(
    shutil.which("make") is None or shutil.which("cc") is None,
    reason="needs make and a C compiler (Debian: build-essential)",
)


def test_the_c_firmware_conforms() -> None:
    with firmware("posix") as uri:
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
    with firmware("posix", "--fault", fault) as uri:
        code, doc = conformance(uri, "--only", check, "--soak", "1", "--host-allowance", "40")
    assert code == 1
    assert [c["name"] for c in doc["checks"] if not c["passed"]] == [check]
