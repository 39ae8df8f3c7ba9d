"""The studies behind docs/sim.md: stiffness and frequency sweeps, phase sweep, resolution, servo limits.

    python bench/sim_plots.py [--out docs] [--quick]

Writes docs/sim_stiffness.png, sim_frequency.png, sim_phase.png, sim_servo.png, sim_mechanism.png and
prints every figure quoted in the documentation. One core, about a minute.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import matplotlib.ticker
import numpy as np

import sim
from sim import DEFAULT_FREQUENCY_HZ as F0
from sim import SimParams, run_crawl

PAPER = {7.54: 8.05, 16.42: 6.05, 3.60: 1.20, None: 0.0, 0.51: -1.83}
TABLE3_SPRINGS = {
    0.51: "linear, very soft",
    3.60: "linear, soft",
    7.54: "linear, normal",
    16.42: "linear, hard",
}
RIGID_COLOR, SPRING_COLOR = "#555555", "#d62728"  # the same spine has the same colour in every plot
CASES: list[float | None] = [7.54, 16.42, 3.60, None, 0.51]


def t_of(k: float | None, params: SimParams | None = None, **kw: float | int | None) -> float:
    spine: sim.Spine = "rigid" if k is None else "spring"
    t = run_crawl(params, spine=spine, stiffness_n_per_mm=k, **kw).time_s  # type: ignore[arg-type]
    return math.inf if math.isnan(t) else t


def improvements(times: dict[float | None, float]) -> dict[float | None, float]:
    rigid = times[None]
    return {k: 100.0 * (rigid - t) / rigid for k, t in times.items()}


def table3(seeds: list[int | None], **kw: float | int | None) -> dict[float | None, float]:
    return {k: float(np.mean([t_of(k, None, seed=s, **kw) for s in seeds])) for k in CASES}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs")
    ap.add_argument("--quick", action="store_true", help="coarser grids")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(exist_ok=True)
    n_rep = 3 if args.quick else 10

    # ---------------------------------------------------------------- Table 3 and resolution
    print("== Table 3 (mean of seeds 1..3, the paper's three repetitions)")
    t3 = table3([1, 2, 3])
    imp = improvements(t3)
    for k in CASES:
        name = "rigid" if k is None else f"{k:5.2f} N/mm"
        print(
            f"  {name:11s} t {t3[k]:6.2f} s  impr {imp[k]:+6.2f} %  paper {PAPER[k]:+6.2f} %"
            f"  error {imp[k] - PAPER[k]:+5.2f} pp"
        )
    tn = table3([None])
    imp_n = improvements(tn)
    print(
        "  nominal (seed None): " + ", ".join(f"{imp_n[k]:+.2f}" for k in CASES) + f"  rigid {tn[None]:.2f} s"
    )

    print(f"== resolution: improvement over {n_rep} single repetitions (seeds 1..{n_rep})")
    per_seed = [improvements({k: t_of(k, seed=s) for k in CASES}) for s in range(1, n_rep + 1)]
    for k in CASES:
        vals = np.array([d[k] for d in per_seed])
        print(
            f"  {k!s:6s} mean {vals.mean():+6.2f}  sd {vals.std(ddof=1):5.2f}"
            f"  range {vals.min():+6.2f}..{vals.max():+6.2f}"
        )
    gap = np.array([d[7.54] - d[16.42] for d in per_seed])
    print(f"  case1 − case2: mean {gap.mean():+.2f} pp, sd {gap.std(ddof=1):.2f}, min {gap.min():+.2f}")
    print("== resolution: improvement over ±5 % of drive frequency (nominal)")
    fac5 = [0.95, 0.975, 1.0, 1.025, 1.05]
    per_f = [improvements({k: t_of(k, frequency_hz=F0 * f) for k in CASES}) for f in fac5]
    for k in CASES:
        vals = np.array([d[k] for d in per_f])
        print(f"  {k!s:6s} " + " ".join(f"{v:+6.2f}" for v in vals) + f"   spread {np.ptp(vals):.2f} pp")

    # ---------------------------------------------------------------- stiffness sweep
    ks = np.geomspace(0.3, 100.0, 12 if args.quick else 24)
    seeds: list[int | None] = [None, 1, 2, 3]
    tk = np.array([[t_of(float(k), seed=s) for s in seeds] for k in ks])
    tr = np.array([t_of(None, seed=s) for s in seeds])
    fig, ax = plt.subplots(figsize=(8, 4.6))
    ax.semilogx(
        ks,
        tk.mean(axis=1),
        "o-",
        color=SPRING_COLOR,
        label=f"spring, mean of {len(seeds)} runs (nominal, seeds 1–3)",
    )
    ax.fill_between(
        ks, tk.min(axis=1), tk.max(axis=1), color=SPRING_COLOR, alpha=0.2, label="spring, range of the runs"
    )
    ax.axhline(
        tr.mean(),
        color=RIGID_COLOR,
        ls="--",
        label=f"rigid, mean of the same {len(seeds)} runs: {tr.mean():.2f} s",
    )
    top = ax.get_ylim()[1]
    for k, name in TABLE3_SPRINGS.items():  # the paper's springs, named as its Table 3 names them
        ax.axvline(k, color="grey", lw=0.7, ls=":")
        ax.text(k, top, f" {name}\n {k:g} N/mm", rotation=90, va="top", ha="right", fontsize=7, color="0.3")
    ax.set_xlabel("spine stiffness (N/mm)")
    ax.set_ylabel(f"crawl time over {sim.DEFAULT_DISTANCE_M * 1e3:.0f} mm (s)")
    ax.set_title("Crawl time against spine stiffness (sim defaults, 180°); dotted: Table 3's springs")
    ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.legend(fontsize=8, loc="center right")
    fig.tight_layout()
    fig.savefig(out / "sim_stiffness.png", dpi=110)
    plt.close(fig)
    best = ks[int(np.argmin(tk.mean(axis=1)))]
    print(
        f"== stiffness sweep: best {best:.2f} N/mm ({tk.mean(axis=1).min():.2f} s), rigid {tr.mean():.2f} s"
    )
    faster = ks[tk.mean(axis=1) < tr.mean()]
    print(f"  faster than rigid from {faster.min():.2f} to {faster.max():.2f} N/mm (grid)")
    for k, t in zip(ks, tk.mean(axis=1), strict=True):
        print(f"  {k:7.2f} N/mm  {t:6.2f} s  {100 * (tr.mean() - t) / tr.mean():+5.2f} %")

    # ---------------------------------------------------------------- frequency sweep
    facs = np.linspace(0.8, 1.2, 9 if args.quick else 17)
    tf = {k: np.array([t_of(k, frequency_hz=F0 * f) for f in facs]) for k in CASES}
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for k in CASES:
        lab = "rigid" if k is None else f"{k} N/mm"
        a1.plot(facs * F0, tf[k], "o-", ms=3, label=lab)
        a2.plot(facs * F0, 100 * (tf[None] - tf[k]) / tf[None], "o-", ms=3, label=lab)
    for a in (a1, a2):
        a.axvspan(0.9 * F0, 1.1 * F0, color="grey", alpha=0.12)
        a.set_xlabel("drive frequency (Hz)")
        a.legend(fontsize=8)
    a1.set_ylabel("crawl time (s)")
    a2.set_ylabel("improvement over rigid (%)")
    fig.suptitle("Table 3 cases against drive frequency (shaded: 0.9–1.1× the default)")
    fig.tight_layout()
    fig.savefig(out / "sim_frequency.png", dpi=110)
    plt.close(fig)
    print("== frequency sweep (improvement %, nominal)")
    for i, f in enumerate(facs):
        row = {k: 100 * (tf[None][i] - tf[k][i]) / tf[None][i] for k in CASES}
        ok = row[3.60] > 0 and row[3.60] < min(row[7.54], row[16.42]) and row[0.51] < 0
        print(
            f"  {f:5.3f}× {f * F0:5.3f} Hz  rigid {tf[None][i]:6.2f} s  "
            + " ".join(f"{row[k]:+6.2f}" for k in CASES)
            + ("  ok" if ok else "  --")
        )
    print("== optimum stiffness against frequency")
    kk = np.geomspace(2.0, 40.0, 10 if args.quick else 16)
    for f in (0.9, 0.95, 1.0, 1.05, 1.1):
        tt = [t_of(float(k), frequency_hz=F0 * f) for k in kk]
        print(f"  {f:4.2f}×: best {kk[int(np.argmin(tt))]:6.2f} N/mm")

    # ---------------------------------------------------------------- phase sweep
    phases = np.arange(0.0, 360.0, 15.0)
    fig, ax = plt.subplots(figsize=(8, 4.6))
    print("== phase sweep (time s)")
    for k in (None, 7.54):
        tp = np.array([t_of(k, phase_deg=float(p), timeout_s=60.0) for p in phases])
        color = RIGID_COLOR if k is None else SPRING_COLOR
        label = "rigid" if k is None else f"linear, normal ({k} N/mm)"
        ax.plot(phases, tp, "o-", color=color, label=label)
        i = int(np.argmin(tp))
        ax.plot(phases[i], tp[i], "*", ms=14, color=color, label=f"fastest, {label}: {phases[i]:.0f}°")
        print(
            f"  {k!s:5s} best {phases[int(np.argmin(tp))]:.0f}°  "
            + " ".join(f"{p:.0f}:{t:.2f}" for p, t in zip(phases, tp, strict=True))
        )
    ax.axvline(180.0, color="k", ls=":", lw=1.0, label="the paper's best phase, 180°")
    ax.set_xlabel("phase difference, front minus rear slider (°)")
    ax.set_ylabel(f"crawl time over {sim.DEFAULT_DISTANCE_M * 1e3:.0f} mm (s)")
    ax.set_xticks(np.arange(0, 361, 45))
    ax.legend(fontsize=8)
    ax.set_title("Phase sweep, 15° steps: one run per phase, nominal parameters (no repetition scatter)")
    fig.tight_layout()
    fig.savefig(out / "sim_phase.png", dpi=110)
    plt.close(fig)

    # ---------------------------------------------------------------- slip, servo and mechanism
    print("== foot slip over the course (mm, rear + front), seeds None,1,2,3")
    for k in CASES:
        spine: sim.Spine = "rigid" if k is None else "spring"
        sl = [run_crawl(spine=spine, stiffness_n_per_mm=k, seed=s).slip_m * 1e3 for s in (None, 1, 2, 3)]
        tot = [float(x.sum()) for x in sl]
        print(f"  {k!s:5s} " + " ".join(f"{t:.2f}" for t in tot) + f"   mean {np.mean(tot):.2f}")
    print("== servo at the defaults")
    p = SimParams()
    for k in (None, 7.54):
        spine = "rigid" if k is None else "spring"
        r = run_crawl(spine=spine, stiffness_n_per_mm=k)
        v = np.gradient(r.block.position_m, p.dt_s, axis=0)
        c = p.servo_stall_force_n / p.servo_no_load_speed_m_per_s
        margin = p.servo_stall_force_n - c * np.abs(v) - np.abs(r.block.force_n)
        print(
            f"  {k!s:5s} peak force {r.peak_force_n.max():.2f} N, peak slide speed {np.abs(v).max():.3f} m/s,"
            f" min margin to the line {margin.min():.2f} N,"
            f" on the line {100 * r.saturated_fraction:.1f} % of steps,"
            f" mean |I| {r.mean_abs_current_a.mean():.3f} A, energy {r.energy_j:.1f} J"
        )
    stalls = [40.0, 20.0, 12.0, 8.0, 6.0, 4.0, 3.0]
    rows = []
    for fs in stalls:
        q = p.replace(servo_stall_force_n=fs)
        rr = run_crawl(q, spine="rigid", timeout_s=80.0)
        rs = run_crawl(q, spine="spring", stiffness_n_per_mm=7.54, timeout_s=80.0)
        rows.append((fs, rr.time_s, rs.time_s, rr.saturated_fraction, rs.saturated_fraction))
        print(
            f"  stall {fs:5.1f} N: rigid {rr.time_s:6.2f} s ({100 * rr.saturated_fraction:4.1f} % on line),"
            f" 7.54 {rs.time_s:6.2f} s ({100 * rs.saturated_fraction:4.1f} %),"
            f" improvement {100 * (rr.time_s - rs.time_s) / rr.time_s:+.2f} %"
        )
    fig, ax = plt.subplots(figsize=(8, 4.6))
    arr = np.array(rows)
    ax.plot(arr[:, 0], arr[:, 1], "o-", color=RIGID_COLOR, label="rigid")
    ax.plot(arr[:, 0], arr[:, 2], "s-", color=SPRING_COLOR, label="linear, normal (7.54 N/mm)")
    for fs, t_r, t_s, sat_r, sat_s in rows:  # how often each run's servos sat on their limit line
        upper = t_r >= t_s  # the higher point's label above it, the lower one's below
        for t, sat, color, up in ((t_r, sat_r, RIGID_COLOR, upper), (t_s, sat_s, SPRING_COLOR, not upper)):
            ax.annotate(
                f"{100 * sat:.0f} %",
                (fs, t),
                textcoords="offset points",
                xytext=(0, 8 if up else -14),
                ha="center",
                fontsize=7,
                color=color,
            )
    ax.set_xscale("log")
    ax.set_xticks(stalls, [f"{fs:g}" for fs in stalls])
    ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    ax.set_xlabel(
        f"servo stall force (N); no-load speed fixed at {p.servo_no_load_speed_m_per_s * 1e3:.0f} mm/s"
    )
    ax.set_ylabel(f"crawl time over {sim.DEFAULT_DISTANCE_M * 1e3:.0f} mm (s)")
    ax.set_title(
        "Servo strength: crawl time against stall force at constant voltage\n"
        "(labels: % of time steps a servo is held to its force–speed line)",
        fontsize=10,
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "sim_servo.png", dpi=110)
    plt.close(fig)

    fig, axs = plt.subplots(3, 1, figsize=(8.5, 7.5), sharex=True)
    for k in (None, 7.54):  # one colour per spine in every panel; rear solid, front dashed
        spine = "rigid" if k is None else "spring"
        r = run_crawl(spine=spine, stiffness_n_per_mm=k)
        b = r.block
        sel = (b.time_s > 8.0) & (b.time_s < 9.4)
        vx_mm_s = np.gradient(b.body_x_m[:, 0], p.dt_s) * 1e3
        lab = "rigid" if k is None else f"linear, normal ({k} N/mm)"
        color = RIGID_COLOR if k is None else SPRING_COLOR
        axs[0].plot(b.time_s[sel], vx_mm_s[sel], color=color, label=lab)
        axs[1].plot(b.time_s[sel], b.spring_deflection_m[sel] * 1e3, color=color, label=lab)
        slip = (b.foot_slip_m[sel] - b.foot_slip_m[sel][0]) * 1e3
        axs[2].plot(b.time_s[sel], slip[:, 0], color=color, label=f"rear foot, {lab}")
        axs[2].plot(b.time_s[sel], slip[:, 1], color=color, ls="--", label=f"front foot, {lab}")
    stroke = 4 * sim.DEFAULT_AMPLITUDE_M * F0
    axs[0].axhline(stroke * 1e3, color="k", ls=":", label=f"stroke speed 4·A·f = {stroke * 1e3:.0f} mm/s")
    axs[0].set_ylabel("rear body speed (mm/s)")
    axs[1].set_ylabel("spine deflection (mm)")
    axs[2].set_ylabel("foot slip since 8 s (mm)")
    axs[2].set_xlabel("time since the trial's start (s)")
    for a, where in zip(axs, ("upper right", "upper right", "upper left"), strict=True):
        a.legend(fontsize=8, loc=where)
        a.grid(True, alpha=0.3)
    fig.suptitle("Mechanism over three strokes (8.0–9.4 s): body speed, spine ringing, foot slip")
    fig.tight_layout()
    fig.savefig(out / "sim_mechanism.png", dpi=110)
    plt.close(fig)
    rig = run_crawl(spine="rigid")
    spr = run_crawl(spine="spring", stiffness_n_per_mm=7.54)
    print(
        f"== mechanism: stroke speed 4Af = {stroke:.4f} m/s; mean speed rigid {rig.mean_speed_m_per_s:.4f}"
        f" ({rig.mean_speed_m_per_s / stroke:.2f}×), 7.54 {spr.mean_speed_m_per_s:.4f}"
        f" ({spr.mean_speed_m_per_s / stroke:.2f}×)"
    )
    p0 = SimParams()
    m_red = (p0.rear_mass_kg * p0.front_mass_kg) / (p0.rear_mass_kg + p0.front_mass_kg)
    for k in (0.51, 3.60, 7.54, 16.42):
        fn = math.sqrt(k * 1000 / m_red) / (2 * math.pi)
        print(
            f"  {k:5.2f} N/mm: spine natural frequency {fn:5.2f} Hz = {fn / F0:4.1f}× drive,"
            f" damping ratio {p0.spine_damping_n_s_per_m / (2 * math.sqrt(k * 1000 * m_red)):.3f}"
        )
    print("== sensitivity of Table 3 to single parameters (±10 %), nominal: improvements of the 5 cases")
    for key in (
        "mu_forward",
        "mu_backward",
        "foot_preload_n",
        "rolling_resistance",
        "spine_damping_n_s_per_m",
        "rear_mass_kg",
        "front_mass_kg",
    ):
        for fac in (0.9, 1.1):
            q = p0.replace(**{key: getattr(p0, key) * fac})
            d = improvements({k: t_of(k, q) for k in CASES})
            order = all(d[CASES[i]] > d[CASES[i + 1]] for i in range(4))
            print(
                f"  {key:24s} ×{fac:3.1f}: "
                + " ".join(f"{d[k]:+6.2f}" for k in CASES)
                + ("  order ok" if order else "  order broken")
            )


if __name__ == "__main__":
    main()
