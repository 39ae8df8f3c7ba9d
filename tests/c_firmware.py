"""Run the C reference firmware (`firmware/run posix|qemu …`) in its own process, as a user would."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from tests.emulator import device_process

FIRMWARE = Path(__file__).resolve().parent.parent / "firmware"
RUN = FIRMWARE / "run"


@contextmanager
def firmware(*args: str) -> Iterator[str]:
    """`firmware/run ARGS` in its own process; yields the URI from its first stdout line."""
    with firmware_process(*args) as (uri, _):
        yield uri


@contextmanager
def firmware_process(*args: str) -> Iterator[tuple[str, subprocess.Popen[str]]]:
    """`firmware/run ARGS` in its own process (the firmware itself: the script execs it); yields
    the URI and the process."""
    with device_process([str(RUN), *args]) as (uri, proc):
        yield uri, proc
