"""Whether anybody can answer on stdin: a robot with neither odometry nor a finish-line sensor ends
each trial on the operator's Enter, and with stdin at its end (`< /dev/null`, a file read to its
end, a pipe whose writer has gone) a trial would wait its whole timeout for a press that cannot
come. `stdin_at_end()` tells, without taking anything from stdin that a prompt would read.
"""

from __future__ import annotations

import array
import os
import select
import stat
import sys

__all__ = ["stdin_at_end"]


def stdin_at_end() -> bool:
    """True when stdin can give no more lines: none, closed, /dev/null, a file read to its end, a
    pipe or socket whose writer is gone with nothing left in it. A terminal, a pipe still open (its
    writer may send Enter later) or input still to read is False."""
    f = sys.stdin
    if f is None or f.closed:
        return True
    try:
        fd = f.fileno()
        if os.isatty(fd):
            return False
        st = os.fstat(fd)
        mode = st.st_mode
        if stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode):
            # Read nothing: what a peek pulled into Python's buffer, a select() on the descriptor
            # (the finish watchers') would no longer see. Readable with no byte waiting: its end.
            ready, _, _ = select.select([fd], [], [], 0)
            if not ready:
                return False  # open, nothing yet
            import fcntl  # (POSIX; here, as the module is imported everywhere trials run)
            import termios

            waiting = array.array("i", [0])
            fcntl.ioctl(fd, termios.FIONREAD, waiting)
            if waiting[0]:
                return False
            # the descriptor is at its end: a peek returns at once, with what an earlier prompt
            # read ahead into Python's buffer, if anything
        elif stat.S_ISCHR(mode):
            if not os.path.samestat(st, os.stat(os.devnull)):
                return False  # some other device: it may answer
        elif not stat.S_ISREG(mode):
            return False
        # (a file or /dev/null: a peek cannot block, and what it buffers a readline still reads)
        buffer = getattr(f, "buffer", None)
        return buffer is not None and not buffer.peek(1)
    except (OSError, ValueError):  # no usable descriptor
        return True
