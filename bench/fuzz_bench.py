"""The decoder fuzzers of tests/test_protocol_fuzz.py at full size: a million bad inputs each.

    python bench/fuzz_bench.py [--inputs N]

The suite feeds a hundred thousand of each (its quick mode); this runs the very same fuzzers with the
same seeds over a million (so the suite's inputs are the first tenth of these) and fails, exit 1,
on the first input a decoder mishandles. It prints the throughput of each fuzzer against a
baseline measured in the same run: decoding the same number of valid frames, one at a time.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the fuzzers live with the tests, so both run the same code

import firmware_protocol as fp  # noqa: E402
from tests.test_protocol_fuzz import FRAMES, VALID, fuzz_can, fuzz_serial  # noqa: E402


def timed(work: Callable[[], object]) -> tuple[float, object]:
    t0 = time.process_time()
    out = work()
    return time.process_time() - t0, out


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--inputs", type=int, default=1_000_000, help="bad inputs per decoder (×50,000)")
    n = parser.parse_args().inputs
    if n <= 0 or n % 50_000:
        parser.error(f"--inputs {n}: expected a positive multiple of 50000")

    def baseline_serial() -> None:
        decoder = fp.SerialDecoder()
        for i in range(n):
            decoder.feed(FRAMES[i % len(FRAMES)])
            for _ in decoder.messages():
                pass

    can_frames = [fp.encode_can(m, 1) for m in VALID]

    def baseline_can() -> None:
        for i in range(n):
            fp.decode_can(can_frames[i % len(can_frames)])

    try:
        for label, fuzz, base in (
            ("serial", lambda: fuzz_serial(n), baseline_serial),
            ("CAN", lambda: fuzz_can(n), baseline_can),
        ):
            base_s, _ = timed(base)
            fuzz_s, count = timed(fuzz)
            print(
                f"{label:<6} {n:,} bad inputs: all recovered, {count:,} rejected; "
                f"{n / fuzz_s:,.0f} inputs/s, {fuzz_s / base_s:.2f}× the time of {n:,} valid frames"
            )
    except AssertionError as exc:
        print(f"FAILED: {exc!r}"[:2000], file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
