"""Run `crawler emulate` in another process, as a user would, and read its device-side event log."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass
class Emulator:
    uri: str
    proc: subprocess.Popen[str]
    events_path: Path

    def events(self) -> list[dict[str, Any]]:
        if not self.events_path.exists():
            return []
        return [json.loads(line) for line in self.events_path.read_text().splitlines() if line.strip()]

    def first(self, kind: str) -> dict[str, Any] | None:
        return next((e for e in self.events() if e["event"] == kind), None)

    def wait_for(self, kind: str, timeout_s: float = 30.0, *, nth: int = 1) -> dict[str, Any]:
        """The `nth` event of `kind` (the first by default), once the device has logged it."""
        deadline = time.monotonic() + timeout_s
        while len(seen := [e for e in self.events() if e["event"] == kind]) < nth:
            if time.monotonic() > deadline:
                raise AssertionError(f"the virtual firmware logged no {kind!r} #{nth} within {timeout_s:g} s")
            time.sleep(0.05)
        return seen[nth - 1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def device_process(
    argv: list[str], *, cwd: Path | None = None, env: dict[str, str] | None = None
) -> Iterator[tuple[str, subprocess.Popen[str]]]:
    """A device in a process of its own (an emulator, a firmware build): yields the URI it prints on
    its first stdout line and the process; SIGTERM (then SIGKILL) and its pipes closed on the way out."""
    proc = subprocess.Popen(
        argv,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=cwd,
        env={**(env or os.environ), "PYTHONUNBUFFERED": "1"},
    )
    try:
        assert proc.stdout is not None
        uri = proc.stdout.readline().strip()
        if not uri:
            raise AssertionError(f"{argv[0]} printed no URI: {proc.stderr.read() if proc.stderr else ''}")
        yield uri, proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


@contextmanager
def emulator(tmp_path: Path, *args: str) -> Iterator[Emulator]:
    """`crawler emulate ARGS --events FILE` in a subprocess; yields once it printed its device URI."""
    events = tmp_path / f"events-{len(list(tmp_path.glob('events-*')))}.jsonl"
    argv = [sys.executable, "-m", "crawler", "emulate", *args, "--events", str(events)]
    with device_process(argv) as (uri, proc):
        yield Emulator(uri, proc, events)
