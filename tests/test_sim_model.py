"""The sim's interface, determinism and parameter handling (fast; no full Table 3 campaign here)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import sim
from hal.plant import Plant, PlantBlock, PlantState
from sim import CrawlerSim, SimParamError, SimParams, load_params, run_crawl


def _drive(model: CrawlerSim, n: int = 3000) -> sim.SimBlock:
    t = (np.arange(n, dtype=np.float64) + 1) * model.dt_s
    sp = sim.setpoints(
        t, frequency_hz=sim.DEFAULT_FREQUENCY_HZ, amplitude_m=sim.DEFAULT_AMPLITUDE_M, phase_deg=180.0
    )
    return model.step_block(sp)


# ------------------------------------------------------------------ the Plant shape
def _members(cls: type) -> list[str]:
    return [name for name, v in vars(cls).items() if isinstance(v, property)]


def test_fields_match_hal_plant_shape() -> None:
    assert [f.name for f in dataclasses.fields(sim.SimBlock)] == _members(PlantBlock)
    assert [f.name for f in dataclasses.fields(sim.SimState)] == _members(PlantState)
    model = CrawlerSim()
    assert isinstance(model, Plant)
    plant: Plant = model  # mypy checks the structural match, including the block and state types
    block: PlantBlock = plant.step_block(np.zeros((3, 2)))
    state: PlantState = plant.state()
    assert block.time_s.shape == (3,) and state.time_s == pytest.approx(0.003)


def test_sim_imports_nothing_of_ours() -> None:
    code = (
        "import sys, sim; ours = {'hal', 'crawler', 'trials', 'firmware_protocol'};"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ours))"
    )
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        cwd=root,
        env={"PYTHONPATH": str(root)},
    )
    assert out.stdout.strip() == "[]"


def test_block_shapes_units_and_state() -> None:
    model = CrawlerSim(spine="spring", stiffness_n_per_mm=7.54)
    assert model.n_servos == 2 and model.dt_s == pytest.approx(0.001)
    blk = _drive(model, 2000)
    n = 2000
    for name in ("position_m", "current_a", "force_n", "body_x_m", "foot_slip_m", "setpoint_m"):
        arr = getattr(blk, name)
        assert arr.shape == (n, 2) and arr.dtype == np.float64, name
    for name in ("time_s", "distance_m", "spring_deflection_m"):
        assert getattr(blk, name).shape == (n,), name
    assert blk.time_s[-1] == pytest.approx(2.0)
    # the slider follows its setpoint to within the servo's lag (a few per cent of the stroke)
    assert np.max(np.abs(blk.position_m[500:] - blk.setpoint_m[500:])) < 1.5e-3
    assert np.all(np.diff(blk.foot_slip_m, axis=0) >= 0.0)
    st = model.state()
    assert st.time_s == pytest.approx(2.0)
    assert st.distance_m == blk.distance_m[-1] > 0.0
    np.testing.assert_array_equal(st.position_m, blk.position_m[-1])
    np.testing.assert_array_equal(st.foot_slip_m, blk.foot_slip_m[-1])
    assert st.spring_deflection_m == blk.spring_deflection_m[-1]


def test_step_holds_setpoints_and_continues_the_record() -> None:
    a = CrawlerSim()
    a.set_setpoints(np.array([0.005, -0.005]))
    a.step(400)
    b = CrawlerSim()
    blk = b.step_block(np.tile([0.005, -0.005], (400, 1)))
    np.testing.assert_array_equal(a.state().position_m, blk.position_m[-1])
    assert a.state().distance_m == blk.distance_m[-1]
    assert a.state().position_m[0] == pytest.approx(0.005, abs=2e-4)


def test_rigid_reports_zero_deflection() -> None:
    blk = _drive(CrawlerSim(spine="rigid"), 500)
    assert np.all(blk.spring_deflection_m == 0.0)
    np.testing.assert_allclose(blk.body_x_m[:, 0], blk.body_x_m[:, 1], atol=1e-9)


def test_public_api_fallback_matches_the_fast_path() -> None:
    fast = CrawlerSim(spine="spring", stiffness_n_per_mm=7.54, seed=2)
    slow = CrawlerSim(spine="spring", stiffness_n_per_mm=7.54, seed=2)
    assert fast.fast
    slow.fast = False  # what runs on a Chipmunk build whose struct layout the probe does not recognise
    a, b = _drive(fast, 1500), _drive(slow, 1500)
    np.testing.assert_allclose(a.body_x_m, b.body_x_m, atol=1e-9)
    np.testing.assert_allclose(a.position_m, b.position_m, atol=1e-9)
    # pymunk's public API reports |impulse| only: the fallback's force sign is an estimate
    np.testing.assert_allclose(np.abs(a.force_n), np.abs(b.force_n), atol=1e-6)


def test_bad_construction_is_refused() -> None:
    with pytest.raises(ValueError, match="spine"):
        CrawlerSim(spine="bendy")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="stiffness"):
        CrawlerSim(spine="spring")
    with pytest.raises(ValueError, match="shape"):
        CrawlerSim().step_block(np.zeros((10, 3)))


# ------------------------------------------------------------------ determinism and scatter
def _blocks_equal(a: sim.SimBlock, b: sim.SimBlock) -> bool:
    return all(np.array_equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))


@pytest.mark.parametrize("spine,k", [("rigid", None), ("spring", 7.54)])
def test_same_seed_is_bit_identical(spine: sim.Spine, k: float | None) -> None:
    a = run_crawl(spine=spine, stiffness_n_per_mm=k, seed=3, distance_m=0.5)
    b = run_crawl(spine=spine, stiffness_n_per_mm=k, seed=3, distance_m=0.5)
    assert a.time_s == b.time_s
    assert _blocks_equal(a.block, b.block)


def test_reset_replays_the_same_trajectory() -> None:
    model = CrawlerSim(spine="spring", stiffness_n_per_mm=3.6, seed=7)
    first = _drive(model)
    model.reset(seed=7)
    assert _blocks_equal(first, _drive(model))
    model.reset(seed=8)
    assert not np.array_equal(first.body_x_m, _drive(model).body_x_m)


def test_scatter_is_seeded_small_and_documented() -> None:
    nominal = CrawlerSim(seed=None).effective_params
    assert nominal == SimParams()
    draws = np.array([[CrawlerSim(seed=s).effective_params.mu_backward for s in range(40)]])
    rel = draws / SimParams().mu_backward - 1.0
    assert 0.005 < float(np.std(rel)) < 0.04  # scatter_friction_rel = 2 %
    times = [run_crawl(seed=s, distance_m=0.8).time_s for s in range(3)]
    assert len(set(times)) == 3  # repetitions differ ...
    assert np.ptp(times) / np.mean(times) < 0.03  # ... by a bench-like per cent or so
    no_scatter = SimParams(scatter_friction_rel=0.0, scatter_preload_rel=0.0, scatter_rolling_rel=0.0)
    assert CrawlerSim(no_scatter, seed=5).effective_params == no_scatter


# ------------------------------------------------------------------ parameters
def test_every_parameter_has_unit_range_and_reason() -> None:
    rows = sim.param_table()
    assert len(rows) == len(dataclasses.fields(SimParams))
    for name, default, unit, why in rows:
        assert unit and len(why) > 20, name
        assert isinstance(default, (int, float))


def test_toml_file_and_overrides(tmp_path: Path) -> None:
    path = tmp_path / "sim.toml"
    path.write_text("[sim]\nmu_forward = 0.06\nsolver_iterations = 30\n")
    p = load_params(path, {"sim.front_mass_kg": "3.1", "dt_s": 0.0005})
    assert (p.mu_forward, p.solver_iterations, p.front_mass_kg, p.dt_s) == (0.06, 30, 3.1, 0.0005)
    flat = tmp_path / "flat.toml"
    flat.write_text("rear_mass_kg = 1.5\n")
    assert load_params(flat).rear_mass_kg == 1.5
    assert SimParams().with_overrides({"sim.solver_iterations": "12"}).solver_iterations == 12


@pytest.mark.parametrize(
    "overrides,match",
    [
        ({"sim.mu_forwrd": "0.1"}, r"unknown sim parameter 'sim.mu_forwrd' \(did you mean sim.mu_forward"),
        ({"nonsense": 1}, "unknown sim parameter 'nonsense'"),
        ({"mu_forward": "slippery"}, "sim.mu_forward: expected a number"),
        ({"mu_forward": -0.1}, r"sim.mu_forward=-0.1 is outside \[0.0, 5.0\]"),
        ({"solver_iterations": "2.5"}, "sim.solver_iterations: expected an integer"),
        ({"solver_iterations": 2.5}, "sim.solver_iterations: expected an integer"),
        ({"dt_s": True}, "sim.dt_s: expected a number"),
        ({"dt_s": "nan"}, "outside"),
    ],
)
def test_bad_overrides_are_named(overrides: dict[str, object], match: str) -> None:
    with pytest.raises(SimParamError, match=match):
        SimParams().with_overrides(overrides)


def test_bad_toml_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[sim]\nmu_forward = = 1\n")
    with pytest.raises(SimParamError, match=r"bad\.toml"):
        load_params(path)
    path.write_text("[sim]\nwheel_count = 4\n")
    with pytest.raises(SimParamError, match="wheel_count"):
        load_params(path)


def test_defaults_toml_matches_the_dataclass() -> None:
    shipped = Path(sim.__file__).with_name("defaults.toml")
    assert load_params(shipped) == SimParams()
