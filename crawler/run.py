"""Wiring an experiment command to the campaign engine: the device to a robot factory, the options
to a `trials.engine.CampaignRun`, and the engine's errors to the command line's. No trial runs here.
"""

from __future__ import annotations

import argparse
import contextlib
import shlex
import sys
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from crawler.common import DeviceError, UsageError, limit_overrides, params
from crawler.wiring import open_robot, servo_limits
from hal.errors import DeviceUriError
from hal.robot import Robot, ServoLimits
from hal.uri import parse_device_uri
from sim import SimParamError, SimParams
from trials.campaign import Campaign
from trials.engine import CampaignRun
from trials.tasks import TrialSource

__all__ = [
    "DeviceFactory",
    "SimFactory",
    "campaign_doc",
    "check_out",
    "close_report_worker",
    "default_out",
    "report",
    "rerun_mode",
    "resume_hint",
    "run",
]

LIVE_DEFAULT = "rerun+http://127.0.0.1:9876/proxy"


@dataclass(frozen=True, slots=True)
class SimFactory:
    """Opens an in-process sim robot with these parameters (picklable: sent to worker processes)."""

    params: SimParams
    limits: tuple[ServoLimits, ...] | None = None

    def __call__(self) -> Robot:
        return open_robot("sim", params=self.params, limits=self.limits)


@dataclass(frozen=True, slots=True)
class DeviceFactory:
    """Opens the robot a device URI names (the engine opens it once and runs every trial on it)."""

    device: str
    params: SimParams
    yes: bool = False
    limits: tuple[ServoLimits, ...] | None = None  # asked of the device (`--set limits.KEY=VALUE`)

    def __call__(self) -> Robot:
        return open_robot(self.device, params=self.params, yes=self.yes, limits=self.limits)


def default_out(kind: str) -> Path:
    """Where a command's results go without --out: runs/<date-time>-<kind> (-2, -3, … when taken)."""
    return Path("runs") / f"{datetime.now().strftime('%Y%m%d-%H%M%S')}-{kind}"


def campaign_doc(campaign: Campaign, device: str, sim: SimParams) -> dict[str, Any]:
    """What the results folder keeps of the campaign: its cases and trial defaults, the device, and
    on the in-process sim every sim parameter (the provenance a rerun of it needs)."""
    doc = campaign.as_dict(device)
    if parse_device_uri(device).kind == "sim":
        doc["sim_params"] = sim.to_dict()
    return doc


def rerun_mode(args: argparse.Namespace) -> tuple[str, str | None]:
    """--rerun off|save|live[=URI] as (mode, live URI)."""
    mode, _, uri = args.rerun.partition("=")
    if mode not in ("off", "save", "live"):
        raise UsageError(f"--rerun {args.rerun!r}: expected off, save or live[=URI]")
    if mode != "live" and uri:
        raise UsageError(f"--rerun {args.rerun!r}: only live takes a URI")
    return mode, ((uri or LIVE_DEFAULT) if mode == "live" else None)


def check_out(args: argparse.Namespace) -> None:
    """--out and --resume as given: UsageError for an empty folder name or --resume without one."""
    if args.out is not None and not args.out.strip():  # `--out ''` (an unset variable): not the default
        raise UsageError("--out '': an empty folder name; give a folder, or leave --out out for runs/…")
    if args.resume and not args.out:
        raise UsageError("--resume needs --out DIR (the folder to continue)")


def resume_hint(folder: Path) -> str:
    """The command line that continues an interrupted campaign in `folder`."""
    argv = list(sys.argv[1:])
    if "--out" not in argv and not any(a.startswith("--out=") for a in argv):
        argv += ["--out", str(folder)]
    if "--resume" not in argv:
        argv.append("--resume")
    return "crawler " + shlex.join(argv)


def report(args: argparse.Namespace, folder: Path) -> list[Path]:
    """Write `folder`'s report (table.md, results.csv, plots): by the report worker `run` started for
    a sim campaign, which has loaded the plotting libraries meanwhile, or here."""
    worker = getattr(args, "report_worker", None)
    args.report_worker = None
    if worker is not None:
        return list(worker.write(folder))
    from trials.report import write_report

    return write_report(folder)


def close_report_worker(args: argparse.Namespace) -> None:
    """Stop a report worker that no report was asked of (the command ended another way)."""
    worker = getattr(args, "report_worker", None)
    args.report_worker = None
    if worker is not None:
        worker.close()


def _what_finished(args: argparse.Namespace, folder: Path) -> None:
    """After an interrupt: redraw the report of what finished, and say how to go on. At once: by the
    report worker if it is ready, else here without the plots (matplotlib alone takes half a
    second to load; `crawler report DIR` draws them)."""
    from trials.report import write_report
    from trials.store import ResultsStoreError

    worker = getattr(args, "report_worker", None)
    args.report_worker = None
    with contextlib.suppress(ResultsStoreError, OSError, ValueError):
        if worker is not None and worker.ready():
            worker.write(folder)
        else:
            if worker is not None:
                worker.close()
            write_report(folder, plots=False)
    print(f"crawler: the results so far are in {folder}; to continue: {resume_hint(folder)}", file=sys.stderr)


def run(
    args: argparse.Namespace,
    campaign: Campaign,
    source: TrialSource,
    *,
    retry_failed: bool = False,
    with_report: bool = True,
) -> Any:
    """Run `source`'s trials for `campaign` as the command's options say; the open results store.
    Bad input raises UsageError before anything moves; a failure DeviceError naming the results
    folder if one was made; an interrupt KeyboardInterrupt, after the report of what finished.
    `with_report`: the command writes the folder's report next (`report`)."""
    from hal.errors import HalError, LimitError
    from trials.campaign import CampaignError, CampaignStopped
    from trials.store import ResultsStoreError
    from trials.tasks import SourceError

    mode, live = rerun_mode(args)
    check_out(args)
    if retry_failed and not args.resume:
        raise UsageError("--retry-failed goes with --resume (it runs again a folder's faulted trials)")
    sim = params(args)
    try:
        kind = parse_device_uri(args.device).kind
    except DeviceUriError as exc:
        raise UsageError(str(exc)) from exc
    workers = getattr(args, "workers", 1)  # trial and find-phase default to one; campaigns to cores
    dask = getattr(args, "dask", None)
    if workers is not None and workers < 1:
        raise UsageError(f"--workers {workers}: must be at least 1")
    if kind != "sim":
        if dask:
            raise UsageError("--dask runs sim campaigns only; hardware campaigns run one trial at a time")
        workers = 1
    else:
        import os

        cores = os.cpu_count() or 1
        if workers is None:
            workers = cores
        elif workers > cores and not dask:
            # a sim trial is one core's work: more processes than cores only share them, and cost
            # a process start and their memory each
            print(
                f"crawler: --workers {workers}: running {cores}, one per core of this computer",
                file=sys.stderr,
            )
            workers = cores
    try:
        limits = servo_limits(limit_overrides(args))
    except DeviceUriError as exc:
        raise UsageError(str(exc)) from exc
    factory = SimFactory(sim, limits) if kind == "sim" else DeviceFactory(args.device, sim, args.yes, limits)
    job = CampaignRun(
        campaign_doc(campaign, args.device, sim),
        source,
        factory,
        out=Path(args.out) if args.out else None,
        default_out=default_out(campaign.kind),
        resume=args.resume,
        retry_failed=retry_failed,
        workers=workers,
        dask=dask,
        recorder_mode=mode,
        live_uri=live,
        progress=not args.json and sys.stderr.isatty(),
    )

    def so_far() -> str:
        return f" (the results so far are in {job.folder})" if job.folder is not None else ""

    if with_report and kind == "sim":  # the report's libraries load on another core meanwhile
        from trials.report_worker import ReportWorker

        args.report_worker = ReportWorker()
    try:
        try:
            return job.run()
        except (DeviceUriError, LimitError, CampaignError) as exc:
            raise UsageError(str(exc)) from exc
        except SimParamError as exc:  # a parameter that a repetition's scatter took out of its range
            raise UsageError(f"{exc}{so_far()}", out=job.folder) from exc
        except ResultsStoreError as exc:
            raise UsageError(str(exc), out=job.folder if args.resume else None) from exc
        except (HalError, CampaignStopped, SourceError) as exc:
            raise DeviceError(f"{exc}{so_far()}", out=job.folder) from exc
        except ConnectionError as exc:  # an unreachable Dask scheduler
            raise DeviceError(str(exc)) from exc
        except KeyboardInterrupt:
            if job.folder is not None:
                _what_finished(args, job.folder)
                args.interrupted_out = job.folder
            raise
    except BaseException:
        close_report_worker(args)  # no report to draw: the command says why it ended
        raise
