"""A small crawl-trial runner for sim-only studies (tests, bench, tuning); real trials go through `hal`.

The setpoints are the paper's oscillator (eq. 12) in the case it is run in: duty D = 0.5 and phases
already locked, so x_i = a(t)·cos(2πf·t + φ_i) with the amplitude's first-order soft start
da/dt = α(A − a), a(0) = 0. Phase convention: φ_rear = 0, φ_front = +phase_deg (front leads).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim.model import CrawlerSim, SimBlock, Spine
from sim.model2d import CrawlerSim2D, Sim2DBlock
from sim.params import SimModel, SimParams
from sim.terrain import Terrain

__all__ = [
    "DEFAULT_AMPLITUDE_M",
    "DEFAULT_DISTANCE_M",
    "DEFAULT_FREQUENCY_HZ",
    "DEFAULT_RAMP_RATE_PER_S",
    "AnyPlant",
    "CrawlResult",
    "make_plant",
    "run_crawl",
    "setpoints",
]

FloatArray = NDArray[np.float64]
AnyPlant = CrawlerSim | CrawlerSim2D

DEFAULT_FREQUENCY_HZ = 2.18  # 4–9× below the spine's spring–mass frequencies for 3.6–16.42 N/mm
DEFAULT_AMPLITUDE_M = 0.011  # ±11 mm stroke: inside the ±15 mm slide
DEFAULT_DISTANCE_M = 2.30  # the course: rigid takes 17.4 s over it (the paper: 17.52 s)
DEFAULT_RAMP_RATE_PER_S = 5.0  # α: amplitude reaches 63 % in 0.2 s, a soft start without a jolt


@dataclass(frozen=True, slots=True)
class CrawlResult:
    """One crawl trial: time to cover the distance (nan if it timed out) and what was measured on the way."""

    completed: bool
    time_s: float
    distance_m: float  # distance covered by the end of the trial (≥ the course when completed)
    mean_speed_m_per_s: float
    slip_m: FloatArray  # (2,) backward travel of each foot on the ground over the trial
    mean_abs_current_a: FloatArray  # (2,)
    peak_force_n: FloatArray  # (2,) largest servo force magnitude
    energy_j: float  # electrical energy drawn by both servos (copper loss plus mechanical work)
    measured_phase_deg: float  # front minus rear, from the measured slider positions' fundamentals
    saturated_fraction: float  # share of steps where a servo ran on its constant-voltage limit
    block: SimBlock | Sim2DBlock  # every recorded step (a Sim2DBlock from the 2D model)


def make_plant(
    params: SimParams | None = None,
    *,
    spine: Spine = "rigid",
    stiffness_n_per_mm: float | None = None,
    seed: int | None = None,
    terrain: Terrain | None = None,
) -> AnyPlant:
    """The plant `params.model` names: the line model (`CrawlerSim`) or the 2D one (`CrawlerSim2D`).

    `terrain` (the 2D model only) replaces the course the parameters describe, e.g. one read by
    `sim.load_terrain` from a file.
    """
    p = params if params is not None else SimParams()
    if p.model is SimModel.TWO_D:
        return CrawlerSim2D(p, spine=spine, stiffness_n_per_mm=stiffness_n_per_mm, seed=seed, terrain=terrain)
    if terrain is not None:
        raise ValueError("a terrain needs the 2D model (sim.model=2d)")
    return CrawlerSim(p, spine=spine, stiffness_n_per_mm=stiffness_n_per_mm, seed=seed)


def setpoints(
    t_s: FloatArray,
    *,
    frequency_hz: float,
    amplitude_m: float,
    phase_deg: float,
    ramp_rate_per_s: float = DEFAULT_RAMP_RATE_PER_S,
) -> FloatArray:
    """(N, 2) slider setpoints at times `t_s`: rear cos(2πft), front cos(2πft + phase), soft-started."""
    a = amplitude_m * (1.0 - np.exp(-ramp_rate_per_s * t_s))
    w = 2.0 * math.pi * frequency_hz * t_s
    return np.column_stack([a * np.cos(w), a * np.cos(w + math.radians(phase_deg))])


def run_crawl(
    params: SimParams | None = None,
    *,
    spine: Spine = "rigid",
    stiffness_n_per_mm: float | None = None,
    phase_deg: float = 180.0,
    frequency_hz: float = DEFAULT_FREQUENCY_HZ,
    amplitude_m: float = DEFAULT_AMPLITUDE_M,
    distance_m: float = DEFAULT_DISTANCE_M,
    seed: int | None = None,
    ramp_rate_per_s: float = DEFAULT_RAMP_RATE_PER_S,
    timeout_s: float = 60.0,
    chunk_s: float = 2.0,
    terrain: Terrain | None = None,
) -> CrawlResult:
    """Reset, drive, and stop when the rear body has covered `distance_m` (or at `timeout_s`).

    The model is the one `params.model` names (`make_plant`); `terrain` is for the 2D model only.
    """
    model = make_plant(params, spine=spine, stiffness_n_per_mm=stiffness_n_per_mm, seed=seed, terrain=terrain)
    p = model.effective_params
    dt = p.dt_s
    n_total = math.ceil(timeout_s / dt)
    chunk = max(1, round(chunk_s / dt))
    blocks: list[SimBlock | Sim2DBlock] = []
    done = 0
    covered = 0.0
    while done < n_total:
        n = min(chunk, n_total - done)
        t = (done + 1 + np.arange(n, dtype=np.float64)) * dt
        sp = setpoints(
            t,
            frequency_hz=frequency_hz,
            amplitude_m=amplitude_m,
            phase_deg=phase_deg,
            ramp_rate_per_s=ramp_rate_per_s,
        )
        blk = model.step_block(sp)
        blocks.append(blk)
        done += n
        last = float(blk.distance_m[-1])
        if last >= distance_m:
            break
        # aim the next block at the finish (plus a margin) so the trial does not run on past it
        speed = (last - covered) / (n * dt)
        covered = last
        if speed > 0.0 and math.isfinite(distance_m):
            eta = 1.05 * (distance_m - last) / speed + 0.05
            chunk = max(min(round(chunk_s / dt), round(eta / dt)), round(0.05 / dt), 1)
    block = _concat(blocks)
    d = block.distance_m
    hit = np.flatnonzero(d >= distance_m)
    if hit.size:
        k = int(hit[0])
        d_prev = d[k - 1] if k > 0 else 0.0
        t_prev = block.time_s[k - 1] if k > 0 else 0.0
        frac = (distance_m - d_prev) / (d[k] - d_prev) if d[k] > d_prev else 1.0
        time_s = float(t_prev + frac * (block.time_s[k] - t_prev))
        end = k + 1
    else:
        time_s = math.nan
        end = d.size
    # the trial's figures cover the course only (the last chunk may run past it)
    block = _slice(block, end)
    return _summarise(block, model, time_s, hit.size > 0, frequency_hz)


def _summarise(
    block: SimBlock | Sim2DBlock, model: AnyPlant, time_s: float, completed: bool, frequency_hz: float
) -> CrawlResult:
    p = model.effective_params
    dt = p.dt_s
    t = block.time_s
    pos = block.position_m
    w = 2.0 * math.pi * frequency_hz
    # fundamental of each measured slider position after the soft start (the first second)
    sel = t > min(1.0, 0.5 * t[-1])
    ph = np.exp(-1j * w * t[sel])
    rear = complex(np.sum(pos[sel, 0] * ph))
    front = complex(np.sum(pos[sel, 1] * ph))
    phase = math.degrees(np.angle(front / rear)) % 360.0 if abs(rear) > 0 and abs(front) > 0 else math.nan
    v_rel = np.gradient(pos, dt, axis=0) if pos.shape[0] > 1 else np.zeros_like(pos)
    r_ohm = p.servo_supply_voltage_v / p.servo_stall_current_a
    power = block.current_a**2 * r_ohm + block.force_n * v_rel
    c_emf = p.servo_stall_force_n / p.servo_no_load_speed_m_per_s
    # on the constant-voltage line when |F| reaches F_s − c·v along the push (0.1 % of F_s tolerance)
    f = block.force_n
    cap = p.servo_stall_force_n - c_emf * v_rel * np.sign(f)
    saturated = np.any(np.abs(f) >= cap - 1e-3 * p.servo_stall_force_n, axis=1)
    covered = float(block.distance_m[-1])
    duration = float(t[-1])
    return CrawlResult(
        completed=completed,
        time_s=time_s,
        distance_m=covered,
        mean_speed_m_per_s=covered / duration,
        slip_m=block.foot_slip_m[-1].copy(),
        mean_abs_current_a=np.mean(np.abs(block.current_a), axis=0),
        peak_force_n=np.max(np.abs(block.force_n), axis=0),
        energy_j=float(np.sum(np.clip(power, 0.0, None)) * dt),
        measured_phase_deg=phase,
        saturated_fraction=float(np.mean(saturated)),
        block=block,
    )


def _concat(blocks: list[SimBlock | Sim2DBlock]) -> SimBlock | Sim2DBlock:
    cls = type(blocks[0])
    return cls(**{name: np.concatenate([getattr(b, name) for b in blocks], axis=0) for name in cls.__slots__})


def _slice(block: SimBlock | Sim2DBlock, end: int) -> SimBlock | Sim2DBlock:
    cls = type(block)
    return cls(**{name: getattr(block, name)[:end] for name in cls.__slots__})
