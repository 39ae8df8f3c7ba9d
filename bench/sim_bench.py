"""Speed of the pymunk crawler on one core: bare ``space.step`` versus the model's full trial loop.

    python bench/sim_bench.py [--repeats N] [--json]

Bare stepping steps the very scene a trial builds (same bodies, joints and solver iterations) with
``space.step`` and nothing else. The trial loop is `sim.run_crawl`: setpoints from the waveform, stepping
with the servos' constant-voltage limits applied, every step recorded into numpy arrays, and the
trial's summary. Best of N repeats for each, interleaved (bare, trial, block, bare, …), so that a
change in the machine's load during the run falls on every figure alike and the ratio compares like
with like on a noisy machine.
Targets (issue 3): trial loop ≤ 1.2 × bare stepping; one ~17 s trial at 1 ms steps under 0.3 s.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import numpy as np

import sim


def _best(fn: Callable[[], object], repeats: int) -> float:
    return _best_interleaved({"fn": fn}, repeats)["fn"]


def _best_interleaved(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Best of `repeats` for each, run in turn (a, b, c, a, b, c, …)."""
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    params = sim.SimParams()
    spine: sim.Spine = "spring"
    k = 7.54
    probe = sim.run_crawl(params, spine=spine, stiffness_n_per_mm=k)
    n_steps = probe.block.time_s.size  # exactly the steps one trial takes
    sim_time_s = n_steps * params.dt_s

    def bare() -> None:
        model = sim.CrawlerSim(params, spine=spine, stiffness_n_per_mm=k)
        space = model.space
        dt = params.dt_s
        for _ in range(n_steps):
            space.step(dt)

    def trial() -> None:
        sim.run_crawl(params, spine=spine, stiffness_n_per_mm=k)

    t_setpoints = (np.arange(n_steps, dtype=np.float64) + 1) * params.dt_s
    sp = sim.setpoints(
        t_setpoints,
        frequency_hz=sim.DEFAULT_FREQUENCY_HZ,
        amplitude_m=sim.DEFAULT_AMPLITUDE_M,
        phase_deg=180.0,
    )

    def block() -> None:
        sim.CrawlerSim(params, spine=spine, stiffness_n_per_mm=k).step_block(sp)

    for fn in (bare, trial, block):  # warm up
        fn()
    best = _best_interleaved({"bare": bare, "trial": trial, "block": block}, args.repeats)
    t_bare, t_trial, t_block = best["bare"], best["trial"], best["block"]
    rigid = sim.run_crawl(params, spine="rigid")
    t_rigid = _best(lambda: sim.run_crawl(params, spine="rigid"), args.repeats)
    out = {
        "steps": n_steps,
        "simulated_s": round(sim_time_s, 3),
        "bare_space_step_s": t_bare,
        "bare_steps_per_s": n_steps / t_bare,
        "trial_loop_s": t_trial,
        "step_block_only_s": t_block,
        "ratio_trial_to_bare": t_trial / t_bare,
        "ratio_block_to_bare": t_block / t_bare,
        "rigid_trial_simulated_s": rigid.time_s,
        "rigid_trial_wall_s": t_rigid,
        "fast_path": sim.CrawlerSim().fast,
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return
    print(
        f"scene: {spine} spine {k} N/mm, {params.solver_iterations} solver iterations,"
        f" dt {params.dt_s * 1e3:g} ms, fast path {out['fast_path']}"
    )
    print(f"one trial: {n_steps} steps = {sim_time_s:.2f} s simulated (best of {args.repeats})")
    print(f"bare space.step        {t_bare:7.4f} s   ({n_steps / t_bare:,.0f} steps/s)")
    print(f"full trial loop        {t_trial:7.4f} s   (run_crawl: setpoints, steps, every step recorded)")
    print(f"  of which step_block  {t_block:7.4f} s")
    print(f"ratio trial / bare     {t_trial / t_bare:7.3f}   (target ≤ 1.2)")
    print(f"rigid trial            {t_rigid:7.4f} s wall for {rigid.time_s:.2f} s simulated (target < 0.3 s)")


if __name__ == "__main__":
    main()
