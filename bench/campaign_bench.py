"""What a campaign costs beyond its physics: a 60-trial phase sweep through the whole command line,
against the same 60 crawls through `sim.run_crawl` in one process, and on 2 workers against 1.

    python bench/campaign_bench.py [--trials 60] [--distance-mm 2300]

Prints the wall times and two ratios, each measured in this run:
  campaign / physics   `crawler sweep-phase --workers 1 --rerun off` over `python -c <60 run_crawl>`
                       (both whole processes: start-up, imports and the report included); goal ≤ 1.2;
                       the median and range of the ratio of each round's pair (the two run one after
                       the other, so a drift in the machine's speed falls on both), beside the ratio
                       of the best of each; and the same in CPU time, which a busy host's steal does
                       not inflate (the campaign's includes its report helper's, on another core)
  1 worker / 2 workers the same sweep on `--workers 2` (goal near 2 on a machine with 2 free cores;
                       beside it, the same crawls as two plain processes side by side, which is
                       what the machine can give two processes during this run)
and find-phase on 1 and 2 workers for the same budget.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

PHYSICS = """
import numpy as np
from sim import SimParams, run_crawl
p = SimParams()
for phase in np.arange(0.0, 360.0, {step!r}):
    run_crawl(p, spine="spring", stiffness_n_per_mm=7.54, phase_deg=float(phase), distance_m={dist!r}, seed=1)
"""


def _span(folder: Path) -> float:
    """First trial's start to last trial's commit, from the results store: the engine's share."""
    con = sqlite3.connect(folder / "results.sqlite")
    try:
        ((first, last),) = con.execute("SELECT MIN(started_at), MAX(recorded_at) FROM trials")
    finally:
        con.close()
    return (datetime.fromisoformat(last) - datetime.fromisoformat(first)).total_seconds()


def _side_by_side(cmd: list[str], cwd: Path) -> float:
    """Two copies of `cmd` at once: what the machine gives two processes right now."""
    t0 = time.perf_counter()
    procs = [
        subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for _ in range(2)
    ]
    for p in procs:
        p.wait()
    return time.perf_counter() - t0


CPU: dict[str, list[float]] = {}  # CPU seconds of each run (the process and every child it waited for)


def _wall(cmd: list[str], cwd: Path, name: str = "") -> float:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    done = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd[:6])}…: exit {done.returncode}\n{done.stderr[-2000:]}")
    if name:
        used = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        CPU.setdefault(name, []).append(used)
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=60)
    ap.add_argument("--distance-mm", type=float, default=2300.0)
    ap.add_argument("--repeat", type=int, default=5, help="rounds: N runs of each, interleaved")
    ap.add_argument("--budget", type=int, default=16, help="find-phase trials")
    a = ap.parse_args()
    step = 360.0 / a.trials
    py = sys.executable
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        physics_cmd = [py, "-c", PHYSICS.format(step=step, dist=a.distance_mm / 1000.0)]
        half_cmd = [py, "-c", PHYSICS.format(step=2 * step, dist=a.distance_mm / 1000.0)]
        sweep = [
            py, "-m", "crawler", "sweep-phase", "--spine", "spring", "--stiffness", "7.54",
            "--phases", f"0:360:{step:g}", "--rerun", "off", "--json",
            "--set", f"trial.distance_mm={a.distance_mm:g}",
        ]  # fmt: skip
        find = [
            py, "-m", "crawler", "find-phase", "--spine", "spring", "--stiffness", "7.54", "--budget",
            str(a.budget), "--rerun", "off", "--json", "--set", f"trial.distance_mm={a.distance_mm:g}",
        ]  # fmt: skip
        times: dict[str, list[float]] = {}
        for i in range(a.repeat):  # interleaved, so a neighbour's load falls on every figure alike
            runs = {
                "physics": physics_cmd,
                "sweep, 1 worker": [*sweep, "--workers", "1", "--out", str(work / f"s1-{i}")],
                "sweep, 2 workers": [*sweep, "--workers", "2", "--out", str(work / f"s2-{i}")],
                "find-phase, 1 worker": [*find, "--workers", "1", "--out", str(work / f"f1-{i}")],
                "find-phase, 2 workers": [*find, "--workers", "2", "--out", str(work / f"f2-{i}")],
            }
            for name, cmd in runs.items():
                times.setdefault(name, []).append(_wall(cmd, work, name))
            # the machine's own parallelism: half the crawls in each of two processes at once
            times.setdefault("physics, 2 processes", []).append(_side_by_side(half_cmd, work))
            for w in (1, 2):
                times.setdefault(f"  trials only, {w} w.", []).append(_span(work / f"s{w}-{i}"))
        best = {k: min(v) for k, v in times.items()}
    print(f"{a.trials} trials of {a.distance_mm:g} mm, best of {a.repeat} rounds, {os.cpu_count()} cores")
    for name, t in best.items():
        print(f"  {name:<24} {t:6.2f} s")
    physics, one, two = best["physics"], best["sweep, 1 worker"], best["sweep, 2 workers"]
    pairs = sorted(s / p for s, p in zip(times["sweep, 1 worker"], times["physics"], strict=True))
    print(
        f"campaign / physics (goal ≤ 1.2):         {statistics.median(pairs):.2f} median of "
        f"{len(pairs)} rounds ({pairs[0]:.2f}–{pairs[-1]:.2f}); of the best runs {one / physics:.2f}"
    )
    print(f"1 worker / 2 workers (goal near 2):       {one / two:.2f}")
    print(f"  what the machine gives 2 processes now: {physics / best['physics, 2 processes']:.2f}")
    print(
        "  the trials alone, 1 / 2 workers:        "
        f"{best['  trials only, 1 w.'] / best['  trials only, 2 w.']:.2f}"
    )
    print(
        f"find-phase 1 / 2 workers, budget {a.budget}:  "
        f"{best['find-phase, 1 worker'] / best['find-phase, 2 workers']:.2f}"
    )
    # CPU time is what steal from a busy hypervisor or a neighbour does not inflate (the campaign's
    # includes its report worker, which runs beside it on another core)
    cpu = {k: min(v) for k, v in CPU.items()}
    cpu_ratio = statistics.median(s / p for s, p in zip(CPU["sweep, 1 worker"], CPU["physics"], strict=True))
    print(f"  the same in CPU time (median):          {cpu_ratio:.2f}")
    summary = {
        "seconds": best,
        "cpu_seconds": cpu,
        "campaign_over_physics": statistics.median(pairs),
        "campaign_over_physics_rounds": pairs,
        "campaign_over_physics_best": one / physics,
        "campaign_over_physics_cpu": cpu_ratio,
        "speedup_2_workers": one / two,
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
