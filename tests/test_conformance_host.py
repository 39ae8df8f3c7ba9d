"""The conformance suite's measure of its own host (`hal.conformance.host`): a real stall of the
host's scheduling (a process stopped by the OS with SIGSTOP) shows in the monitor, where and as
long as it happened, and excuses a failure only as large as itself."""

from __future__ import annotations

import os
import signal
import sys
import time

import pytest

from hal.conformance.host import HostDemand, HostMonitor, Problems

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="SIGSTOP is POSIX")


def _stop(pid: int, seconds: float) -> tuple[float, float]:
    t0 = time.monotonic()
    os.kill(pid, signal.SIGSTOP)
    time.sleep(seconds)
    os.kill(pid, signal.SIGCONT)
    return t0, time.monotonic()


def test_another_process_held_off_the_cpu_shows_as_one_stall_of_its_length() -> None:
    """The echo process stopped for 0.3 s: the loopback round trip in flight then waits for it,
    and the monitor records one stall of about 0.3 s inside that span, none before it."""
    with HostMonitor() as host:
        time.sleep(0.5)
        assert host._echo is not None
        t0, t1 = _stop(host._echo.pid, 0.3)
        time.sleep(0.3)
        before = host.stalls(t0 - 0.45, t0 - 0.05)
        during = host.stalls(t0, t1)
        summary = host.summary()
    assert during.samples > 0 and 0.25 <= during.worst_s <= 0.6, during
    # ~80 samples at 5 ms on a quiet host (50 with a 100 ms stall on a loaded CI host)
    assert before.samples > 20 and before.worst_s < 0.25, before
    assert summary["loopback_rtt_max_ms"] >= 250, summary


def test_a_failure_is_excused_only_by_a_stall_as_large_and_where_it_was() -> None:
    with HostMonitor() as host:
        time.sleep(0.2)
        assert host._echo is not None
        t0, t1 = _stop(host._echo.pid, 0.4)
        time.sleep(0.2)
        window = (t0 - 0.2, t1 + 0.2)
        # an answer 0.3 s late between the stop's start and end: the stall explains it
        assert HostDemand(events=((t0, t1, 0.3),)).explained_by(host, window)
        # 0.8 s late: more than the host lost
        assert not HostDemand(events=((t0, t1, 0.8),)).explained_by(host, window)
        # 0.3 s late, but in the 0.15 s before the stall: not explained (a loaded CI host once
        # stalled ~0.1 s there, so the figure is well above what a host loses unforced)
        assert not HostDemand(events=((t0 - 0.2, t0 - 0.05, 0.3),)).explained_by(host, window)
        # 0.3 s of samples lost over the window: the host lost 0.4 s
        assert HostDemand(total_s=0.3).explained_by(host, window)
        assert not HostDemand(total_s=1.0).explained_by(host, window)


def test_a_check_with_one_problem_no_host_causes_is_not_excused() -> None:
    p = Problems()
    p.append("round trip median 30 ms", worst_s=0.015)
    assert p.demand() == HostDemand(worst_s=0.015)
    p.append("the echo differs")  # a wrong value: no host does that
    assert p.demand() is None
    assert list(p) == ["round trip median 30 ms", "the echo differs"] and len(p) == 2


def test_without_its_echo_process_the_monitor_says_so_and_excuses_nothing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(sys, "executable", "/nonexistent/python")
    host = HostMonitor().start()
    host.close()
    assert "not measured" in host.summary()["error"]
    assert host.stalls(0, time.monotonic()).samples == 0
