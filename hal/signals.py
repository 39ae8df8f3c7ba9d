"""Stop requests by signal while a robot may move: Ctrl-C (SIGINT), SIGTERM and SIGHUP, none lost.

Inside `stop_on_signals()`, each of them becomes a stop request: a flag, and a KeyboardInterrupt
(`signal SIGTERM`, or a bare one for Ctrl-C, as Python raises it) that every exit path already
handles by stopping the robot. Where the signal arrives decides when the KeyboardInterrupt is
raised:

- in our own code or the standard library (a loop, a wait, a prompt, a sleep): at once, as Python
  does for Ctrl-C;
- inside a third-party library (a C extension's finalizer that the garbage collector runs, such as
  pymunk's `ffi.gc` callbacks, where an exception is printed as "Exception ignored" and dropped,
  and the campaign would carry on as if nothing was asked): not there. The flag stays set, and the
  next safe point raises it: `check_stop()`, called after each chunk of a trial, between the
  trials of a campaign and on each pass of `drive`, `monitor` and the emulators' loops.

Leaving the context is a safe point as well, so a request is never lost between the last safe point
and the end; the handlers are then restored. Only the main thread receives signals in Python;
elsewhere the context does nothing.
"""

from __future__ import annotations

import os
import signal
import sysconfig
import threading
import types
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["STOP_SIGNALS", "check_stop", "deferred_stops", "stop_on_signals", "stop_requested"]

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_ROOT = Path(__file__).resolve().parents[1]
_OURS = tuple(str(_ROOT / p) + os.sep for p in ("crawler", "trials", "hal", "sim", "firmware_protocol"))
_PATHS = sysconfig.get_paths()


def _dirs(*keys: str) -> tuple[str, ...]:
    return tuple(dict.fromkeys(str(Path(_PATHS[k]).resolve()) + os.sep for k in keys))


_STDLIB = _dirs("stdlib", "platstdlib")
_SITE = _dirs("purelib", "platlib")  # third-party packages (a venv's own, or under the stdlib's folder)

_pending: signal.Signals | None = None
_deferring = 0  # inside `deferred_stops()`: raise nothing until it ends


def _may_raise_in(filename: str) -> bool:
    """Whether a KeyboardInterrupt may be raised in a frame of this file: ours, or the standard
    library's (not a third-party package's, which may be a finalizer that drops it)."""
    path = os.path.realpath(filename) if filename and not filename.startswith("<") else filename
    if path.startswith(_OURS):
        return True
    if path.startswith(_SITE):
        return False
    return path.startswith(_STDLIB) or filename.startswith("<")  # <frozen …>, <string>: the interpreter's


def _interrupt_for(sig: signal.Signals) -> KeyboardInterrupt:
    return KeyboardInterrupt() if sig is signal.SIGINT else KeyboardInterrupt(f"signal {sig.name}")


def _handler(signum: int, frame: types.FrameType | None) -> None:
    global _pending
    sig = signal.Signals(signum)
    _pending = sig
    if not _deferring and (frame is None or _may_raise_in_frame(frame)):
        raise _interrupt_for(sig)


# Standard-library code that runs as a finalizer or weakref callback (during garbage collection,
# anywhere): an exception raised there is printed as "Exception ignored" and dropped (CI: a
# SIGTERM landed in WeakValueDictionary's `remove`). Left pending, the next check_stop() raises it.
_CALLBACK_FILES = ("weakref.py", "_weakrefset.py")


def _may_raise_in_frame(frame: types.FrameType) -> bool:
    code = frame.f_code
    if code.co_name == "__del__" or code.co_filename.endswith(_CALLBACK_FILES):
        return False
    return _may_raise_in(code.co_filename)


def stop_requested() -> bool:
    """Whether a stop signal has arrived inside the current `stop_on_signals()`."""
    return _pending is not None


def check_stop() -> None:
    """A safe point: raise the KeyboardInterrupt of a stop signal that has arrived (and may have
    been swallowed where it was first raised). Nothing when none has."""
    if _pending is not None:
        raise _interrupt_for(_pending)


@contextmanager
def deferred_stops() -> Iterator[None]:
    """A short stretch that must not be cut in half (making a results folder, while nothing moves):
    a stop signal inside it is raised as it ends, not in the middle."""
    global _deferring
    _deferring += 1
    try:
        yield
    finally:
        _deferring -= 1
    if not _deferring:
        check_stop()


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """While inside, Ctrl-C, SIGTERM and SIGHUP are stop requests (see the module docstring), so
    every exit path runs the robot's stop. Leaving the context is a safe point too: a request that
    came where it could not be raised, with no safe point after it, is raised there. Only in the
    main thread; elsewhere it does nothing."""
    global _pending
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, _handler) for s in STOP_SIGNALS}
    outer = _pending
    _pending = None
    try:
        yield
    except BaseException:
        _pending = outer
        raise
    else:
        arrived, _pending = _pending, outer
        if arrived is not None:
            raise _interrupt_for(arrived)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
