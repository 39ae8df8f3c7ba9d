"""Shared fixtures: an isolated HOME (no ~/.canrc or rerun config leaks in) and a leak check."""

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
