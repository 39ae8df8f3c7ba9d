"""The same campaign on two devices, side by side: `crawler compare DIR_A DIR_B [--json]`
(`compare_document`, printed by crawler.experiments through the common emitter).

The users' workflow is a campaign on the sim, then the same campaign on the robot, then this. Two
results folders are comparable when their campaigns (campaign.json) agree in everything but the
device: the `device` URI and the sim's own parameters (`sim_params`, which describe the device).
Trials are matched by case and repetition. For every case and measure the comparison gives A's and
B's means over the matched, completed pairs and the difference B − A with its 95 % interval:

- crawl time, measured phase, current and energy: the paired differences of matched trials, a
  t interval on their mean (phase differences wrapped to ±180°);
- improvement over rigid, a case-level figure: each side's improvement by the results table's
  estimator (trials.stats.improvement) on the matched pairs of the case and of its rigid reference
  only (a repetition one side lacks enters neither), and B − A with a paired interval
  (trials.stats.paired_improvement_difference): a folder compared with itself gives +0.00 (0 to 0).
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats as scipy_stats

from trials.stats import case_stats, improvement, paired_improvement_difference
from trials.store import ResultsStore, ResultsStoreError

__all__ = [
    "DEVICE_KEYS",
    "MEASURES",
    "CompareError",
    "campaign_differences",
    "compare_document",
    "compare_folders",
    "compare_text",
    "plot_comparison",
    "text_report",
]

DEVICE_KEYS = ("device", "sim_params")  # what campaign.json says about the device, not the campaign


class CompareError(ValueError):
    """Folders that cannot be compared: not results folders, or campaigns that differ."""


@dataclass(frozen=True, slots=True)
class Measure:
    """One measure compared trial by trial: its JSON key, label with unit, and how it is read off a
    results row (None where the row has none)."""

    key: str
    label: str
    value: Callable[[dict[str, Any]], float | None]
    circular_deg: bool = False  # a phase: differences wrapped to [-180, 180)


def _col(name: str) -> Callable[[dict[str, Any]], float | None]:
    return lambda row: _finite(row.get(name))


def _mean_current(row: dict[str, Any]) -> float | None:
    values = [_finite(row.get(k)) for k in ("mean_current_rear_a", "mean_current_front_a")]
    ok = [v for v in values if v is not None]
    return float(np.mean(ok)) if ok else None


MEASURES: tuple[Measure, ...] = (
    Measure("time_s", "crawl time (s)", _col("time_s")),
    Measure("measured_phase_deg", "measured phase (°)", _col("measured_phase_deg"), circular_deg=True),
    Measure("mean_current_a", "mean |current|, both servos (A)", _mean_current),
    Measure("mean_current_rear_a", "mean |current| rear (A)", _col("mean_current_rear_a")),
    Measure("mean_current_front_a", "mean |current| front (A)", _col("mean_current_front_a")),
    Measure("energy_j", "energy (J)", _col("energy_j")),
)
IMPROVEMENT = ("improvement_pct", "improvement over rigid (%)")


def _finite(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


# ----------------------------------------------------------------------------------- loading


def _load(folder: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    if not folder.is_dir():
        raise CompareError(f"{folder}: no such results folder")
    try:
        with ResultsStore.open(folder, readonly=True) as store:  # while a campaign may write it
            return store.campaign, store.rows()
    except ResultsStoreError as exc:
        raise CompareError(str(exc)) from exc
    except Exception as exc:  # a damaged or unreadable database: say which folder
        raise CompareError(f"{folder}: cannot read its results: {exc}") from exc


def _diff_paths(a: Any, b: Any, path: str, out: list[str]) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in list(a) + [k for k in b if k not in a]:
            sub = f"{path}.{k}" if path else str(k)
            if k not in a:
                out.append(f"{sub}: only in B ({b[k]!r})")
            elif k not in b:
                out.append(f"{sub}: only in A ({a[k]!r})")
            else:
                _diff_paths(a[k], b[k], sub, out)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append(f"{path}: {len(a)} entries vs {len(b)}")
        for i, (x, y) in enumerate(zip(a, b, strict=False)):
            name = x.get("name") if isinstance(x, dict) else None
            _diff_paths(x, y, f"{path}[{name!r}]" if name is not None else f"{path}[{i}]", out)
    elif a != b and not (_finite(a) is not None and _finite(a) == _finite(b)):
        out.append(f"{path}: {a!r} vs {b!r}")


def campaign_differences(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """Where two campaign.json documents differ, other than in the device (`DEVICE_KEYS`): one
    "path: A vs B" line per difference, empty when the campaigns are the same."""
    out: list[str] = []
    _diff_paths(
        {k: v for k, v in a.items() if k not in DEVICE_KEYS},
        {k: v for k, v in b.items() if k not in DEVICE_KEYS},
        "",
        out,
    )
    return out


# ------------------------------------------------------------------------------------ numbers


def _t_interval(values: Sequence[float]) -> tuple[float | None, float | None, float | None]:
    """Mean and 95 % t interval of `values` (None where there are too few)."""
    if not values:
        return None, None, None
    mean = float(np.mean(values))
    if len(values) < 2:
        return mean, None, None
    sd = float(np.std(values, ddof=1))
    half = float(scipy_stats.t.ppf(0.975, len(values) - 1)) * sd / math.sqrt(len(values))
    return mean, mean - half, mean + half


def _wrap_deg(d: float) -> float:
    return (d + 180.0) % 360.0 - 180.0


def _circular_mean_deg(values: Sequence[float]) -> float | None:
    if not values:
        return None
    rad = np.radians(values)
    return float(np.degrees(np.arctan2(np.sin(rad).mean(), np.cos(rad).mean())) % 360.0)


def _measure_summary(m: Measure, pairs: Sequence[tuple[dict[str, Any], dict[str, Any]]]) -> dict[str, Any]:
    a_vals, b_vals, diffs = [], [], []
    for ra, rb in pairs:
        va, vb = m.value(ra), m.value(rb)
        if va is None or vb is None:
            continue
        a_vals.append(va)
        b_vals.append(vb)
        diffs.append(_wrap_deg(vb - va) if m.circular_deg else vb - va)
    mean = _circular_mean_deg if m.circular_deg else (lambda v: float(np.mean(v)) if v else None)
    d_mean, lo, hi = _t_interval(diffs)
    a_mean = mean(a_vals)

    def ci(values: list[float]) -> list[float | None]:  # each side's own 95 % interval of its mean
        return [None, None] if m.circular_deg else list(_t_interval(values)[1:])

    return {
        "n": len(diffs),
        "a_mean": a_mean,
        "b_mean": mean(b_vals),
        "a_ci": ci(a_vals),
        "b_ci": ci(b_vals),
        "diff": d_mean,
        "diff_ci": [lo, hi],
        "diff_pct": None if d_mean is None or not a_mean or m.circular_deg else 100.0 * d_mean / abs(a_mean),
    }


def _improvement_summary(
    name: str,
    reference: str | None,
    pairs: dict[str, list[tuple[dict[str, Any], dict[str, Any]]]],
) -> dict[str, Any]:
    """Improvement over rigid on A and on B from the matched, completed pairs only (the results
    table's estimator, trials.stats.improvement, on the trials both sides have), and B − A with its
    paired interval (trials.stats.paired_improvement_difference)."""
    out: dict[str, Any] = {"n": 0, "n_reference": 0, "reference": reference}
    out.update({"a_mean": None, "b_mean": None, "a_ci": [None, None], "b_ci": [None, None]})
    out.update({"diff": None, "diff_ci": [None, None], "diff_pct": None})
    if reference is None:
        return out

    def times(case: str, side: int) -> list[float]:
        return [float(p[side]["time_s"]) for p in pairs.get(case, [])]

    xa, xb, ra, rb = times(name, 0), times(name, 1), times(reference, 0), times(reference, 1)
    out["n"], out["n_reference"] = len(xa), len(ra)
    if not xa or not ra:
        return out
    if name == reference:  # the reference itself: exactly zero on both sides
        out.update({"a_mean": 0.0, "b_mean": 0.0, "a_ci": [0.0, 0.0], "b_ci": [0.0, 0.0]})
        out.update({"diff": 0.0, "diff_ci": [0.0, 0.0]})
        return out
    for side, case_t, ref_t in (("a", xa, ra), ("b", xb, rb)):
        imp = improvement(case_stats(case_t), case_stats(ref_t))
        out[f"{side}_mean"] = _finite(imp.pct)
        out[f"{side}_ci"] = [_finite(imp.ci_pct[0]), _finite(imp.ci_pct[1])]
    d = paired_improvement_difference(xa, xb, ra, rb)
    out["diff"] = _finite(d.pct)
    out["diff_ci"] = [_finite(d.ci_pct[0]), _finite(d.ci_pct[1])]
    return out


def _pick(row: dict[str, Any]) -> dict[str, Any]:
    keys = (
        "key",
        "status",
        "reason",
        "time_s",
        "measured_phase_deg",
        "mean_current_rear_a",
        "mean_current_front_a",
        "energy_j",
        "distance_mm",
        "rrd",
    )
    return {k: row.get(k) for k in keys}


def compare_folders(dir_a: Path, dir_b: Path) -> dict[str, Any]:
    """The comparison of two results folders as one JSON-ready document (what `--json` prints).
    CompareError for a folder that is not a results folder, or campaigns that differ in anything but
    the device (naming every difference)."""
    from trials.report import case_table

    dir_a, dir_b = Path(dir_a), Path(dir_b)
    camp_a, rows_a = _load(dir_a)
    camp_b, rows_b = _load(dir_b)
    differences = campaign_differences(camp_a, camp_b)
    if differences:
        shown = "; ".join(differences[:6]) + (
            f"; and {len(differences) - 6} more" if len(differences) > 6 else ""
        )
        raise CompareError(f"{dir_a} and {dir_b}: the campaigns differ in more than the device: {shown}")

    def index(rows: list[dict[str, Any]]) -> dict[tuple[str, int], dict[str, Any]]:
        return {(str(r["case_name"]), int(r["repetition"])): r for r in rows}

    ia, ib = index(rows_a), index(rows_b)
    order = [str(c["name"]) for c in camp_a.get("cases") or []]
    order += [n for n in dict.fromkeys(k[0] for k in [*ia, *ib]) if n not in order]
    table_a = {str(e["name"]): e for e in case_table(rows_a, camp_a)}  # each case's reference

    trials: list[dict[str, Any]] = []
    matched: dict[str, list[tuple[dict[str, Any], dict[str, Any]]]] = {}
    for name in order:
        reps = sorted({r for (c, r) in [*ia, *ib] if c == name})
        pairs = []
        for rep in reps:
            ra, rb = ia.get((name, rep)), ib.get((name, rep))
            trials.append(
                {
                    "case": name,
                    "repetition": rep,
                    "a": _pick(ra) if ra else None,
                    "b": _pick(rb) if rb else None,
                }
            )
            done = ra and rb and ra["status"] == "completed" and rb["status"] == "completed"
            if done and _finite(ra.get("time_s")) is not None and _finite(rb.get("time_s")) is not None:
                pairs.append((ra, rb))
        matched[name] = pairs
    cases: list[dict[str, Any]] = []
    for name in order:
        measures = {m.key: _measure_summary(m, matched[name]) for m in MEASURES}
        reference = (table_a.get(name) or {}).get("reference")
        measures[IMPROVEMENT[0]] = _improvement_summary(name, reference, matched)
        cases.append({"name": name, "pairs": len(matched[name]), "measures": measures})

    return {
        "a": {"dir": str(dir_a), "device": camp_a.get("device"), "trials": len(rows_a)},
        "b": {"dir": str(dir_b), "device": camp_b.get("device"), "trials": len(rows_b)},
        "campaign": camp_a.get("name"),
        "measures": [{"key": m.key, "label": m.label} for m in MEASURES]
        + [{"key": IMPROVEMENT[0], "label": IMPROVEMENT[1]}],
        "cases": cases,
        "trials": trials,
        "matched": sum(1 for t in trials if t["a"] and t["b"]),
        "a_only": [f"{t['case']} rep {t['repetition']}" for t in trials if t["a"] and not t["b"]],
        "b_only": [f"{t['case']} rep {t['repetition']}" for t in trials if t["b"] and not t["a"]],
    }


# ------------------------------------------------------------------------------------- output

TEXT_MEASURES = ("time_s", IMPROVEMENT[0], "measured_phase_deg", "mean_current_a", "energy_j")


def _num(x: float | None, spec: str) -> str:
    return "–" if x is None else format(x, spec)


def text_report(doc: dict[str, Any]) -> str:
    """The comparison as text that fits 80 columns: per case, each measure on A and B, and B − A
    with its 95 % interval."""
    labels = {m["key"]: m["label"] for m in doc["measures"]}
    digits = {"time_s": ".2f", "improvement_pct": ".2f", "measured_phase_deg": ".1f"}
    digits.update({"mean_current_a": ".4f", "energy_j": ".3f"})
    lines = [
        f"A: {doc['a']['dir']} ({doc['a']['device']}, {doc['a']['trials']} trials)",
        f"B: {doc['b']['dir']} ({doc['b']['device']}, {doc['b']['trials']} trials)",
        f"{doc['matched']} trials matched by case and repetition"
        + (f"; only in A: {', '.join(doc['a_only'])}" if doc["a_only"] else "")
        + (f"; only in B: {', '.join(doc['b_only'])}" if doc["b_only"] else ""),
    ]
    head = f"{'measure':<31} {'A':>8} {'B':>8}  B − A (95 % CI)"
    for case in doc["cases"]:
        lines += ["", f"{case['name']}  ({case['pairs']} completed pairs)", head]
        for key in TEXT_MEASURES:
            s = case["measures"][key]
            f = digits.get(key, ".3g")
            lo, hi = s["diff_ci"]
            ci = "" if lo is None else f" ({_num(lo, '+' + f)} to {_num(hi, '+' + f)})"
            diff = _num(s["diff"], "+" + f) + ci
            lines.append(f"{labels[key]:<31} {_num(s['a_mean'], f):>8} {_num(s['b_mean'], f):>8}  {diff}")
    return "\n".join(lines)


PLOT_MEASURES = TEXT_MEASURES
PLOT_SUFFIXES = (".png", ".svg", ".pdf")  # what `--plot` may be drawn as (matplotlib's formats)


def plot_comparison(doc: dict[str, Any], path: Path) -> Path:
    """Each measure in its own panel: A and B side by side per case with each one's 95 % interval
    (top row), and B − A with its 95 % interval (bottom row)."""
    from matplotlib.figure import Figure

    labels = {m["key"]: m["label"] for m in doc["measures"]}
    names = [c["name"] for c in doc["cases"]]
    x = np.arange(len(names))
    fig = Figure(figsize=(3.2 * len(PLOT_MEASURES), 7.2), layout="constrained")
    axes = fig.subplots(2, len(PLOT_MEASURES), sharex=True, squeeze=False)
    a_label = f"A: {doc['a']['device']} ({Path(doc['a']['dir']).name})"
    b_label = f"B: {doc['b']['device']} ({Path(doc['b']['dir']).name})"
    for j, key in enumerate(PLOT_MEASURES):
        top, bottom = axes[0][j], axes[1][j]
        rows = [c["measures"][key] for c in doc["cases"]]

        def val(r: dict[str, Any], k: str) -> float:
            v = r.get(k)
            return math.nan if v is None else float(v)

        for offset, side, label, color in ((-0.12, "a", a_label, "#1f77b4"), (0.12, "b", b_label, "#ff7f0e")):
            y = np.array([val(r, f"{side}_mean") for r in rows])
            ci = [r.get(f"{side}_ci") for r in rows]
            yerr = None
            if all(c is not None and c[0] is not None and c[1] is not None for c in ci):
                yerr = np.array([[y[i] - ci[i][0], ci[i][1] - y[i]] for i in range(len(rows))]).T
            top.errorbar(x + offset, y, yerr=yerr, fmt="o", capsize=3, color=color, label=label)
        top.set_title(labels[key], fontsize=10)
        d = np.array([val(r, "diff") for r in rows])
        lo = np.array([math.nan if r["diff_ci"][0] is None else float(r["diff_ci"][0]) for r in rows])
        hi = np.array([math.nan if r["diff_ci"][1] is None else float(r["diff_ci"][1]) for r in rows])
        err = np.vstack([np.where(np.isfinite(lo), d - lo, 0.0), np.where(np.isfinite(hi), hi - d, 0.0)])
        bottom.errorbar(x, d, yerr=err, fmt="s", capsize=3, color="#2ca02c")
        bottom.axhline(0.0, color="0.5", linewidth=0.8)
        bottom.set_title("B − A, with 95 % interval", fontsize=10)
        bottom.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
        for ax in (top, bottom):
            ax.grid(True, alpha=0.3)
            ax.ticklabel_format(axis="y", useOffset=False, style="plain")
        for ax, values in (
            (top, np.concatenate([[val(r, "a_mean"), val(r, "b_mean")] for r in rows])),
            (bottom, d),
        ):
            finite = values[np.isfinite(values)]
            floor = 5.0 if key == "measured_phase_deg" else 0.0  # a flat line reads as flat, not as noise
            if finite.size and np.ptp(finite) < floor:
                mid = float(finite.mean())
                ax.set_ylim(mid - floor, mid + floor)
    axes[0][0].legend(fontsize=8, loc="best")
    fig.suptitle(
        f"{doc['campaign']}: {doc['matched']} trials matched by case and repetition "
        "(points: means of completed pairs)",
        fontsize=11,
    )
    path = Path(path)
    image = io.BytesIO()
    fig.savefig(image, dpi=120, format=path.suffix.lower().lstrip("."))
    with open(path, "wb") as f:  # closed here, so a full disk is an OSError, not a silent half file
        f.write(image.getvalue())
    return path


def compare_document(dir_a: str, dir_b: str, *, plot: str | None) -> dict[str, Any]:
    """The comparison (compare_folders), drawn to `plot` (a .png, .svg or .pdf path; None or "off"
    for none) and named in its "plot". CompareError for bad input, before anything is drawn."""
    drawn = plot is not None and plot != "off"
    if drawn:  # checked before anything is read or drawn
        target = Path(plot)
        if target.suffix.lower() not in PLOT_SUFFIXES:
            raise CompareError(f"--plot {plot}: must end in {', '.join(PLOT_SUFFIXES)} (or be off)")
        if target.is_dir() or not target.parent.is_dir():
            raise CompareError(f"--plot {plot}: not a file in an existing folder")
    doc = compare_folders(Path(dir_a), Path(dir_b))
    doc["plot"] = None
    if drawn:
        from trials.report import missing_glyphs_quiet

        try:
            with missing_glyphs_quiet():
                doc["plot"] = str(plot_comparison(doc, target))
        except OSError as exc:
            raise CompareError(f"--plot {plot}: cannot write it ({exc.strerror or exc})") from exc
    return doc


def compare_text(doc: dict[str, Any]) -> str:
    return text_report(doc) + (f"\n\nplot: {doc['plot']}" if doc["plot"] else "")
