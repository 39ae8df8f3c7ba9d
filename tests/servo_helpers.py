"""Shared by the servo tests: run a command, the sim's time of each Table 3 case on a short course,
and one trial through a family's emulator beside the sim's."""

from __future__ import annotations

import functools
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

COURSE_MM = 300


def run(*args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "crawler", *args], capture_output=True, text=True, timeout=timeout
    )


def run_json(*args: str) -> Any:
    proc = run(*args, "--json")
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


@functools.cache
def sim_times() -> dict[str, float]:
    """The sim's crawl time of each Table 3 case on a COURSE_MM course, one repetition, in process
    (the trials `crawler campaign` runs on `--device sim`)."""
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


def trial_beside_the_sim(tmp_path: Path, emulate: list[str], *, rate_hz: int = 100) -> dict[str, Any]:
    """`crawler trial` at the paper's 7.54 N/mm on a COURSE_MM course through an emulator started
    with `emulate` (in real time, `rate=rate_hz`), and the same trial's time on the sim. The
    five Table 3 cases of each family are `python bench/servo_table3_bench.py`'s."""
    from crawler.wiring import open_robot
    from tests.emulator import emulator
    from trials.spec import TrialSpec
    from trials.trial import run_trial

    spec = {"spine": "spring", "stiffness_n_per_mm": 7.54, "distance_mm": COURSE_MM, "seed": 1}
    with open_robot("sim") as sim:
        expected = run_trial(sim, TrialSpec.from_dict(spec)).time_s
    with emulator(tmp_path, *emulate) as emu:
        proc = run(
            "trial", "--spine", "spring", "--stiffness", "7.54", "--distance", str(COURSE_MM), "--seed", "1",
            "--device", f"{emu.uri}&rate={rate_hz}", "--out", str(tmp_path / "t"), "--rerun", "off", "--json",
        )  # fmt: skip
        resets = [e["stiffness_n_per_mm"] for e in emu.events() if e["event"] == "reset_plant"]
    doc = json.loads(proc.stdout)
    assert doc["status"] == "completed", (doc.get("reason"), proc.stderr)
    return {"doc": doc, "sim_s": expected, "resets": resets, "stderr": proc.stderr}
