"""The 2D crawler: chassis, wheels and feet as pymunk bodies on contacts, with pitch and terrain.

What the line model (`sim.model`) reduces away is here as bodies and shapes, so that it can be
measured: each half is a chassis box with mass and moment of inertia on two wheel bodies (circle
shapes on pivot joints, rolling on the floor with friction and a rolling resistance); the slider is a
body on a prismatic slide of its chassis (a groove joint and a gear joint), driven by the same servo
as the line model (`sim.servo.ServoLine`: the constraint and its torque–speed line); the wedge foot
is a polygon body on a prismatic guide of its slider, pressed on the floor by a damped preload
spring. Normal forces come from the contacts: the floor pushes back on the wheels and feet, and load
moves between them as the servos' thrust and the spine's force act at their heights.

The wedge's direction-dependent friction is the one-sided constraint DESIGN.md measured: the foot's
contact has the low friction μ_low (so the isotropic part of its friction follows the real contact
normal force in every solver pass), and a one-sided rope anchored 1 km ahead along the floor resists
only backward foot motion, its force capped at |μ_b − μ_f|·N. Chipmunk cannot tie a joint's cap to a
contact inside its solver, so N for the cap is read once a step, before the step, from the preload
spring's compression and rate (F = k·(L₀ − L) − c·L̇, plus the foot's weight): the foot's contact force
without the foot's own vertical inertia (12 g; bench/sim2d_bench.py measures the error against the
contact impulse). A foot hanging at the bottom of its guide has no contact, and its rope is slack.
The wheels' rolling resistance is a velocity-only motor between wheel and chassis whose torque is
capped at c_rr·N·r, N read from each wheel's contact impulse every `rolling_update_s`.

The floor is static segments in the slope's frame (x along the incline, y normal to it); a slope
tilts gravity. No Python collision callbacks: each step is one ``cpSpaceStep`` and a handful of field
reads and writes, in the step loop the line model uses too (`sim.servo.FastLoop`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymunk
from numpy.typing import NDArray
from pymunk import batch as pm_batch

from sim.model import SimState, Spine, _scatter
from sim.params import SimParams, check_2d
from sim.servo import FAST, SERVO_ARM_M, FastLoop, ServoLine, backward_travel, float_view
from sim.terrain import Terrain

__all__ = ["FOOT_VERTICES_M", "CrawlerSim2D", "Sim2DBlock"]

FloatArray = NDArray[np.float64]

_FAR_M = 1000.0  # the wedge ropes' anchors: 1 km ahead along the floor, so their lines stay parallel to it
_SLIDE_MARGIN_M = 0.005  # the slide's hard ends lie this far beyond the setpoint clip
_REC = 6  # floats recorded per body per step: angle, x, y, vx, vy, angular velocity
# The carriage's and the foot's own moments of inertia are raised to m·(20 mm)² (about 10× a
# 20 mm part's): they turn only with their chassis (gear joints), so this adds under 4 % to a half's
# pitch inertia, and it makes Gauss–Seidel converge across the 1:1000 inertia ratio to the chassis
# (with their true moments, 20 passes left a 7 % error in crawl distance; with these, 0.3 %).
_GYRATION_M = 0.02
_FLOOR_RADIUS_M = 0.005  # thickness of the floor's segments below its surface
_ROBOT_GROUP = 1  # shapes of one robot never collide with each other
# The wedge in its own frame (m, x forward, y up, origin at the contact edge's centre): a flat sole
# 6 mm long and a leading face at 45° that lets the foot ride up onto steps instead of catching.
FOOT_VERTICES_M = ((-0.004, 0.0), (0.002, 0.0), (0.006, 0.004), (0.006, 0.008), (-0.004, 0.008))

# body order in every record: rear chassis, front chassis, wheels rear-rear, rear-front, front-rear,
# front-front, rear slider, front slider, rear foot, front foot
_CHASSIS = (0, 1)
_WHEELS = (2, 3, 4, 5)
_SLIDERS = (6, 7)
_FEET = (8, 9)


def _probe_pivot_impulse() -> int:
    """Index (in doubles) of a pivot joint's accumulated impulse vector jAcc; -1 if not found."""
    if not FAST.ok:
        return -1
    try:
        space = pymunk.Space()
        space.gravity = (0.0, -9.81)
        b = pymunk.Body(2.0, 1.0)
        b.position = (0.3, 0.0)
        b.velocity = (0.5, 0.2)
        pivot = pymunk.PivotJoint(space.static_body, b, (0.0, 0.0), (-0.3, 0.0))
        space.add(b, pivot)
        space.step(0.01)
        p = FAST.ffi.cast("double *", pivot._constraint)
        hits = [
            i
            for i in range(4, 40)
            if p[i] != 0.0 and p[i + 1] != 0.0 and abs(math.hypot(p[i], p[i + 1]) - pivot.impulse) < 1e-12
        ]
        return hits[0] if len(hits) == 1 else -1
    except Exception:  # pragma: no cover - another Chipmunk build: the public API path is used
        return -1


def _probe_spring_impulse() -> int:
    """Index (in doubles) of a damped spring's accumulated impulse jAcc; -1 if not found."""
    if not FAST.ok:
        return -1
    try:
        space = pymunk.Space()
        a, b = pymunk.Body(1.0, 1.0), pymunk.Body(1.0, 1.0)
        b.position = (0.0, 0.1)
        b.velocity = (0.0, 0.3)
        spring = pymunk.DampedSpring(a, b, (0.0, 0.0), (0.0, 0.0), 0.2, 100.0, 0.7)
        space.add(a, b, spring)
        space.step(0.001)
        p = FAST.ffi.cast("double *", spring._constraint)
        hits = [i for i in range(4, 40) if p[i] == spring.impulse and p[i] != 0.0]
        return hits[0] if len(hits) == 1 else -1
    except Exception:  # pragma: no cover
        return -1


_PIVOT_J_IX = _probe_pivot_impulse()
_SPRING_J_IX = _probe_spring_impulse()


@dataclass(frozen=True, slots=True)
class Sim2DBlock:
    """N recorded steps: the fields of ``hal.PlantBlock`` plus the 2D model's own measurements."""

    time_s: FloatArray
    setpoint_m: FloatArray
    position_m: FloatArray
    current_a: FloatArray
    force_n: FloatArray
    body_x_m: FloatArray
    distance_m: FloatArray
    spring_deflection_m: FloatArray
    foot_slip_m: FloatArray
    # --- 2D only
    body_y_m: FloatArray  # (N, 2) height of each chassis' centre of mass above its start
    pitch_rad: FloatArray  # (N, 2) chassis angle, positive nose up
    foot_normal_n: FloatArray  # (N, 2) normal force each foot's rope cap was set from (0: no contact)
    wheel_slip_m: FloatArray  # (N, 4) cumulative |skid| of each wheel's contact point

    @property
    def body_pose(self) -> FloatArray:
        """(N, 2, 2) each body's height (m) and pitch (rad): what a recording draws the bodies with."""
        return np.stack([self.body_y_m, self.pitch_rad], axis=-1)


PLANT_FIELDS = (
    "time_s",
    "setpoint_m",
    "position_m",
    "current_a",
    "force_n",
    "body_x_m",
    "distance_m",
    "spring_deflection_m",
    "foot_slip_m",
)


class CrawlerSim2D:
    """The 2D crawler plant: ``reset(seed)``, ``set_setpoints``, ``step``/``step_block``, ``state``.

    Structurally a ``hal.Plant``, like `sim.CrawlerSim`; the same parameters mean the same things.
    Deterministic: the same parameters, spine, terrain and seed give bit-identical trajectories.
    `terrain` (with its own slope) replaces the course the parameters describe.
    """

    n_servos = 2

    def __init__(
        self,
        params: SimParams | None = None,
        *,
        spine: Spine = "rigid",
        stiffness_n_per_mm: float | None = None,
        seed: int | None = None,
        terrain: Terrain | None = None,
    ) -> None:
        if spine not in ("rigid", "spring"):
            raise ValueError(f"spine must be 'rigid' or 'spring', got {spine!r}")
        if spine == "spring" and (stiffness_n_per_mm is None or not 0.0 < stiffness_n_per_mm <= 1e5):
            raise ValueError(f"a spring spine needs 0 < stiffness_n_per_mm ≤ 1e5, got {stiffness_n_per_mm}")
        self.params = params if params is not None else SimParams()
        p = self.params
        check_2d(p)  # SimParamError (a ValueError) for a scene the 2D model cannot build or resolve
        self.spine: Spine = spine
        self.stiffness_n_per_mm = stiffness_n_per_mm if spine == "spring" else None
        self.terrain = terrain if terrain is not None else Terrain.from_params(p)
        self.fast = FAST.ok and _PIVOT_J_IX >= 0 and _SPRING_J_IX >= 0
        self.reset(seed)

    # ----------------------------------------------------------------- Plant shape
    @property
    def dt_s(self) -> float:
        return self.params.dt_s

    def reset(self, seed: int | None = None) -> None:
        """Rebuild the scene, robot at rest on the floor, sliders centred; `seed` draws the scatter."""
        self.seed = seed
        self.effective_params = _scatter(self.params, seed)
        self._build(self.effective_params)
        self._steps = 0
        self._setpoint = np.zeros(2)
        self._last_position = np.zeros(2)
        self._last_current = np.zeros(2)
        self._last_foot_x = self._x0[list(_FEET)].copy()
        self._slip = np.zeros(2)
        self._wheel_slip = np.zeros(4)
        self._last_body_x = np.zeros(2)
        self._last_deflection = 0.0
        self._last_jn = [0.0, 0.0]
        self._since_rolling = 0

    def set_setpoints(self, position_m: FloatArray) -> None:
        """Command both sliders (m along the slide from its centre, positive forward; held until changed)."""
        self._setpoint = np.asarray(position_m, dtype=np.float64).reshape(2).copy()

    def step(self, n: int = 1) -> None:
        """Advance `n` steps holding the current setpoints."""
        if n > 0:
            self.step_block(np.broadcast_to(self._setpoint, (n, 2)))

    def state(self) -> SimState:
        """The crawler now."""
        return SimState(
            time_s=self._steps * self.params.dt_s,
            position_m=self._last_position.copy(),
            current_a=self._last_current.copy(),
            distance_m=float(self._last_body_x[0]),
            spring_deflection_m=self._last_deflection,
            foot_slip_m=self._slip.copy(),
        )

    def step_block(self, setpoint_m: FloatArray) -> Sim2DBlock:
        """Advance one step per row of `setpoint_m` (N, 2), recording every step into numpy arrays."""
        sp = np.asarray(setpoint_m, dtype=np.float64)
        if sp.ndim != 2 or sp.shape[1] != 2:
            raise ValueError(f"setpoint_m must have shape (N, 2), got {sp.shape}")
        n = sp.shape[0]
        raw, jn, normal = self._run(sp, n)
        return self._record(sp, raw, jn, normal, n)

    # ----------------------------------------------------------------- the scene
    def _build(self, p: SimParams) -> None:
        space = pymunk.Space()
        space.iterations = p.solver_iterations_2d
        slope = math.radians(self.terrain.slope_deg)
        g = p.gravity_m_per_s2
        space.gravity = (-g * math.sin(slope), -g * math.cos(slope))
        space.collision_slop = p.contact_slop_m
        ground = space.static_body
        # The floor: rounded segments _FLOOR_RADIUS_M thick whose top surface is the profile (their
        # centre line runs that far below it); a thick floor cannot be tunnelled through by a foot
        # pressed onto it, which zero-thickness segments allowed at the vertices of a bump.
        floor = [(x, y - _FLOOR_RADIUS_M) for x, y in self.terrain.polyline()]
        segments = []
        for k in range(len(floor) - 1):
            seg = pymunk.Segment(ground, floor[k], floor[k + 1], _FLOOR_RADIUS_M)
            seg.friction = 1.0  # contact friction is the product of both shapes': the robot's set it
            seg.set_neighbors(floor[max(k - 1, 0)], floor[min(k + 2, len(floor) - 1)])
            segments.append(seg)
        space.add(*segments)

        robot = pymunk.ShapeFilter(group=_ROBOT_GROUP)
        spacing = p.body_spacing_m
        r = p.wheel_radius_m
        h_com = p.com_height_m
        slide_y = p.slide_height_m - h_com  # the slide's line in chassis coordinates
        # start on the floor's highest point under the robot (flat unless a file says otherwise)
        span = np.linspace(-0.1, spacing + 0.1, 41)
        lift = float(np.max(self.terrain.height_at(span)))
        xs = (0.0, spacing)
        masses = (p.rear_mass_kg, p.front_mass_kg)
        carriage_mass = p.slider_mass_kg - p.foot_mass_kg
        line = ServoLine.from_params(p)
        mu_lo = min(p.mu_forward, p.mu_backward)
        self._mu_extra = abs(p.mu_backward - p.mu_forward)
        rope_side = _FAR_M if p.mu_backward > p.mu_forward else -_FAR_M
        cos_slope = math.cos(slope)
        # the spring force at rest that gives the nominal normal force `foot_preload_n` on a flat floor
        self._k_foot = p.foot_spring_n_per_mm * 1000.0
        self._c_foot = p.foot_spring_damping_n_s_per_m
        self._foot_weight_n = p.foot_mass_kg * g * cos_slope
        spring_at_rest = max(p.foot_preload_n - p.foot_mass_kg * g, 0.0)
        self._foot_rest_m = p.slide_height_m + spring_at_rest / self._k_foot
        self._foot_free_m = p.slide_height_m + p.foot_travel_m  # guide length at its bottom stop

        chassis, wheels, sliders, feet = [], [], [], []
        motors, servos, ropes, axles, preloads = [], [], [], [], []
        joints: list[pymunk.Constraint] = []
        shapes: list[pymunk.Shape] = []
        for i in range(2):
            x0 = xs[i]
            mc = masses[i] - p.slider_mass_kg - 2 * p.wheel_mass_kg
            c = pymunk.Body(mc, pymunk.moment_for_box(mc, (p.chassis_length_m, p.chassis_height_m)))
            c.position = (x0, h_com + lift)
            chassis.append(c)
            wheel_load_n = max(masses[i] * g * cos_slope - p.foot_preload_n, 0.0) / 2
            for dx in (-p.wheel_base_m / 2, p.wheel_base_m / 2):
                w = pymunk.Body(p.wheel_mass_kg, pymunk.moment_for_circle(p.wheel_mass_kg, 0.0, r))
                w.position = (x0 + dx, r + lift)
                shape = pymunk.Circle(w, r)
                shape.friction = p.wheel_friction
                shape.filter = robot
                shapes.append(shape)
                axle = pymunk.PivotJoint(c, w, (dx, r - h_com), (0.0, 0.0))
                axles.append(axle)
                joints.append(axle)
                motor = pymunk.SimpleMotor(c, w, 0.0)
                motor.max_force = p.rolling_resistance * wheel_load_n * r  # a torque cap (N·m)
                motors.append(motor)
                wheels.append(w)
            s = pymunk.Body(carriage_mass, carriage_mass * _GYRATION_M**2)
            s.position = (x0, p.slide_height_m + lift)
            sliders.append(s)
            end = p.slide_travel_m + _SLIDE_MARGIN_M
            joints.append(pymunk.GrooveJoint(c, s, (-end, slide_y), (end, slide_y), (0.0, 0.0)))
            joints.append(pymunk.GearJoint(c, s, 0.0, 1.0))
            servos.append(line.joint(c, s, (-SERVO_ARM_M, slide_y)))
            f = pymunk.Body(p.foot_mass_kg, p.foot_mass_kg * _GYRATION_M**2)
            f.position = (x0, lift)
            feet.append(f)
            sole = pymunk.Poly(f, FOOT_VERTICES_M)
            sole.friction = mu_lo
            sole.filter = robot
            shapes.append(sole)
            top, bottom = -p.slide_height_m + p.foot_travel_m, -p.slide_height_m - p.foot_travel_m
            joints.append(pymunk.GrooveJoint(s, f, (0.0, top), (0.0, bottom), (0.0, 0.0)))
            joints.append(pymunk.GearJoint(s, f, 0.0, 1.0))
            preload = pymunk.DampedSpring(
                s, f, (0.0, 0.0), (0.0, 0.0), self._foot_rest_m, self._k_foot, self._c_foot
            )
            preloads.append(preload)
            joints.append(preload)
            rope = pymunk.SlideJoint(ground, f, (x0 + rope_side, lift), (0.0, 0.0), 0.0, 0.0)
            rope.max_bias = 0.0
            rope.max_force = self._mu_extra * p.foot_preload_n
            ropes.append(rope)
        if self.spine == "rigid":
            mid = (spacing / 2, h_com + lift)
            joints.append(pymunk.PivotJoint(chassis[0], chassis[1], mid))
        else:
            k_n_per_m = float(self.stiffness_n_per_mm or 0.0) * 1000.0
            joints.append(
                pymunk.GrooveJoint(
                    chassis[0],
                    chassis[1],
                    (spacing - p.spine_travel_m, 0.0),
                    (spacing + p.spine_travel_m, 0.0),
                    (0.0, 0.0),
                )
            )
            joints.append(
                pymunk.DampedSpring(
                    chassis[0], chassis[1], (0, 0), (0, 0), spacing, k_n_per_m, p.spine_damping_n_s_per_m
                )
            )
        # the halves keep their relative pitch: a plate, or a spring on a linear guide along their axis
        joints.append(pymunk.GearJoint(chassis[0], chassis[1], 0.0, 1.0))
        bodies = [*chassis, *wheels, *sliders, *feet]
        space.add(*bodies, *shapes, *joints, *motors, *servos, *ropes)
        self._space = space
        self._bodies = bodies
        self._wheel_shapes = [sh for sh in shapes if isinstance(sh, pymunk.Circle)]
        self._motors = motors
        self._axles = axles
        self._preloads = preloads
        self._wheel_weight_n = p.wheel_mass_kg * g * cos_slope
        self._servos = servos
        self._ropes = ropes
        self._line = line
        self._x0 = np.array([b.position.x for b in bodies])
        self._y0 = np.array([b.position.y for b in bodies])
        self._rolling_every = max(1, round(p.rolling_update_s / p.dt_s))
        # the order cpSpaceEachBody reports bodies in, mapped to ours
        probe = pm_batch.Buffer()
        pm_batch.get_space_bodies(space, pm_batch.BodyFields.BODY_ID, probe)
        ids = list(memoryview(probe.int_buf()).cast("P"))
        self._body_cols = np.array([ids.index(b.id) for b in bodies])
        self._n_rec = len(ids)
        self._batch_fields = (
            pm_batch.BodyFields.ANGLE
            | pm_batch.BodyFields.POSITION
            | pm_batch.BodyFields.VELOCITY
            | pm_batch.BodyFields.ANGULAR_VELOCITY
        )
        if self.fast:
            self._loop = FastLoop(space, servos, chassis, sliders, self._batch_fields, self._n_rec, _REC)
            # the wedges' and wheels' fields the step hook reads and writes (see _run)
            n_body = FAST.vel_ix + 1
            self._fast_sliders = [FAST.doubles(b, n_body) for b in sliders]
            self._fast_feet = [FAST.doubles(b, n_body) for b in feet]
            self._fast_ropes = [FAST.doubles(r, FAST.max_force_ix + 1) for r in ropes]
            self._fast_preloads = [FAST.doubles(s, _SPRING_J_IX + 1) for s in preloads]
            self._fast_axles = [
                (FAST.doubles(a, _PIVOT_J_IX + 2), FAST.doubles(m, FAST.max_force_ix + 1))
                for a, m in zip(axles, motors, strict=True)
            ]

    # ----------------------------------------------------------------- stepping
    def _update_rolling(self) -> None:
        """Cap each wheel's rolling-resistance torque at c_rr·N·r (public-API path; see `_run`)."""
        p = self.effective_params
        k = p.rolling_resistance * p.wheel_radius_m
        for axle, motor in zip(self._axles, self._motors, strict=True):
            # pymunk's public API gives |impulse| only; the axle's load is nearly all normal force
            load = axle.impulse / p.dt_s
            motor.max_force = k * (load + self._wheel_weight_n)

    def _run(self, sp: FloatArray, n: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Step `n` times; returns raw body records (n, bodies, 6), servo impulses (n, 2), foot N (n, 2)."""
        p = self.effective_params
        dt = p.dt_s
        nr = np.empty(n)
        nf = np.empty(n)
        inv_dt = 1.0 / dt
        w_foot = self._foot_weight_n
        extra = self._mu_extra
        free_tol = self._foot_free_m - 2e-4  # within 0.2 mm of the guide's bottom stop: the foot hangs
        every = self._rolling_every
        if self.fast and n > 0:
            sr, sf = self._fast_sliders
            fr, ff = self._fast_feet
            rr_, rf_ = self._fast_ropes
            spr, spf = self._fast_preloads
            axle_views = self._fast_axles
            mi = FAST.max_force_ix
            py = FAST.vel_ix - 1  # cpBody: p (x, y) just before v (x, y)
            sj, pj = _SPRING_J_IX, _PIVOT_J_IX
            nr_mv = float_view(nr)
            nf_mv = float_view(nf)
            w_wheel = self._wheel_weight_n
            k_roll = p.rolling_resistance * p.wheel_radius_m
            since = self._since_rolling

            def before_step(i: int) -> None:
                nonlocal since
                if since >= every:
                    # rolling caps from each wheel's normal force: the axle's push on the wheel
                    # (normal to the floor) plus the wheel's weight, i.e. the contact's load (read
                    # from the step that made them due: nothing moves them between the two steps)
                    since = 0
                    for ax, mo in axle_views:
                        load = w_wheel - ax[pj + 1] * inv_dt
                        mo[mi] = k_roll * load if load > 0.0 else 0.0
                since += 1
                # wedge: the rope's cap from the preload spring's last force plus the foot's
                # weight, unless the foot hangs at the bottom of its guide (no contact)
                if sr[py] - fr[py] < free_tol:
                    nn = spr[sj] * inv_dt + w_foot
                    nn = nn if nn > 0.0 else 0.0
                else:
                    nn = 0.0
                nr_mv[i] = nn
                rr_[mi] = extra * nn
                if sf[py] - ff[py] < free_tol:
                    nn = spf[sj] * inv_dt + w_foot
                    nn = nn if nn > 0.0 else 0.0
                else:
                    nn = 0.0
                nf_mv[i] = nn
                rf_[mi] = extra * nn

            raw, jn = self._loop.run(sp, p.slide_travel_m, self._line, dt, self._last_jn, before_step)
            self._since_rolling = since
            return raw.reshape(n, self._n_rec, _REC), jn, np.column_stack([nr, nf])
        # the public-API path, for a Chipmunk build whose fields the probe could not find
        dist = (np.clip(sp, -p.slide_travel_m, p.slide_travel_m) + SERVO_ARM_M).tolist()
        raw = np.empty((n, self._n_rec * _REC))
        jn = np.empty((n, 2))
        j_last = list(self._last_jn)
        since = self._since_rolling
        bodies = self._bodies
        buf = pm_batch.Buffer()
        for i in range(n):
            for j in range(2):
                c, s, f = bodies[_CHASSIS[j]], bodies[_SLIDERS[j]], bodies[_FEET[j]]
                servo, rope = self._servos[j], self._ropes[j]
                servo.distance = dist[i][j]
                servo.max_force = self._line.cap(s.velocity.x - c.velocity.x, j_last[j] >= 0.0)
                nn = 0.0
                if s.position.y - f.position.y < free_tol:
                    nn = max(self._preloads[j].impulse * inv_dt + w_foot, 0.0)
                (nr if j == 0 else nf)[i] = nn
                rope.max_force = extra * nn
            self._space.step(dt)
            buf.clear()
            pm_batch.get_space_bodies(self._space, self._batch_fields, buf)
            raw[i] = np.frombuffer(buf.float_buf(), dtype=np.float64)
            # pymunk reports |impulse| only: the sign from the slider's side of the setpoint
            for j in range(2):
                c, s = bodies[_CHASSIS[j]], bodies[_SLIDERS[j]]
                local_x = c.world_to_local(s.position).x + SERVO_ARM_M
                ahead = local_x > self._servos[j].distance
                jn[i, j] = j_last[j] = -self._servos[j].impulse if ahead else self._servos[j].impulse
            since += 1
            if since >= every:
                since = 0
                self._update_rolling()
        self._since_rolling = since
        return raw.reshape(n, self._n_rec, _REC), jn, np.column_stack([nr, nf])

    def _record(
        self, sp: FloatArray, raw: FloatArray, jn: FloatArray, normal: FloatArray, n: int
    ) -> Sim2DBlock:
        p = self.effective_params
        dt = p.dt_s
        rec = raw[:, self._body_cols, :]  # (n, 10, 6): angle, x, y, vx, vy, w in our body order
        ang, x, y = rec[..., 0], rec[..., 1], rec[..., 2]
        a_c = ang[:, 0:2]
        ca, sa = np.cos(a_c), np.sin(a_c)
        dx = x[:, 6:8] - x[:, 0:2]
        dy = y[:, 6:8] - y[:, 0:2]
        position = dx * ca + dy * sa  # the slider along its chassis' slide, from the slide's centre
        body_x = x[:, 0:2] - self._x0[0:2]
        body_y = y[:, 0:2] - self._y0[0:2]
        force, current = self._line.force_current(jn, dt)
        foot_x = x[:, 8:10]
        slip = backward_travel(self._last_foot_x, foot_x, self._slip)
        # a wheel's contact point moves at v + ω·r along the floor (ω counter-clockwise positive);
        # counted only while the wheel touches it (centre within 0.2 mm of r above the floor)
        skid = np.abs(rec[:, 2:6, 3] + rec[:, 2:6, 5] * p.wheel_radius_m) * dt
        if not self.terrain.flat or self.spine == "spring":
            gap = y[:, 2:6] - self.terrain.height_at(x[:, 2:6]) - p.wheel_radius_m
            skid = np.where(gap < 2e-4, skid, 0.0)
        wheel_slip = self._wheel_slip[None, :] + np.cumsum(skid, axis=0)
        if self.spine == "rigid":
            deflection = np.zeros(n)
        else:
            ddx, ddy = x[:, 1] - x[:, 0], y[:, 1] - y[:, 0]
            deflection = ddx * ca[:, 0] + ddy * sa[:, 0] - p.body_spacing_m
        time = (self._steps + 1 + np.arange(n, dtype=np.float64)) * dt
        self._steps += n
        if n:
            self._last_position = position[-1].copy()
            self._last_current = current[-1].copy()
            self._last_foot_x = foot_x[-1].copy()
            self._slip = slip[-1].copy()
            self._wheel_slip = wheel_slip[-1].copy()
            self._last_body_x = body_x[-1].copy()
            self._last_deflection = float(deflection[-1])
            self._setpoint = sp[-1].copy()
            self._last_jn = [float(jn[-1, 0]), float(jn[-1, 1])]
        return Sim2DBlock(
            time_s=time,
            setpoint_m=np.array(sp, dtype=np.float64),
            position_m=position,
            current_a=current,
            force_n=force,
            body_x_m=body_x,
            distance_m=body_x[:, 0].copy(),
            spring_deflection_m=deflection,
            foot_slip_m=slip,
            body_y_m=body_y,
            pitch_rad=a_c.copy(),
            foot_normal_n=normal,
            wheel_slip_m=wheel_slip,
        )

    # ----------------------------------------------------------------- for the bench and tests
    @property
    def space(self) -> pymunk.Space:
        """The pymunk scene (for benchmarks and inspection; do not add or remove objects)."""
        return self._space

    @property
    def bodies(self) -> tuple[pymunk.Body, ...]:
        """Rear and front chassis, the four wheels (rear body's first), the two sliders, the two feet."""
        return tuple(self._bodies)

    def contact_normal_n(self) -> FloatArray:
        """Normal force on each foot (2,) and wheel (4,) from the contacts of the last step (N)."""
        out = np.zeros(6)
        for k, b in enumerate([self._bodies[i] for i in (*_FEET, *_WHEELS)]):
            acc = [0.0]

            def add(arb: pymunk.Arbiter, acc: list[float] = acc) -> None:
                acc[0] += abs(arb.total_impulse.dot(arb.normal))

            b.each_arbiter(add)
            out[k] = acc[0] / self.effective_params.dt_s
        return out
