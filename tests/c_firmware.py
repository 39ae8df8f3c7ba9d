"""Run the C reference firmware (`firmware/run posix|qemu …`) in its own process, as a user would."""

from __future__ import annotations

import signal
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

FIRMWARE = Path(__file__).resolve().parent.parent / "firmware"
RUN = FIRMWARE / "run"


@contextmanager
def firmware(*args: str) -> Iterator[str]:
    """`firmware/run ARGS` in its own process; yields the URI from its first stdout line."""
    proc = subprocess.Popen([str(RUN), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        uri = proc.stdout.readline().strip()
        if not uri:
            raise AssertionError(f"firmware/run printed no URI: {proc.stderr.read() if proc.stderr else ''}")
        yield uri
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()
