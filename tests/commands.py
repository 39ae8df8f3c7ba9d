"""Running the real command line from the tests: `crawler(...)` and `run_json(...)` start
`python -m crawler`; `in_process(...)` calls the command line's own `main` with the same argv."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
import threading
import traceback
import warnings
from pathlib import Path
from typing import Any


def crawler(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "crawler", *args], capture_output=True, text=True, timeout=timeout
    )


def run_json(*args: str, ok: tuple[int, ...] = (0,)) -> dict[str, Any]:
    result = crawler(*args, "--json")
    assert result.returncode in ok, result.stderr
    return json.loads(result.stdout)  # --json: one document on stdout, nothing else


def in_process(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """`python -m crawler ARGS` without a Python start-up (about 0.5 s of CPU each): the command
    line's `main(ARGS)` in this process, in its main thread (so its signal handling is installed as
    in a process of its own), from `cwd`; its exit code, stdout and stderr as `crawler` returns them.
    An exception out of `main` is what the interpreter makes of it: a traceback and exit 1.

    Only for commands whose outcome does not hang on being a process: none that a test signals or
    kills, none that holds a lock against a second process, none whose stderr warnings are asserted
    (a warning already shown in this process is not shown again)."""
    from tqdm import tqdm

    from crawler.cli import main

    assert threading.current_thread() is threading.main_thread(), "main() installs signal handlers"
    out, err = io.StringIO(), io.StringIO()
    here = os.getcwd()
    interval = tqdm.monitor_interval
    tqdm.monitor_interval = 0  # no tqdm monitor thread outliving the command, as a process's would not
    formatwarning = warnings.formatwarning  # main() sets its own
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(list(args))
            except SystemExit as exc:  # argparse's --help and --version
                code = exc.code if isinstance(exc.code, int) else 0 if exc.code is None else 1
            except Exception:  # what the interpreter prints for an uncaught exception, and its exit
                traceback.print_exc()
                code = 1
    finally:
        os.chdir(here)
        tqdm.monitor_interval = interval
        warnings.formatwarning = formatwarning
    return subprocess.CompletedProcess(["crawler", *args], code, out.getvalue(), err.getvalue())
