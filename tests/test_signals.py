"""Stop requests by signal are never lost (hal/signals.py): raised at once in our code and the
standard library, deferred to the next safe point where they land in a third-party library (a
finalizer that would drop them), and a campaign sent SIGTERM at random moments exits 130 within a
second, every time, with the report of what finished."""

from __future__ import annotations

import os
import random
import signal
import sqlite3
import subprocess
import sys
import sysconfig
import threading
import time
from pathlib import Path
from types import FrameType

import pytest

from hal import signals
from hal.signals import check_stop, stop_on_signals, stop_requested


def _frame_in(filename: str) -> FrameType:
    """A real frame whose code says it is in `filename`."""
    scope: dict[str, object] = {"sys": sys}
    exec(compile("def here():\n    return sys._getframe()\n", filename, "exec"), scope)
    frame = scope["here"]()  # type: ignore[operator]
    assert isinstance(frame, FrameType)
    return frame


SITE = os.path.join(sysconfig.get_paths()["purelib"], "somepackage", "finalizer.py")
OURS = str(Path(signals.__file__).with_name("robot.py"))
STDLIB = threading.__file__


def test_a_signal_in_our_code_or_the_standard_library_is_raised_at_once() -> None:
    with stop_on_signals():
        for where in (OURS, STDLIB):
            with pytest.raises(KeyboardInterrupt, match=r"^signal SIGTERM$"):
                signals._handler(signal.SIGTERM, _frame_in(where))
        with pytest.raises(KeyboardInterrupt) as ctrl_c:
            signals._handler(signal.SIGINT, _frame_in(OURS))
        assert str(ctrl_c.value) == ""  # Ctrl-C as Python raises it: "interrupted (Ctrl-C)"
        signals._pending = None


def test_a_signal_in_a_weakref_callback_or_a_finalizer_waits_too() -> None:
    # the standard library's weakref callbacks run inside garbage collection, where an exception is
    # printed as "Exception ignored" and dropped (CI: a SIGTERM landed in WeakValueDictionary.remove)
    import weakref

    scope: dict[str, object] = {"sys": sys}
    exec(compile("def __del__():\n    return sys._getframe()\n", STDLIB, "exec"), scope)
    finalizer = scope["__del__"]()  # type: ignore[operator]
    for frame in (_frame_in(weakref.__file__), finalizer):
        with stop_on_signals():
            signals._handler(signal.SIGTERM, frame)  # not raised here
            assert stop_requested()
            with pytest.raises(KeyboardInterrupt, match=r"^signal SIGTERM$"):
                check_stop()
            signals._pending = None


def test_a_signal_in_a_library_s_code_waits_for_the_next_safe_point() -> None:
    with stop_on_signals():
        signals._handler(signal.SIGTERM, _frame_in(SITE))  # no exception here: it would be dropped
        assert stop_requested()
        with pytest.raises(KeyboardInterrupt, match=r"^signal SIGTERM$"):
            check_stop()
        with pytest.raises(KeyboardInterrupt, match=r"^signal SIGTERM$"):
            check_stop()  # still asked: every later safe point says so too
        signals._pending = None
        check_stop()  # nothing pending: nothing raised


def test_leaving_the_context_is_a_safe_point_and_restores_the_handlers() -> None:
    before = {s: signal.getsignal(s) for s in signals.STOP_SIGNALS}
    with pytest.raises(KeyboardInterrupt, match=r"^signal SIGHUP$"), stop_on_signals():
        signals._handler(signal.SIGHUP, _frame_in(SITE))
    assert {s: signal.getsignal(s) for s in signals.STOP_SIGNALS} == before
    assert not stop_requested()
    with stop_on_signals():  # nested: the inner one's request reaches the outer one's exit
        with pytest.raises(KeyboardInterrupt), stop_on_signals():
            signals._handler(signal.SIGTERM, _frame_in(SITE))
        assert not stop_requested()


def test_a_stretch_that_must_not_be_cut_raises_the_stop_as_it_ends() -> None:
    done = []
    with stop_on_signals():
        with pytest.raises(KeyboardInterrupt, match=r"^signal SIGTERM$"), signals.deferred_stops():
            signals._handler(signal.SIGTERM, _frame_in(OURS))  # even in our code: not raised here
            done.append("the rest of the stretch")
        assert done == ["the rest of the stretch"]
        signals._pending = None
        with signals.deferred_stops():
            pass  # nothing asked: nothing raised


def test_a_real_sigterm_during_a_wait_is_raised_at_once() -> None:
    with pytest.raises(KeyboardInterrupt, match=r"^signal SIGTERM$"), stop_on_signals():
        t0 = time.monotonic()
        threading.Timer(0.05, os.kill, (os.getpid(), signal.SIGTERM)).start()
        threading.Event().wait(5.0)
    assert time.monotonic() - t0 < 1.0


def _campaign_rows(folder: Path) -> int:
    con = sqlite3.connect(folder / "results.sqlite")
    try:
        return int(con.execute("select count(*) from trials").fetchone()[0])
    finally:
        con.close()


def _rows_so_far(folder: Path) -> int:
    """The trials recorded so far, while the campaign may still be making its store."""
    try:
        return _campaign_rows(folder)
    except sqlite3.OperationalError:  # the file is there, its tables not yet
        return 0


def sigterm_campaigns(
    tmp_path: Path,
    n: int,
    seed: int,
    window_s: tuple[float, float] = (0.0, 1.5),
    *,
    after_first_trial: bool = False,
) -> list[dict[str, float | int | bool | str]]:
    """`crawler table3` on the sim, one worker, each sent SIGTERM at a random moment `window_s`
    after its results store appeared (0 to 30 ms: while the folder is being made), or with
    `after_first_trial` after its first trial was recorded (in its trials, however long a loaded
    host took to start them); what each did, and the rows recorded before the signal. Also the
    figures of bench/signal_bench.py."""
    rng = random.Random(seed)
    out = []
    for i in range(n):
        folder = tmp_path / f"run{i}"
        command = ["table3", "--reps", "50", "--workers", "1", "--rerun", "off"]
        command += ["--set", "trial.distance_mm=100"]
        proc = subprocess.Popen(
            [sys.executable, "-m", "crawler", *command, "--out", str(folder)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        deadline = time.monotonic() + 60
        while not (folder / "results.sqlite").exists() and time.monotonic() < deadline:
            time.sleep(0.0005)
        while after_first_trial and _rows_so_far(folder) == 0 and time.monotonic() < deadline:
            time.sleep(0.005)
        time.sleep(rng.uniform(*window_s))
        before = _rows_so_far(folder) if after_first_trial else 0
        sent = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
        took = time.monotonic() - sent
        out.append(
            {
                "code": proc.returncode,
                "exit_s": took,
                "report": (folder / "table.md").exists() and (folder / "campaign.json").exists(),
                "rows": _campaign_rows(folder),
                "rows_before": before,
                "dropped": "Exception ignored" in err,
                "stderr": err[-500:],
            }
        )
    return out


def test_a_campaign_sent_sigterm_at_random_moments_exits_130_and_reports(tmp_path: Path) -> None:
    # How fast it stops is bench/signal_bench.py's to measure (within 1 s on a quiet machine, 100 of
    # 100); here, that the request is honoured: long before the campaign's 250 trials would end (a
    # lost one ran them all, once 43 s after the signal), and on a host with a core kept busy.
    # (From the first trial recorded: a signal 0.27 s after the store appeared once came, on a
    # loaded CI host, before any trial had started, and 0 rows was then the right answer.)
    for run in sigterm_campaigns(tmp_path, 4, seed=24, after_first_trial=True):
        assert run["code"] == 130, run["stderr"]
        assert run["exit_s"] < 10.0, run
        # nothing recorded before the signal is lost, and the campaign did not run on to its end
        assert run["report"] and 1 <= int(run["rows_before"]) <= int(run["rows"]) < 250, run
        assert not run["dropped"], run["stderr"]


def test_a_sigterm_while_the_results_folder_is_made_leaves_it_whole(tmp_path: Path) -> None:
    """Not half a folder that `--resume` refuses: the folder is made whole, then the stop is
    honoured, with the report of what finished (nothing, or the trial in hand, aborted)."""
    for run in sigterm_campaigns(tmp_path, 3, seed=7, window_s=(0.0, 0.03)):
        assert run["code"] == 130 and run["report"], run
