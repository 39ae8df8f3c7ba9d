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


# what each family's emulator logs when a servo is energized and when it is let go, and its key
POWER_EVENTS = {"dynamixel": ("torque_on", "torque_off", "id"), "feetech": ("torque_on", "torque_off", "id"),
                "odrive": ("closed_loop", "idle", "node")}  # fmt: skip


def trial_beside_the_sim(
    tmp_path: Path, emulate: list[str], *, family: str, rate_hz: int = 100
) -> dict[str, Any]:
    """`crawler trial` at the paper's 7.54 N/mm on a COURSE_MM course through an emulator started
    with `emulate` (in real time, `rate=rate_hz`), and the same trial on the sim. Whatever the
    family, the trial completes, the current it read is the sim's (within 25 %: DYNAMIXEL's
    2.69 mA steps read 2-12 % low, Feetech's 6.5 mA 4-6 %, ODrive's floats within 1 %; a sign or
    unit slip is 10-1000× off), and on the way out every servo was let go (its emulator's last
    power event for it is the one that unpowers it). The five Table 3 cases of each family are
    `python bench/servo_table3_bench.py`'s."""
    import math

    from crawler.wiring import open_robot
    from tests.emulator import emulator
    from trials.spec import TrialSpec
    from trials.trial import run_trial

    spec = {"spine": "spring", "stiffness_n_per_mm": 7.54, "distance_mm": COURSE_MM, "seed": 1}
    with open_robot("sim") as sim:
        expected = run_trial(sim, TrialSpec.from_dict(spec))
    on, off, key = POWER_EVENTS[family]
    with emulator(tmp_path, *emulate) as emu:
        proc = run(
            "trial", "--spine", "spring", "--stiffness", "7.54", "--distance", str(COURSE_MM), "--seed", "1",
            "--device", f"{emu.uri}&rate={rate_hz}", "--out", str(tmp_path / "t"), "--rerun", "off", "--json",
        )  # fmt: skip
        emu.wait_for(off, 10.0, nth=2)  # logged as the emulator handles it: maybe after the host left
        events = emu.events()
    resets = [e["stiffness_n_per_mm"] for e in events if e["event"] == "reset_plant"]
    last_power = {e[key]: e["event"] for e in events if e["event"] in (on, off)}
    doc = json.loads(proc.stdout)
    assert doc["status"] == "completed", (doc.get("reason"), proc.stderr)
    assert len(last_power) == 2 and set(last_power.values()) == {off}, last_power
    for got, sim_a in zip(doc["mean_current_a"], expected.mean_current_a, strict=True):
        assert math.isfinite(got) and abs(got / sim_a - 1) < 0.25, (
            doc["mean_current_a"],
            expected.mean_current_a,
        )
    return {"doc": doc, "sim_s": expected.time_s, "resets": resets, "stderr": proc.stderr}
