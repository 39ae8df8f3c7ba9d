"""Shared fixtures: an isolated HOME (no ~/.canrc or rerun config leaks in), a leak check, and the
xdist groups that keep the real-time test files from running at once."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
import threading
from collections.abc import Iterator

import pytest

# Before anything imports python-can or rerun: their config files live under HOME.
_HOME = tempfile.mkdtemp(prefix="crawler-test-home-")
os.environ["HOME"] = _HOME
atexit.register(shutil.rmtree, _HOME, ignore_errors=True)  # leave no test home behind
os.environ.pop("CAN_INTERFACE", None)
os.environ.pop("CAN_CHANNEL", None)
os.environ.pop("CAN_CONFIG", None)
# Every --json document a command prints in this run, in this process or any it starts, is checked
# against docs/schemas/ (crawler/schemas.py) into one log; the run fails on a bad one. The first
# process to load this file (the xdist controller) names the log; its workers inherit it.
os.environ.setdefault("CRAWLER_CHECK_SCHEMAS", os.path.join(_HOME, "schema-checks.log"))
SCHEMA_LOG = os.environ["CRAWLER_CHECK_SCHEMAS"]
# The suite starts `python -m crawler` a few hundred times. Where the environment forbids bytecode
# caches (PYTHONDONTWRITEBYTECODE), each start compiles the project and its libraries again: 0.58 s
# a start against 0.41 s with caches, measured here. The suite's processes keep theirs in a folder
# of their own, outside the source tree (PYTHONPYCACHEPREFIX), which a later run reuses.
if os.environ.pop("PYTHONDONTWRITEBYTECODE", None):
    os.environ.setdefault(
        "PYTHONPYCACHEPREFIX", os.path.join(tempfile.gettempdir(), f"crawler-tests-pycache-{os.getuid()}")
    )


# Process-wide pools that libraries keep for the life of the process, by design (not ours to close).
LIBRARY_POOLS = ("Dask-Offload", "Dask-Callback", "TCP-Executor", "IO loop")


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    """Every thread a test starts must be gone when it ends."""
    before = set(threading.enumerate())
    yield
    deadline = 2.0
    leaked = [
        t
        for t in threading.enumerate()
        if t not in before and t.is_alive() and not t.name.startswith(LIBRARY_POOLS)
    ]
    for t in leaked:
        t.join(deadline)
    still = [t.name for t in leaked if t.is_alive()]
    assert not still, f"threads left running: {still}"


# The test files whose devices are paced in real time and judged on their timing (servo emulators,
# the worked example's among them, streaming goals; conformance deadlines; campaigns at 10–20× device
# speed; the C firmware in real time). Under pytest-xdist (addopts) they share one group: they run
# one after another on one worker, never two at once, as on a one-process run; a test of theirs
# marked `anywhere` (its verdict does not hang on timing) runs beside them instead. Every other file
# is a group of its own (whole files to one worker, so a module's shared fixtures are made once).
REALTIME = {
    "test_compare.py",
    "test_conformance.py",
    "test_conformance_c_firmware.py",
    "test_dynamixel.py",
    "test_example_family.py",
    "test_feetech_device.py",
    "test_firmware.py",
    "test_firmware_wire.py",
    "test_hal_faults.py",
    "test_hal_session.py",
    "test_known_limits.py",
    "test_known_session.py",
    "test_odrive.py",
    "test_protocol_v2.py",
    "test_protocol_v2_c_device.py",
    "test_seek_device.py",
    "test_trials_cli_device.py",
}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        name = item.path.name
        if name in REALTIME and item.get_closest_marker("anywhere") is None:
            item.add_marker(pytest.mark.xdist_group("realtime"))
        else:  # (a real-time file's `anywhere` tests: a group of their own, beside the rest)
            item.add_marker(pytest.mark.xdist_group(name))


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """On the controller (or a run without xdist): fail the run if any --json document broke its
    schema, and say how many were checked."""
    if hasattr(session.config, "workerinput"):  # an xdist worker: the controller reports
        return
    try:
        with open(SCHEMA_LOG, encoding="utf-8") as f:
            lines = f.read().splitlines()
    except FileNotFoundError:
        return
    bad = [line for line in lines if line.startswith("BAD ")]
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None:
        reporter.write_line(f"JSON documents checked against docs/schemas/: {len(lines)}, {len(bad)} bad")
        for line in bad[:20]:
            reporter.write_line(line, red=True)
    if bad:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
