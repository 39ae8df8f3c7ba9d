"""`crawler compare` on the sim alone: campaigns that differ refused naming each difference, a
folder that is not one refused by name, a folder compared with itself differing by nothing.
(The sim beside the virtual firmware: tests/test_compare.py.)"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.test_compare import CAMPAIGN, crawler
from trials.compare import CompareError, campaign_differences, compare_folders


@pytest.fixture(scope="module")
def folders(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, None]:
    """A: the small campaign on the sim (no B: these tests need none)."""
    tmp = tmp_path_factory.mktemp("compare-sim")
    toml = tmp / "small.toml"
    toml.write_text(CAMPAIGN)
    a = tmp / "sim"
    done = crawler("campaign", str(toml), "--out", str(a), "--rerun", "off", "--workers", "1")
    assert done.returncode == 0, done.stderr
    return a, None


def test_campaigns_that_differ_in_more_than_the_device_are_refused(
    folders: tuple[Path, None], tmp_path: Path
) -> None:
    a, _ = folders
    toml = tmp_path / "other.toml"
    toml.write_text(CAMPAIGN.replace("7.54", "8.0").replace("reps = 2", "reps = 1"))
    c = tmp_path / "other"
    assert crawler("campaign", str(toml), "--out", str(c), "--rerun", "off").returncode == 0
    done = crawler("compare", str(a), str(c), "--plot", "off")
    assert done.returncode == 2 and done.stdout == ""
    err = done.stderr.strip()
    assert "\n" not in err and "Traceback" not in err
    assert "differ in more than the device" in err
    assert "reps: 2 vs 1" in err
    assert "cases['linear, normal'].stiffness_n_per_mm: 7.54 vs 8.0" in err


def test_a_folder_that_is_not_a_results_folder_is_refused_by_name(
    folders: tuple[Path, None], tmp_path: Path
) -> None:
    a, _ = folders
    for other in (tmp_path / "missing", tmp_path):
        with pytest.raises(CompareError, match=str(other)):
            compare_folders(a, other)


def test_a_folder_compared_with_itself_differs_by_nothing(folders: tuple[Path, None]) -> None:
    a, _ = folders
    done = crawler("compare", str(a), str(a), "--json", "--plot", "off")
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    for case in doc["cases"]:
        for key in ("time_s", "energy_j", "improvement_pct"):
            s = case["measures"][key]
            assert s["diff"] == 0.0 and s["diff_ci"] == [0.0, 0.0], (case["name"], key, s)
            assert s["a_mean"] == s["b_mean"]


def test_the_device_and_its_sim_parameters_are_not_the_campaign() -> None:
    base = {"name": "x", "reps": 3, "cases": [{"name": "rigid", "trial": {"phase_deg": 180.0}}]}
    a = {**base, "device": "sim", "sim_params": {"mu_forward": 0.05}}
    b = {**base, "device": "serial:/dev/ttyUSB0"}
    assert campaign_differences(a, b) == []
    c = {**b, "cases": [{"name": "rigid", "trial": {"phase_deg": 90.0}}], "base_seed": 2}
    assert campaign_differences(a, c) == [
        "cases['rigid'].trial.phase_deg: 180.0 vs 90.0",
        "base_seed: only in B (2)",
    ]
