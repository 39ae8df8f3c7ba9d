"""Speed of the 2D crawler (sim.model=2d) on one core, against bare stepping and the line model.

    python bench/sim2d_bench.py [--repeats N] [--json]

Bare stepping steps the very scene a 2D trial builds (same bodies, shapes, joints, solver passes)
with ``space.step`` and nothing else. The trial loop is `sim.run_crawl` on the 2D model: setpoints,
stepping with the servos' torque–speed line and the wedges' caps set from the preload springs, the
wheels' rolling caps from their contacts, every step recorded, the summary. Best of N for each, interleaved.
Targets (issue 12): trial loop ≤ 1.3 × bare stepping; a 17 s 2D trial well under 2 s. Also printed:
a 2D trial against a line-model trial, and how far the wedge caps' normal force (from the preload
spring) is from the foot's contact normal force, step by step.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import numpy as np

import sim


def _best_interleaved(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Best of `repeats` for each, run in turn (a, b, c, a, b, c, …) so that a change in the machine's
    load during the run hits every measurement alike, and the ratios compare like with like."""
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t0)
    return best


def cap_error(params: sim.SimParams, n_steps: int = 3000) -> dict[str, float]:
    """Wedge caps' N (preload spring, before each step) against the feet's contact N (after it)."""
    model = sim.CrawlerSim2D(params, spine="spring", stiffness_n_per_mm=7.54)
    t = (np.arange(n_steps, dtype=np.float64) + 1) * params.dt_s
    sp = sim.setpoints(
        t, frequency_hz=sim.DEFAULT_FREQUENCY_HZ, amplitude_m=sim.DEFAULT_AMPLITUDE_M, phase_deg=180.0
    )
    est = np.empty((n_steps, 2))
    contact = np.empty((n_steps, 2))
    for i in range(n_steps):
        blk = model.step_block(sp[i : i + 1])
        est[i] = blk.foot_normal_n[0]
        contact[i] = model.contact_normal_n()[:2]
    sel = slice(500, None)  # after the soft start
    err = est[sel] - contact[sel]
    return {
        "contact_n_mean": float(np.mean(contact[sel])),
        "contact_n_min": float(np.min(contact[sel])),
        "contact_n_max": float(np.max(contact[sel])),
        "cap_error_rms_n": float(np.sqrt(np.mean(err**2))),
        "cap_error_max_n": float(np.max(np.abs(err))),
        "cap_error_rms_rel": float(np.sqrt(np.mean(err**2)) / np.mean(contact[sel])),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    params = sim.SimParams(model=sim.SimModel.TWO_D)
    line = sim.SimParams()
    spine: sim.Spine = "spring"
    k = 7.54
    probe = sim.run_crawl(params, spine=spine, stiffness_n_per_mm=k)
    n_steps = probe.block.time_s.size
    dt = params.dt_s

    def bare() -> None:
        space = sim.CrawlerSim2D(params, spine=spine, stiffness_n_per_mm=k).space
        for _ in range(n_steps):
            space.step(dt)

    def trial() -> None:
        sim.run_crawl(params, spine=spine, stiffness_n_per_mm=k)

    def line_trial() -> None:
        sim.run_crawl(line, spine=spine, stiffness_n_per_mm=k)

    rigid = sim.run_crawl(params, spine="rigid")

    def rigid_trial() -> None:
        sim.run_crawl(params, spine="rigid")

    for fn in (bare, trial, line_trial):  # warm up
        fn()
    best = _best_interleaved(
        {"bare": bare, "trial": trial, "line": line_trial, "rigid": rigid_trial}, args.repeats
    )
    t_bare, t_trial, t_line, t_rigid = best["bare"], best["trial"], best["line"], best["rigid"]
    caps = cap_error(params)
    out = {
        "steps": n_steps,
        "simulated_s": round(n_steps * dt, 3),
        "bodies": len(sim.CrawlerSim2D(params).space.bodies),
        "bare_space_step_s": t_bare,
        "bare_steps_per_s": n_steps / t_bare,
        "trial_loop_s": t_trial,
        "ratio_trial_to_bare": t_trial / t_bare,
        "line_trial_s": t_line,
        "ratio_2d_to_line": t_trial / t_line,
        "rigid_trial_simulated_s": rigid.time_s,
        "rigid_trial_wall_s": t_rigid,
        "fast_path": sim.CrawlerSim2D(params).fast,
        **caps,
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return
    print(
        f"2D scene: {out['bodies']} bodies, {spine} spine {k} N/mm, {params.solver_iterations_2d} solver"
        f" iterations, dt {dt * 1e3:g} ms, fast path {out['fast_path']}"
    )
    print(f"one trial: {n_steps} steps = {n_steps * dt:.2f} s simulated (best of {args.repeats})")
    print(f"bare space.step        {t_bare:7.4f} s   ({n_steps / t_bare:,.0f} steps/s)")
    print(f"full 2D trial loop     {t_trial:7.4f} s   (run_crawl, sim.model=2d)")
    print(f"ratio trial / bare     {t_trial / t_bare:7.3f}   (target ≤ 1.3)")
    print(f"line-model trial       {t_line:7.4f} s   (2D / line = {t_trial / t_line:.2f})")
    print(
        f"rigid 2D trial         {t_rigid:7.4f} s wall for {rigid.time_s:.2f} s simulated"
        " (target well under 2 s)"
    )
    print(
        f"wedge cap N vs contact N: contact {caps['contact_n_mean']:.2f} N"
        f" ({caps['contact_n_min']:.2f}…{caps['contact_n_max']:.2f}),"
        f" error rms {1e3 * caps['cap_error_rms_n']:.2f} mN ({100 * caps['cap_error_rms_rel']:.3f} %),"
        f" max {1e3 * caps['cap_error_max_n']:.2f} mN"
    )


if __name__ == "__main__":
    main()
