"""What a rerun recording adds to a sim trial: the trial alone, the trial then its recording to a
file, and their ratio (medians over repetitions, interleaved in one run so that both see the same
machine). The budget is a ratio under 1.10; the exit status checks it on 1 + recording / trial,
the steadier of the two estimates (the recording is timed on its own as well).

    python bench/rerun_bench.py [--reps N] [--max-rate-hz HZ | --every-sample] [--spine …]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import rerun as rr

from crawler.wiring import open_robot
from trials.layout import Geometry, set_sinks_with_layout
from trials.recording import APPLICATION_ID, DEFAULT_MAX_RATE_HZ, record_trial
from trials.spec import TrialSpec
from trials.trial import TrialResult, run_trial

BUDGET_RATIO = 1.10


def _trial(spec: TrialSpec) -> TrialResult:
    with open_robot("sim") as robot:
        return run_trial(robot, spec)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=15, help="repetitions of each (default 15)")
    ap.add_argument("--spine", choices=("rigid", "spring"), default="spring")
    ap.add_argument("--stiffness", type=float, default=7.54, help="N/mm, for a spring spine")
    rate = ap.add_mutually_exclusive_group()
    rate.add_argument("--max-rate-hz", type=float, default=DEFAULT_MAX_RATE_HZ, help="series rate cap")
    rate.add_argument("--every-sample", action="store_true", help="record every telemetry sample")
    args = ap.parse_args(argv)
    spec = TrialSpec(
        spine=args.spine, stiffness_n_per_mm=args.stiffness if args.spine == "spring" else None, seed=1
    )
    max_rate_hz = None if args.every_sample else args.max_rate_hz

    with tempfile.TemporaryDirectory(prefix="rerun-bench-") as tmp:
        out = Path(tmp)
        warm = _trial(spec)  # imports, caches, rerun's first-use set-up: not what a trial costs
        record_trial(warm, out / "warm.rrd", max_rate_hz=max_rate_hz)
        bare_s: list[float] = []
        recorded_s: list[float] = []
        record_only_s: list[float] = []
        layout_s: list[float] = []
        size_b = 0
        for i in range(args.reps):
            t0 = time.perf_counter()
            _trial(spec)
            bare_s.append(time.perf_counter() - t0)

            t0 = time.perf_counter()
            result = _trial(spec)
            t1 = time.perf_counter()
            path = record_trial(result, out / f"trial-{i}.rrd", max_rate_hz=max_rate_hz)
            t2 = time.perf_counter()
            recorded_s.append(t2 - t0)
            record_only_s.append(t2 - t1)
            size_b = path.stat().st_size if path is not None else 0

            # the part of a recording that is its layout (the blueprint every .rrd carries)
            stream = rr.RecordingStream(APPLICATION_ID)
            t0 = time.perf_counter()
            sink = [rr.FileSink(out / f"layout-{i}.rrd")]
            set_sinks_with_layout(
                stream, sink, APPLICATION_ID, Geometry(), 1.0 / spec.frequency_hz, spec.amplitude_mm
            )
            layout_s.append(time.perf_counter() - t0)
            stream.disconnect()

    bare, recorded, rec, layout = (
        statistics.median(x) for x in (bare_s, recorded_s, record_only_s, layout_s)
    )
    ratio = recorded / bare
    rate_text = "every sample" if max_rate_hz is None else f"series ≤ {max_rate_hz:g} Hz"
    print(f"sim trial ({spec.case_name}), {len(warm.telemetry)} samples; recording: {rate_text}")
    print(f"  trial alone            {bare * 1e3:8.1f} ms   (median of {args.reps})")
    print(f"  trial + recording      {recorded * 1e3:8.1f} ms")
    print(f"  recording alone        {rec * 1e3:8.1f} ms   ({rec / bare * 100:.1f} % of the trial)")
    print(f"  of which the layout    {layout * 1e3:8.1f} ms")
    print(f"  ratio                  {ratio:8.3f}      (with / without; budget < {BUDGET_RATIO:.2f})")
    print(f"  1 + recording / trial  {1 + rec / bare:8.3f}")
    print(f"  file                   {size_b / 1e6:8.2f} MB")
    return 0 if 1 + rec / bare < BUDGET_RATIO else 1


if __name__ == "__main__":
    sys.exit(main())
