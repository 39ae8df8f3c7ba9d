"""The studies behind the 2D section of docs/sim.md: Table 3 and phase against the line model, the
flat-floor differences, slope and terrain.

    python bench/sim2d_plots.py [--out docs] [--quick]

Writes docs/sim2d_table3.png, sim2d_phase.png, sim2d_flat.png, sim2d_slope.png and sim2d_terrain.png
and prints every figure the documentation quotes. One core, a few minutes (--quick: coarser grids).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import sim
from sim import CrawlResult, SimModel, SimParams, run_crawl

PAPER = {7.54: 8.05, 16.42: 6.05, 3.60: 1.20, None: 0.0, 0.51: -1.83}
CASES: list[float | None] = [7.54, 16.42, 3.60, None, 0.51]
LINE = SimParams()
TWO_D = SimParams(model=SimModel.TWO_D)


def crawl(params: SimParams, k: float | None, **kw: object) -> CrawlResult:
    spine: sim.Spine = "rigid" if k is None else "spring"
    return run_crawl(params, spine=spine, stiffness_n_per_mm=k, **kw)  # type: ignore[arg-type]


def t_of(params: SimParams, k: float | None, **kw: object) -> float:
    t = crawl(params, k, **kw).time_s
    return math.inf if math.isnan(t) else t


def improvements(times: dict[float | None, float]) -> dict[float | None, float]:
    return {k: 100.0 * (times[None] - t) / times[None] for k, t in times.items()}


def name_of(k: float | None) -> str:
    return "rigid" if k is None else f"{k:g} N/mm"


def table3_study(out: Path) -> None:
    print("== Table 3: line model vs 2D model (nominal parameters, and the mean of seeds 1..3)")
    rows = {}
    for label, seeds in (("nominal", [None]), ("seeds 1-3", [1, 2, 3])):
        for model, params in (("line", LINE), ("2d", TWO_D)):
            t = {k: float(np.mean([t_of(params, k, seed=s) for s in seeds])) for k in CASES}
            rows[(label, model)] = (t, improvements(t))
        for k in CASES:
            (tl, il), (t2, i2) = rows[(label, "line")], rows[(label, "2d")]
            print(
                f"  {label:9s} {name_of(k):11s} line {tl[k]:6.2f} s {il[k]:+6.2f} %"
                f"   2d {t2[k]:6.2f} s {i2[k]:+6.2f} %   2d − line {i2[k] - il[k]:+5.2f} pp"
                f"   paper {PAPER[k]:+5.2f} %"
            )
    fig, ax = plt.subplots(figsize=(7.5, 3.8))
    x = np.arange(len(CASES))
    il = rows[("seeds 1-3", "line")][1]
    i2 = rows[("seeds 1-3", "2d")][1]
    ax.bar(x - 0.27, [PAPER[k] for k in CASES], 0.27, label="paper", color="0.6")
    ax.bar(x, [il[k] for k in CASES], 0.27, label="line model", color="tab:blue")
    ax.bar(x + 0.27, [i2[k] for k in CASES], 0.27, label="2D model", color="tab:orange")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xticks(x, [f"case {i + 1}\n{name_of(k)}" for i, k in enumerate(CASES)])
    ax.set_ylabel("improvement over rigid (%)")
    ax.set_title("Table 3: the 2D model against the line model (mean of 3 seeded repetitions)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "sim2d_table3.png", dpi=110)
    plt.close(fig)


def phase_study(out: Path, step_deg: float) -> None:
    print(f"== Phase sweep ({step_deg:g}° steps)")
    phases = np.arange(0.0, 360.0, step_deg)
    fig, ax = plt.subplots(figsize=(7.5, 3.8))
    for model, params, style in (("line", LINE, "--"), ("2d", TWO_D, "-")):
        for k, color in ((None, "tab:gray"), (7.54, "tab:red")):
            t = np.array([t_of(params, k, phase_deg=float(ph), timeout_s=40.0) for ph in phases])
            best = float(phases[int(np.argmin(t))])
            at = {
                int(ph): round(float(v), 2)
                for ph, v in zip(phases, t, strict=True)
                if ph in (0, 165, 180, 195)
            }
            print(f"  {model:4s} {name_of(k):10s} best {best:5.1f}°  {at}")
            ax.plot(phases, t, style, color=color, marker=".", label=f"{model}, {name_of(k)}")
    ax.set_xlabel("phase difference, front leads rear (°)")
    ax.set_ylabel("crawl time (s)")
    ax.set_title("Phase sweep: line model (dashed) and 2D model (solid)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "sim2d_phase.png", dpi=110)
    plt.close(fig)


def flat_study(out: Path) -> None:
    """What the line model leaves out, measured on the flat floor: pitch, load transfer, wheel slip."""
    print("== Flat floor: pitch, load transfer, slip (2D model, nominal)")
    for k in (None, 7.54):
        res = crawl(TWO_D, k)
        blk = res.block
        assert isinstance(blk, sim.Sim2DBlock)
        line = crawl(LINE, k)
        sel = blk.time_s > 1.0
        print(
            f"  {name_of(k):10s} time 2d {res.time_s:.2f} s, line {line.time_s:.2f} s;"
            f" pitch ±{np.degrees(np.max(np.abs(blk.pitch_rad[sel]))):.3f}°,"
            f" body height {1e3 * np.min(blk.body_y_m[sel]):+.3f}…{1e3 * np.max(blk.body_y_m[sel]):+.3f} mm,"
            f" foot N {np.min(blk.foot_normal_n[sel]):.2f}…{np.max(blk.foot_normal_n[sel]):.2f} N,"
            f" foot slip 2d {1e3 * res.slip_m.sum():.2f} mm, line {1e3 * line.slip_m.sum():.2f} mm,"
            f" wheel skid {1e3 * np.max(blk.wheel_slip_m[-1]):.3f} mm max per wheel"
        )
    # three strokes of the 7.54 N/mm robot, step by step, reading every contact's normal force
    model = sim.CrawlerSim2D(TWO_D, spine="spring", stiffness_n_per_mm=7.54)
    dt = TWO_D.dt_s
    t0, t1 = 6.0, 6.0 + 3.0 / sim.DEFAULT_FREQUENCY_HZ
    t = (np.arange(round(t1 / dt), dtype=np.float64) + 1) * dt
    sp = sim.setpoints(
        t, frequency_hz=sim.DEFAULT_FREQUENCY_HZ, amplitude_m=sim.DEFAULT_AMPLITUDE_M, phase_deg=180.0
    )
    n0 = round(t0 / dt)
    model.step_block(sp[:n0])
    normals = []
    blocks = []
    for i in range(n0, len(t)):
        blocks.append(model.step_block(sp[i : i + 1]))
        normals.append(model.contact_normal_n())
    nn = np.array(normals)
    pitch = np.degrees(np.concatenate([b.pitch_rad for b in blocks]))
    pos = np.concatenate([b.position_m for b in blocks]) * 1e3
    tt = t[n0:]
    wheels = nn[:, 2:]
    rear_transfer = wheels[:, 1] - wheels[:, 0]
    front_transfer = wheels[:, 3] - wheels[:, 2]
    print(
        f"  7.54 N/mm over 3 strokes: wheel loads rear {wheels[:, 0].mean():.2f}/{wheels[:, 1].mean():.2f} N,"
        f" front {wheels[:, 2].mean():.2f}/{wheels[:, 3].mean():.2f} N (rear/front wheel of each half);"
        f" load transfer within the rear half {rear_transfer.min():+.2f}…{rear_transfer.max():+.2f} N,"
        f" front half {front_transfer.min():+.2f}…{front_transfer.max():+.2f} N;"
        f" feet {nn[:, 0].min():.2f}…{nn[:, 1].max():.2f} N; total {nn.sum(axis=1).mean():.2f} N"
        f" (weight {(TWO_D.rear_mass_kg + TWO_D.front_mass_kg) * TWO_D.gravity_m_per_s2:.2f} N)"
    )
    fig, axs = plt.subplots(3, 1, figsize=(7.5, 6.5), sharex=True)
    axs[0].plot(tt, pos[:, 0], label="rear slider")
    axs[0].plot(tt, pos[:, 1], label="front slider")
    axs[0].set_ylabel("slider (mm)")
    axs[0].legend(fontsize=8, loc="upper right")
    labels = [
        "rear half, rear wheel",
        "rear half, front wheel",
        "front half, rear wheel",
        "front half, front wheel",
    ]
    for j in range(4):
        axs[1].plot(tt, wheels[:, j], label=labels[j])
    axs[1].plot(tt, nn[:, 0], "k--", lw=0.8, label="rear foot")
    axs[1].plot(tt, nn[:, 1], "k:", lw=0.8, label="front foot")
    axs[1].set_ylabel("normal force (N)")
    axs[1].legend(fontsize=7, ncol=3, loc="upper right")
    axs[2].plot(tt, pitch[:, 0], label="pitch (both halves: the spine keeps them parallel)")
    axs[2].set_ylabel("pitch (°)")
    axs[2].set_xlabel("time (s)")
    axs[2].legend(fontsize=8, loc="upper right")
    axs[0].set_title("2D model, 7.54 N/mm, flat floor: the contacts' normal forces over three strokes")
    fig.tight_layout()
    fig.savefig(out / "sim2d_flat.png", dpi=110)
    plt.close(fig)


def slope_study(out: Path, step_deg: float) -> None:
    print("== Slope: crawl time over the 2.30 m course (timeout 120 s), and the mean speed")
    slopes = np.arange(0.0, 10.0 + 1e-9, step_deg)
    fig, axs = plt.subplots(1, 2, figsize=(9.0, 3.6))
    for k, color in ((None, "tab:gray"), (7.54, "tab:red")):
        times, speeds = [], []
        for s in slopes:
            res = crawl(TWO_D.replace(slope_deg=float(s)), k, timeout_s=120.0)
            times.append(res.time_s)
            speeds.append(res.mean_speed_m_per_s * 1e3)
        times_a, speeds_a = np.array(times), np.array(speeds)
        climbs = slopes[speeds_a > 0.0]
        print(
            f"  {name_of(k):10s} "
            + "  ".join(
                f"{s:g}°: {t:.2f} s" if math.isfinite(t) else f"{s:g}°: ({v:+.1f} mm/s)"
                for s, t, v in zip(slopes, times_a, speeds_a, strict=True)
            )
        )
        print(f"  {name_of(k):10s} still climbs up to {climbs.max() if climbs.size else 0:g}°")
        axs[0].plot(slopes, times_a, marker=".", color=color, label=name_of(k))
        axs[1].plot(slopes, speeds_a, marker=".", color=color, label=name_of(k))
    axs[0].set_xlabel("slope (°, uphill)")
    axs[0].set_ylabel("crawl time over 2.30 m (s)")
    axs[0].set_title("time (missing: not done in 120 s)")
    axs[1].axhline(0.0, color="k", lw=0.6)
    axs[1].set_xlabel("slope (°, uphill)")
    axs[1].set_ylabel("mean speed (mm/s)")
    axs[1].set_title("mean speed (negative: slides back)")
    for ax in axs:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "sim2d_slope.png", dpi=110)
    plt.close(fig)


def terrain_study(out: Path) -> None:
    print("== Terrain courses (2.30 m)")
    courses = {
        "flat": {},
        "4 bumps 3 mm × 50 mm": dict(
            bump_height_m=0.003, bump_length_m=0.05, bump_x_m=0.4, bump_count=4, bump_pitch_m=0.45
        ),
        "3 steps up 2 mm": dict(step_height_m=0.002, step_x_m=0.4, step_count=3, step_pitch_m=0.6),
        "3 steps down 3 mm": dict(step_height_m=-0.003, step_x_m=0.4, step_count=3, step_pitch_m=0.6),
    }
    traces = {}
    for name, ch in courses.items():
        for k in (None, 7.54):
            res = crawl(TWO_D.replace(**ch), k, timeout_s=60.0)
            blk = res.block
            assert isinstance(blk, sim.Sim2DBlock)
            print(
                f"  {name:22s} {name_of(k):10s} time {res.time_s:6.2f} s  covered {res.distance_m:.3f} m"
                f"  max pitch {np.degrees(np.max(np.abs(blk.pitch_rad))):.2f}°"
                f"  rear body up to {1e3 * np.max(blk.body_y_m[:, 0]):.2f} mm"
                f"  foot slip {1e3 * res.slip_m.sum():.1f} mm"
            )
            if name.startswith("4 bumps"):
                traces[k] = blk
    print("== One step up, 0.5 m from the start: the highest step each robot gets over (1 m course, 40 s)")
    for k in (None, 7.54):
        passed = []
        for h_mm in (1, 2, 3, 4, 5, 6, 8):
            res = crawl(
                TWO_D.replace(step_height_m=h_mm * 1e-3, step_x_m=0.5), k, distance_m=1.0, timeout_s=40.0
            )
            passed.append((h_mm, res.completed))
        print(f"  {name_of(k):10s} " + "  ".join(f"{h} mm: {'yes' if ok else 'no'}" for h, ok in passed))
    terrain = sim.Terrain.from_params(TWO_D.replace(**courses["4 bumps 3 mm × 50 mm"]))
    fig, axs = plt.subplots(3, 1, figsize=(7.5, 6.5), sharex=True)
    xs = np.linspace(0.3, 0.75, 500)
    axs[0].plot(xs * 1e3, terrain.height_at(xs) * 1e3, "k", lw=1.0, label="floor")
    for k, color in ((None, "tab:gray"), (7.54, "tab:red")):
        blk = traces[k]
        xr = blk.body_x_m[:, 0] + 0.0
        sel = (xr > 0.15) & (xr < 0.75)
        axs[0].plot(
            xr[sel] * 1e3, blk.body_y_m[sel, 0] * 1e3, color=color, label=f"rear body height, {name_of(k)}"
        )
        axs[1].plot(xr[sel] * 1e3, np.degrees(blk.pitch_rad[sel, 0]), color=color, label=name_of(k))
        axs[2].plot(
            xr[sel] * 1e3, blk.foot_normal_n[sel, 0], color=color, lw=0.8, label=f"rear foot, {name_of(k)}"
        )
    axs[0].set_ylabel("height (mm)")
    axs[1].set_ylabel("pitch (°)")
    axs[2].set_ylabel("foot normal force (N)")
    axs[2].set_xlabel("rear body position (mm); the front body is 120 mm ahead")
    for ax in axs:
        ax.legend(fontsize=7, loc="upper right")
    axs[0].set_title("Over the first bump (3 mm × 50 mm at 400 mm)")
    fig.tight_layout()
    fig.savefig(out / "sim2d_terrain.png", dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs")
    ap.add_argument("--quick", action="store_true", help="coarser grids")
    ap.add_argument("--only", choices=["table3", "phase", "flat", "slope", "terrain"], action="append")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(exist_ok=True)
    todo = args.only or ["table3", "phase", "flat", "slope", "terrain"]
    if "table3" in todo:
        table3_study(out)
    if "phase" in todo:
        phase_study(out, 30.0 if args.quick else 15.0)
    if "flat" in todo:
        flat_study(out)
    if "slope" in todo:
        slope_study(out, 2.0 if args.quick else 0.5)
    if "terrain" in todo:
        terrain_study(out)


if __name__ == "__main__":
    main()
