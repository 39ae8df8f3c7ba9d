"""`SimRobot`: a `Plant` driven in process through the robot interface, with the reference
oscillator over blocks of steps, on the sim clock, as fast as the CPU allows. Any object of the
`hal.Plant` shape will do; `crawler` hands in the pymunk crawler (hal never imports sim)."""

from __future__ import annotations

import math

import numpy as np

import firmware_protocol as fp
from firmware_protocol.waveform import Oscillator
from hal.errors import DeviceFault, HalError
from hal.plant import Plant
from hal.robot import PlantFactory, Robot, RobotInfo, ServoLimits, Spine, TelemetryBlock, WaveformCommand

__all__ = ["SimRobot"]


class SimRobot(Robot):
    """A `Plant` driven in process: the reference oscillator over blocks of steps, on the sim clock."""

    def __init__(self, make_plant: PlantFactory, limits: tuple[ServoLimits, ...] | None = None) -> None:
        self._make_plant = make_plant
        self.limits = limits or (ServoLimits(), ServoLimits())
        self.plant: Plant | None = None
        self.osc = Oscillator(len(self.limits))
        caps = int(fp.Capability.VIRTUAL | fp.Capability.PLANT_RESET)
        self.info = RobotInfo(
            "sim", True, True, len(self.limits), "in-process sim", fp.PROTOCOL_VERSION, fp.SCHEMA_HASH, caps
        )
        self._t0 = 0.0
        self._d0 = 0.0
        self._travel_m = np.array([lim.travel_mm * 1e-3 for lim in self.limits])
        self._current_a = np.array([lim.current_a for lim in self.limits])

    def _plant(self) -> Plant:
        if self.plant is None:
            raise HalError("place the robot first")
        return self.plant

    def place(self, spine: Spine, seed: int | None) -> None:
        self.plant = self._make_plant(spine)
        self.plant.reset(seed)
        self.osc = Oscillator(len(self.limits))

    def start(self, cmd: WaveformCommand) -> None:
        state = self._plant().state()
        self._t0, self._d0 = state.time_s, state.distance_m
        self.osc.start(cmd.waves, state.position_m)

    def retarget(self, cmd: WaveformCommand) -> None:
        self.osc.retarget(cmd.waves)

    def advance(self, duration_s: float) -> TelemetryBlock:
        plant = self._plant()
        n = max(1, round(duration_s / plant.dt_s))
        command = np.clip(self.osc.run(n, plant.dt_s), -self._travel_m, self._travel_m)
        blk = plant.step_block(command)
        pose = getattr(blk, "body_pose", None)  # a Plant may report its bodies' poses too (2D sim)
        out = TelemetryBlock(
            time_s=blk.time_s - self._t0,
            position_m=blk.position_m,
            command_m=blk.setpoint_m,
            current_a=blk.current_a,
            distance_m=blk.distance_m - self._d0,
            foot_slip_m=blk.foot_slip_m,
            spring_deflection_m=blk.spring_deflection_m,
            body_x_m=blk.body_x_m,
            body_pose=pose if pose is not None else np.full((len(blk.time_s), 2, 2), math.nan),
        )
        over = np.abs(blk.current_a) > self._current_a
        if over.any():
            self.estop()
            row, servo = np.argwhere(over)[0]
            raise DeviceFault(
                f"servo {servo}: current {blk.current_a[row, servo]:.2f} A above the limit "
                f"{self.limits[servo].current_a:g} A"
            )
        return out

    def stop(self, timeout_s: float = 5.0) -> TelemetryBlock:
        if self.plant is None:
            return TelemetryBlock.empty(len(self.limits))
        self.osc.stop()
        blocks = []
        # Whole 0.1 s blocks, counted, not summed: 0.1 added fifty times is just under 5, which
        # ran one block past the timeout.
        for _ in range(math.ceil(timeout_s / 0.1 - 1e-9)):
            if self.osc.settled:
                break
            blocks.append(self.advance(0.1))
        return TelemetryBlock.concat(blocks)

    def estop(self) -> None:
        if self.plant is not None:
            self.osc = Oscillator(len(self.limits))  # nothing drives the sliders any more
            self.plant.set_setpoints(self.plant.state().position_m)

    def close(self) -> None:
        self.plant = None
