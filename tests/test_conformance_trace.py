"""The conformance suite's telemetry decoding (`hal.conformance.trace.decode_telemetry`) on frames
built by hand: samples indexed through their 8-bit seq and the SampleClocks, a sample sent twice
counted as a duplicate, and frames that a gap of 240 samples or more leaves the seq unable to place
told apart from duplicates (a host stalled past a device's buffer makes those, a device does not)."""

from __future__ import annotations

import pytest

import firmware_protocol as fp
from hal.conformance.probe import Rx
from hal.conformance.trace import decode_telemetry

RATE = 1000.0


def frames(ks: range, t0: float = 0.0) -> list[Rx]:
    """Both servos' Telemetry for samples `ks`, each position its own (k, servo)."""
    out = []
    for k in ks:
        for s in range(2):
            msg = fp.Telemetry(seq=k % 256, servo=s, flags=fp.ServoFlags.ENABLED, position_mm=k / 100 + s,
                               command_mm=0.0, current_a=0.0)  # fmt: skip
            out.append(Rx(t0 + k / RATE, msg, float("nan")))
    return out


def clock(k: int) -> Rx:
    return Rx(k / RATE, fp.SampleClock(sample_index=k, device_time_us=k * 1000), k / RATE)


def test_an_unbroken_stream_is_indexed_and_timed_by_its_sample_clocks() -> None:
    tr = decode_telemetry([clock(0), *frames(range(0, 128)), clock(128), *frames(range(128, 300))], RATE, 2)
    assert list(tr.k) == list(range(300)) and tr.lost == [0, 0]
    assert tr.time_s[299] == pytest.approx(0.299) and tr.position_mm[299, 1] == pytest.approx(3.99)
    assert tr.duplicates == [0, 0] and tr.misplaced == [0, 0]


def test_a_sample_sent_twice_is_a_duplicate() -> None:
    again = frames(range(50, 51))[:1]  # servo 0's sample 50, the same values once more
    tr = decode_telemetry([clock(0), *frames(range(0, 60)), *again, *frames(range(60, 70))], RATE, 2)
    assert tr.duplicates == [1, 0] and tr.misplaced == [0, 0] and tr.lost == [0, 0]


def test_frames_after_a_long_gap_are_not_taken_for_duplicates() -> None:
    # samples 100..349 never arrive (a host stopped while a device's buffer overflowed): 350 % 256
    # is 94, five behind 99, so the seq puts samples 350.. on 94.., which hold other values
    rxs = [clock(0), *frames(range(0, 100)), *frames(range(350, 360)), clock(384), *frames(range(384, 400))]
    tr = decode_telemetry(rxs, RATE, 2)
    assert tr.duplicates == [0, 0]
    # 350..355 land on 94..99, held; 356..359 on 100..103, free: phantom samples there
    assert tr.misplaced == [6, 6]
    # 0..103 and 384..399 held, of 0..399: the 280 holes count the lost samples, misplaced ones among them
    assert tr.lost == [280, 280]
    assert tr.position_mm[-1, 0] == pytest.approx(3.99)  # re-anchored by the next SampleClock


def test_a_seq_that_goes_back_without_a_gap_is_a_duplicate_not_a_misplaced_frame() -> None:
    # a device that sends samples 50..59 again with new values (its seq went back by ten), no
    # sample skipped: the next SampleClock follows the last sample held, so these are the device's
    again = _moved(frames(range(50, 60)))
    rxs = [clock(0), *frames(range(0, 60)), *again, *frames(range(60, 128)), clock(128)]
    tr = decode_telemetry(rxs, RATE, 2)
    assert tr.misplaced == [0, 0] and tr.duplicates == [10, 10]


def _moved(rxs: list[Rx]) -> list[Rx]:
    """The same frames with other positions."""
    out = []
    for rx in rxs:
        m = rx.msg
        assert isinstance(m, fp.Telemetry)
        moved = fp.Telemetry(seq=m.seq, servo=m.servo, flags=m.flags, position_mm=m.position_mm + 0.5,
                             command_mm=m.command_mm, current_a=m.current_a)  # fmt: skip
        out.append(Rx(rx.host_s, moved, rx.device_s))
    return out


def test_clashes_after_the_last_sample_clock_wait_for_the_next_one() -> None:
    # the frames after a gap, with no SampleClock after them yet: neither duplicates nor misplaced
    # until one comes (the soak then waits for it, hal.conformance.streams._duplicates)
    rxs = [clock(0), *frames(range(0, 100)), *frames(range(350, 356))]
    tr = decode_telemetry(rxs, RATE, 2)
    assert tr.unresolved == [6, 6] and tr.duplicates == [0, 0] and tr.misplaced == [0, 0]
    settled = decode_telemetry([*rxs, clock(384)], RATE, 2)
    assert settled.unresolved == [0, 0] and settled.misplaced == [6, 6]
