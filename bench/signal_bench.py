"""SIGTERM at random moments of a campaign: does every one stop it, at once, with its report?

    python bench/signal_bench.py [--runs 100] [--seed 1]

Each run is `crawler table3 --reps 50 --workers 1 --rerun off --set trial.distance_mm=100` on the
sim, sent SIGTERM at a random moment of its trials (0 to 1.5 s after its results store appears).
Prints how many exited 130, the time from the signal to the exit (median and worst), how many left
the report of what finished (table.md) and a store with their finished trials, and how many
printed a dropped exception ("Exception ignored …"). The test suite runs four of these
(tests/test_signals.py).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.test_signals import sigterm_campaigns


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        runs = sigterm_campaigns(Path(tmp), a.runs, a.seed)
    exits = [float(r["exit_s"]) for r in runs]
    summary = {
        "runs": len(runs),
        "exit_130": sum(r["code"] == 130 for r in runs),
        "other_exits": sorted({int(r["code"]) for r in runs if r["code"] != 130}),
        "exit_s_median": statistics.median(exits),
        "exit_s_max": max(exits),
        "within_1s": sum(t < 1.0 for t in exits),
        "with_report": sum(bool(r["report"]) for r in runs),
        "trials_kept_min_max": [min(int(r["rows"]) for r in runs), max(int(r["rows"]) for r in runs)],
        "dropped_exceptions": sum(bool(r["dropped"]) for r in runs),
    }
    print(f"{summary['exit_130']} of {summary['runs']} exited 130; {summary['within_1s']} within 1 s")
    print(f"signal to exit: median {summary['exit_s_median']:.3f} s, worst {summary['exit_s_max']:.3f} s")
    print(f"{summary['with_report']} left table.md; trials kept per run {summary['trials_kept_min_max']}")
    print(f"dropped exceptions printed: {summary['dropped_exceptions']}")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
