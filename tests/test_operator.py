"""`hal.operator.stdin_at_end`, on a child process's real stdin of each kind: it tells the ends
of input (nothing, /dev/null, a file read out, a pipe whose writer left) from an operator who may
still answer (input waiting, a pipe still open), and takes nothing from stdin that a prompt reads."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

PROBE = "from hal.operator import stdin_at_end; e = stdin_at_end(); print(e, repr(sys.stdin.read()))"
ROOT = Path(__file__).resolve().parents[1]


def probe(stdin: object) -> str:
    proc = subprocess.run(
        [sys.executable, "-c", "import sys; " + PROBE], stdin=stdin, capture_output=True, text=True,
        timeout=30, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip()


def written_pipe(data: bytes) -> int:
    """The read end of a pipe that holds `data` and whose writer has closed."""
    r, w = os.pipe()
    os.write(w, data)
    os.close(w)
    return r


def test_dev_null_is_the_end() -> None:
    assert probe(subprocess.DEVNULL) == "True ''"


@pytest.mark.parametrize(("text", "at_end"), [("", True), ("\n\n", False)])
def test_a_file_is_the_end_when_read_out(tmp_path: Path, text: str, at_end: bool) -> None:
    f = tmp_path / "in.txt"
    f.write_text(text)
    with f.open() as fh:
        assert probe(fh) == f"{at_end} {text!r}"  # and the lines are all still there to read


def test_a_pipe_with_lines_or_still_open_may_answer() -> None:
    r = written_pipe(b"\n")
    assert probe(r) == "False '\\n'"  # written, then closed: the line is left to read
    os.close(r)
    waits = "import sys; from hal.operator import stdin_at_end as e; print(e(), flush=True); sys.stdin.read()"
    proc = subprocess.Popen(
        [sys.executable, "-c", waits], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT
    )
    assert proc.stdout is not None and proc.stdin is not None
    assert proc.stdout.readline().strip() == "False"  # open, nothing written yet
    proc.stdin.close()
    assert proc.wait(timeout=30) == 0


def test_a_pipe_whose_writer_left_empty_is_the_end() -> None:
    r = written_pipe(b"")
    assert probe(r) == "True ''"
    os.close(r)


def test_a_line_waiting_in_an_open_pipe_is_left_for_the_finish_watcher() -> None:
    # the watchers select() on the descriptor: a probe that pulled the line into Python's buffer
    # would hide it from them, and the operator's early Enter would be lost
    waits = (
        "import select, sys; from hal.operator import stdin_at_end as e; at_end = e(); "
        "ready = select.select([sys.stdin], [], [], 5)[0]; "
        "print(at_end, bool(ready), repr(sys.stdin.readline()))"
    )
    r, w = os.pipe()
    os.write(w, b"\n")  # written, the writer still there
    proc = subprocess.run([sys.executable, "-c", waits], stdin=r, capture_output=True, text=True, timeout=30,
                          cwd=ROOT)  # fmt: skip
    os.close(r)
    os.close(w)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "False True '\\n'"
