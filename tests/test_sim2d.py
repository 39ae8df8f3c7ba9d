"""The 2D model (sim.model=2d): its Plant shape, physical sense, terrain, and Table 3 against the line model.

Quick checks on short courses; the full sweeps (phase in 15° steps, slope, terrain) are in
``bench/sim2d_plots.py`` and quoted in ``docs/sim.md``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import sim
from hal.plant import Plant, PlantBlock, PlantState
from sim import CrawlerSim2D, CrawlResult, SimModel, SimParamError, SimParams, Terrain, run_crawl
from sim.model2d import PLANT_FIELDS

P2 = SimParams(model=SimModel.TWO_D)
CASES = (7.54, 16.42, 3.60, None, 0.51)  # the paper's case order


def _crawl(params: SimParams, k: float | None = None, **kw: object) -> CrawlResult:
    return run_crawl(params, spine="rigid" if k is None else "spring", stiffness_n_per_mm=k, **kw)  # type: ignore[arg-type]


def _drive(model: CrawlerSim2D, n: int = 2000) -> sim.Sim2DBlock:
    t = (np.arange(n, dtype=np.float64) + 1) * model.dt_s
    sp = sim.setpoints(
        t, frequency_hz=sim.DEFAULT_FREQUENCY_HZ, amplitude_m=sim.DEFAULT_AMPLITUDE_M, phase_deg=180.0
    )
    return model.step_block(sp)


# ------------------------------------------------------------------ shape and selection
def test_plant_shape_and_selection() -> None:
    model = sim.make_plant(P2, spine="spring", stiffness_n_per_mm=7.54)
    assert isinstance(model, CrawlerSim2D) and isinstance(model, Plant)
    assert isinstance(sim.make_plant(SimParams()), sim.CrawlerSim)  # the line model stays the default
    plant: Plant = model
    block: PlantBlock = plant.step_block(np.zeros((3, 2)))
    state: PlantState = plant.state()
    assert state.time_s == pytest.approx(0.003) and block.time_s.shape == (3,)
    names = [f.name for f in dataclasses.fields(sim.Sim2DBlock)]
    assert tuple(names[: len(PLANT_FIELDS)]) == PLANT_FIELDS
    blk = _drive(model)
    for name in ("position_m", "current_a", "force_n", "body_x_m", "foot_slip_m", "setpoint_m", "pitch_rad"):
        assert getattr(blk, name).shape == (2000, 2), name
    assert blk.wheel_slip_m.shape == (2000, 4)
    # the slider follows its setpoint along its (pitching) slide as closely as in the line model
    assert np.max(np.abs(blk.position_m[500:] - blk.setpoint_m[500:])) < 1.5e-3
    st = model.state()
    assert st.distance_m == blk.distance_m[-1] > 0.0
    assert st.spring_deflection_m == blk.spring_deflection_m[-1]
    np.testing.assert_array_equal(st.foot_slip_m, blk.foot_slip_m[-1])


def test_model_parameter_parses_and_is_checked() -> None:
    assert SimParams().with_overrides({"sim.model": "2d"}).model is SimModel.TWO_D
    assert SimParams().with_overrides({"model": "LINE"}).model is SimModel.LINE
    assert P2.to_dict()["model"] == "2d"
    with pytest.raises(SimParamError, match=r"sim\.model: expected line or 2d, got '3d'"):
        SimParams().with_overrides({"sim.model": "3d"})
    with pytest.raises(SimParamError, match=r"sim.slope_deg=5.0 needs sim.model=2d"):
        SimParams().with_overrides({"sim.slope_deg": "5"})
    with pytest.raises(ValueError, match="2D model"):
        sim.make_plant(SimParams(), terrain=Terrain())
    # a foot the time step cannot resolve is refused before anything is built
    with pytest.raises(SimParamError, match=r"not resolved by sim\.dt_s=0\.001 \(ω·dt = 1\.00"):
        P2.with_overrides({"sim.foot_mass_kg": "0.0005"})
    with pytest.raises(SimParamError, match="foot_mass_kg must be below"):
        P2.replace(foot_mass_kg=0.05)


def test_cli_trial_on_the_2d_model(tmp_path: Path) -> None:
    env = {**os.environ, "HOME": str(tmp_path)}
    cmd = [sys.executable, "-m", "crawler", "trial", "--spine", "spring", "--stiffness", "7.54"]
    cmd += ["--distance", "300", "--set", "sim.model=2d", "--rerun", "off", "--json"]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert doc["status"] == "completed" and doc["distance_mm"] >= 300.0
    line = run_crawl(spine="spring", stiffness_n_per_mm=7.54, distance_m=0.3, seed=doc["spec"]["seed"])
    assert abs(doc["time_s"] - line.time_s) < 0.1 * line.time_s  # a different model, the same robot
    bad = subprocess.run([*cmd[:-1], "--set", "sim.slope_deg=3"], capture_output=True, text=True, env=env)
    assert bad.returncode == 0  # slope is the 2D model's: accepted with sim.model=2d ...
    bad = subprocess.run(
        [*cmd[:8], "--set", "sim.slope_deg=3", "--rerun", "off"], capture_output=True, text=True, env=env
    )
    assert bad.returncode == 2 and "needs sim.model=2d" in bad.stderr  # ... and refused without it


def test_same_seed_is_bit_identical() -> None:
    a = _crawl(P2, 7.54, seed=4, distance_m=0.3)
    b = _crawl(P2, 7.54, seed=4, distance_m=0.3)
    assert a.time_s == b.time_s
    assert all(np.array_equal(getattr(a.block, n), getattr(b.block, n)) for n in sim.Sim2DBlock.__slots__)


def test_public_api_fallback_matches_the_fast_path() -> None:
    fast = CrawlerSim2D(P2, spine="spring", stiffness_n_per_mm=7.54)
    slow = CrawlerSim2D(P2, spine="spring", stiffness_n_per_mm=7.54)
    assert fast.fast
    slow.fast = False
    a, b = _drive(fast, 800), _drive(slow, 800)
    # the public API gives the axles' |impulse| only, so the fallback's rolling caps use the axle
    # load's magnitude rather than its normal component: trajectories agree to well under a micron
    np.testing.assert_allclose(a.body_x_m, b.body_x_m, atol=1e-7)
    np.testing.assert_allclose(a.pitch_rad, b.pitch_rad, atol=1e-7)
    np.testing.assert_allclose(np.abs(a.force_n), np.abs(b.force_n), atol=1e-4)


# ------------------------------------------------------------------ physical sense
def test_no_drive_no_motion() -> None:
    res = _crawl(P2, 7.54, amplitude_m=0.0, distance_m=math.inf, timeout_s=3.0)
    # the robot settles onto its contacts by a few hundredths of a millimetre, and stays there
    assert np.max(np.abs(res.block.body_x_m)) < 1e-4
    assert np.max(np.abs(res.block.body_x_m[-1000:] - res.block.body_x_m[-1])) < 1e-6


def test_normal_forces_come_from_the_contacts() -> None:
    model = CrawlerSim2D(P2)
    _drive(model, 1500)
    n = model.contact_normal_n()  # feet (2), wheels (4)
    p = model.effective_params
    weight = (p.rear_mass_kg + p.front_mass_kg) * p.gravity_m_per_s2
    assert n.sum() == pytest.approx(weight, rel=0.03)  # the floor carries the robot, nothing else
    assert np.all(n > 0.5)  # every wheel and foot touches
    # the feet carry their preload (9.3 N) within the spring's small swing, the wheels the rest
    np.testing.assert_allclose(n[:2], p.foot_preload_n, rtol=0.1)


def test_at_rest_each_foot_carries_its_preload_and_the_wheels_the_rest() -> None:
    """Hand statics on a flat floor, the servos holding still for 3 s: the contacts carry the
    robot's weight (m_rear + m_front)·g, each foot exactly its preload (the spring's rest force plus
    the foot's own weight: 9.3 N, where the foot is 0.118 N, 1.3 % of it, so a spring set to the
    whole preload reads 1.013), and the four wheels the weight less both preloads. Measured:
    feet 1.0006 and 1.0015 of the preload."""
    model = CrawlerSim2D(P2)
    model.step_block(np.zeros((3000, 2)))
    n = model.contact_normal_n()  # feet (2), wheels (4)
    p = model.effective_params
    weight = (p.rear_mass_kg + p.front_mass_kg) * p.gravity_m_per_s2
    assert n.sum() == pytest.approx(weight, rel=1e-3)
    np.testing.assert_allclose(n[:2], p.foot_preload_n, rtol=0.005)
    assert n[2:].sum() == pytest.approx(weight - 2 * p.foot_preload_n, rel=0.005)


def test_wheels_roll_without_slipping_at_nominal_load() -> None:
    res = _crawl(P2, distance_m=0.6)
    skid = res.block.wheel_slip_m[-1]
    assert np.all(skid < 1e-4 * res.distance_m), skid  # under 0.1 mm per metre


def test_reversed_wedges_reverse_the_crawl() -> None:
    forward = _crawl(P2, distance_m=math.inf, timeout_s=4.0).distance_m
    rev = P2.replace(mu_forward=P2.mu_backward, mu_backward=P2.mu_forward)
    backward = _crawl(rev, distance_m=math.inf, timeout_s=4.0).distance_m
    assert forward > 0.3
    assert -1.05 * forward < backward < -0.95 * forward


def test_very_stiff_spring_matches_rigid() -> None:
    rigid = _crawl(P2).time_s
    stiff = _crawl(P2, 1000.0).time_s
    assert abs(stiff - rigid) / rigid < 0.005, (rigid, stiff)


@pytest.mark.parametrize("k", [None, 7.54])
def test_time_step_convergence(k: float | None) -> None:
    t1 = _crawl(P2, k).time_s
    t_half = _crawl(P2.replace(dt_s=0.0005), k).time_s
    assert abs(t_half - t1) / t1 < 0.01, (t1, t_half)


# ------------------------------------------------------------------ Table 3 against the line model
@pytest.fixture(scope="module")
def table3() -> dict[str, dict[float | None, float]]:
    return {
        model: {k: _crawl(SimParams(model=SimModel.parse(model)), k).time_s for k in CASES}
        for model in ("line", "2d")
    }


def test_table3_matches_the_line_model(table3: dict[str, dict[float | None, float]]) -> None:
    def pct(t: dict[float | None, float], k: float | None) -> float:
        return 100.0 * (t[None] - t[k]) / t[None]

    for k in CASES:
        assert abs(pct(table3["2d"], k) - pct(table3["line"], k)) <= 1.5, (k, table3)
    two = table3["2d"]
    # the paper's order, with cases 1 and 2 within the models' resolution of each other (docs/sim.md)
    assert max(two[7.54], two[16.42]) < two[3.60] < two[None] < two[0.51]
    assert abs(two[None] - table3["line"][None]) / table3["line"][None] < 0.01


def test_phase_sweep_best_near_180() -> None:
    phases = np.arange(0.0, 360.0, 30.0)
    times = np.array([_crawl(P2, phase_deg=float(ph), distance_m=0.6).time_s for ph in phases])
    best = float(phases[int(np.argmin(times))])
    assert abs(best - 180.0) <= 15.0, dict(zip(phases.tolist(), times.tolist(), strict=True))
    assert times[0] > 1.1 * times.min()


# ------------------------------------------------------------------ terrain
def test_terrain_from_parameters() -> None:
    p = P2.replace(step_height_m=0.002, step_x_m=0.5, step_count=2, step_pitch_m=0.3)
    t = Terrain.from_params(p)
    np.testing.assert_allclose(
        t.height_at([0.0, 0.49, 0.51, 0.79, 0.81, 5.0]), [0, 0, 0.002, 0.002, 0.004, 0.004]
    )
    b = Terrain.from_params(P2.replace(bump_height_m=0.003, bump_length_m=0.05, bump_x_m=1.0))
    assert b.height_at(1.025) == pytest.approx(0.003)
    assert b.height_at(0.9) == 0.0 and b.height_at(1.2) == 0.0
    with pytest.raises(SimParamError, match="overlaps"):
        Terrain.from_params(
            P2.replace(step_height_m=0.002, bump_height_m=0.002, bump_x_m=0.49, bump_length_m=0.05)
        )


def test_terrain_from_a_file(tmp_path: Path) -> None:
    csv = tmp_path / "course.csv"
    csv.write_text("x_m,y_m\n0.4,0\n0.45,0.002\n0.6,0.002\n0.65,0\n")
    t = sim.load_terrain(csv, slope_deg=2.0)
    assert t.height_at(0.5) == pytest.approx(0.002) and t.slope_deg == 2.0
    toml = tmp_path / "course.toml"
    toml.write_text("[terrain]\nx_m = [0.4, 0.45]\ny_m = [0.0, 0.001]\nslope_deg = 1.0\n")
    assert sim.load_terrain(toml).height_at(1.0) == pytest.approx(0.001)
    bad = tmp_path / "bad.csv"
    bad.write_text("0,0\n0.5,high\n")
    with pytest.raises(SimParamError, match=r"bad\.csv:2"):
        sim.load_terrain(bad)
    with pytest.raises(SimParamError, match="must not decrease"):
        Terrain((0.5, 0.4), (0.0, 0.0))
    res = _crawl(P2, 7.54, terrain=t, distance_m=0.8)
    assert res.completed
    assert np.max(res.block.body_y_m) > 0.0015  # the bodies went up over the plateau ...
    assert np.max(np.abs(res.block.pitch_rad)) > math.radians(0.3)  # ... and pitched on its ramps


def test_a_slope_slows_the_crawl_and_a_steep_one_stops_it() -> None:
    flat = _crawl(P2, distance_m=0.4).time_s
    up = _crawl(P2.replace(slope_deg=4.0), distance_m=0.4)
    assert up.completed and up.time_s > 1.1 * flat
    steep = _crawl(P2.replace(slope_deg=12.0), distance_m=math.inf, timeout_s=3.0)
    assert steep.distance_m < 0.0  # the wedges cannot hold it: it slides back down


def test_a_bump_course_is_crossed_with_pitch() -> None:
    p = P2.replace(bump_height_m=0.002, bump_length_m=0.05, bump_x_m=0.3, bump_count=1)
    res = _crawl(p, 7.54, distance_m=0.6)
    assert res.completed
    blk = res.block
    # the pitch-locked frame rides on the wheel at the crest, nose down: the rear body's wheels leave
    # the floor and it rises by up to twice the bump's height (measured: 4.0 mm at −1.3° for 2 mm)
    assert 0.0005 < np.max(blk.body_y_m) < 0.006
    assert np.max(np.abs(blk.pitch_rad)) > math.radians(0.5)
    assert np.max(np.abs(blk.pitch_rad[-200:])) < math.radians(0.1)  # level again past the bump


# ------------------------------------------------------------------ recordings draw the real poses
def test_recording_draws_the_bodies_with_their_height_and_pitch(tmp_path: Path) -> None:
    from crawler.wiring import open_robot
    from tests.test_recording import read
    from trials.layout import Geometry
    from trials.recording import record_trial
    from trials.spec import TrialSpec
    from trials.trial import run_trial

    p = P2.replace(bump_height_m=0.003, bump_length_m=0.05, bump_x_m=0.25, bump_count=1)
    with open_robot("sim", params=p) as robot:
        result = run_trial(robot, TrialSpec(spine="rigid", seed=1, distance_mm=450.0))
    tel = result.telemetry
    assert tel.body_pose.shape == (len(tel), 2, 2)
    assert np.max(np.abs(tel.body_pose[..., 1])) > math.radians(0.5)  # it pitched on the bump
    geo = Geometry()
    entities = read(record_trial(result, tmp_path / "t.rrd", geometry=geo) or Path())
    robot_e, wheels = entities["scene/robot"], entities["scene/wheels"]
    idx = np.searchsorted(tel.time_s, robot_e.time_s - 1e-9)
    strips = robot_e.columns["LineStrips2D:strips"]
    for k in (0, 1):  # each body's top edge (corners 0 → 1) is turned by its pitch (y points down)
        top = np.array([np.array(f[k][:2]) for f in strips])
        pitch = np.arctan2(-(top[:, 1, 1] - top[:, 0, 1]), top[:, 1, 0] - top[:, 0, 0])
        np.testing.assert_allclose(pitch, tel.body_pose[idx, k, 1], atol=2e-4)
        centre_y = np.array([np.mean(np.array(f[k][:4])[:, 1]) for f in strips])
        level = -(geo.wheel_radius_m + geo.body_height_m / 2) * 1e3
        np.testing.assert_allclose(centre_y, level - tel.body_pose[idx, k, 0] * 1e3, atol=2e-3)
    w = np.array(wheels.columns["Points2D:positions"])
    lifted = int(np.argmax(tel.body_pose[idx, 0, 0]))
    assert w[lifted, :2, 1].mean() < -geo.wheel_radius_m * 1e3 - 1.0  # the rear wheels rose with it
    # a line-model trial has no poses: its scene is level, as before
    with open_robot("sim") as robot:
        flat = run_trial(robot, TrialSpec(spine="rigid", seed=1, distance_mm=100.0))
    assert np.isnan(flat.telemetry.body_pose).all()
