"""The experiment commands' handlers: trial, table3, campaign, sweep-phase, find-phase, report, view."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tomllib
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from crawler.cli import EXIT_FAILED, EXIT_OK, DeviceError, UsageError, _emit, _params, _set_overrides

__all__ = ["add_parsers"]

LIVE_DEFAULT = "rerun+http://127.0.0.1:9876/proxy"


def _rerun(args: argparse.Namespace) -> tuple[str, str | None]:
    mode, _, uri = args.rerun.partition("=")
    if mode not in ("off", "save", "live"):
        raise UsageError(f"--rerun {args.rerun!r}: expected off, save or live[=URI]")
    if mode != "live" and uri:
        raise UsageError(f"--rerun {args.rerun!r}: only live takes a URI")
    return mode, ((uri or LIVE_DEFAULT) if mode == "live" else None)


def _config_trial(args: argparse.Namespace) -> dict[str, Any]:
    """[trial] of --config, then --set trial.KEY=VALUE (values parsed as numbers where they are)."""
    values: dict[str, Any] = {}
    if args.config:
        try:
            with open(args.config, "rb") as f:
                doc = tomllib.load(f)
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise UsageError(f"--config {args.config}: {exc}") from exc
        unknown = sorted(set(doc) - {"sim", "trial"})
        if unknown:
            raise UsageError(
                f"--config {args.config}: unknown table(s) {unknown}; expected [sim] and [trial]"
            )
        values.update(doc.get("trial", {}))
    for key, raw in _set_overrides(args.set).get("trial", {}).items():
        try:
            values[key] = int(raw) if raw.lstrip("-").isdigit() else float(raw)
        except ValueError:
            values[key] = raw
    return values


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


def _run(args: argparse.Namespace, campaign: Any, tasks: list[Any]) -> Any:
    from crawler.run import default_out, run
    from hal.errors import DeviceUriError, HalError, LimitError
    from trials.campaign import CampaignStopped

    mode, live = _rerun(args)
    if args.resume and not args.out:
        raise UsageError("--resume needs --out DIR (the folder to continue)")
    out = Path(args.out) if args.out else default_out(campaign.kind)
    try:
        return run(
            campaign,
            tasks,
            device=args.device,
            params=_params(args),
            out=out,
            resume=args.resume,
            workers=getattr(args, "workers", 1),
            dask=getattr(args, "dask", None),
            recorder_mode=mode,
            live_uri=live,
            yes=args.yes,
            progress=not args.json and sys.stderr.isatty(),
        )
    except (DeviceUriError, LimitError) as exc:
        raise UsageError(str(exc)) from exc
    except (HalError, CampaignStopped) as exc:
        raise DeviceError(f"{exc} (the results so far are in {out})") from exc
    except ValueError as exc:  # results folder, resume mismatch, dask on hardware
        raise UsageError(str(exc)) from exc


def _load_campaign(args: argparse.Namespace, builtin: str | None) -> Any:
    from trials.campaign import Campaign, CampaignError, builtin_campaign

    try:
        campaign = builtin_campaign(builtin) if builtin else Campaign.from_toml(Path(args.file))
        if args.reps is not None:
            if args.reps < 1:
                raise UsageError(f"--reps {args.reps}: must be at least 1")
            campaign = dataclasses.replace(campaign, reps=args.reps)
        if args.seed is not None:
            campaign = dataclasses.replace(campaign, base_seed=args.seed)
        overrides = _config_trial(args)
        return campaign.with_trial_overrides(overrides) if overrides else campaign
    except CampaignError as exc:
        raise UsageError(str(exc)) from exc


def _failed(rows: list[dict[str, Any]]) -> bool:
    return any(r["status"] != "completed" for r in rows)


def _cmd_table3(args: argparse.Namespace, builtin: str | None = "table3") -> int:
    from trials.report import case_table, markdown_table, write_report

    campaign = _load_campaign(args, builtin)
    store = _run(args, campaign, campaign.tasks())
    with store:
        rows = store.rows()
        cases = case_table(rows, store.campaign)
    write_report(store.folder)
    doc = {"device": args.device, "cases": cases, "out": str(store.folder)}
    _emit(args, doc, lambda d: markdown_table(d["cases"]) + f"\nresults: {d['out']}")
    return EXIT_FAILED if _failed(rows) else EXIT_OK


def _cmd_campaign(args: argparse.Namespace) -> int:
    return _cmd_table3(args, builtin=None)


def _one_case(args: argparse.Namespace, kind: str, name: str, fields: dict[str, Any], reps: int) -> Any:
    from trials.campaign import Campaign, CampaignError

    doc = {
        "name": name,
        "kind": kind,
        "reps": reps,
        "base_seed": args.seed if args.seed is not None else 1,
        "case": [{"name": name, **_config_trial(args), **fields}],
    }
    try:
        return Campaign.from_dict(doc, source=kind)
    except CampaignError as exc:
        raise UsageError(str(exc).replace(f"{kind}: case {name!r}: ", "")) from exc


def _cmd_trial(args: argparse.Namespace) -> int:
    fields = _trial_fields(args)
    name = "rigid" if fields.get("spine") == "rigid" else f"spring {fields.get('stiffness_n_per_mm')} N/mm"
    campaign = _one_case(args, "trial", name, fields, 1)
    store = _run(args, campaign, campaign.tasks())
    with store:
        row = store.rows()[-1]
    doc = {
        "status": row["status"],
        "reason": row["reason"],
        "time_s": row["time_s"],
        "distance_mm": row["distance_mm"],
        "mean_speed_mm_s": row["mean_speed_mm_s"],
        "measured_phase_deg": row["measured_phase_deg"],
        "mean_current_a": [row["mean_current_rear_a"], row["mean_current_front_a"]],
        "energy_j": row["energy_j"],
        "slip_mm": [row["slip_rear_mm"], row["slip_front_mm"]],
        "rrd": str(store.folder / row["rrd"]) if row.get("rrd") else None,
        "spec": json.loads(row["spec_json"]),
        "out": str(store.folder),
    }
    _emit(args, doc, lambda d: "\n".join(f"{k}: {v}" for k, v in d.items()))
    return EXIT_OK if row["status"] == "completed" else EXIT_FAILED


def _parse_phases(text: str) -> list[float]:
    import numpy as np

    try:
        start, stop, step = (float(x) for x in text.split(":"))
    except ValueError:
        raise UsageError(f"--phases {text!r}: expected START:STOP:STEP in degrees, e.g. 0:360:10") from None
    if step <= 0 or stop <= start or not 0 <= start < 360 or stop > 360:
        raise UsageError(f"--phases {text!r}: need 0 ≤ START < STOP ≤ 360 and STEP > 0")
    return [float(p) for p in np.arange(start, stop - 1e-9, step)]


def _cmd_sweep_phase(args: argparse.Namespace) -> int:
    from trials.campaign import Case, summary_points
    from trials.report import write_report

    phases = _parse_phases(args.phases)
    fields = {k: v for k, v in _trial_fields(args).items() if k != "phase_deg"}
    base = _one_case(args, "sweep-phase", "sweep", fields, args.reps or 1)
    cases = tuple(Case(f"phase {p:g}", {**base.cases[0].trial, "phase_deg": p}) for p in phases)
    campaign = dataclasses.replace(base, cases=cases)
    store = _run(args, campaign, campaign.tasks())
    with store:
        rows = store.rows()
    write_report(store.folder)
    points = summary_points(rows)
    best = min(points, key=lambda p: p["mean_time_s"])["phase_deg"] if points else None
    doc = {"points": points, "best_phase_deg": best, "out": str(store.folder)}

    def text(d: dict[str, Any]) -> str:
        lines = [
            f"{p['phase_deg']:>6g}°  {p['mean_time_s']:.3f} s  ({len(p['times_s'])} trials)"
            for p in d["points"]
        ]
        return "\n".join([*lines, f"best phase: {d['best_phase_deg']}°", f"results: {d['out']}"])

    _emit(args, doc, text)
    return EXIT_FAILED if _failed(rows) else EXIT_OK


def _cmd_find_phase(args: argparse.Namespace) -> int:
    from crawler.run import campaign_doc, default_out, open_store
    from crawler.wiring import open_robot
    from hal.errors import DeviceUriError, HalError, LimitError
    from hal.robot import stop_on_signals
    from trials.campaign import CampaignStopped, Recorder, preflight
    from trials.phase import PhaseSearch
    from trials.report import write_report
    from trials.trial import TrialAborted, run_trial

    if args.budget < 6:
        raise UsageError(f"--budget {args.budget}: at least 6 trials (the first six spread the phases)")
    mode, live = _rerun(args)
    fields = {k: v for k, v in _trial_fields(args).items() if k != "phase_deg"}
    campaign = _one_case(args, "find-phase", "find-phase", fields, 1)
    tasks = campaign.tasks()
    base_spec = tasks[0].spec
    out = Path(args.out) if args.out else default_out("find-phase")
    recorder = Recorder(mode, out, live)
    store = None
    try:
        with stop_on_signals(), open_robot(args.device, params=_params(args), yes=args.yes) as robot:
            preflight(robot, tasks)  # before the folder is made or anything moves
            store = open_store(out, campaign_doc(campaign, args.device, _params(args)), args.resume)
            done = {r["key"]: r for r in store.rows() if r["status"] != "aborted"}

            def measure(phase: float, i: int) -> float:
                assert store is not None
                key = f"trial{i:02d}@{phase:g}"
                if key in done:  # --resume: the search makes the same choices from the same data
                    t = done[key]["time_s"]
                    return float(t) if t is not None else math.nan
                spec = base_spec.replace(phase_deg=phase, repetition=i, seed=base_spec.seed + i)
                started = datetime.now(UTC)
                try:
                    result = run_trial(robot, spec)
                except TrialAborted as stop:
                    store.record(key, "find-phase", stop.result, started_at=started, wall_s=0.0, rrd=None)
                    raise
                rrd = recorder.record(result, key)
                wall = (datetime.now(UTC) - started).total_seconds()
                store.record(key, "find-phase", result, started_at=started, wall_s=wall, rrd=rrd)
                if result.status == "fault" and not robot.recover(result.reason):
                    raise CampaignStopped(f"trial at {phase:g}°: {result.reason}")
                return result.time_s if result.status == "completed" else math.nan

            try:
                fit, points = PhaseSearch(budget=args.budget, seed=args.seed or 0).run(measure)
            except ValueError as exc:  # too few trials finished to fit anything
                raise DeviceError(f"find-phase: {exc} (the results so far are in {out})") from exc
        store.export_csv()
    except (DeviceUriError, LimitError) as exc:
        raise UsageError(str(exc)) from exc
    except (HalError, CampaignStopped) as exc:
        raise DeviceError(f"{exc} (the results so far are in {out})") from exc
    except ValueError as exc:  # the results folder
        raise UsageError(str(exc)) from exc
    finally:
        if store is not None:
            store.close()
    write_report(out)
    doc = {
        "best_phase_deg": fit.best_phase_deg,
        "ci_deg": [fit.ci_deg[0], fit.ci_deg[1]],
        "trials": len(points),
        "points": [{"phase_deg": p, "time_s": None if math.isnan(t) else t} for p, t in points],
        "out": str(out),
    }
    _emit(
        args,
        doc,
        lambda d: (
            f"best phase {d['best_phase_deg']:g}° (95 % interval {d['ci_deg'][0]:g}° to "
            f"{d['ci_deg'][1]:g}°) from {d['trials']} trials\nresults: {d['out']}"
        ),
    )
    return EXIT_FAILED if any(math.isnan(t) for _, t in points) else EXIT_OK


def _cmd_report(args: argparse.Namespace) -> int:
    from trials.report import case_table, markdown_table, write_report
    from trials.store import ResultsStore, ResultsStoreError

    folder = Path(args.dir)
    try:
        paths = write_report(folder)
        with ResultsStore.open(folder) as store:
            cases = case_table(store.rows(), store.campaign)
    except ResultsStoreError as exc:
        raise UsageError(str(exc)) from exc
    doc = {"out": str(folder), "files": [str(p) for p in paths], "cases": cases}
    _emit(args, doc, lambda d: markdown_table(d["cases"]) + "\n" + "\n".join(d["files"]))
    return EXIT_OK


def _cmd_view(args: argparse.Namespace) -> int:
    from trials.recording import view

    return view(args.paths)


def _cmd_compare(args: argparse.Namespace) -> int:
    from trials.compare import CompareError, compare_command

    try:
        return compare_command(args.dir_a, args.dir_b, as_json=args.json, plot=args.plot)
    except CompareError as exc:
        raise UsageError(str(exc)) from exc


def add_parsers(sub: Any, device: argparse.ArgumentParser) -> None:
    """The experiment commands, on the `crawler` parser's subcommands."""
    run_opts = argparse.ArgumentParser(add_help=False, parents=[device])
    run_opts.add_argument("--out", metavar="DIR", help="results folder (default runs/<time>-<kind>)")
    run_opts.add_argument("--resume", action="store_true", help="continue the campaign in --out")
    run_opts.add_argument(
        "--rerun",
        default="save",
        metavar="off|save|live[=URI]",
        help="rerun recordings: none, a file per trial (default), or also stream to a viewer",
    )
    campaign_opts = argparse.ArgumentParser(add_help=False, parents=[run_opts])
    campaign_opts.add_argument("--reps", type=int, default=None, help="repetitions per case")
    campaign_opts.add_argument(
        "--workers", type=int, default=None, help="sim trials in parallel (default: cores)"
    )
    campaign_opts.add_argument("--dask", metavar="ADDR", help="hand sim trials to a Dask scheduler at ADDR")
    trial_opts = argparse.ArgumentParser(add_help=False)
    trial_opts.add_argument("--spine", choices=["rigid", "spring"], required=True)
    trial_opts.add_argument("--stiffness", type=float, metavar="N_PER_MM", help="spring stiffness, N/mm")
    trial_opts.add_argument("--frequency", type=float, metavar="HZ")
    trial_opts.add_argument("--amplitude", type=float, metavar="MM")
    trial_opts.add_argument("--duty", type=float, metavar="D")
    trial_opts.add_argument("--distance", type=float, metavar="MM")
    trial_opts.add_argument("--timeout", type=float, metavar="S")

    p = sub.add_parser(
        "table3", parents=[campaign_opts], help="the paper's Table 3: five cases × 3 repetitions"
    )
    p.set_defaults(run=_cmd_table3)
    p = sub.add_parser("campaign", parents=[campaign_opts], help="a campaign of your own, from a TOML file")
    p.add_argument("file", help="campaign TOML (see trials/table3.toml)")
    p.set_defaults(run=_cmd_campaign)
    p = sub.add_parser("trial", parents=[run_opts, trial_opts], help="one crawl trial")
    p.add_argument("--phase", type=float, metavar="DEG")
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
    p.set_defaults(run=_cmd_find_phase)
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
        "--plot", metavar="PNG", default="compare.png", help="where to draw it, or off (default compare.png)"
    )
    p.set_defaults(run=_cmd_compare)
