"""The whole conformance table on every broken virtual firmware, and on the C reference firmware
with each of its device-side faults (the full run of the suite's own tests).

    python bench/conformance_bench.py [--soak S] [--no-c] [--faults NAME,...]

tests/test_conformance.py grades each broken firmware of tests/broken_firmware.py on the check that
covers it and the checks beside it (`--only`, a few seconds each). This runs the whole table on
each of them, in real time, one after another as the tests do, and exits 1 unless every one fails
exactly the checks that cover it and the virtual firmware passes them all. It prints each run's
wall time against the virtual firmware's whole-table run, measured first in the same run. Then the
same for the C firmware's POSIX build (`firmware/run posix`, needs make and a C compiler): the
faultless build first, then one run per fault of tests/c_firmware.py's C_FAULTS, each of which
must fail exactly its check; the table it prints is (rule broken, build, the checks that failed).
Run it on a quiet machine: the whole table holds timing checks that a host loaded several times
over fails.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from functools import partial
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the devices and the table of broken firmwares live with the tests

from tests.c_firmware import C_ALSO, C_FAULTS, C_MAY, firmware  # noqa: E402
from tests.emulator import emulator  # noqa: E402
from tests.test_conformance import BENCH_BROKEN, BROKEN, broken, conformance, failed  # noqa: E402

# Faults that two checks cover: the late watchdog is late in DIRECT too (801 ms after the last
# Heartbeat, against 200 configured), which watchdog_direct judges since it reads the device clock;
# Status at half its rate is so in FAULT too, which latched_state times.
# Protocol v3's checks meet some of them too: a firmware that ignores EStop ignores one of any length;
# one that restarts from rest on a retarget never re-phases through the coupling; one that never acks
# StageShape stalls every restaging (the commit check's and the coupling's).
ALSO = {
    "late-watchdog": ("watchdog_direct",),
    "slow-status": ("latched_state",),  # the Status rate in FAULT
    "ignores-estop": ("estop_any_length",),
    "restart-on-retarget": ("waveform_coupling",),
    "silent-stage-shape": ("staged_at_commit", "waveform_coupling"),
}


def _grade(
    label: str,
    device: Callable[[], AbstractContextManager[str]],
    args: tuple[str, ...],
    want: set[str],
    base_s: float | None = None,
    may: tuple[str, ...] = (),
) -> tuple[bool, float]:
    """The whole table on the device `device()` opens (its URI): whether exactly `want` failed, with
    perhaps some of `may` (an empty `want`: whether it conforms), and the run's wall time. Prints
    one line, and the detail of every check that failed unexpected."""
    t0 = time.monotonic()
    with device() as uri:
        code, doc = conformance(uri, *args)
    wall_s = time.monotonic() - t0
    got = failed(doc)
    good = code == 1 and want <= got <= want | set(may) if want else code == 0 and not got
    verdict = "ok" if good else f"WRONG: expected {f'only {sorted(want)}' if want else 'none'}"
    ratio = f" ({wall_s / base_s:.2f}×)" if base_s else " (baseline)" if not want else ""
    rate = doc.get("telemetry_rate_hz")
    shown = sorted(got) or "none"
    print(f"{label:<30} exit {code}  failed {shown}  {wall_s:5.1f} s{ratio}  {rate} Hz  {verdict}")
    for c in doc["checks"]:
        if not c["passed"] and c["name"] not in want | set(may):
            print(f"    {c['name']}: {c['detail']}")
    return good, wall_s


@contextmanager
def _virtual(tmp: Path) -> Iterator[str]:
    with emulator(tmp, "--serial", "--speed", "1") as emu:
        yield emu.uri


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--soak", type=float, default=1.0, help="seconds of telemetry soak (default 1)")
    parser.add_argument("--no-c", action="store_true", help="leave out the C firmware's faults")
    parser.add_argument(
        "--faults",
        help="only these C firmware faults (comma-separated names of C_FAULTS), after the C baseline; "
        "no broken virtual firmware",
    )
    opts = parser.parse_args()
    chosen = set(opts.faults.split(",")) if opts.faults else None
    unknown = (chosen or set()) - {f for f, _, _ in C_FAULTS}
    if unknown:
        parser.error(f"no such C fault: {', '.join(sorted(unknown))}")
    args = ("--soak", f"{opts.soak:g}", "--host-allowance", "40")
    with tempfile.TemporaryDirectory() as tmp:
        ok, base_s = (
            (True, None) if chosen else _grade("virtual firmware", partial(_virtual, Path(tmp)), args, set())
        )
    for kind, check, _ in [] if chosen else [*BROKEN, *BENCH_BROKEN]:
        want = {check, *ALSO.get(kind, ())}
        ok &= _grade(kind, partial(broken, kind), args, want, base_s)[0]
    if opts.no_c:
        return 0 if ok else 1
    good, base_s = _grade("C firmware", partial(firmware, "posix"), args, set())
    ok &= good
    for tick_us in () if chosen else (500, 2000):  # the other control periods the spec allows: all pass
        device = partial(firmware, "posix", "--tick-us", str(tick_us))
        good, _ = _grade(f"C --tick-us {tick_us}", device, args, set(), base_s)
        ok &= good
    for fault, check, _ in C_FAULTS:
        if chosen is not None and fault not in chosen:
            continue
        want = {check, *C_ALSO.get(fault, ())}
        device = partial(firmware, "posix", "--fault", fault)
        good, _ = _grade(f"C --fault {fault}", device, args, want, base_s, C_MAY.get(fault, ()))
        ok &= good
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
