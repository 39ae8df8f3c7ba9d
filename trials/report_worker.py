"""A results folder's report (`trials.report.write_report`), drawn by a helper process that loads
its libraries while the campaign runs.

matplotlib and scipy take about a second to import: a tenth of a 60-trial sim campaign, paid after
the last trial. A campaign on the sim starts a `ReportWorker` before its first trial: a child process
of the same Python that imports them on another core and says so (a line "ready" on its stdout,
which `ready()` looks for without waiting), then waits for one line on its stdin (the folder, as
JSON), writes that folder's report, answers with one line on its stdout (the files written) and
exits. `ReportWorker.write(folder)` returns what `write_report(folder)` would; where the worker
cannot do it (it did not start, died, timed out or failed), the report is written in this process
instead, so that an error is raised here as `write_report` raises it. Ctrl-C is left to the parent
(the child ignores SIGINT); a child whose parent is gone sees its stdin close and exits.

    python -m trials.report_worker     the child's side (started by ReportWorker, not by hand)
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

from trials.report import write_report

__all__ = ["ReportWorker"]

WRITE_TIMEOUT_S = 120.0  # far beyond any report's drawing time: a hung child, not a slow one
READY = "ready"  # the child's first line: its libraries are loaded


def _warm() -> None:
    """Import what drawing a report needs (the plots' Agg canvas, scipy's t quantile), and draw a
    small figure once: a process's first drawing also loads the fonts and fills the text caches."""
    import io

    import scipy.special  # noqa: F401
    from matplotlib.figure import Figure

    fig = Figure(figsize=(2, 1.5), layout="constrained")
    ax = fig.subplots()
    ax.plot([0, 1], [0, 1], label="warm")
    ax.fill_between([0, 1], [0, 0], [1, 1], alpha=0.2)
    ax.scatter([0.5], [0.5])
    ax.set_xlabel("phase difference (°)")
    ax.set_title("warm")
    ax.legend()
    fig.savefig(io.BytesIO(), format="png")


class ReportWorker:
    """The helper process, started now; `write(folder)` once, then it is gone. A context manager."""

    def __init__(self) -> None:
        root = str(Path(__file__).resolve().parents[1])  # where this `trials` package is found
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
        try:
            self._proc: subprocess.Popen[str] | None = subprocess.Popen(
                [sys.executable, "-m", "trials.report_worker"],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
                env=env,
            )
        except OSError:  # no process to be had: the report is drawn here
            self._proc = None
        self._ready = False

    def ready(self) -> bool:
        """Whether the helper has loaded its libraries (it can draw a report in a fraction of a
        second); never waits."""
        if self._ready:
            return True
        proc = self._proc
        if proc is None or proc.stdout is None or proc.poll() is not None:
            return False
        fd = proc.stdout.fileno()
        if select.select([fd], [], [], 0)[0]:
            self._ready = os.read(fd, len(READY) + 1).decode(errors="replace").strip() == READY
        return self._ready

    def write(self, folder: Path | str) -> list[Path]:
        """The report of `folder`, as `write_report(folder)` writes it; the files written."""
        proc, self._proc = self._proc, None
        if proc is not None:
            try:
                out, _ = proc.communicate(json.dumps(str(folder)) + "\n", timeout=WRITE_TIMEOUT_S)
                reply = json.loads(out.splitlines()[-1]) if out.strip() else {}
                if proc.returncode == 0 and isinstance(reply.get("files"), list):
                    return [Path(f) for f in reply["files"]]
            except (OSError, ValueError, subprocess.SubprocessError):
                pass
            finally:
                _end(proc)
        return write_report(Path(folder))

    def close(self) -> None:
        """Stop the helper without a report (a campaign that failed or was interrupted)."""
        proc, self._proc = self._proc, None
        if proc is not None:
            _end(proc)

    def __enter__(self) -> ReportWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _end(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait()
    for stream in (proc.stdin, proc.stdout):
        if stream is not None:
            try:
                stream.close()
            except OSError:
                pass


def _one_line_warning(message: Warning | str, *_: Any, **__: Any) -> str:
    return f"crawler: warning: {message}\n"  # as the command line prints its own


def main() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides what an interrupt means
    warnings.formatwarning = _one_line_warning
    _warm()
    print(READY, flush=True)
    line = sys.stdin.readline()
    if not line.strip():
        return 0  # the parent went without a report
    try:
        files = write_report(Path(json.loads(line)))
    except Exception as exc:  # the parent writes it again itself, and raises what it raises
        print(json.dumps({"error": f"{type(exc).__name__}: {exc}"}), flush=True)
        return 1
    print(json.dumps({"files": [str(f) for f in files]}), flush=True)
    return 0


def _exit(code: int) -> None:
    """Exit at once: the files are written and closed, and the parent waits on this process;
    tearing down an interpreter that holds matplotlib costs it a tenth of a second for nothing."""
    sys.stderr.flush()
    sys.stdout.flush()
    os._exit(code)


if __name__ == "__main__":
    _exit(main())
