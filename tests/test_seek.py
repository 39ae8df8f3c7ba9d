"""seek-phase: the seeker's arithmetic against responses whose best phase is known (noise-free, with
ripples, with scatter: its interval must cover the truth as often as it says), and the command on
the sim as a user runs it: the answer, the folder, the recording read back, Ctrl-C and --resume."""

from __future__ import annotations

import json
import math
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from tests.commands import crawler, in_process, run_json
from trials.recording import read_series
from trials.seek import Level, PhaseSeeker, SeekError, SeekSettings, _fit_top

LEVEL_S = 5 / 2.18  # the default level: 2 cycles settling and 3 held at 2.18 Hz


def seek(response: Callable[[float], float], settings: SeekSettings, max_levels: int = 2000) -> PhaseSeeker:
    """Feed the seeker `response(phase)` at every phase it asks for, until it is done."""
    s = PhaseSeeker(settings)
    t = 0.0
    for _ in range(max_levels):
        phase = s.next_phase()
        if phase is None:
            break
        s.record(response(phase % 360.0), t, t + LEVEL_S)
        t += LEVEL_S
    return s


def arc_error(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


@pytest.mark.parametrize("start", [20.0, 90.0, 270.0, 340.0])
def test_a_smooth_response_settles_on_its_top_from_anywhere(start: float) -> None:
    def response(p: float) -> float:  # best at 150°, 10 mm/s deep
        return 100.0 + 10.0 * math.cos(math.radians(p - 150.0))

    s = seek(response, SeekSettings(start_deg=start))
    out = s.outcome()
    assert out.status == "settled", out.reason
    assert arc_error(out.phase_deg, 150.0) < 0.5, out
    lo, hi = out.ci_deg or (math.nan, math.nan)
    assert lo <= out.phase_deg <= hi and hi - lo < 1.0
    assert out.speed_mm_s == pytest.approx(110.0, abs=0.2)
    assert len(s.iterations) < 15  # Newton within the dither's span: a handful of rounds


def test_a_wide_dither_sees_past_the_ripples_a_narrow_one_sticks_in() -> None:
    # a spring spine's response has ripples (docs/seek.md): local tops 60° apart on a broad one at 180°
    def response(p: float) -> float:
        return (
            100.0 + 10.0 * math.cos(math.radians(p - 180.0)) + 1.5 * math.cos(math.radians(6 * (p - 180.0)))
        )

    wide = seek(response, SeekSettings(start_deg=90.0, dither_deg=40.0)).outcome()
    narrow = seek(response, SeekSettings(start_deg=90.0, dither_deg=5.0, dither_min_deg=5.0)).outcome()
    assert wide.status == "settled" and arc_error(wide.phase_deg, 180.0) < 2.0, wide
    assert arc_error(narrow.phase_deg, 180.0) > 30.0, narrow  # the ripple next to where it started


def test_the_interval_covers_the_true_top_about_as_often_as_it_says() -> None:
    truth = 200.0
    covered = settled = 0
    for seed in range(60):
        rng = random.Random(seed)

        def response(p: float, rng: random.Random = rng) -> float:
            return 100.0 + 8.0 * math.cos(math.radians(p - truth)) + rng.gauss(0.0, 0.1)

        out = seek(response, SeekSettings(start_deg=100.0)).outcome()
        if out.status != "settled":
            assert out.ci_deg is None and out.status == "too noisy", out  # a verdict, not a phase
            continue
        settled += 1
        lo, hi = out.ci_deg or (math.nan, math.nan)
        covered += lo <= truth <= hi
    assert settled >= 45  # 52 today: the rest say "too noisy"
    # A 95 % interval (Fieller's, from a fresh stretch sized by the one before) that holds the top
    # in 48 of these 52 (92 %; 92–93 % over 200 seeds at 0.05 and 0.1 mm/s, 85 % at 0.3:
    # docs/seek.md). Below 85 % here something has got worse.
    assert covered >= 0.85 * settled, (covered, settled)


def test_a_signal_lost_in_scatter_gets_a_verdict_not_a_phase() -> None:
    rng = random.Random(3)

    def response(p: float) -> float:  # 0.5 mm/s deep against 5 mm/s of scatter
        return 100.0 + 0.5 * math.cos(math.radians(p - 180.0)) + rng.gauss(0.0, 5.0)

    s = PhaseSeeker(SeekSettings(start_deg=90.0))
    for _ in range(60):  # the budget of a 2-minute run
        phase = s.next_phase()
        if phase is None:
            break
        s.record(response(phase % 360.0), 0.0, 1.0)
    out = s.outcome()
    assert out.status in ("not settled", "too noisy"), out
    assert out.ci_deg is None
    if out.status == "too noisy":
        assert "too noisy to place the best phase" in out.reason and "--hold" in out.reason


def test_the_fit_finds_an_exact_quadratics_vertex() -> None:
    levels = [
        Level(0, p, 0.0, 10.0, "seek", 0.0, 1.0, 50.0 - 0.01 * (p - 33.0) ** 2 + 0.001 * k)
        for k, p in enumerate([20.0, 25.0, 30.0, 35.0, 40.0, 30.0])
    ]
    fit = _fit_top(levels)
    assert fit is not None
    vertex, se, info = fit
    assert vertex == pytest.approx(33.0, abs=0.05)
    assert se is not None and se[0] < vertex < se[1] and se[1] - se[0] < 0.5
    assert info["curvature"] == pytest.approx(-0.01, rel=1e-2) and info["dof"] == 3.0
    flat = [
        Level(0, lv.phase_deg, 0.0, 10.0, "seek", 0.0, 1.0, 50.0 + 0.3 * (-1) ** k)
        for k, lv in enumerate(levels)
    ]
    top = _fit_top(flat)
    assert top is None or top[1] is None  # no bend to speak of: no interval, not a narrow one
    assert _fit_top(levels[:2] + levels[:2]) is None  # two phases: no quadratic


@pytest.mark.parametrize(
    ("changes", "says"),
    [
        ({"start_deg": 360.0}, "start_deg"),
        ({"dither_deg": 0.5}, "dither_deg"),
        ({"dither_deg": 20.0, "dither_min_deg": 30.0}, "dither_min_deg"),
        ({"hold_cycles": 1}, "hold_cycles"),
        ({"settle_cycles": 0}, "settle_cycles"),
    ],
)
def test_settings_out_of_range_are_named(changes: dict[str, float], says: str) -> None:
    with pytest.raises(SeekError, match=says):
        SeekSettings(**changes)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("spine", "start"), [(["--spine", "rigid"], "90"), (["--spine", "spring", "--stiffness", "7.54"], "270")]
)
def test_on_the_sim_it_settles_within_5_degrees_of_the_sweeps_best(
    tmp_path: Path, spine: list[str], start: str
) -> None:
    # the line model's 10° sweep is fastest at 180° for both (docs/seek.md has the sweeps)
    doc = run_json("seek-phase", *spine, "--start", start, "--out", str(tmp_path / "s"))
    assert doc["status"] == "ok" and doc["outcome"] == "settled", doc["reason"]
    assert arc_error(doc["phase_deg"], 180.0) < 5.0
    lo, hi = doc["ci_deg"]
    assert lo <= doc["phase_deg"] <= hi
    assert 0 < doc["settled_after_cycles"] < doc["cycles"] and doc["distance_mm"] > 1000
    assert doc["speed_mm_s"] == pytest.approx(doc["distance_mm"] / doc["crawl_s"], rel=0.1)
    folder = tmp_path / "s"
    levels = [json.loads(line) for line in (folder / "levels.jsonl").read_text().splitlines()]
    assert len(levels) == doc["levels"] and levels[0]["phase_deg"] == float(start)
    assert json.loads((folder / "seek.json").read_text())["phase_deg"] == doc["phase_deg"]
    # the recording: the phase held against time, ending at the settled phase's neighbourhood
    t, held = read_series(folder / doc["rrd"], "phase_deg/commanded")
    assert len(t) == 2 * len(levels) and held[0, 0] == float(start)
    assert arc_error(float(held[-1, 0]), doc["phase_deg"]) <= doc["settings"]["dither_min_deg"] * 1.5 + 0.5
    _, paper = read_series(folder / doc["rrd"], "phase_deg/paper")
    assert paper[0, 0] == 180.0


def test_bad_options_are_refused_before_anything_moves(tmp_path: Path) -> None:
    for args, says in [
        (["--dither", "0"], "--dither"),
        (["--hold", "1"], "--hold"),
        (["--duration", "0.5"], "--duration"),
        (["--distance", "-3"], "--distance"),
        (["--stiffness", "7.54"], "rigid spine takes no stiffness"),
    ]:
        r = in_process("seek-phase", "--spine", "rigid", *args, "--out", str(tmp_path / "x"))
        assert r.returncode == 2 and says in r.stderr, (args, r.stderr)
        assert not (tmp_path / "x").exists()


def test_a_short_budget_says_not_settled_and_resume_carries_on(tmp_path: Path) -> None:
    out = tmp_path / "r"
    first = run_json(
        "seek-phase", "--spine", "rigid", "--start", "60", "--duration", "20", "--out", str(out), ok=(1,)
    )
    assert first["outcome"] == "not settled" and first["ci_deg"] == [None, None]
    assert "before the phase settled" in first["reason"]
    other = crawler("seek-phase", "--spine", "rigid", "--start", "90", "--out", str(out), "--resume")
    assert other.returncode == 2 and "other settings" in other.stderr
    # a kill mid-write leaves half a line: that level is dropped (and held again), with a warning
    levels = out / "levels.jsonl"
    levels.write_text(levels.read_text() + '{"iteration": 3, "phase_de')
    done = run_json("seek-phase", "--spine", "rigid", "--start", "60", "--out", str(out), "--resume")
    assert done["outcome"] == "settled" and arc_error(done["phase_deg"], 180.0) < 5.0
    assert done["resumed_levels"] == first["levels"] and done["levels"] > first["levels"]
    again = crawler("seek-phase", "--spine", "rigid", "--start", "60", "--out", str(out), "--resume")
    assert again.returncode == 2 and "already finished" in again.stderr
    assert json.loads((out / "seek.json").read_text())["outcome"] == "settled"  # the answer kept


def test_the_course_length_is_never_overrun(tmp_path: Path) -> None:
    doc = run_json("seek-phase", "--spine", "rigid", "--start", "60", "--distance", "3000",
                   "--out", str(tmp_path / "d"), ok=(1,))  # fmt: skip
    assert doc["outcome"] == "not settled" and 2000 < doc["distance_mm"] <= 3000


def test_sigterm_stops_the_run_keeps_its_levels_and_says_how_to_go_on(tmp_path: Path) -> None:
    out = tmp_path / "i"
    proc = subprocess.Popen(
        [sys.executable, "-m", "crawler", "seek-phase", "--spine", "rigid", "--start", "60", "--hold", "40",
         "--duration", "3600", "--out", str(out), "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if (out / "levels.jsonl").exists() and len((out / "levels.jsonl").read_text().splitlines()) >= 2:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 130, stderr
    assert json.loads(stdout)["status"] == "interrupted"
    assert json.loads((out / "seek.json").read_text())["status"] == "interrupted"
    levels = (out / "levels.jsonl").read_text().splitlines()
    assert len(levels) >= 2 and all(json.loads(line)["speed_mm_s"] > 0 for line in levels)
    assert "--resume" in stderr


def test_speed_from_whole_cycles_ignores_the_gaits_ripple() -> None:
    from hal.robot import TelemetryBlock
    from trials.seek import _cycle_speed

    f = 2.0
    t = np.arange(0, 3.0, 0.001)
    d = 0.1 * t + 0.004 * np.sin(2 * np.pi * f * t) ** 2  # 100 mm/s and a stepping gait
    n = len(t)
    tel = TelemetryBlock(
        t,
        np.zeros((n, 2)),
        np.zeros((n, 2)),
        np.zeros((n, 2)),
        d,
        np.zeros((n, 2)),
        np.zeros(n),
        np.zeros((n, 2)),
    )
    assert _cycle_speed(tel, 0.5, 1 / f, 4) == pytest.approx(100.0, abs=0.05)
    assert math.isnan(_cycle_speed(tel.head(1000), 0.5, 1 / f, 4))  # the last cycle not there
