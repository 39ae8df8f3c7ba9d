"""Encode and decode throughput of telemetry frames over both codecs, against a saturated CAN bus.

    python bench/protocol_bench.py [--frames N]

Prints frames per second on one core and the share of a core needed to keep up with the busiest
classic CAN bus (1 Mbit/s carries at most about 8,000 frames/s) and with 2 servos × 1 kHz telemetry.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import firmware_protocol as fp

BUS_LIMIT_FPS = 8_000
TELEMETRY_FPS = 2 * 1_000


def rate(label: str, n: int, work: Callable[[], object]) -> float:
    best = float("inf")
    for _ in range(3):
        t0 = time.process_time()
        work()
        best = min(best, time.process_time() - t0)
    fps = n / best
    print(
        f"{label:<34} {fps:>12,.0f} frames/s   saturated bus: {BUS_LIMIT_FPS / fps:6.1%} of a core   "
        f"telemetry 2×1 kHz: {TELEMETRY_FPS / fps:6.2%}"
    )
    return fps


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=100_000)
    n = parser.parse_args().frames
    msgs = [
        fp.Telemetry(
            seq=i % 256,
            servo=i % 2,
            flags=3,
            position_mm=(i % 2000) / 100 - 10,
            command_mm=(i % 1999) / 100 - 10,
            current_a=(i % 3000) / 1000 - 1.5,
        )
        for i in range(n)
    ]
    can_frames = [fp.encode_can(m) for m in msgs]
    stream = b"".join(fp.encode_frame(m) for m in msgs)
    print(f"{n:,} Telemetry frames (8-byte payload; serial frames {len(stream) / n:.1f} bytes), one core:")

    def serial_decode() -> None:
        decoder = fp.SerialDecoder()
        for i in range(0, len(stream), 4096):  # chunks as a reader thread would hand them over
            decoder.feed(stream[i : i + 4096])
            for _ in decoder.messages():
                pass
        assert decoder.frames_ok == n

    values = [{f.name: getattr(m, f.name) for f in fp.Telemetry.FIELDS} for m in msgs]
    values += [{**v, "flags": fp.ServoFlags(v["flags"])} for v in values[: n // 2]]  # as a device builds them
    values = values[:n]

    def full_check(self: fp.Message) -> None:  # the baseline: every field through FieldSpec.check
        for spec in self.FIELDS:
            spec.check(type(self).__name__, getattr(self, spec.name))

    # what a device pays to build each frame it sends (every field checked): the fast path for plain
    # numbers inside their range and for members of a field's own enumeration, against the full
    # check of every field (before 2026-12-21)
    built = rate("construct (fields checked)", n, lambda: [fp.Telemetry(**v) for v in values])
    fast = fp.Telemetry.__post_init__
    fp.Telemetry.__post_init__ = full_check  # type: ignore[method-assign]
    try:
        slow = rate("  baseline: every field fully checked", n, lambda: [fp.Telemetry(**v) for v in values])
    finally:
        fp.Telemetry.__post_init__ = fast  # type: ignore[method-assign]
    print(f"  construction at {slow / built:.2f}x the baseline's time")
    rate("payload encode", n, lambda: [m.encode() for m in msgs])
    rate("payload decode", n, lambda: [fp.Telemetry.decode(f.data) for f in can_frames])
    rate("CAN encode (message → CanFrame)", n, lambda: [fp.encode_can(m) for m in msgs])
    can_fps = rate("CAN decode (CanFrame → message)", n, lambda: [fp.decode_can(f) for f in can_frames])
    rate("serial encode (COBS + CRC)", n, lambda: [fp.encode_frame(m) for m in msgs])
    serial_fps = rate("serial decode (stream → messages)", n, serial_decode)
    worst = min(can_fps, serial_fps)
    verdict = "meets" if BUS_LIMIT_FPS / worst < 0.10 else "MISSES"
    print(
        f"decoders at a saturated bus: {BUS_LIMIT_FPS / worst:.1%} of a core at worst "
        f"({verdict} the 10 % target)"
    )


if __name__ == "__main__":
    main()
