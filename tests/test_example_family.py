"""The worked example of docs/servos.md ("Writing a family"), installed from its own folder as a
user would install a plugin, and reached only through the command line: its emulator by
`crawler emulate --kind textservo`, its host side by `info` and `trial`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.emulator import device_process

EXAMPLE = Path(__file__).resolve().parent.parent / "docs" / "example_family"


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """`pip install docs/example_family` into a folder of its own; the environment that sees it."""
    pytest.importorskip("setuptools", reason="pip builds the example with setuptools (the test extra)")
    target = tmp_path_factory.mktemp("site")
    done = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
         "--no-index", "--target", str(target), str(EXAMPLE)],
        capture_output=True, text=True, timeout=120, cwd=tmp_path_factory.mktemp("build"),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert (target / "textservo.py").exists()
    yield {**os.environ, "PYTHONPATH": os.pathsep.join([str(target), os.environ.get("PYTHONPATH", "")])}


def _crawler(env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "crawler", *args], capture_output=True, text=True, timeout=120, env=env
    )


def test_the_installed_example_runs_its_emulator_info_and_a_trial(
    installed: dict[str, str], tmp_path: Path
) -> None:
    argv = [sys.executable, "-m", "crawler", "emulate", "--kind", "textservo"]
    with device_process(argv, env=installed) as (uri, _proc):
        assert uri.startswith("textservo:/dev/pts/") and "plant=127.0.0.1:" in uri
        info = _crawler(installed, "info", "--device", uri, "--json")
        assert info.returncode == 0, info.stderr
        doc = json.loads(info.stdout)
        assert doc["info"]["firmware"] == "textservo 1"
        watchdog = doc["servo_watchdog"]
        assert watchdog["present"] and watchdog["period_ms"] == 200.0, watchdog
        trial = _crawler(
            installed, "trial", "--spine", "rigid", "--distance", "150", "--device", uri,
            "--out", str(tmp_path / "t"), "--rerun", "off", "--json",
        )  # fmt: skip
        result = json.loads(trial.stdout)
        assert result["status"] == "completed", (result.get("reason"), trial.stderr)
        assert abs(result["measured_phase_deg"] - 180) < 5
    from crawler.wiring import open_robot
    from trials.spec import TrialSpec
    from trials.trial import run_trial

    with open_robot("sim") as sim:
        sim_s = run_trial(sim, TrialSpec(spine="rigid", distance_mm=150.0)).time_s
    # a text line each way per period at 100 Hz: 1.345-1.348 s against the sim's 1.346 s, also with
    # a core kept busy; 5 %, as for the built-in families, beside the rest of the suite
    assert result["time_s"] == pytest.approx(sim_s, rel=0.05)


def test_without_the_package_the_kind_is_unknown() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "crawler", "emulate", "--kind", "textservo"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2 and "no servo family 'textservo'" in done.stderr
