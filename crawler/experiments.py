"""The experiment commands: trial, table3, campaign, sweep-phase, find-phase, seek-phase (its own
module, crawler.seek_cmd), report, view, compare.

Each one parses its options into a campaign and a source of trials, hands them to the engine
(through `crawler.run`), and prints what came back. No trial runs here.
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import json
import math
import shutil
import sqlite3
import sys
from pathlib import Path
from typing import Any

from crawler.common import EXIT_FAILED, EXIT_OK, DeviceError, UsageError, config_trial, emit

__all__ = ["add_parsers"]

TRIAL_OPTIONS = {
    "spine": "spine",
    "stiffness": "stiffness_n_per_mm",
    "phase": "phase_deg",
    "frequency": "frequency_hz",
    "amplitude": "amplitude_mm",
    "duty": "duty",
    "distance": "distance_mm",
    "timeout": "timeout_s",
}


def _trial_fields(args: argparse.Namespace) -> dict[str, Any]:
    """The trial fields given as options (only those given)."""
    return {f: getattr(args, o) for o, f in TRIAL_OPTIONS.items() if getattr(args, o, None) is not None}


def _load_campaign(args: argparse.Namespace, builtin: str | None) -> Any:
    from trials.campaign import Campaign, CampaignError, builtin_campaign

    try:
        campaign = builtin_campaign(builtin) if builtin else Campaign.from_toml(Path(args.file))
        if args.reps is not None:
            campaign = campaign.with_reps(args.reps)
        if args.seed is not None:
            top = 2**32 - 1 - campaign.reps
            if not 0 <= args.seed <= top:
                raise UsageError(f"--seed {args.seed}: must be from 0 to {top}")
            campaign = dataclasses.replace(campaign, base_seed=args.seed)
        overrides = config_trial(args)
        return campaign.with_trial_overrides(overrides) if overrides else campaign
    except CampaignError as exc:
        raise UsageError(str(exc)) from exc


def _failed(rows: list[dict[str, Any]]) -> bool:
    return any(r["status"] != "completed" for r in rows)


def _warn_failed(rows: list[dict[str, Any]]) -> None:
    """One line on stderr per trial that did not complete, saying why (text and --json alike)."""
    for r in rows:
        if r["status"] != "completed":
            print(f"crawler: trial {r['key']} ({r['status']}): {r['reason']}", file=sys.stderr)


def _width() -> int | None:
    """The terminal's width when stdout is one (tables are fitted to it); None for files and pipes."""
    return shutil.get_terminal_size().columns if sys.stdout.isatty() else None


def _cmd_table3(args: argparse.Namespace, builtin: str | None = "table3") -> int:
    from crawler.run import report, run
    from trials.report import case_table, markdown_table
    from trials.tasks import FixedList

    campaign = _load_campaign(args, builtin)
    store = run(args, campaign, FixedList(campaign.tasks()), retry_failed=args.retry_failed)
    report(args, store.folder)
    with store:
        rows = store.rows()
        cases = case_table(rows, store.campaign)
    _warn_failed(rows)
    doc = {
        "status": "failed" if _failed(rows) else "ok",
        "device": args.device,
        "cases": cases,
        "out": str(store.folder),
    }
    width = _width()
    _emit_doc(args, doc, lambda d: markdown_table(d["cases"], width=width) + f"\nresults: {d['out']}")
    return EXIT_FAILED if _failed(rows) else EXIT_OK


def _emit_doc(args: argparse.Namespace, doc: dict[str, Any], text: Any) -> None:
    """The command's document, with a "status" first (ok, or failed when a trial did not complete)."""
    emit(args, {"status": doc.get("status", "ok"), **doc}, text)


def _cmd_campaign(args: argparse.Namespace) -> int:
    return _cmd_table3(args, builtin=None)


def _one_case(args: argparse.Namespace, kind: str, name: str, fields: dict[str, Any], reps: int) -> Any:
    from trials.campaign import Campaign, CampaignError

    top = 2**32 - 1 - reps
    if args.seed is not None and not 0 <= args.seed <= top:  # named as the user typed it
        raise UsageError(f"--seed {args.seed}: must be from 0 to {top}")
    doc = {
        "name": name,
        "kind": kind,
        "reps": reps,
        "base_seed": args.seed if args.seed is not None else 1,
        "case": [{"name": name, **config_trial(args), **fields}],
    }
    try:
        return Campaign.from_dict(doc, source=kind)
    except CampaignError as exc:
        raise UsageError(str(exc).replace(f"{kind}: case {name!r}: ", "")) from exc


def _trial_doc(row: dict[str, Any], folder: Path) -> dict[str, Any]:
    from trials.report import loss_of

    return {
        "status": row["status"],
        "reason": row["reason"],
        "time_s": row["time_s"],
        "distance_mm": row["distance_mm"],
        "mean_speed_mm_s": row["mean_speed_mm_s"],
        "measured_phase_deg": row["measured_phase_deg"],
        "mean_current_a": [row["mean_current_rear_a"], row["mean_current_front_a"]],
        "energy_j": row["energy_j"],
        "slip_mm": [row["slip_rear_mm"], row["slip_front_mm"]],
        "loss": loss_of(row),
        "rrd": str(folder / row["rrd"]) if row.get("rrd") else None,
        "spec": json.loads(row["spec_json"]),
        "out": str(folder),
    }


def _num(x: float | None, spec: str, unit: str = "") -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:{spec}}{unit}"


def _trial_text(d: dict[str, Any]) -> str:
    """A trial for a reader: what happened, the figures with units, the link's health, the files."""
    spec = d["spec"]
    spine = "rigid spine" if spec["spine"] == "rigid" else f"spring spine {spec['stiffness_n_per_mm']:g} N/mm"
    head = f"{spine}, phase {spec['phase_deg']:g}°, {spec['frequency_hz']:g} Hz, ±{spec['amplitude_mm']:g} mm"
    if d["status"] == "completed":
        what = f"completed {spec['distance_mm']:g} mm in {_num(d['time_s'], '.2f', ' s')}"
    else:
        what = f"{d['status']}: {d['reason']}"
    cur = d["mean_current_a"]
    slip = d["slip_mm"]
    lines = [
        head,
        what,
        f"  distance     {_num(d['distance_mm'], '.0f', ' mm')}, "
        f"mean speed {_num(d['mean_speed_mm_s'], '.1f', ' mm/s')}",
        f"  phase        {_num(d['measured_phase_deg'], '.1f', '°')} measured",
        f"  current      rear {_num(cur[0], '.3f', ' A')}, front {_num(cur[1], '.3f', ' A')} (mean |I|)",
        f"  energy       {_num(d['energy_j'], '.1f', ' J')}",
        f"  foot slip    rear {_num(slip[0], '.2f', ' mm')}, front {_num(slip[1], '.2f', ' mm')}",
        f"  telemetry    {d['loss']['summary']}",
    ]
    if d.get("rrd"):
        lines.append(f"recording: {d['rrd']}")
    lines.append(f"results: {d['out']}")
    if d.get("error"):
        lines.append(f"error: {d['error']['message']}")
    return "\n".join(lines)


def _cmd_trial(args: argparse.Namespace) -> int:
    from crawler.run import run
    from trials.store import ResultsStore, ResultsStoreError
    from trials.tasks import FixedList

    fields = _trial_fields(args)
    name = "rigid" if fields.get("spine") == "rigid" else f"spring {fields.get('stiffness_n_per_mm')} N/mm"
    campaign = _one_case(args, "trial", name, fields, 1)
    try:
        store = run(args, campaign, FixedList(campaign.tasks()), with_report=False)
    except DeviceError as exc:
        # The trial ended in a fault the robot could not recover from: it is in the store; show it.
        if exc.out is None:
            raise
        try:
            with ResultsStore.open(exc.out, readonly=True) as failed:
                rows = failed.rows()
        except ResultsStoreError:
            raise exc from None
        if not rows:
            raise
        doc = _trial_doc(rows[-1], exc.out) | {
            "error": {"kind": type(exc.__cause__ or exc).__name__, "message": str(exc)}
        }
        emit(args, doc, _trial_text)
        print(f"crawler: {exc}", file=sys.stderr)
        return EXIT_FAILED
    with store:
        row = store.rows()[-1]
    doc = _trial_doc(row, store.folder)
    emit(args, doc, _trial_text)
    _warn_failed([row])  # one line on stderr saying why, with --json too
    return EXIT_OK if row["status"] == "completed" else EXIT_FAILED


def _parse_phases(text: str) -> list[float]:
    import numpy as np

    from trials.campaign import MAX_PHASES

    try:
        start, stop, step = (float(x) for x in text.split(":"))
    except ValueError:
        raise UsageError(f"--phases {text!r}: expected START:STOP:STEP in degrees, e.g. 0:360:10") from None
    if not all(math.isfinite(x) for x in (start, stop, step)):
        raise UsageError(f"--phases {text!r}: expected finite numbers")
    if step <= 0 or stop <= start or not 0 <= start < 360 or stop > 360:
        raise UsageError(f"--phases {text!r}: need 0 ≤ START < STOP ≤ 360 and STEP > 0")
    if (stop - start) / step > MAX_PHASES:
        raise UsageError(f"--phases {text!r}: more than {MAX_PHASES} phases; use a step of 0.1° or more")
    return [float(p) for p in np.arange(start, stop - 1e-9, step)]


def _cmd_sweep_phase(args: argparse.Namespace) -> int:
    from crawler.run import report, run
    from trials.campaign import CampaignError, summary_points
    from trials.tasks import FixedList

    phases = _parse_phases(args.phases)
    fields = {k: v for k, v in _trial_fields(args).items() if k != "phase_deg"}
    spine = fields.get("spine")
    name = "rigid" if spine == "rigid" else f"spring {fields.get('stiffness_n_per_mm')} N/mm"
    base = _one_case(args, "sweep-phase", name, fields, args.reps or 1)
    try:
        # One case over many phases (not a case per phase): the report draws its phase response.
        campaign = base.with_phases(phases)
        tasks = campaign.tasks()
    except CampaignError as exc:
        raise UsageError(str(exc)) from exc
    store = run(args, campaign, FixedList(tasks), retry_failed=args.retry_failed)
    with store:
        rows = store.rows()
    report(args, store.folder)
    _warn_failed(rows)
    points = summary_points(rows)
    best = min(points, key=lambda p: p["mean_time_s"])["phase_deg"] if points else None
    doc = {
        "status": "failed" if _failed(rows) else "ok",
        "points": points,
        "best_phase_deg": best,
        "out": str(store.folder),
    }

    def text(d: dict[str, Any]) -> str:
        lines = [
            f"{p['phase_deg']:>6g}°  {p['mean_time_s']:.3f} s  ({len(p['times_s'])} trials)"
            for p in d["points"]
        ]
        best_text = "–" if d["best_phase_deg"] is None else f"{d['best_phase_deg']:g}°"
        return "\n".join([*lines, f"best phase: {best_text}", f"results: {d['out']}"])

    _emit_doc(args, doc, text)
    return EXIT_FAILED if _failed(rows) else EXIT_OK


def _cmd_find_phase(args: argparse.Namespace) -> int:
    from crawler.run import report, rerun_mode, run
    from trials.phase import PhaseSearch, PhaseSource

    if args.budget < 6:
        raise UsageError(f"--budget {args.budget}: at least 6 trials (the first six spread the phases)")
    if args.budget > 1000:
        raise UsageError(f"--budget {args.budget}: at most 1000 trials")
    if args.workers < 1:
        raise UsageError(f"--workers {args.workers}: must be at least 1")
    rerun_mode(args)
    fields = {k: v for k, v in _trial_fields(args).items() if k != "phase_deg"}
    campaign = _one_case(args, "find-phase", "find-phase", fields, 1)
    search = PhaseSearch(budget=args.budget, seed=args.seed or 0, batch=args.workers)
    # The search is part of what the folder holds: --resume must continue the same one.
    campaign = dataclasses.replace(
        campaign, extra={"search": {"budget": args.budget, "seed": args.seed or 0, "batch": args.workers}}
    )
    source = PhaseSource(campaign.tasks()[0].spec, search)
    store = run(args, campaign, source)
    with store:
        rows = store.rows()
    out = store.folder
    report(args, out)
    points = search.points
    failed = [r for r in rows if r["status"] != "completed"]
    _warn_failed(failed)
    try:
        fit = search.fit()
    except ValueError as exc:  # too few trials finished to fit a response: no best phase to give
        print(f"crawler: find-phase: no best phase: {exc}", file=sys.stderr)
        fit = None
    # What happened to the search, said once: a trial that timed out is a phase slower than the
    # timeout (the fit goes on without it), not a failure of the search; one that faulted or was
    # aborted is the robot's, and fails the command whatever the fit says.
    search_outcome = "none" if fit is None else "found" if fit.local is not None else "undecided"
    broke = [r for r in failed if r["status"] != "timeout"]
    status = "failed" if search_outcome == "none" or broke else "ok"
    timeout_s = campaign.tasks()[0].spec.timeout_s
    doc = {
        "status": status,
        "search": search_outcome,
        "best_phase_deg": fit.best_phase_deg if fit is not None else None,
        "ci_deg": [fit.ci_deg[0], fit.ci_deg[1]] if fit is not None else [None, None],
        "trials": len(points),
        "timed_out": len(failed) - len(broke),
        "points": [{"phase_deg": p, "time_s": None if math.isnan(t) else t} for p, t in points],
        "failed": [
            {"key": r["key"], "phase_deg": r["phase_deg"], "status": r["status"], "reason": r["reason"]}
            for r in failed
        ],
        "out": str(out),
    }
    _emit_doc(args, doc, lambda d: _find_phase_text(d, timeout_s))
    return EXIT_FAILED if status == "failed" else EXIT_OK


def _find_phase_text(d: dict[str, Any], timeout_s: float) -> str:
    if d["best_phase_deg"] is None:
        head = "no best phase"
    else:
        interval = f"95 % interval {d['ci_deg'][0]:g}° to {d['ci_deg'][1]:g}°"
        head = f"best phase {d['best_phase_deg']:g}° ({interval})"
        if d["search"] == "undecided":  # the evidence cannot place the minimum: say so
            head = (
                f"no minimum pinned down: too few trials near the fastest; the fitted curve's lowest "
                f"point is {d['best_phase_deg']:g}° ({interval}); a larger --budget places it"
            )
    lines = [head + f" from {d['trials']} trials"]
    if d["timed_out"]:
        lines.append(
            f"{d['timed_out']} trial(s) timed out (slower than {timeout_s:g} s at their phase); "
            "the fit goes on without them"
        )
    broke = len(d["failed"]) - d["timed_out"]
    if broke:
        lines.append(f"{broke} trial(s) faulted or were aborted: the robot's, not the search's (see stderr)")
    return "\n".join([*lines, f"results: {d['out']}"])


def _cmd_report(args: argparse.Namespace) -> int:
    from trials.report import case_table, markdown_table, write_report
    from trials.store import ResultsStore, ResultsStoreError

    folder = Path(args.dir)
    try:
        with ResultsStore.open(folder, readonly=True) as store:
            cases = case_table(store.rows(), store.campaign)
    except ResultsStoreError as exc:
        raise UsageError(str(exc)) from exc
    except (OSError, sqlite3.Error) as exc:  # a folder we may not read
        why = getattr(exc, "strerror", None) or exc
        raise UsageError(f"{folder}: cannot read its results ({why})") from exc
    except (TypeError, ValueError) as exc:  # a row edited by hand: a time that is not a number
        raise UsageError(f"{folder}: a trial's row is damaged ({exc})") from exc
    not_written = None
    try:
        paths = write_report(folder)
    except OSError as exc:
        why = f"{exc.strerror or exc}" + (f": {exc.filename}" if exc.filename else "")
        if exc.errno not in (errno.EROFS, errno.EACCES, errno.EPERM):  # a damaged folder: no report
            raise UsageError(f"{folder}: tables and plots not written ({why})") from exc
        # a folder we may read but not write (archived, read-only media): the table still prints,
        # and both the text and the JSON say that nothing was written
        print(f"crawler: {folder}: tables and plots not written ({why})", file=sys.stderr)
        paths, not_written = [], why
    doc = {"out": str(folder), "files": [str(p) for p in paths], "not_written": not_written, "cases": cases}
    width = _width()
    _emit_doc(args, doc, lambda d: "\n".join([markdown_table(d["cases"], width=width), *d["files"]]).rstrip())
    return EXIT_OK


def _cmd_view(args: argparse.Namespace) -> int:
    from trials.viewer import view

    return view(args.paths)


def _cmd_compare(args: argparse.Namespace) -> int:
    from trials.compare import CompareError, compare_document, compare_text

    try:
        doc = compare_document(args.dir_a, args.dir_b, plot=args.plot)
    except CompareError as exc:
        raise UsageError(str(exc)) from exc
    emit(args, doc, compare_text)
    return EXIT_OK


# The trial options and the TrialSpec fields they set (units, ranges and defaults from TrialSpec).
TRIAL_FLAGS = (
    ("--frequency", "frequency_hz", "HZ"),
    ("--amplitude", "amplitude_mm", "MM"),
    ("--duty", "duty", "D"),
    ("--distance", "distance_mm", "MM"),
    ("--timeout", "timeout_s", "S"),
)


def _trial_help(name: str) -> str:
    """ "drive frequency, Hz (0.05..20; default 2.18)": from the TrialSpec field's own metadata. A
    campaign file's or --config's [trial] table changes the default; the option wins over both."""
    from trials.spec import TrialSpec

    f = next(f for f in dataclasses.fields(TrialSpec) if f.name == name)
    lo, hi = f.metadata["range"]
    unit = f", {f.metadata['unit']}" if f.metadata["unit"] else ""
    return f"{f.metadata['doc']}{unit} ({lo:g}..{hi:g}; default {f.default:g})"


def add_parsers(sub: Any, device: argparse.ArgumentParser) -> None:
    """The experiment commands, on the `crawler` parser's subcommands."""
    run_opts = argparse.ArgumentParser(add_help=False, parents=[device])
    run_opts.add_argument(
        "--out", metavar="DIR", help="results folder (default runs/<date-time>-<kind>, never one that exists)"
    )
    run_opts.add_argument("--resume", action="store_true", help="continue the campaign in --out")
    run_opts.add_argument(
        "--rerun",
        default="save",
        metavar="off|save|live[=URI]",
        help="rerun recordings: none, a file per trial (default), or also stream to a viewer",
    )
    campaign_opts = argparse.ArgumentParser(add_help=False, parents=[run_opts])
    campaign_opts.add_argument("--reps", type=int, default=None, help="repetitions per case (1 to 1000)")
    campaign_opts.add_argument(
        "--workers", type=int, default=None, help="sim trials in parallel (default: cores)"
    )
    campaign_opts.add_argument("--dask", metavar="ADDR", help="hand sim trials to a Dask scheduler at ADDR")
    campaign_opts.add_argument(
        "--retry-failed",
        action="store_true",
        help="with --resume: run again the trials that ended in a fault",
    )
    trial_opts = argparse.ArgumentParser(add_help=False)
    trial_opts.add_argument(
        "--spine", choices=["rigid", "spring"], required=True, help="rigid plate or spring"
    )
    trial_opts.add_argument(
        "--stiffness",
        type=float,
        metavar="N_PER_MM",
        help="spring stiffness, N/mm (0.1..1000; a spring needs it)",
    )
    for flag, name, metavar in TRIAL_FLAGS:
        trial_opts.add_argument(flag, type=float, metavar=metavar, help=_trial_help(name))

    p = sub.add_parser(
        "table3", parents=[campaign_opts], help="the paper's Table 3: five cases × 3 repetitions"
    )
    p.set_defaults(run=_cmd_table3)
    p = sub.add_parser("campaign", parents=[campaign_opts], help="a campaign of your own, from a TOML file")
    p.add_argument("file", help="campaign TOML (see trials/table3.toml)")
    p.set_defaults(run=_cmd_campaign)
    p = sub.add_parser("trial", parents=[run_opts, trial_opts], help="one crawl trial")
    p.add_argument("--phase", type=float, metavar="DEG", help=_trial_help("phase_deg"))
    p.set_defaults(run=_cmd_trial)
    p = sub.add_parser(
        "sweep-phase", parents=[campaign_opts, trial_opts], help="crawl time over a grid of phases"
    )
    p.add_argument(
        "--phases", default="0:360:10", metavar="START:STOP:STEP", help="degrees (default 0:360:10)"
    )
    p.set_defaults(run=_cmd_sweep_phase)
    p = sub.add_parser("find-phase", parents=[run_opts, trial_opts], help="the best phase in few trials")
    p.add_argument("--budget", type=int, default=12, help="trials to spend (default 12)")
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="sim trials at a time (default 1, the sequential search; N > 1 proposes N trials at once)",
    )
    p.set_defaults(run=_cmd_find_phase)
    from crawler.seek_cmd import add_parser as add_seek_phase

    add_seek_phase(sub, run_opts, TRIAL_FLAGS, _trial_help)
    p = sub.add_parser("report", help="redraw tables and plots of a results folder")
    p.add_argument("dir")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    p.set_defaults(run=_cmd_report)
    p = sub.add_parser("view", help="open a run's .rrd files in the rerun viewer")
    p.add_argument("paths", nargs="+", metavar="PATH")
    p.set_defaults(run=_cmd_view)
    p = sub.add_parser("compare", help="the same campaign on two devices, side by side")
    p.add_argument("dir_a", metavar="DIR_A")
    p.add_argument("dir_b", metavar="DIR_B")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    p.add_argument(
        "--plot",
        metavar="FILE",
        default="compare.png",
        help="where to draw it: a .png, .svg or .pdf file, or off (default compare.png)",
    )
    p.set_defaults(run=_cmd_compare)
