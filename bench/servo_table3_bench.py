"""The five Table 3 cases, in the paper's order, through each servo family's emulator, beside the sim
run in the same process (the baseline): each case's crawl time, its ratio to the sim's, the
measured phase, and the bus's cycle (a host or emulator too slow for its stream makes the sliders
lag, and the crawl slower). One repetition per case on a short course, as the tests' campaigns.

    python bench/servo_table3_bench.py [--families dynamixel,feetech,odrive] [--course MM]
                                       [--speed X] [--rate HZ] [--long]

`--long` adds one trial of the paper's 7.54 N/mm spring on an 800 mm course through DYNAMIXEL at its
factory 57,600 baud (the URI's default rate at that baud, device time = wall time).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
ORDER = ["linear, normal", "linear, hard", "linear, soft", "rigid", "linear, very soft"]
EMULATE = {
    "dynamixel": ["--dynamixel", "?baudrate=1000000"],
    "feetech": ["--kind", "feetech"],
    "odrive": ["--odrive", "serve:127.0.0.1:0"],
}


def _emulator(args: list[str]) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "crawler", "emulate", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    assert proc.stdout is not None
    return proc, proc.stdout.readline().strip()


def _crawler(*args: str) -> dict[str, Any]:
    done = subprocess.run([sys.executable, "-m", "crawler", *args, "--json"], capture_output=True, text=True)
    if not done.stdout:
        raise SystemExit(f"crawler {' '.join(args)}: {done.stderr.strip()}")
    return dict(json.loads(done.stdout))


def _campaign_file(folder: Path, course_mm: float) -> Path:
    src = (ROOT / "trials" / "table3.toml").read_text()
    text = src.replace('kind = "table3"', 'kind = "campaign"').replace("reps = 3", "reps = 1")
    text = text.replace(
        "[trial]  # every case's trial parameters, unless a case sets its own\n",
        f"[trial]\ndistance_mm = {course_mm:g}\n",
    )
    path = folder / "table3.toml"
    path.write_text(text)
    return path


def _phases(folder: Path) -> dict[str, float]:
    from trials.store import ResultsStore

    with ResultsStore.open(folder, readonly=True) as store:
        return {r["case_name"]: r["measured_phase_deg"] for r in store.rows()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", default="dynamixel,feetech,odrive")
    ap.add_argument("--course", type=float, default=300.0, help="course length, mm (default 300)")
    ap.add_argument("--speed", default="2", help="emulator time scale (default 2)")
    ap.add_argument("--rate", default="400", help="host goals a wall second (default 400)")
    ap.add_argument("--long", action="store_true", help="also DYNAMIXEL at 57,600 baud on 800 mm")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="servo-table3-"))
    campaign = _campaign_file(tmp, args.course)
    sim = _crawler("campaign", str(campaign), "--out", str(tmp / "sim"), "--rerun", "off", "--workers", "1")
    sim_t = {c["name"]: c["mean_time_s"] for c in sim["cases"]}
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; course {args.course:g} mm, "
          f"emulators at --speed {args.speed}, rate={args.rate}")  # fmt: skip
    print(f"{'family':10s} {'case':18s} {'device s':>9s} {'sim s':>7s} {'ratio':>7s} {'phase':>6s}")
    for family in args.families.split(","):
        proc, uri = _emulator([*EMULATE[family], "--speed", args.speed])
        try:
            doc = _crawler(
                "campaign", str(campaign), "--device", f"{uri}&rate={args.rate}",
                "--out", str(tmp / family), "--rerun", "off",
            )  # fmt: skip
        finally:
            proc.terminate()
            proc.wait(10)
        names = [c["name"] for c in doc["cases"]]
        phases = _phases(tmp / family)
        for case in doc["cases"]:
            t = case["mean_time_s"]
            print(f"{family:10s} {case['name']:18s} {t:9.3f} {sim_t[case['name']]:7.3f} "
                  f"{t / sim_t[case['name']]:7.4f} {phases[case['name']]:6.1f}")  # fmt: skip
        worst = max(abs(c["mean_time_s"] / sim_t[c["name"]] - 1) for c in doc["cases"])
        print(f"{family:10s} in the paper's order: {names == ORDER}; worst {100 * worst:.2f} % off the sim")
    if args.long:
        spec = ["--spine", "spring", "--stiffness", "7.54", "--distance", "800", "--seed", "1"]
        ref = _crawler("trial", *spec, "--out", str(tmp / "long-sim"), "--rerun", "off")
        proc, uri = _emulator(["--dynamixel", ""])  # factory 57,600 baud, speed 1
        try:
            dev = _crawler("trial", *spec, "--device", uri, "--out", str(tmp / "long-dxl"), "--rerun", "off")
        finally:
            proc.terminate()
            proc.wait(10)
        bus = dev["loss"].get("bus", {})
        print(f"dynamixel 57600 baud, 800 mm at 7.54 N/mm: {dev['time_s']:.3f} s, sim {ref['time_s']:.3f} s, "
              f"ratio {dev['time_s'] / ref['time_s']:.4f}; bus {bus.get('rate_hz')} Hz, cycle median "
              f"{bus.get('cycle_median_us', 0) / 1e3:.1f} ms, missed {bus.get('missed_slots')}")  # fmt: skip


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()
