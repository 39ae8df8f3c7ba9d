"""`crawler compare` on the sim alone: campaigns that differ refused naming each difference, a
folder that is not one refused by name, a folder compared with itself differing by nothing.
(The sim beside the virtual firmware: tests/test_compare.py.)"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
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


def _edit(folder: Path, sql: str, *args: object) -> None:
    import sqlite3

    con = sqlite3.connect(folder / "results.sqlite")
    with con:
        con.execute(sql, args)
    con.close()


def test_paired_statistics_by_hand(folders: tuple[Path, None], tmp_path: Path) -> None:
    """Two copies of one folder, their results edited in the store: B's times each scaled by a
    known factor, one trial's phase across 0° (A 359°, B 1°), one of B's rigid trials aborted.
    compare's figures are then worked out here from the rows themselves: the mean paired
    difference with its 95 % t interval (t(0.975, n − 1) · sd / √n of the differences, not of
    either side), the phase difference wrapped (+2°, not −358°), the aborted trial in neither the
    pairs nor A's mean."""
    import shutil
    import sqlite3

    from scipy import stats as scipy_stats

    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(folders[0], a)
    shutil.copytree(folders[0], b)
    factor = {
        ("linear, normal", 0): 1.10,
        ("linear, normal", 1): 1.02,
        ("rigid", 0): 0.95,
        ("rigid", 1): 1.30,
    }
    where = "WHERE case_name = ? AND repetition = ?"
    for (case, rep), f in factor.items():
        _edit(b, f"UPDATE trials SET time_s = time_s * ? {where}", f, case, rep)
    _edit(b, f"UPDATE trials SET status = 'aborted' {where}", "rigid", 1)
    _edit(a, f"UPDATE trials SET measured_phase_deg = 359.0 {where}", "linear, normal", 0)
    _edit(b, f"UPDATE trials SET measured_phase_deg = 1.0 {where}", "linear, normal", 0)
    con = sqlite3.connect(a / "results.sqlite")
    times_a = {(c, r): t for c, r, t in con.execute("SELECT case_name, repetition, time_s FROM trials")}
    con.close()
    doc = compare_folders(a, b)
    cases = {c["name"]: c for c in doc["cases"]}

    spring = cases["linear, normal"]["measures"]["time_s"]
    d = np.array([times_a[("linear, normal", r)] * (factor[("linear, normal", r)] - 1) for r in (0, 1)])
    half = scipy_stats.t.ppf(0.975, 1) * d.std(ddof=1) / math.sqrt(2)
    assert spring["n"] == 2
    assert spring["diff"] == pytest.approx(d.mean())
    assert spring["diff_ci"] == pytest.approx([d.mean() - half, d.mean() + half])
    a_mean = np.mean([times_a[("linear, normal", r)] for r in (0, 1)])
    assert spring["diff_pct"] == pytest.approx(100 * d.mean() / a_mean)

    phase = cases["linear, normal"]["measures"]["measured_phase_deg"]
    assert phase["n"] == 2 and phase["diff"] == pytest.approx(1.0)  # (+2° + 0°) / 2

    rigid = cases["rigid"]["measures"]["time_s"]
    assert cases["rigid"]["pairs"] == 1 and rigid["n"] == 1  # the aborted rep 1 pairs with nothing
    assert rigid["a_mean"] == pytest.approx(times_a[("rigid", 0)])  # nor joins A's mean
    assert rigid["diff"] == pytest.approx(times_a[("rigid", 0)] * -0.05)
    assert rigid["diff_ci"] == [None, None]  # one pair: no interval
