"""Shared by the servo tests: run a command, a campaign file of the five Table 3 cases on a short
course, and the sim's times for it."""

from __future__ import annotations

import functools
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

TABLE3_ORDER = ["linear, normal", "linear, hard", "linear, soft", "rigid", "linear, very soft"]
COURSE_MM = 300


def run(*args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "crawler", *args], capture_output=True, text=True, timeout=timeout
    )


def run_json(*args: str) -> Any:
    proc = run(*args, "--json")
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def short_table3(tmp_path: Path) -> Path:
    """The five cases of Table 3, in the paper's order, one repetition each, on a COURSE_MM course."""
    src = (Path(__file__).parent.parent / "trials" / "table3.toml").read_text()
    text = src.replace('kind = "table3"', 'kind = "campaign"').replace("reps = 3", "reps = 1")
    text = text.replace(
        "[trial]  # every case's trial parameters, unless a case sets its own\n",
        f"[trial]\ndistance_mm = {COURSE_MM}\n",
    )
    path = tmp_path / "short_table3.toml"
    path.write_text(text)
    return path


@functools.cache
def sim_times() -> dict[str, float]:
    """The sim's crawl time of each case of `short_table3`, in process (the same trials
    `crawler campaign` runs on `--device sim`)."""
    import tomllib

    from crawler.wiring import open_robot
    from trials.spec import TrialSpec
    from trials.trial import run_trial

    doc = tomllib.loads((Path(__file__).parent.parent / "trials" / "table3.toml").read_text())
    out = {}
    for case in doc["case"]:
        fields = {"spine": case["spine"], "distance_mm": COURSE_MM, "seed": doc["base_seed"], **doc["trial"]}
        if "stiffness_n_per_mm" in case:
            fields["stiffness_n_per_mm"] = case["stiffness_n_per_mm"]
        with open_robot("sim") as robot:
            result = run_trial(robot, TrialSpec.from_dict(fields))
        out[case["name"]] = result.time_s
    return out


def case_times(doc: dict[str, Any]) -> dict[str, float]:
    return {c["name"]: c["mean_time_s"] for c in doc["cases"]}


def measured_phases_deg(folder: Path) -> dict[str, float]:
    """Each case's measured phase difference, from the results folder's stored trials."""
    from trials.store import ResultsStore

    with ResultsStore.open(folder, readonly=True) as store:
        return {r["case_name"]: r["measured_phase_deg"] for r in store.rows()}
