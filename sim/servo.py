"""The slider servo both crawler models drive, and the step loop they share.

`ServoLine` is the servo: a pin between chassis and slider whose length is the setpoint, `max_force`
the stall force and `max_bias` the no-load speed, its force capped each step by the constant-voltage
torque–speed line F ∈ [−F_s − c·v, F_s − c·v] (c = F_s / v0, the motor's back-EMF; v the slider's
speed on its chassis): along its push the drive gives F_s − c·v, against it F_s + c·v (braking).
Its force is the pin's impulse / dt, its current that force over the motor constant.

`FastLoop` steps a model's scene with no Python callbacks: each step writes both servos' setpoints
and caps, calls ``cpSpaceStep`` directly, copies every body's state into one numpy buffer through
pymunk's batch API, and reads both servos' signed impulses. A model adds the work of its own scene
(the 2D model's wedge and rolling caps) as one callable run before each step. Chipmunk's fields are
read and written as doubles through memoryviews over the joints' and bodies' own memory; the
layout is found by probing live joints (`FAST`), and where that fails (another Chipmunk build) the
models step through pymunk's public API instead.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pymunk
from numpy.typing import NDArray
from pymunk import batch as pm_batch

from sim.params import SimParams

__all__ = ["FAST", "FastLoop", "ServoLine", "backward_travel", "float_view"]

FloatArray = NDArray[np.float64]
SERVO_ARM_M = 0.1  # servo anchor this far behind the slide centre (pin lengths stay positive)


class _Fast:
    """Direct field access to Chipmunk pin joints (dist, signed jnAcc, max force), a body's velocity,
    and the raw step function.

    The layout is found by probing live joints and checked against pymunk's own getters; if the
    probe fails (another Chipmunk build) every access falls back to the public pymunk API.
    """

    def __init__(self) -> None:
        self.ok = False
        self.dist_ix = -1
        self.jn_ix = -1
        self.max_force_ix = -1
        self.vel_ix = -1
        try:
            from pymunk._chipmunk_cffi import ffi, lib

            self.ffi: Any = ffi
            self.lib: Any = lib
            self._probe()
        except Exception:
            self.ok = False

    def _probe(self) -> None:
        space = pymunk.Space()
        a = pymunk.Body(1.0, math.inf)
        b = pymunk.Body(0.25, math.inf)
        b.position = (0.123456789, 0.0)
        b.velocity = (0.7, 0.0)
        pin = pymunk.PinJoint(a, b)
        pin.max_force = 3.0
        space.add(a, b, pin)
        space.step(0.001)
        p = self.ffi.cast("double *", pin._constraint)
        dist = [i for i in range(4, 40) if p[i] == 0.123456789]
        jn = [i for i in range(4, 40) if abs(p[i]) == pin.impulse and p[i] != 0.0]
        mf = [i for i in range(4, 40) if p[i] == 3.0]
        pb = self.ffi.cast("double *", b._body)
        b.velocity = (0.654321, 0.0)
        vel = [i for i in range(2, 40) if pb[i] == 0.654321]
        if len(dist) != 1 or len(jn) != 1 or len(mf) != 1 or len(vel) != 1:
            return
        self.dist_ix, self.jn_ix, self.max_force_ix, self.vel_ix = dist[0], jn[0], mf[0], vel[0]
        p[self.dist_ix] = 0.2
        p[self.max_force_ix] = 2.5
        # pulled back, so the sign is meaningful; writes land where pymunk reads
        self.ok = pin.distance == 0.2 and pin.max_force == 2.5 and p[self.jn_ix] < 0.0
        if self.ok:  # the memoryviews the loop uses see the same memory
            mv = self.doubles(pin, self.jn_ix + 1)
            self.ok = mv[self.dist_ix] == 0.2 and mv[self.jn_ix] == p[self.jn_ix]

    def doubles(self, obj: pymunk.Constraint | pymunk.Body, n: int) -> memoryview[float]:
        """The first `n` doubles of a joint's or body's Chipmunk struct, read and written in place
        (a memoryview reads a double in about half the time a cffi pointer does)."""
        raw = obj._constraint if isinstance(obj, pymunk.Constraint) else obj._body
        return memoryview(self.ffi.buffer(raw, 8 * n)).cast("d")


FAST = _Fast()


@dataclass(frozen=True, slots=True)
class ServoLine:
    """The constant-voltage servo of `SimParams`: stall force, no-load speed, back-EMF slope, motor
    constant, and the first-order position loop (error_bias: the fraction of error left after 1 s)."""

    stall_force_n: float
    no_load_speed_m_per_s: float
    back_emf_n_s_per_m: float  # c = F_s / v0
    force_per_a: float  # F_s / I_stall
    error_bias: float

    @classmethod
    def from_params(cls, p: SimParams) -> ServoLine:
        return cls(
            stall_force_n=p.servo_stall_force_n,
            no_load_speed_m_per_s=p.servo_no_load_speed_m_per_s,
            back_emf_n_s_per_m=p.servo_stall_force_n / p.servo_no_load_speed_m_per_s,
            force_per_a=p.servo_stall_force_n / p.servo_stall_current_a,
            error_bias=math.exp(-1.0 / p.servo_time_constant_s),
        )

    def joint(
        self, chassis: pymunk.Body, slider: pymunk.Body, anchor: tuple[float, float]
    ) -> pymunk.PinJoint:
        """The servo between a chassis (at `anchor`, in its frame) and its slider's centre."""
        servo = pymunk.PinJoint(chassis, slider, anchor, (0.0, 0.0))
        servo.max_force = self.stall_force_n
        servo.max_bias = self.no_load_speed_m_per_s
        servo.error_bias = self.error_bias
        return servo

    def cap(self, slider_speed_m_per_s: float, pushing: bool) -> float:
        """The force the drive can give now: F_s − c·v along its push, F_s + c·v against it."""
        drop = self.back_emf_n_s_per_m * slider_speed_m_per_s
        return max(self.stall_force_n - drop if pushing else self.stall_force_n + drop, 0.0)

    def force_current(self, impulse_n_s: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray]:
        """Each step's servo force on its slider (N, positive forward) and motor current (A)."""
        force = impulse_n_s / dt_s
        return force, force / self.force_per_a


def float_view(array: FloatArray) -> memoryview[float]:
    """A 1-D float64 array's memory as a memoryview: a step loop writes a float into it about twice
    as fast as into the array itself."""
    return memoryview(array)  # type: ignore[arg-type]  # numpy arrays export the buffer protocol


def backward_travel(last_x: FloatArray, x: FloatArray, slip0: FloatArray) -> FloatArray:
    """Cumulative backward travel (N, k) of points at `x` (N, k), from `last_x` (k,) before the first
    row and `slip0` (k,) already counted: how far each foot slipped back."""
    prev = np.vstack([last_x[None, :], x[:-1]])
    return np.asarray(slip0[None, :] + np.cumsum(np.maximum(prev - x, 0.0), axis=0))


class FastLoop:
    """One model's scene stepped through Chipmunk directly (see the module docstring). Made once per
    scene, after every body and joint is in the space."""

    def __init__(
        self,
        space: pymunk.Space,
        servos: Sequence[pymunk.PinJoint],
        chassis: Sequence[pymunk.Body],
        sliders: Sequence[pymunk.Body],
        fields: pm_batch.BodyFields,
        n_rec: int,
        rec_width: int,
    ) -> None:
        ffi = FAST.ffi
        self.space = space
        self._buf = pm_batch.Buffer()
        self._data = ffi.new("pmBatchedData *")
        self._data.fields = fields.value
        self._data.floatArray = self._buf._float_arr
        self._data.intArray = self._buf._int_arr
        self._floats_per_step = n_rec * rec_width
        joint_n = max(FAST.dist_ix, FAST.jn_ix, FAST.max_force_ix) + 1
        self._servos = [FAST.doubles(s, joint_n) for s in servos]
        self._chassis = [FAST.doubles(b, FAST.vel_ix + 1) for b in chassis]
        self._sliders = [FAST.doubles(b, FAST.vel_ix + 1) for b in sliders]

    def run(
        self,
        setpoint_m: FloatArray,
        limit_m: float,
        line: ServoLine,
        dt_s: float,
        impulse: Sequence[float],
        before_step: Callable[[int], None] | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Step once per row of `setpoint_m` (N, 2; clipped to ±`limit_m`), the servos starting from
        the signed `impulse`s of the step before. Returns every body's state after each step
        (N, floats per step, as the batch API lays them out) and both servos' impulses (N, 2)."""
        n = setpoint_m.shape[0]
        dist = np.clip(setpoint_m, -limit_m, limit_m) + SERVO_ARM_M
        dist_r, dist_f = dist[:, 0].tolist(), dist[:, 1].tolist()  # floats: no lists for the GC to track
        # one spare record: Chipmunk's array push must never need to grow (realloc) numpy memory
        raw = np.empty((n + 1, self._floats_per_step))
        jr = np.empty(n)
        jf = np.empty(n)
        ffi, lib = FAST.ffi, FAST.lib
        farr = self._buf._float_arr
        saved = farr.arr, farr.max, farr.num
        target = ffi.cast("cpFloat *", ffi.from_buffer(raw))
        farr.arr = target
        farr.max = raw.size
        farr.num = 0
        space_ptr = self.space._space
        step = lib.cpSpaceStep
        each = lib.cpSpaceEachBody
        fn = ffi.addressof(lib, "pmSpaceBodyGetIteratorFuncBatched")
        data = self._data
        pr, pf = self._servos
        cr, cf = self._chassis
        sr, sf = self._sliders
        di, ji, mi, vx = FAST.dist_ix, FAST.jn_ix, FAST.max_force_ix, FAST.vel_ix
        f_stall = line.stall_force_n
        c_emf = line.back_emf_n_s_per_m
        jr_mv = float_view(jr)
        jf_mv = float_view(jf)
        j_r, j_f = impulse
        try:
            for i in range(n):
                pr[di] = dist_r[i]
                pf[di] = dist_f[i]
                # the torque–speed line (ServoLine.cap), inline: it runs every step
                drop = c_emf * (sr[vx] - cr[vx])
                cap = f_stall - drop if j_r >= 0.0 else f_stall + drop
                pr[mi] = cap if cap > 0.0 else 0.0
                drop = c_emf * (sf[vx] - cf[vx])
                cap = f_stall - drop if j_f >= 0.0 else f_stall + drop
                pf[mi] = cap if cap > 0.0 else 0.0
                if before_step is not None:
                    before_step(i)
                step(space_ptr, dt_s)
                each(space_ptr, fn, data)
                j_r = jr_mv[i] = pr[ji]
                j_f = jf_mv[i] = pf[ji]
        finally:
            grown = farr.arr != target or farr.num != n * self._floats_per_step
            farr.arr, farr.max, farr.num = saved
        if grown:  # pragma: no cover - the spare record makes this impossible
            raise RuntimeError("pymunk batch buffer was reallocated during a block")
        return raw[:n], np.column_stack([jr, jf])
