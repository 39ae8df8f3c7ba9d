"""`crawler seek-phase`: the best phase in one run, by extremum seeking while the robot crawls
(`trials.seek`). The results folder holds the settings (`seek.json`, rewritten with the answer at
the end), one line per level held (`levels.jsonl`, written as each ends: an interrupted run loses
none), and the recording (`rrd/seek.rrd`). `--resume` replays those levels and carries on."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from crawler.common import EXIT_FAILED, EXIT_OK, UsageError, config_trial, emit, open_robot_for

__all__ = ["add_parser"]

SETTINGS_FILE, LEVELS_FILE, RRD = "seek.json", "levels.jsonl", "rrd/seek.rrd"
DEFAULT_DURATION_S = 120.0
TRIAL_FIELDS = ("frequency_hz", "amplitude_mm", "duty")  # the drive; the seek sets phase and course


def add_parser(
    sub: Any, run_opts: argparse.ArgumentParser, trial_flags: Sequence[tuple[str, str, str]], trial_help: Any
) -> None:
    from trials.seek_settings import SeekSettings

    d = SeekSettings()
    p = sub.add_parser(
        "seek-phase",
        parents=[run_opts],
        help="the best phase in one run: extremum seeking while the robot crawls",
    )
    p.add_argument("--spine", choices=["rigid", "spring"], required=True, help="rigid plate or spring")
    p.add_argument(
        "--stiffness", type=float, metavar="N_PER_MM", help="spring stiffness, N/mm (a spring needs it)"
    )
    for flag, name, metavar in trial_flags:
        if name in TRIAL_FIELDS:
            p.add_argument(flag, dest=name, type=float, metavar=metavar, help=trial_help(name))
    p.add_argument(
        "--start",
        type=float,
        default=d.start_deg,
        metavar="DEG",
        help=f"phase to start from (default {d.start_deg:g})",
    )
    p.add_argument(
        "--dither", type=float, default=d.dither_deg, metavar="DEG",
        help=f"dither amplitude to start with, ° (1..90; default {d.dither_deg:g}): wide sees past ripples",
    )  # fmt: skip
    p.add_argument(
        "--dither-min", type=float, default=d.dither_min_deg, metavar="DEG",
        help=f"the smallest dither, ° (default {d.dither_min_deg:g}): the span the answer is fitted over",
    )  # fmt: skip
    p.add_argument(
        "--settle", type=int, default=d.settle_cycles, metavar="CYCLES",
        help=f"drive cycles let pass after each phase change (default {d.settle_cycles})",
    )  # fmt: skip
    p.add_argument(
        "--hold", type=int, default=d.hold_cycles, metavar="CYCLES",
        help=f"drive cycles each speed is measured over (default {d.hold_cycles})",
    )  # fmt: skip
    budget = p.add_mutually_exclusive_group()
    budget.add_argument(
        "--duration", type=float, metavar="S",
        help=f"crawl time to spend at most, s (1..3600; default {DEFAULT_DURATION_S:g})",
    )  # fmt: skip
    budget.add_argument(
        "--distance", type=float, metavar="MM",
        help="course the robot has, mm: no level starts that would run past it (a bench robot needs it)",
    )  # fmt: skip
    p.set_defaults(run=_cmd_seek_phase)


def _spec(args: argparse.Namespace) -> Any:
    from trials.spec import TrialSpec, TrialSpecError

    fields: dict[str, Any] = {
        k: v for k, v in config_trial(args).items() if k not in ("phase_deg", "distance_mm", "timeout_s")
    }
    fields["spine"] = args.spine
    if args.stiffness is not None:
        fields["stiffness_n_per_mm"] = args.stiffness
    fields.update({name: getattr(args, name) for name in TRIAL_FIELDS if getattr(args, name) is not None})
    if args.seed is not None:
        fields["seed"] = args.seed
    fields.setdefault("timeout_s", 3600.0)
    try:
        return TrialSpec.from_dict(fields)
    except TrialSpecError as exc:
        raise UsageError(str(exc)) from exc


def _settings(args: argparse.Namespace) -> Any:
    from trials.seek import SeekError, SeekSettings

    try:
        return SeekSettings(
            start_deg=args.start % 360.0 if math.isfinite(args.start) else args.start,
            dither_deg=args.dither,
            dither_min_deg=args.dither_min,
            settle_cycles=args.settle,
            hold_cycles=args.hold,
        )
    except SeekError as exc:
        flag = {"start_deg": "--start", "dither_deg": "--dither", "dither_min_deg": "--dither-min",
                "settle_cycles": "--settle", "hold_cycles": "--hold"}  # fmt: skip
        name = str(exc).split(" ", 1)[0]
        raise UsageError(f"{flag.get(name, name)}: {exc}") from exc


def _folder(args: argparse.Namespace, header: dict[str, Any]) -> tuple[Path, list[dict[str, Any]]]:
    """The results folder, made (or, with --resume, read back: the levels it recorded)."""
    from crawler.run import check_out, default_out

    check_out(args)
    if args.resume:
        out = Path(args.out)
        try:
            before = json.loads((out / SETTINGS_FILE).read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise UsageError(f"--resume {out}: no seek-phase run to continue there ({exc})") from exc
        differ = [k for k in ("spec", "settings", "device") if before.get(k) != header[k]]
        if differ:
            raise UsageError(
                f"--resume {out}: that run had other {' and '.join(differ)}: "
                + "; ".join(f"{k} was {json.dumps(before.get(k))}" for k in differ)
            )
        levels_path = out / LEVELS_FILE
        lines = levels_path.read_text(encoding="utf-8").splitlines() if levels_path.exists() else []
        rows = []
        for i, line in enumerate(lines):
            try:
                rows.append(json.loads(line))
            except ValueError:
                if i < len(lines) - 1:
                    raise UsageError(f"--resume {out}: {LEVELS_FILE} line {i + 1} is not JSON") from None
                # the last line cut short by a kill mid-write: that level is held again
                print(
                    f"crawler: warning: {levels_path}: its last line is incomplete; dropped", file=sys.stderr
                )
        if len(lines) > len(rows):
            levels_path.write_text("".join(json.dumps(r) + "\n" for r in rows), encoding="utf-8")
        return out, rows
    from trials.store import ResultsStoreError, claim_folder

    try:
        out = claim_folder(Path(args.out) if args.out else default_out("seek-phase"), exact=bool(args.out))
    except ResultsStoreError as exc:
        raise UsageError(str(exc)) from exc
    return out, []


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    tmp.replace(path)


def _num(x: float | None, nd: int = 3) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def _doc(run: Any, header: dict[str, Any], out: Path, rrd: Path | None, wall_s: float) -> dict[str, Any]:
    o = run.outcome
    return {
        "status": "ok" if o.status == "settled" else "failed",
        "outcome": o.status,
        "phase_deg": _num(o.phase_deg),
        "ci_deg": [_num(o.ci_deg[0]), _num(o.ci_deg[1])] if o.ci_deg else [None, None],
        "speed_mm_s": _num(o.speed_mm_s),
        "reason": o.reason,
        "paper_phase_deg": 180.0,
        "iterations": len(run.seeker.iterations),
        "levels": len(run.seeker.levels),
        "resumed_levels": run.resumed_levels,
        "cycles": _num(run.cycles, 1),
        "settled_after_cycles": _num(run.settled_after_cycles, 1),
        "crawl_s": _num(run.duration_s),
        "distance_mm": _num(run.distance_mm, 1),
        "wall_s": _num(wall_s),
        "fit": {k: _num(v, 9) for k, v in o.fit.items()},
        "steps": [
            {
                "centre_deg": _num(it.centre_deg % 360.0),
                "dither_deg": _num(it.dither_deg),
                "speeds_mm_s": [_num(v) for v in it.speeds_mm_s],
                "gradient": _num(it.gradient, 6),
                "curvature": _num(it.curvature, 8),
                "step_deg": _num(it.step_deg),
                "at_s": _num(it.end_s),
            }
            for it in run.seeker.iterations
        ],
        **header,
        "device_info": run.device,
        "rrd": None if rrd is None else str(rrd.relative_to(out)),
        "out": str(out),
    }


def _text(d: dict[str, Any]) -> str:
    if d["outcome"] == "settled" and None not in d["ci_deg"] and d["speed_mm_s"] is not None:
        lo, hi = d["ci_deg"]
        head = (
            f"settled at {d['phase_deg']:.1f}° (95 % interval {lo:.1f}° to {hi:.1f}°), "
            f"{d['speed_mm_s']:.2f} mm/s there"
        )
    else:
        head = f"{d['outcome']}: {d['reason']}"
    after = d["settled_after_cycles"]
    lines = [
        head,
        f"  {d['iterations']} iterations, {d['cycles']:g} drive cycles"
        + (f" (settled after {after:g})" if after is not None else "")
        + f", {d['crawl_s']:g} s and {d['distance_mm']:g} mm of crawl, {d['wall_s']:g} s wall",
        f"  the paper's phase: {d['paper_phase_deg']:g}°",
    ]
    if d.get("rrd"):
        lines.append(f"recording: {Path(d['out']) / d['rrd']}")
    lines.append(f"results: {d['out']}")
    return "\n".join(lines)


def _cmd_seek_phase(args: argparse.Namespace) -> int:
    from crawler.run import rerun_mode, resume_hint
    from hal.errors import LimitError
    from trials.seek import SeekError, check_robot, run_seek

    mode, live = rerun_mode(args)
    spec = _spec(args)
    settings = _settings(args)
    if args.duration is not None and not (math.isfinite(args.duration) and 1.0 <= args.duration <= 3600.0):
        raise UsageError(f"--duration {args.duration:g}: expected 1 to 3600 s of crawl")
    if args.distance is not None and not (math.isfinite(args.distance) and args.distance > 0.0):
        raise UsageError(f"--distance {args.distance:g}: expected a course longer than 0 mm")
    header = {"spec": spec.as_dict(), "settings": settings.as_dict(), "device": args.device}
    robot = open_robot_for(args)
    try:
        if args.distance is None and not robot.info.virtual:
            raise UsageError(
                "--distance MM: on a real robot give the length of course it can crawl (a seek on the "
                "default drive crawls about 8.5 m: a long course or a treadmill); nothing has moved"
            )
        try:  # refused before a folder is made or anything moves
            check_robot(robot, spec, settings.start_deg)
        except (SeekError, LimitError) as exc:
            raise UsageError(str(exc)) from exc
        out, replay = _folder(args, header)
        if not replay:  # a new run; a resumed one keeps its document until it has a level to add
            _write_json(out / SETTINGS_FILE, {**header, "status": "running"})
        levels_file = (out / LEVELS_FILE).open("a", encoding="utf-8")
        progress = not args.json and sys.stderr.isatty()
        running = [not replay]

        def on_level(level: Any, seeker: Any) -> None:
            if not running[0]:
                _write_json(out / SETTINGS_FILE, {**header, "status": "running"})
                running[0] = True
            levels_file.write(json.dumps(level.as_dict()) + "\n")
            levels_file.flush()
            if progress:
                print(
                    f"\r{level.end_s:7.1f} s  {level.phase_deg % 360:6.1f}°  {level.speed_mm_s:7.2f} mm/s  "
                    f"centre {seeker.centre % 360:6.1f}°  dither {seeker.dither:4.1f}°",
                    end="",
                    file=sys.stderr,
                    flush=True,
                )

        t0 = time.perf_counter()
        try:
            run = run_seek(
                robot,
                spec,
                settings,
                duration_s=args.duration
                if args.duration is not None
                else (3600.0 if args.distance else DEFAULT_DURATION_S),
                distance_mm=args.distance if args.distance is not None else math.inf,
                replay=replay,
                on_level=on_level,
            )
        except (SeekError, LimitError) as exc:
            raise UsageError(str(exc), out=out) from exc
        except KeyboardInterrupt:
            _write_json(out / SETTINGS_FILE, {**header, "status": "interrupted"})
            args.interrupted_out = out
            print(
                f"\ncrawler: the levels so far are in {out}; to continue: {resume_hint(out)}",
                file=sys.stderr,
            )
            raise
        finally:
            levels_file.close()
            if progress:
                print(file=sys.stderr)
        wall = time.perf_counter() - t0
    finally:
        robot.close()
    rrd = None
    if mode != "off":
        rrd = record_seek_safely(run, out / RRD if mode in ("save", "live") else None, live)
    doc = _doc(run, header, out, rrd, wall)
    _write_json(out / SETTINGS_FILE, doc)
    emit(args, doc, _text)
    if run.outcome.status == "fault":
        print(f"crawler: {run.outcome.reason}", file=sys.stderr)
    elif run.outcome.status != "settled":  # (text and --json alike: the document is for scripts)
        print(f"crawler: seek-phase: {run.outcome.status}: {run.outcome.reason}", file=sys.stderr)
    return EXIT_OK if run.outcome.status == "settled" else EXIT_FAILED


def record_seek_safely(run: Any, path: Path | None, live: str | None) -> Path | None:
    """The recording, or a warning: a failed recording does not lose the run's answer."""
    import warnings

    from trials.seek_recording import record_seek

    try:
        return record_seek(run, path, live_uri=live)
    except Exception as exc:  # a full disk, a viewer gone mid-stream: the folder's JSON holds the run
        warnings.warn(f"the recording was not written: {exc}", RuntimeWarning, stacklevel=2)
        return None
