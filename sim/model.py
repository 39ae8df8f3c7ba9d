"""The pymunk crawler: two wheeled bodies, two servo-driven wedge sliders, a rigid or spring spine.

The scene is a side view reduced to the direction of travel: every anchor lies on one horizontal line
and every body has infinite moment, so all constraint impulses are exactly horizontal and the model is
a chain of 1-D bodies solved by Chipmunk's constraint solver. Gravity enters through the normal forces
(wheel load, the feet's preload), which are nominal and constant. No collision shapes, no Python
callbacks: each step is one ``cpSpaceStep`` plus a handful of field reads and writes.

Constraints (all pymunk/Chipmunk joints):
- wheels: a velocity-only pin to the ground (``max_bias`` 0) capped at c_rr·(m·g − preload) —
  Coulomb-like rolling resistance, the documented equivalent of passive wheels;
- wedge: a velocity-only pin to the ground capped at μ_low·N (isotropic friction) plus a one-sided
  rope (a slide joint that can only pull) capped at |μ_back − μ_fwd|·N, which resists motion only
  in the high-friction direction;
- servo: `sim.servo.ServoLine`, a pin between chassis and slider whose length is the setpoint, its
  force capped each step by the constant-voltage torque–speed line F ∈ [−F_s − c·v, F_s − c·v];
- spine: a pin (rigid) or a damped spring with end stops (spring).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pymunk
from numpy.typing import NDArray
from pymunk import batch as pm_batch

from sim.params import SimParams
from sim.servo import FAST, SERVO_ARM_M, FastLoop, ServoLine, backward_travel

__all__ = ["CrawlerSim", "SimBlock", "SimState", "Spine"]

FloatArray = NDArray[np.float64]
Spine = Literal["rigid", "spring"]

_FAR_M = 1000.0  # ground anchors of the friction joints: far ahead, so their lines stay horizontal
_REC = 4  # floats recorded per body per step: x, y, vx, vy


@dataclass(frozen=True, slots=True)
class SimState:
    """One instant of the crawler (same fields as ``hal.PlantState``; 0 = rear, 1 = front)."""

    time_s: float
    position_m: FloatArray
    current_a: FloatArray
    distance_m: float
    spring_deflection_m: float
    foot_slip_m: FloatArray


@dataclass(frozen=True, slots=True)
class SimBlock:
    """N recorded steps, one row per step (same fields as ``hal.PlantBlock``)."""

    time_s: FloatArray
    setpoint_m: FloatArray
    position_m: FloatArray
    current_a: FloatArray
    force_n: FloatArray
    body_x_m: FloatArray
    distance_m: FloatArray
    spring_deflection_m: FloatArray
    foot_slip_m: FloatArray


class CrawlerSim:
    """The crawler plant: ``reset(seed)``, ``set_setpoints``, ``step``/``step_block``, ``state``.

    Structurally a ``hal.Plant``. Deterministic: the same parameters, spine and seed give bit-identical
    trajectories; ``seed=None`` runs the nominal parameters, an integer seed draws one repetition's
    scatter (see `effective_params`).
    """

    n_servos = 2

    def __init__(
        self,
        params: SimParams | None = None,
        *,
        spine: Spine = "rigid",
        stiffness_n_per_mm: float | None = None,
        seed: int | None = None,
    ) -> None:
        if spine not in ("rigid", "spring"):
            raise ValueError(f"spine must be 'rigid' or 'spring', got {spine!r}")
        if spine == "spring" and (stiffness_n_per_mm is None or not 0.0 < stiffness_n_per_mm <= 1e5):
            raise ValueError(f"a spring spine needs 0 < stiffness_n_per_mm ≤ 1e5, got {stiffness_n_per_mm}")
        self.params = params if params is not None else SimParams()
        self.spine: Spine = spine
        self.stiffness_n_per_mm = stiffness_n_per_mm if spine == "spring" else None
        self.fast = FAST.ok
        self.reset(seed)

    # ----------------------------------------------------------------- Plant shape
    @property
    def dt_s(self) -> float:
        return self.params.dt_s

    def reset(self, seed: int | None = None) -> None:
        """Rebuild the scene, robot at rest with sliders centred; `seed` draws the repetition's scatter."""
        self.seed = seed
        self.effective_params = _scatter(self.params, seed)
        self._build(self.effective_params)
        self._steps = 0
        self._setpoint = np.zeros(2)
        self._last_position = np.zeros(2)
        self._last_current = np.zeros(2)
        self._last_foot_x = np.array([self._x0[2], self._x0[3]])
        self._slip = np.zeros(2)
        self._last_body_x = np.zeros(2)
        self._last_jn = (0.0, 0.0)

    def set_setpoints(self, position_m: FloatArray) -> None:
        """Command both sliders (m along the slide from its centre, positive forward; held until changed)."""
        sp = np.asarray(position_m, dtype=np.float64).reshape(2)
        self._setpoint = sp.copy()

    def step(self, n: int = 1) -> None:
        """Advance `n` steps holding the current setpoints (still tracking slip and state)."""
        if n > 0:
            self.step_block(np.broadcast_to(self._setpoint, (n, 2)))

    def state(self) -> SimState:
        """The crawler now."""
        return SimState(
            time_s=self._steps * self.params.dt_s,
            position_m=self._last_position.copy(),
            current_a=self._last_current.copy(),
            distance_m=float(self._last_body_x[0]),
            spring_deflection_m=self._deflection(self._last_body_x),
            foot_slip_m=self._slip.copy(),
        )

    def step_block(self, setpoint_m: FloatArray) -> SimBlock:
        """Advance one step per row of `setpoint_m` (N, 2), recording every step into numpy arrays."""
        sp = np.asarray(setpoint_m, dtype=np.float64)
        if sp.ndim != 2 or sp.shape[1] != 2:
            raise ValueError(f"setpoint_m must have shape (N, 2), got {sp.shape}")
        n = sp.shape[0]
        raw, jn = self._run(sp, n)
        return self._record(sp, raw, jn, n)

    # ----------------------------------------------------------------- internals
    def _build(self, p: SimParams) -> None:
        space = pymunk.Space()
        space.iterations = p.solver_iterations
        ground = space.static_body
        spacing = p.body_spacing_m
        chassis_mass = (p.rear_mass_kg - p.slider_mass_kg, p.front_mass_kg - p.slider_mass_kg)
        if min(chassis_mass) <= 0.0:
            raise ValueError("slider_mass_kg must be below each half's mass")
        xs = (0.0, spacing)
        chassis = []
        sliders = []
        for i in range(2):
            c = pymunk.Body(chassis_mass[i], math.inf)
            c.position = (xs[i], 0.0)
            s = pymunk.Body(p.slider_mass_kg, math.inf)
            s.position = (xs[i], 0.0)
            chassis.append(c)
            sliders.append(s)
        space.add(*chassis, *sliders)
        joints: list[pymunk.Constraint] = []
        servos: list[pymunk.PinJoint] = []
        line = ServoLine.from_params(p)
        mu_lo = min(p.mu_forward, p.mu_backward)
        mu_extra = abs(p.mu_backward - p.mu_forward)
        # the rope's anchor sits on the side it pulls toward: ahead resists backward motion
        rope_side = _FAR_M if p.mu_backward > p.mu_forward else -_FAR_M
        masses = (p.rear_mass_kg, p.front_mass_kg)
        for i in range(2):
            c, s = chassis[i], sliders[i]
            wheel_load_n = max(masses[i] * p.gravity_m_per_s2 - p.foot_preload_n, 0.0)
            roll = pymunk.PinJoint(ground, c, (xs[i] + _FAR_M, 0.0), (0.0, 0.0))
            roll.max_bias = 0.0
            roll.max_force = p.rolling_resistance * wheel_load_n
            fric = pymunk.PinJoint(ground, s, (xs[i] + _FAR_M, 0.0), (0.0, 0.0))
            fric.max_bias = 0.0
            fric.max_force = mu_lo * p.foot_preload_n
            joints += [roll, fric]
            if mu_extra > 0.0:
                rope = pymunk.SlideJoint(ground, s, (xs[i] + rope_side, 0.0), (0.0, 0.0), 0.0, 0.0)
                rope.max_bias = 0.0
                rope.max_force = mu_extra * p.foot_preload_n
                joints.append(rope)
            servo = line.joint(c, s, (-SERVO_ARM_M, 0.0))
            joints.append(servo)
            servos.append(servo)
        if self.spine == "rigid":
            joints.append(pymunk.PinJoint(chassis[0], chassis[1]))
        else:
            k_n_per_m = float(self.stiffness_n_per_mm or 0.0) * 1000.0
            joints.append(
                pymunk.DampedSpring(
                    chassis[0], chassis[1], (0, 0), (0, 0), spacing, k_n_per_m, p.spine_damping_n_s_per_m
                )
            )
            joints.append(
                pymunk.SlideJoint(
                    chassis[0],
                    chassis[1],
                    (0, 0),
                    (0, 0),
                    spacing - p.spine_travel_m,
                    spacing + p.spine_travel_m,
                )
            )
        space.add(*joints)
        self._space = space
        self._chassis = chassis
        self._sliders = sliders
        self._servos = servos
        self._line = line
        self._x0 = np.array([xs[0], xs[1], xs[0], xs[1]])
        # the order cpSpaceEachBody reports bodies in, mapped to (rear, front, rear slider, front slider)
        probe = pm_batch.Buffer()
        pm_batch.get_space_bodies(space, pm_batch.BodyFields.BODY_ID, probe)
        ids = list(memoryview(probe.int_buf()).cast("P"))
        wanted = [b.id for b in (*chassis, *sliders)]
        self._body_cols = np.array([ids.index(w) for w in wanted])
        self._n_rec = len(ids)  # the ground's static body is reported too
        if self.fast:
            fields = pm_batch.BodyFields.POSITION | pm_batch.BodyFields.VELOCITY
            self._loop = FastLoop(space, servos, chassis, sliders, fields, self._n_rec, _REC)

    def _run(self, sp: FloatArray, n: int) -> tuple[FloatArray, FloatArray]:
        """Step `n` times; returns the raw body records (n, bodies, x y vx vy) and servo impulses (n, 2)."""
        p = self.effective_params
        if self.fast and n > 0:
            raw, jn = self._loop.run(sp, p.slide_travel_m, self._line, p.dt_s, self._last_jn)
            return raw.reshape(n, self._n_rec, _REC), jn
        # the public-API path, for a Chipmunk build whose fields the probe could not find
        dist = (np.clip(sp, -p.slide_travel_m, p.slide_travel_m) + SERVO_ARM_M).tolist()
        raw = np.empty((n, self._n_rec * _REC))
        jn = np.empty((n, 2))
        sr, sf = self._servos
        bodies = (*self._chassis, *self._sliders)
        j_last = list(self._last_jn)
        for i in range(n):
            sr.distance, sf.distance = dist[i]
            for j, s in enumerate((sr, sf)):
                v = bodies[2 + j].velocity.x - bodies[j].velocity.x
                s.max_force = self._line.cap(v, j_last[j] >= 0)
            self._space.step(p.dt_s)
            for k, b in enumerate(bodies):
                base = int(self._body_cols[k]) * _REC
                raw[i, base : base + 4] = (b.position.x, b.position.y, b.velocity.x, b.velocity.y)
            # pymunk reports |impulse| only: estimate the sign from the slider's side of the setpoint
            for j, s in enumerate((sr, sf)):
                ahead = (bodies[2 + j].position.x - bodies[j].position.x + SERVO_ARM_M) > s.distance
                jn[i, j] = j_last[j] = -s.impulse if ahead else s.impulse
        return raw.reshape(n, self._n_rec, _REC), jn

    def _record(self, sp: FloatArray, raw: FloatArray, jn: FloatArray, n: int) -> SimBlock:
        p = self.effective_params
        dt = p.dt_s
        cols = self._body_cols
        x = raw[:, cols, 0]  # (n, 4) absolute x: rear, front, rear slider, front slider
        body_x = x[:, 0:2] - self._x0[0:2]
        position = x[:, 2:4] - x[:, 0:2]
        force, current = self._line.force_current(jn, dt)
        foot_x = x[:, 2:4]
        slip = backward_travel(self._last_foot_x, foot_x, self._slip)
        deflection = np.zeros(n) if self.spine == "rigid" else body_x[:, 1] - body_x[:, 0]
        time = (self._steps + 1 + np.arange(n, dtype=np.float64)) * dt
        self._steps += n
        if n:
            self._last_position = position[-1].copy()
            self._last_current = current[-1].copy()
            self._last_foot_x = foot_x[-1].copy()
            self._slip = slip[-1].copy()
            self._last_body_x = body_x[-1].copy()
            self._setpoint = sp[-1].copy()
            self._last_jn = (float(jn[-1, 0]), float(jn[-1, 1]))
        return SimBlock(
            time_s=time,
            setpoint_m=np.array(sp, dtype=np.float64),
            position_m=position,
            current_a=current,
            force_n=force,
            body_x_m=body_x,
            distance_m=body_x[:, 0].copy(),
            spring_deflection_m=deflection,
            foot_slip_m=slip,
        )

    def _deflection(self, body_x: FloatArray) -> float:
        return 0.0 if self.spine == "rigid" else float(body_x[1] - body_x[0])

    # ----------------------------------------------------------------- for the bench
    @property
    def space(self) -> pymunk.Space:
        """The pymunk scene (for benchmarks and inspection; do not add or remove objects)."""
        return self._space


def _scatter(params: SimParams, seed: int | None) -> SimParams:
    """One repetition's parameters: nominal for ``seed=None``, else seeded Gaussian scatter (±3 σ clip).

    What varies between repeats on a bench: the floor patch under each wedge and its wear (both friction
    coefficients together, ``scatter_friction_rel``), how the foot reseats its preload spring when the
    robot is placed (``scatter_preload_rel``), and wheel drag (``scatter_rolling_rel``).
    """
    if seed is None:
        return params
    rng = np.random.default_rng(seed)
    z = np.clip(rng.standard_normal(4), -3.0, 3.0)
    return params.replace(
        mu_forward=params.mu_forward * (1.0 + params.scatter_friction_rel * float(z[0])),
        mu_backward=params.mu_backward * (1.0 + params.scatter_friction_rel * float(z[1])),
        foot_preload_n=params.foot_preload_n * (1.0 + params.scatter_preload_rel * float(z[2])),
        rolling_resistance=params.rolling_resistance * (1.0 + params.scatter_rolling_rel * float(z[3])),
    )
