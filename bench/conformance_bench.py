"""The whole conformance table on every broken virtual firmware, and on the C reference firmware
with each of its device-side faults (the full run of the suite's own tests).

    python bench/conformance_bench.py [--soak S] [--no-c]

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
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the devices and the table of broken firmwares live with the tests

from tests.c_firmware import C_ALSO, C_FAULTS, firmware  # noqa: E402
from tests.emulator import emulator  # noqa: E402
from tests.test_conformance import BROKEN, broken, conformance, failed  # noqa: E402

# Faults that two checks cover: the late watchdog is late in DIRECT too (801 ms after the last
# Heartbeat, against 200 configured), which watchdog_direct judges since it reads the device clock;
# Status at half its rate is so in FAULT too, which latched_state times.
ALSO = {"late-watchdog": ("watchdog_direct",), "slow-status": ("latched_state",)}  # the Status rate in FAULT


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--soak", type=float, default=1.0, help="seconds of telemetry soak (default 1)")
    parser.add_argument("--no-c", action="store_true", help="leave out the C firmware's faults")
    opts = parser.parse_args()
    args = ("--soak", f"{opts.soak:g}", "--host-allowance", "40")
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.monotonic()
        with emulator(Path(tmp), "--serial", "--speed", "1") as emu:
            code, doc = conformance(emu.uri, *args)
        base_s = time.monotonic() - t0
    bad = sorted(failed(doc))
    print(f"{'virtual firmware':<20} exit {code}  failed {bad or 'none'}  {base_s:5.1f} s (baseline)")
    ok &= code == 0 and not bad
    for kind, check, _ in BROKEN:
        t0 = time.monotonic()
        with broken(kind) as uri:
            code, doc = conformance(uri, *args)
        wall_s = time.monotonic() - t0
        got = failed(doc)
        want = {check, *ALSO.get(kind, ())}
        verdict = "ok" if code == 1 and got == want else f"WRONG: expected only {sorted(want)}"
        ok &= verdict == "ok"
        ratio = wall_s / base_s
        print(f"{kind:<20} exit {code}  failed {sorted(got)}  {wall_s:5.1f} s ({ratio:.2f}×)  {verdict}")
        for c in doc["checks"]:
            if not c["passed"] and c["name"] not in want:
                print(f"    {c['name']}: {c['detail']}")
    if not opts.no_c:
        ok &= _c_faults(args)
    return 0 if ok else 1


def _c_faults(args: tuple[str, ...]) -> bool:
    t0 = time.monotonic()
    with firmware("posix") as uri:
        code, doc = conformance(uri, *args)
    base_s = time.monotonic() - t0
    bad = sorted(failed(doc))
    print(f"{'C firmware':<20} exit {code}  failed {bad or 'none'}  {base_s:5.1f} s (baseline)")
    ok = code == 0 and not bad
    for tick_us in (500, 2000):  # the other control periods the spec allows: every check passes
        t0 = time.monotonic()
        with firmware("posix", "--tick-us", str(tick_us)) as uri:
            code, doc = conformance(uri, *args)
        bad = sorted(failed(doc))
        good = code == 0 and not bad
        ok &= good
        print(
            f"C --tick-us {tick_us:<15} exit {code}  failed {bad or 'none'}  {time.monotonic() - t0:5.1f} s  "
            f"telemetry {doc.get('telemetry_rate_hz')} Hz  {'ok' if good else 'WRONG: expected none'}"
        )
        for c in doc["checks"]:
            if not c["passed"]:
                print(f"    {c['name']}: {c['detail']}")
    for fault, check, _ in C_FAULTS:
        t0 = time.monotonic()
        with firmware("posix", "--fault", fault) as uri:
            code, doc = conformance(uri, *args)
        wall_s = time.monotonic() - t0
        got = failed(doc)
        want = {check, *C_ALSO.get(fault, ())}
        verdict = "ok" if code == 1 and got == want else f"WRONG: expected only {sorted(want)}"
        ok &= verdict == "ok"
        print(f"C --fault {fault:<18} exit {code}  failed {sorted(got)}  {wall_s:5.1f} s  {verdict}")
        for c in doc["checks"]:
            if not c["passed"] and c["name"] not in want:
                print(f"    {c['name']}: {c['detail']}")
    return ok


if __name__ == "__main__":
    sys.exit(main())
