"""Running the real command line from the tests: `crawler(...)` and `run_json(...)`."""

from __future__ import annotations

import json
import subprocess
import sys
from typing import Any


def crawler(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "crawler", *args], capture_output=True, text=True, timeout=timeout
    )


def run_json(*args: str, ok: tuple[int, ...] = (0,)) -> dict[str, Any]:
    result = crawler(*args, "--json")
    assert result.returncode in ok, result.stderr
    return json.loads(result.stdout)  # --json: one document on stdout, nothing else
