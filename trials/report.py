"""Tables and plots from a results folder: `crawler report DIR`, and the table3 command's case summary.

Everything is redrawn from the folder alone (campaign.json and results.sqlite), so a report can be
made again at any time, on any machine, from a campaign that is finished, interrupted or running.
Plots use matplotlib's object API on an Agg canvas: no display, and no global backend switched
under whoever imported us.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from trials.phase_fit import WINDOW_DEG, PhaseFit, fit_response
from trials.stats import CaseStats, Improvement, case_stats, improvement
from trials.store import RESULTS_SCHEMA_VERSION, ResultsStore

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = [
    "PAPER_BEST_PHASE_DEG",
    "case_table",
    "loss_of",
    "markdown_table",
    "phase_fits",
    "phase_table",
    "plot_phase_response",
    "plot_table3",
    "write_report",
]

PAPER_BEST_PHASE_DEG = 180.0  # paper, section 5
MIN_PHASES_FOR_FIT = 3  # distinct phases with a finished trial before a phase response is drawn
DPI = 130


def _r(x: float | None) -> float | None:
    """A JSON-ready number: None for a figure that is missing or not finite (JSON has no NaN)."""
    return None if x is None or not math.isfinite(x) else float(x)


def _completed_times(rows: Sequence[dict[str, Any]]) -> list[float]:
    return [float(r["time_s"]) for r in rows if r["status"] == "completed" and r["time_s"] is not None]


def _group(rows: Sequence[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    groups: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault(str(row["case_name"]), []).append(row)
    return groups


def loss_of(row: dict[str, Any]) -> dict[str, Any]:
    """A trial's link health from its row: samples lost and received per servo, the share lost,
    Status messages lost and bad frames, and a one-line summary ("clean" when nothing was lost)."""
    lost = [row.get("telemetry_lost_rear"), row.get("telemetry_lost_front")]
    received = [row.get("telemetry_received_rear"), row.get("telemetry_received_front")]
    n_lost = sum(int(x) for x in lost if x is not None)
    n_all = n_lost + sum(int(x) for x in received if x is not None)
    pct = 100.0 * n_lost / n_all if n_all else 0.0
    status_lost = int(row.get("status_lost") or 0)
    bad = int(row.get("bad_frames") or 0)
    measured = any(x is not None for x in (*lost, *received))  # the sim has no link to lose anything on
    clean = n_lost == 0 and status_lost == 0 and bad == 0
    bus = _servo_bus(row) if not measured else None
    if bus is not None:  # a servo family's trial: its bus's cycles, the failed ones and missed slots
        clean = bus["failed_cycles"] == 0
        summary = _bus_summary(bus)
    elif not measured:
        summary = "no link (in-process sim)"
    elif clean:
        summary = f"clean ({n_all} samples, none lost)"
    else:
        bits = [f"{n_lost} of {n_all} samples lost ({pct:.1f} %)"] if n_lost else []
        bits += [f"{bad} bad frame{'s' if bad != 1 else ''}"] if bad else []
        bits += [f"{status_lost} Status message{'s' if status_lost != 1 else ''} lost"] if status_lost else []
        summary = "LOSS: " + ", ".join(bits)
    return {
        "clean": clean,
        "telemetry_lost": lost,
        "telemetry_received": received,
        "telemetry_lost_pct": round(pct, 3),
        "status_lost": status_lost,
        "bad_frames": bad,
        "bus": bus,
        "summary": summary,
    }


def _loss_cell(row: dict[str, Any]) -> str:
    return str(loss_of(row)["summary"]).removeprefix("LOSS: ")


def _servo_bus(row: dict[str, Any]) -> dict[str, Any] | None:
    """The servo bus's statistics a servo family's trial keeps in its loss (hal.servo.robot), or None."""
    try:
        loss = json.loads(row.get("loss_json") or "{}")
    except (TypeError, ValueError):
        return None
    if not isinstance(loss, dict) or not isinstance(loss.get("cycles"), int):
        return None
    keys = ("cycles", "failed_cycles", "missed_slots", "rate_hz", "cycle_median_us", "cycle_p99_us")
    bus = {k: loss.get(k) for k in (*keys, "realtime")}
    bus["failed_cycles"] = int(bus["failed_cycles"] or 0)
    bus["missed_slots"] = int(bus["missed_slots"] or 0)
    bus["stale_cycles"] = int(loss.get("stale_cycles") or 0)  # None in rows stored before it was counted
    return bus


def _bus_summary(bus: dict[str, Any]) -> str:
    """ "servo bus: 3120 cycles at 200 Hz, none failed, 0 slots missed, cycle 1.9 ms (p99 2.4 ms)"."""
    failed = bus["failed_cycles"]
    rate = f" at {bus['rate_hz']:g} Hz" if isinstance(bus.get("rate_hz"), (int, float)) else ""
    text = f"servo bus: {bus['cycles']} cycles{rate}, "
    text += "none failed" if not failed else f"LOSS: {failed} failed"
    text += f", {bus['missed_slots']} slot{'s' if bus['missed_slots'] != 1 else ''} missed"
    if bus.get("stale_cycles"):  # answers lost (a polled bus) or none due yet (CAN between messages)
        text += f", {bus['stale_cycles']} with no new reading"
    med, p99 = bus.get("cycle_median_us"), bus.get("cycle_p99_us")
    if isinstance(med, (int, float)) and isinstance(p99, (int, float)):
        text += f", cycle {med / 1e3:.1f} ms (p99 {p99 / 1e3:.1f} ms)"
    return text


# The conditions a case's crawl time depends on besides its spine: improvement over rigid compares
# a case only with a rigid case run under the same ones (row column, campaign trial field).
_CONDITIONS: tuple[tuple[str, str], ...] = (
    ("phase_deg", "phase_deg"),
    ("frequency_hz", "frequency_hz"),
    ("amplitude_mm", "amplitude_mm"),
    ("duty", "duty"),
    ("course_mm", "distance_mm"),
    ("coupling_per_s", "coupling_per_s"),
    ("alpha_per_s", "alpha_per_s"),
)


def _conditions(case: dict[str, Any], rows: Sequence[dict[str, Any]]) -> frozenset[tuple[Any, ...]] | None:
    """The set of trial conditions a case ran under (from its rows, else from the campaign)."""
    if rows:
        return frozenset(
            tuple(None if r.get(col) is None else round(float(r[col]), 6) for col, _ in _CONDITIONS)
            for r in rows
        )
    trial = case.get("trial")
    if not isinstance(trial, dict):
        return None
    try:
        return frozenset([tuple(round(float(trial[f]), 6) for _, f in _CONDITIONS)])
    except (KeyError, TypeError, ValueError):
        return None


def case_table(store_rows: Sequence[dict[str, Any]], campaign: dict[str, Any]) -> list[dict[str, Any]]:
    """Per case: times, mean, sd, 95 % interval, improvement over rigid with its interval, and the
    paper's figures. Cases in the campaign's order, then any the rows hold that it does not name."""
    groups = _group(store_rows)
    cases: list[dict[str, Any]] = [dict(c) for c in campaign.get("cases") or []]
    named = {str(c["name"]) for c in cases}
    for name, rows in groups.items():
        if name not in named:
            first = rows[0]
            cases.append(
                {"name": name, "spine": first["spine"], "stiffness_n_per_mm": first["stiffness_n_per_mm"]}
            )
    reps = campaign.get("reps")
    stats: dict[str, CaseStats] = {}
    for case in cases:
        stats[case["name"]] = case_stats(_completed_times(groups.get(case["name"], [])))

    def spine_of(case: dict[str, Any]) -> str | None:
        if case.get("spine") is not None:
            return str(case["spine"])
        rows = groups.get(case["name"])
        return str(rows[0]["spine"]) if rows else None

    conditions = {c["name"]: _conditions(c, groups.get(c["name"], [])) for c in cases}
    rigid = [c["name"] for c in cases if spine_of(c) == "rigid"]

    def reference_of(name: str) -> str | None:
        """The rigid case run under the same conditions as `name` (itself, if it is rigid)."""
        if name in rigid:
            return name
        mine = conditions[name]
        return next((r for r in rigid if mine is not None and conditions[r] == mine), None)

    table: list[dict[str, Any]] = []
    for case in cases:
        rows = groups.get(case["name"], [])
        spine = spine_of(case)
        st = stats[case["name"]]
        ref = reference_of(case["name"])
        if ref == case["name"]:
            imp = Improvement(0.0, (0.0, 0.0)) if st.n else None  # the reference itself: exactly zero
        else:
            imp = improvement(st, stats[ref]) if ref is not None else None
        stiffness = case.get("stiffness_n_per_mm")
        if stiffness is None and spine == "spring" and rows:
            stiffness = rows[0]["stiffness_n_per_mm"]
        expected = max(int(reps) if isinstance(reps, int) else 0, len(rows))
        status = "ok" if expected and st.n == expected else f"{st.n}/{expected} completed"
        others = [r["status"] for r in rows if r["status"] != "completed"]
        if others:  # say how the rest ended: "1/3 completed, 1 timeout, 1 fault"
            status += "".join(f", {others.count(s)} {s}" for s in sorted(set(others)))
        lossy = sum(1 for r in rows if r["status"] == "completed" and not loss_of(r)["clean"])
        if lossy:  # completed, but the link lost telemetry or frames on the way: say so
            status += f", {lossy} with telemetry loss"
        table.append(
            {
                "name": case["name"],
                "spine": spine,
                "stiffness_n_per_mm": None if spine == "rigid" else _r(stiffness),
                "times_s": [_r(t) for t in _completed_times(rows)],
                "n": st.n,
                "mean_time_s": _r(st.mean_s),
                "sd_time_s": _r(st.sd_s),
                "ci_time_s": [_r(st.ci_s[0]), _r(st.ci_s[1])],
                "improvement_pct": _r(imp.pct) if imp is not None else None,
                "improvement_ci_pct": [_r(imp.ci_pct[0]), _r(imp.ci_pct[1])] if imp else [None, None],
                "paper_time_s": case.get("paper_time_s"),
                "paper_improvement_pct": case.get("paper_improvement_pct"),
                "phases_deg": sorted({float(r["phase_deg"]) for r in rows}),
                "reference": ref,
                "lossy_trials": sum(1 for r in rows if not loss_of(r)["clean"]),
                "status": status,
            }
        )
    return table


def phase_table(store_rows: Sequence[dict[str, Any]], case: str | None = None) -> list[dict[str, Any]]:
    """Per phase (of one case, or of all rows): the sweep-phase JSON's "points"."""
    rows = [r for r in store_rows if case is None or r["case_name"] == case]
    phases = sorted({float(r["phase_deg"]) for r in rows})
    points = []
    for phase in phases:
        times = _completed_times([r for r in rows if float(r["phase_deg"]) == phase])
        points.append(
            {
                "phase_deg": phase,
                "times_s": [_r(t) for t in times],
                "mean_time_s": _r(float(np.mean(times))) if times else None,
            }
        )
    return points


def phase_fits(store_rows: Sequence[dict[str, Any]], *, order: int = 2) -> dict[str, PhaseFit]:
    """A Fourier fit of crawl time against phase for every case whose finished trials span enough phases."""
    fits: dict[str, PhaseFit] = {}
    for name, rows in _group(store_rows).items():
        done = [r for r in rows if r["status"] == "completed" and r["time_s"] is not None]
        if len({float(r["phase_deg"]) for r in done}) < MIN_PHASES_FOR_FIT:
            continue
        phases = [float(r["phase_deg"]) for r in done]
        times = [float(r["time_s"]) for r in done]
        fits[name] = fit_response(phases, times, order=order, seed=0)
    return fits


# -- text ------------------------------------------------------------------------------------------


def _fmt(x: float | None, spec: str = ".2f") -> str:
    return "–" if x is None else format(x, spec)


def _interval(pair: Sequence[float | None], spec: str = ".2f") -> str:
    lo, hi = pair
    return "–" if lo is None or hi is None else f"{lo:{spec}} to {hi:{spec}}"


def _phases(phases_deg: Sequence[float]) -> str:
    if not phases_deg:
        return "–"
    if len(phases_deg) == 1:
        return f"{phases_deg[0]:g}"
    return f"{min(phases_deg):g}–{max(phases_deg):g} ({len(phases_deg)} phases)"


# The case table's columns, and the order they are left out in when the terminal is too narrow.
_HEAD = (
    "case",
    "spine",
    "K (N/mm)",
    "phase (deg)",
    "n",
    "mean ± sd (s)",
    "95 % CI (s)",
    "improvement (%)",
    "95 % CI (%)",
    "paper time (s)",
    "paper improvement (%)",
    "status",
)
_DROP_ORDER = ("95 % CI (%)", "95 % CI (s)", "spine", "phase (deg)", "paper time (s)", "n")
_SHORT = {"paper improvement (%)": "paper (%)", "improvement (%)": "impr. (%)", "mean ± sd (s)": "time (s)"}


def _cells(e: dict[str, Any]) -> list[str]:
    mean_sd = "–" if e["mean_time_s"] is None else f"{e['mean_time_s']:.2f} ± {_fmt(e['sd_time_s'])}"
    return [
        str(e["name"]),
        str(e["spine"]),
        "∞" if e["spine"] == "rigid" else _fmt(e["stiffness_n_per_mm"], "g"),
        _phases(e["phases_deg"]),
        str(e["n"]),
        mean_sd,
        _interval(e["ci_time_s"]),
        _fmt(e["improvement_pct"]),
        _interval(e["improvement_ci_pct"]),
        _fmt(e["paper_time_s"]),
        _fmt(e["paper_improvement_pct"]),
        str(e["status"]),
    ]


def _render(head: Sequence[str], body: Sequence[Sequence[str]], align: bool) -> list[str]:
    if not align:  # a file: plain Markdown, for any renderer
        return [
            "| " + " | ".join(head) + " |",
            "|" + "|".join("---" for _ in head) + "|",
            *("| " + " | ".join(r) + " |" for r in body),
        ]
    widths = [max([len(h), *(len(r[i]) for r in body)]) for i, h in enumerate(head)]

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)) + " |"

    return [line(head), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *(line(r) for r in body)]


def markdown_table(entries: Sequence[dict[str, Any]], *, width: int | None = None) -> str:
    """The case summary as a Markdown table (readable as plain text too), its columns aligned.
    With `width` (a terminal's), the columns are aligned and the least needed left out, then the
    headers shortened, until the table fits; every column is in table.md and the JSON."""
    head = list(_HEAD)
    body = [_cells(e) for e in entries]
    lines = _render(head, body, width is not None)
    for name in (*_DROP_ORDER, None):
        if width is None or max(len(x) for x in lines) <= width:
            break
        if name is None:  # the last resort: shorter headers
            head = [_SHORT.get(h, h) for h in head]
        else:
            i = head.index(name)
            head.pop(i)
            body = [r[:i] + r[i + 1 :] for r in body]
        lines = _render(head, body, True)
    return "\n".join(lines) + "\n"


def _phase_markdown(name: str, fit: PhaseFit, points: Sequence[dict[str, Any]]) -> str:
    lo, hi = fit.ci_deg
    if fit.local is not None:
        how = (
            f"vertex of a quadratic fitted to the trials within ±{WINDOW_DEG:.0f}° of the fastest "
            f"({fit.center_deg:g}°), interval from a residual bootstrap of that fit; the quadratic's time "
            f"there {fit.best_time_s:.2f} s"
        )
    else:
        how = (
            f"minimum of an order-{fit.order} Fourier fit (too few trials near the fastest for a local "
            f"fit), interval from a residual bootstrap; the fit's time there {fit.best_time_s:.2f} s"
        )
    out = [
        f"### {name}",
        "",
        f"Best phase {fit.best_phase_deg:.0f}° (95 % interval {lo:.0f}° to {hi:.0f}°: {how}; Fourier fit "
        f"residual sd {fit.residual_sd_s:.3f} s). The paper's best: {PAPER_BEST_PHASE_DEG:.0f}°.",
        "",
        "| phase (deg) | n | mean time (s) | times (s) |",
        "|---|---|---|---|",
    ]
    for p in points:
        times = ", ".join(f"{t:.2f}" for t in p["times_s"]) or "–"
        out.append(f"| {p['phase_deg']:g} | {len(p['times_s'])} | {_fmt(p['mean_time_s'])} | {times} |")
    return "\n".join(out) + "\n"


# -- plots -----------------------------------------------------------------------------------------


def _case_label(e: dict[str, Any]) -> str:
    k = "K = ∞" if e["spine"] == "rigid" else f"K = {e['stiffness_n_per_mm']:g} N/mm"
    return f"{e['name']}\n{k}"


def _errorbar(ax: Axes, x: float, mean: float | None, ci: Sequence[float | None], **kw: Any) -> None:
    if mean is None:
        return
    lo, hi = ci
    yerr = None if lo is None or hi is None else [[mean - lo], [hi - mean]]
    ax.errorbar([x], [mean], yerr=yerr, fmt="o", capsize=4, markersize=7, **kw)


def plot_table3(entries: Sequence[dict[str, Any]], campaign: dict[str, Any], path: Path) -> Path:
    """Crawl time per case and improvement over rigid, each with 95 % intervals, beside the paper's."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12.5, 5.0), layout="constrained")
    ax_t, ax_i = fig.subplots(1, 2)
    device = campaign.get("device", "robot")
    x = np.arange(len(entries), dtype=float)
    seen: set[str] = set()

    def once(label: str) -> str:
        # one legend entry per kind of mark, however many cases draw it
        if label in seen:
            return "_nolegend_"
        seen.add(label)
        return label

    for xi, e in zip(x, entries, strict=True):
        times = e["times_s"]
        if times:
            jitter = np.linspace(-0.05, 0.05, len(times)) if len(times) > 1 else np.zeros(1)
            ax_t.scatter(xi - 0.12 + jitter, times, s=14, color="0.55", zorder=3, label=once("repetitions"))
        _errorbar(
            ax_t, xi, e["mean_time_s"], e["ci_time_s"], color="C0", label=once(f"{device}: mean, 95 % CI")
        )
    scale = _paper_scale(entries)
    ax_p = ax_t if scale == 1.0 else ax_t.twinx()
    for xi, e in zip(x, entries, strict=True):
        if e["paper_time_s"] is not None:
            ax_p.plot(
                [xi + 0.18], [e["paper_time_s"]], "D", color="C3", markersize=7, label=once("paper, Table 3")
            )
            if ax_p is not ax_t:  # an invisible twin on the left axis, so its limits take the paper in
                ax_t.plot([xi + 0.18], [e["paper_time_s"] / scale], alpha=0.0)
    handles, labels = ax_t.get_legend_handles_labels()
    if ax_p is not ax_t:
        # The paper crawled a course of its own: its times on a right axis in proportion to the left,
        # scaled so that the two rigid cases sit level; relative differences read the same on both.
        lo, hi = ax_t.get_ylim()
        ax_p.set_ylim(lo * scale, hi * scale)
        ax_p.set_ylabel("paper's crawl time (s), axis scaled to match the rigid case", color="C3")
        ax_p.tick_params(axis="y", colors="C3")
        more_handles, more_labels = ax_p.get_legend_handles_labels()
        handles, labels = handles + more_handles, labels + more_labels
    ax_t.legend(handles, labels, fontsize=8.5, loc="best")
    seen.clear()
    for xi, e in zip(x, entries, strict=True):
        _errorbar(
            ax_i,
            xi,
            e["improvement_pct"],
            e["improvement_ci_pct"],
            color="C0",
            label=once(f"{device}: improvement, 95 % CI"),
        )
        if e["paper_improvement_pct"] is not None:
            ax_i.plot(
                [xi + 0.18],
                [e["paper_improvement_pct"]],
                "D",
                color="C3",
                markersize=7,
                label=once("paper, Table 3"),
            )
    ax_i.axhline(0.0, color="0.3", linewidth=0.8, linestyle="--", label="rigid (reference)")
    labels = [_case_label(e) for e in entries]
    for ax in (ax_t, ax_i):
        ax.set_xticks(x, labels, fontsize=8.5)
        ax.set_xlim(-0.6, len(entries) - 0.4)
        ax.grid(axis="y", alpha=0.35)
    ax_i.legend(fontsize=8.5, loc="best")
    ax_t.set_ylabel("crawl time (s)")
    ax_t.set_title("Crawl time per case")
    ax_i.set_ylabel("improvement over rigid (%)")
    ax_i.set_title("Improvement over the rigid spine, (t_rigid − t) / t_rigid")
    fig.suptitle(_title(campaign, entries))
    fig.savefig(path, dpi=DPI)
    return path


def _paper_scale(entries: Sequence[dict[str, Any]]) -> float:
    """Paper time over measured time for the rigid case (or the median case), when the two are on
    different scales (a course other than the paper's); 1.0 when they are comparable as they are."""
    pairs = [
        (e["paper_time_s"], e["mean_time_s"])
        for e in entries
        if e["paper_time_s"] is not None and e["mean_time_s"] is not None and e["mean_time_s"] > 0
    ]
    if not pairs:
        return 1.0
    rigid = [
        e["paper_time_s"] / e["mean_time_s"]
        for e in entries
        if e["spine"] == "rigid" and e["paper_time_s"] is not None and e["mean_time_s"]
    ]
    ratio = rigid[0] if rigid else float(np.median([p / m for p, m in pairs]))
    return 1.0 if 0.8 <= ratio <= 1.25 else ratio


def _title(campaign: dict[str, Any], entries: Sequence[dict[str, Any]]) -> str:
    name = campaign.get("name") or campaign.get("kind", "results")
    course = (campaign.get("trial_defaults") or {}).get("distance_mm")
    reps = campaign.get("reps")
    bits = [str(name)]
    if course is not None:
        bits.append(f"course {course:g} mm")
    if reps is not None:
        bits.append(f"{reps} repetition{'s' if reps != 1 else ''} per case")
    bits.append(f"{sum(e['n'] for e in entries)} completed trials")
    return " · ".join(bits)


def _arc_spans(lo_deg: float, hi_deg: float) -> list[tuple[float, float]]:
    """An interval on the circle as spans within 0..360 (it may run past either end)."""
    if hi_deg - lo_deg >= 360.0:
        return [(0.0, 360.0)]
    lo, hi = lo_deg % 360.0, hi_deg % 360.0
    if lo <= hi:
        return [(lo, hi)]
    return [(lo, 360.0), (0.0, hi)]


def plot_phase_response(
    store_rows: Sequence[dict[str, Any]], fits: dict[str, PhaseFit], campaign: dict[str, Any], path: Path
) -> Path:
    """Crawl time against phase difference: the trials, the Fourier fit with its bootstrap band, and the
    best phase with its interval, one panel per case."""
    from matplotlib.figure import Figure

    names = list(fits)
    cols = min(2, len(names))
    rows_n = math.ceil(len(names) / cols)
    fig = Figure(figsize=(6.8 * cols + 0.4, 4.4 * rows_n + 0.9), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows_n, cols, squeeze=False)).ravel()
    grid = np.arange(0.0, 360.5, 1.0)
    for ax, name in zip(axes, names, strict=False):
        fit = fits[name]
        mine = [r for r in store_rows if r["case_name"] == name]
        done = [r for r in mine if r["status"] == "completed" and r["time_s"] is not None]
        lo, hi = fit.band(grid)
        ax.fill_between(grid, lo, hi, color="C0", alpha=0.15, linewidth=0, label="Fourier fit, 95 % band")
        ax.plot(
            grid,
            fit.predict(grid),
            color="C0",
            linewidth=1.4,
            alpha=0.8,
            label=f"Fourier fit, order {fit.order} (its shape)",
        )
        if fit.local is not None and fit.boot_local is not None:
            # The fit that chose the best phase: a quadratic in the wrapped angle about the fastest trial.
            u = np.linspace(-WINDOW_DEG, WINDOW_DEG, 91)
            quad = np.column_stack([np.ones_like(u), u, u * u])
            boot = quad @ fit.boot_local.T
            at = fit.center_deg + u
            for shift in (-360.0, 0.0, 360.0):  # drawn where it falls within 0..360
                x = at + shift
                if x.max() < 0 or x.min() > 360:
                    continue
                first = shift == 0.0
                ax.fill_between(
                    x,
                    np.quantile(boot, 0.025, axis=1),
                    np.quantile(boot, 0.975, axis=1),
                    color="C1",
                    alpha=0.25,
                    linewidth=0,
                    label="local fit, 95 % band" if first else "_nolegend_",
                )
                ax.plot(
                    x,
                    quad @ fit.local,
                    color="C1",
                    linewidth=2.0,
                    label=f"local quadratic fit (±{WINDOW_DEG:.0f}°), chooses the phase"
                    if first
                    else "_nolegend_",
                )
        phases = np.array([float(r["phase_deg"]) for r in done])
        times = np.array([float(r["time_s"]) for r in done])
        at_zero = phases % 360.0 == 0.0  # 0° and 360° are one phase: show those trials at both ends
        ax.scatter(
            np.concatenate([phases, np.full(int(at_zero.sum()), 360.0)]),
            np.concatenate([times, times[at_zero]]),
            s=16,
            color="k",
            zorder=3,
            label="trials",
        )
        failed = [r for r in mine if r["status"] != "completed"]
        if failed:
            ax.scatter(
                [float(r["phase_deg"]) for r in failed],
                [float(np.max(hi))] * len(failed),
                marker="x",
                color="C3",
                zorder=3,
                label="trials that did not finish",
            )
        c_lo, c_hi = fit.ci_deg
        for i, (a, b) in enumerate(_arc_spans(c_lo, c_hi)):
            ax.axvspan(
                a,
                b,
                color="C2",
                alpha=0.18,
                linewidth=0,
                label="best phase, 95 % interval" if i == 0 else "_nolegend_",
            )
        ax.axvline(
            fit.best_phase_deg,
            color="C2",
            linewidth=1.8,
            label="best phase (local fit's minimum)"
            if fit.local is not None
            else "best phase (Fourier minimum)",
        )
        ax.axvline(
            PAPER_BEST_PHASE_DEG,
            color="C3",
            linewidth=1.2,
            linestyle=":",
            label=f"paper's best, {PAPER_BEST_PHASE_DEG:.0f}°",
        )
        ax.set_xlim(-8.0, 368.0)
        ax.set_xticks(np.arange(0.0, 361.0, 45.0))
        ax.set_xlabel("phase difference, front − rear slider (deg)")
        ax.set_ylabel("crawl time (s)")
        ax.set_title(
            f"{name}: best {fit.best_phase_deg:.0f}° (95 % interval {c_lo:.0f}° to {c_hi:.0f}°)", fontsize=10
        )
        ax.grid(alpha=0.35)
    for ax in axes[len(names) :]:
        ax.set_visible(False)
    legend: dict[str, Any] = {}  # one entry per label across the panels
    for ax in axes[: len(names)]:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            legend.setdefault(label, handle)
    fig.legend(
        list(legend.values()),
        list(legend),
        loc="outside lower center",
        ncols=2 if cols == 1 else 3,
        fontsize=8.5,
    )
    title = campaign.get("name") or campaign.get("kind", "results")
    fig.suptitle(f"{title} · crawl time against phase difference")
    fig.savefig(path, dpi=DPI)
    return path


# -- the report ------------------------------------------------------------------------------------


@contextmanager
def missing_glyphs_quiet() -> Iterator[None]:
    """Plots of case names in a script matplotlib's default font lacks (柔らかい) draw those letters as
    boxes; the names are whole in table.md and the JSON. Say nothing of it per letter on stderr."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"Glyph \d+ .* missing from font")
        yield


def write_report(folder: Path, *, plots: bool = True) -> list[Path]:
    """Redraw table.md, results.csv and the PNG plots of a results folder; returns the files written.
    `plots=False` (an interrupted campaign that must exit at once) leaves the plots as they were,
    and table.md says how to draw them (`crawler report DIR`)."""
    with missing_glyphs_quiet():
        return _write_report(Path(folder), plots=plots)


def _write_report(folder: Path, *, plots: bool) -> list[Path]:
    with ResultsStore.open(folder, readonly=True) as store:  # reading needs no write access
        campaign = store.campaign
        rows = store.rows()
        meta = store.meta
        written = [store.export_csv()]
    entries = case_table(rows, campaign)
    fits = phase_fits(rows, order=int(campaign.get("fit_order", 2)))
    statuses: dict[str, int] = {}
    for r in rows:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    counts = ", ".join(f"{n} {s}" for s, n in sorted(statuses.items())) or "none yet"
    title = campaign.get("name") or campaign.get("kind", "results")
    md = [
        f"# {title}",
        "",
        f"Kind `{campaign.get('kind')}` on device `{campaign.get('device')}`; {len(rows)} "
        f"trial{'' if len(rows) == 1 else 's'} "
        f"({counts}). Results schema v{meta.get('schema_version', RESULTS_SCHEMA_VERSION)}, created "
        f"{meta.get('created_at')} by crawler {meta.get('software_version')}.",
        "",
        "Times are of completed repetitions; intervals are 95 % (t interval of the mean; improvement by "
        "the delta method). Improvement is over the rigid case, (t_rigid − t) / t_rigid.",
        "",
        markdown_table(entries),
    ]
    lossy = [r for r in rows if not loss_of(r)["clean"]]
    if lossy:
        md += [
            "## Trials with telemetry loss",
            "",
            "These trials ended as shown above, but the link lost telemetry or frames on the way: their "
            "figures come from fewer samples than were sent.",
            "",
            "| trial | status | loss |",
            "|---|---|---|",
            *(f"| {r['key']} | {r['status']} | {_loss_cell(r)} |" for r in lossy),
            "",
        ]
    if not plots:
        md += [f"Plots not drawn (the campaign was interrupted): `crawler report {folder}` draws them.", ""]
    # The case plot compares cases; a one-case phase sweep has nothing to compare.
    elif any(e["mean_time_s"] is not None for e in entries) and (len(entries) > 1 or not fits):
        written.append(plot_table3(entries, campaign, folder / "table3.png"))
        md += ["![crawl time and improvement per case](table3.png)", ""]
    if fits:
        if plots:
            written.append(plot_phase_response(rows, fits, campaign, folder / "phase_response.png"))
        md += ["## Phase response", ""]
        for name, fit in fits.items():
            md += [_phase_markdown(name, fit, phase_table(rows, name))]
        if plots:
            md += ["![crawl time against phase difference](phase_response.png)", ""]
    table_md = folder / "table.md"
    table_md.write_text("\n".join(md), encoding="utf-8")
    return [table_md, *written]
