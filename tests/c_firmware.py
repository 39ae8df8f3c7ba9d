"""Run the C reference firmware (`firmware/run posix|qemu …`) in its own process, as a user would."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from tests.emulator import device_process

FIRMWARE = Path(__file__).resolve().parent.parent / "firmware"
RUN = FIRMWARE / "run"


@contextmanager
def firmware(*args: str) -> Iterator[str]:
    """`firmware/run ARGS` in its own process; yields the URI from its first stdout line."""
    with device_process([str(RUN), *args]) as (uri, _):
        yield uri
