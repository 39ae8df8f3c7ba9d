"""The experiment commands: trial, table3, campaign, sweep-phase, find-phase — wiring a device,
an executor and a results folder around `trials`.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from concurrent.futures import Executor, ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from crawler.wiring import open_robot
from hal.robot import Robot, stop_on_signals
from hal.uri import parse_device_uri
from sim import SimParams
from trials.campaign import Campaign, Recorder, Task, preflight, run_campaign
from trials.store import ResultsStore

__all__ = ["SimFactory", "campaign_doc", "default_out", "executor_for", "open_store", "run"]


@dataclass(frozen=True, slots=True)
class SimFactory:
    """Opens an in-process sim robot with these parameters (picklable: sent to worker processes)."""

    params: SimParams

    def __call__(self) -> Robot:
        return open_robot("sim", params=self.params)


def default_out(kind: str) -> Path:
    return Path("runs") / f"{datetime.now().strftime('%Y%m%d-%H%M%S')}-{kind}"


def _ignore_sigint() -> None:
    # Workers leave Ctrl-C to the parent, which cancels them and records what was in hand.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextmanager
def executor_for(device: str, workers: int | None, dask: str | None) -> Iterator[Executor | None]:
    """A process pool (or a Dask cluster's executor) for sim campaigns; None: run in order."""
    if dask:
        if parse_device_uri(device).kind != "sim":
            raise ValueError("--dask runs sim campaigns only; hardware campaigns run one trial at a time")
        from distributed import Client

        client = Client(dask, timeout="10s")  # type: ignore[no-untyped-call]
        try:
            yield client.get_executor()  # type: ignore[no-untyped-call]
        finally:
            client.close()  # type: ignore[no-untyped-call]
        return
    n = workers if workers is not None else (os.cpu_count() or 1)
    if parse_device_uri(device).kind != "sim" or n <= 1:
        yield None
        return
    with ProcessPoolExecutor(max_workers=n, initializer=_ignore_sigint) as pool:
        yield pool


def campaign_doc(campaign: Campaign, device: str, params: SimParams) -> dict[str, Any]:
    """What the results folder keeps of the campaign: its cases and trial defaults, the device, and
    on the in-process sim every sim parameter (the provenance a rerun of it needs)."""
    doc = campaign.as_dict(device)
    if parse_device_uri(device).kind == "sim":
        doc["sim_params"] = params.to_dict()
    return doc


def open_store(out: Path, campaign: dict[str, Any], resume: bool) -> ResultsStore:
    if resume:
        store = ResultsStore.open(out)
        old = store.campaign
        same = ("cases", "reps", "base_seed", "trial_defaults", "device", "sim_params")
        if any(old.get(k) != campaign.get(k) for k in same):
            store.close()
            raise ValueError(f"{out}: --resume needs the same campaign as the one started there")
        return store
    if out.exists() and any(out.iterdir()):
        raise ValueError(f"{out} exists and is not empty: pass --resume to continue it, or another --out")
    return ResultsStore.create(out, campaign)


def run(
    campaign: Campaign,
    tasks: list[Task],
    *,
    device: str,
    params: SimParams,
    out: Path,
    resume: bool,
    workers: int | None,
    dask: str | None,
    recorder_mode: str,
    live_uri: str | None,
    yes: bool,
    progress: bool,
) -> ResultsStore:
    """Run `tasks` into the results folder `out` (created, or continued with `resume`). Every
    task's drive is checked against the robot's limits before the folder is made or anything moves."""
    recorder = Recorder(recorder_mode, out, live_uri)
    store: ResultsStore | None = None
    try:
        with stop_on_signals(), executor_for(device, workers, dask) as executor:
            if executor is not None:
                factory = SimFactory(params)
                with factory() as probe:
                    preflight(probe, tasks)
                store = open_store(out, campaign_doc(campaign, device, params), resume)
                run_campaign(
                    tasks, store, factory=factory, executor=executor, recorder=recorder, progress=progress
                )
            else:
                with open_robot(device, params=params, yes=yes) as robot:
                    preflight(robot, tasks)
                    store = open_store(out, campaign_doc(campaign, device, params), resume)
                    run_campaign(tasks, store, robot=robot, recorder=recorder, progress=progress)
        store.export_csv()
    except BaseException:
        if store is not None:
            try:
                store.export_csv()
            finally:
                store.close()
        raise
    return store
