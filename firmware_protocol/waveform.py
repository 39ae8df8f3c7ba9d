"""The reference oscillator both ends of the wire implement (the paper's eq. 12).

Each servo i has a phase φ_i, an amplitude a_i and an offset o_i:

    dφ_i/dt = 2πf_i + Σ_{j≠i} k_i · sin(φ_j − φ_i − φ_ij),   φ_ij = p_j − p_i
    da_i/dt = α_i (A_i − a_i)          do_i/dt = α_i (O_i − o_i)
    θ_i = φ_i / (2D)                           for 0 ≤ φ_i ≤ 2πD
    θ_i = (φ_i + 2π(1 − 2D)) / (2(1 − D))      for 2πD < φ_i < 2π       (φ_i mod 2π)
    x_i = a_i cos θ_i + o_i

The printed paper has 2(1 − 2D) in the second denominator, which is discontinuous at φ = 2πD;
2(1 − D) is the continuous form. D = 0.5 gives a pure sinusoid; D is the fraction of the period
spent moving from +a to −a.

Discretisation (what a firmware must do to agree with the host, at its control period dt):
amplitude and offset are advanced exactly, a ← A + (a − A)·e^(−α·dt); the phase by one explicit
Euler step with the coupling evaluated at the old phases. When every running servo has the same
frequency and the phase errors are below 1e-12 rad the coupling is zero and a block is computed in
closed form; otherwise step by step. (The Python reference takes metres; the wire carries mm.)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from firmware_protocol.errors import LocalProtocolError

__all__ = ["Oscillator", "ServoWave", "duty_angle", "position"]

TWO_PI = 2.0 * math.pi
LOCKED_RAD = 1e-12
FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True, kw_only=True)
class ServoWave:
    """The targets of one servo's oscillator (what StageWaveform and StageShape carry)."""

    amplitude_m: float
    frequency_hz: float
    phase_deg: float = 0.0
    offset_m: float = 0.0
    duty: float = 0.5
    coupling_per_s: float = 10.0
    alpha_per_s: float = 5.0

    def __post_init__(self) -> None:
        checks = (
            ("amplitude_m", self.amplitude_m >= 0),
            ("frequency_hz", self.frequency_hz >= 0),
            ("duty", 0 < self.duty < 1),
            ("coupling_per_s", self.coupling_per_s >= 0),
            ("alpha_per_s", self.alpha_per_s > 0),
        )
        for name, ok in checks:
            value = getattr(self, name)
            if not (math.isfinite(value) and ok):
                raise LocalProtocolError(f"ServoWave.{name} = {value!r} is not allowed")
        if not (math.isfinite(self.phase_deg) and math.isfinite(self.offset_m)):
            raise LocalProtocolError("ServoWave.phase_deg and offset_m must be finite")


def duty_angle(phase_rad: FloatArray | float, duty: FloatArray | float) -> FloatArray:
    """θ(φ) for duty factor D (φ taken mod 2π): the continuous form of eq. 12."""
    phi = np.mod(phase_rad, TWO_PI)
    d = np.asarray(duty, dtype=float)
    rising = phi / (2.0 * d)
    falling = (phi + TWO_PI * (1.0 - 2.0 * d)) / (2.0 * (1.0 - d))
    return np.asarray(np.where(phi <= TWO_PI * d, rising, falling), dtype=float)


def position(
    phase_rad: FloatArray, amplitude_m: FloatArray, offset_m: FloatArray, duty: FloatArray
) -> FloatArray:
    """x = a cos θ(φ) + o, elementwise."""
    return np.asarray(amplitude_m * np.cos(duty_angle(phase_rad, duty)) + offset_m, dtype=float)


class Oscillator:
    """The coupled oscillators of `n` servos, stepped at a fixed period.

    `start` commits targets from rest (φ_i = p_i, a_i = 0, o_i = where the servo is), so the phase
    difference is exact from the first sample; `retarget` adopts new targets while running, reached
    smoothly; `stop` sends every amplitude to zero at rate α (a soft stop).
    """

    def __init__(self, n_servos: int) -> None:
        if n_servos < 1:
            raise LocalProtocolError(f"an oscillator needs at least one servo, not {n_servos}")
        self.n_servos = n_servos
        self.phase_rad = np.zeros(n_servos)
        self.amplitude_m = np.zeros(n_servos)
        self.offset_m = np.zeros(n_servos)
        self.running = np.zeros(n_servos, dtype=bool)
        self._omega = np.zeros(n_servos)
        self._target_phase = np.zeros(n_servos)  # p_i in radians
        self._target_amplitude = np.zeros(n_servos)
        self._target_offset = np.zeros(n_servos)
        self._duty = np.full(n_servos, 0.5)
        self._coupling = np.zeros(n_servos)
        self._alpha = np.ones(n_servos)

    def _adopt(self, waves: Sequence[ServoWave | None]) -> None:
        if len(waves) != self.n_servos:
            raise LocalProtocolError(f"{len(waves)} waves given for {self.n_servos} servos")
        for i, wave in enumerate(waves):
            if wave is None:
                continue
            self._omega[i] = TWO_PI * wave.frequency_hz
            self._target_phase[i] = math.radians(wave.phase_deg)
            self._target_amplitude[i] = wave.amplitude_m
            self._target_offset[i] = wave.offset_m
            self._duty[i] = wave.duty
            self._coupling[i] = wave.coupling_per_s
            self._alpha[i] = wave.alpha_per_s
            self.running[i] = True

    def start(self, waves: Sequence[ServoWave | None], position_m: Sequence[float] | FloatArray) -> None:
        """Start the servos given a wave (None leaves a servo as it is) from rest at `position_m`."""
        self._adopt(waves)
        for i, wave in enumerate(waves):
            if wave is not None:
                self.phase_rad[i] = self._target_phase[i]
                self.amplitude_m[i] = 0.0
                self.offset_m[i] = float(position_m[i])

    def retarget(self, waves: Sequence[ServoWave | None]) -> None:
        """Adopt new targets for running servos; the state moves to them through eq. 12's dynamics."""
        self._adopt(waves)

    def stop(self) -> None:
        """Soft stop: every amplitude decays to zero; offsets and phases carry on."""
        self._target_amplitude[:] = 0.0

    @property
    def settled(self) -> bool:
        """True once a soft stop has brought every amplitude below 1 µm."""
        return bool(np.all(self._target_amplitude == 0.0) and np.all(self.amplitude_m < 1e-6))

    def positions(self) -> FloatArray:
        """Where each servo should be now."""
        return position(self.phase_rad, self.amplitude_m, self.offset_m, self._duty)

    def _phase_rate(self, phase: FloatArray) -> FloatArray:
        # error e_ij = φ_j − φ_i − (p_j − p_i) = (φ_j − p_j) − (φ_i − p_i)
        lag = np.where(self.running, phase - self._target_phase, 0.0)
        err = lag[None, :] - lag[:, None]
        pull = (np.sin(err) * self.running[None, :]).sum(axis=1)
        return np.asarray(self.running * (self._omega + self._coupling * pull), dtype=float)

    def _locked(self) -> bool:
        run = self.running
        if not run.any():
            return True
        omega = self._omega[run]
        if np.any(omega != omega[0]):
            return False
        lag = self.phase_rad[run] - self._target_phase[run]
        err = np.angle(np.exp(1j * (lag - lag[0])))
        return bool(np.all(np.abs(err) < LOCKED_RAD))

    def step(self, dt_s: float) -> FloatArray:
        """Advance one period; the positions after it."""
        self.phase_rad = np.mod(self.phase_rad + dt_s * self._phase_rate(self.phase_rad), TWO_PI)
        decay = np.exp(-self._alpha * dt_s)
        self.amplitude_m = self._target_amplitude + (self.amplitude_m - self._target_amplitude) * decay
        self.offset_m = self._target_offset + (self.offset_m - self._target_offset) * decay
        return self.positions()

    def run(self, n_steps: int, dt_s: float) -> FloatArray:
        """Advance `n_steps` periods; positions after each, shape (n_steps, n_servos)."""
        if n_steps <= 0:
            return np.zeros((0, self.n_servos))
        if not self._locked():
            return np.stack([self.step(dt_s) for _ in range(n_steps)])
        k = np.arange(1, n_steps + 1, dtype=float)[:, None]
        phase = self.phase_rad + (self.running * self._omega) * dt_s * k
        decay = np.exp(-self._alpha * dt_s * k)
        amp = self._target_amplitude + (self.amplitude_m - self._target_amplitude) * decay
        off = self._target_offset + (self.offset_m - self._target_offset) * decay
        self.phase_rad = np.mod(phase[-1], TWO_PI)
        self.amplitude_m, self.offset_m = amp[-1].copy(), off[-1].copy()
        return position(phase, amp, off, self._duty)
