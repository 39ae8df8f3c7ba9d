"""What every off-the-shelf servo family shares: `bus` (the `ServoBus` a family fills in, its facts
and feedback, the rotation → slider mapping, URI options), `robot` (`ServoRobot`, the robot
interface over any `ServoBus`: the oscillator, the synchronized start, the stream and its
statistics, torque off on every exit), `emulator` (`ServoEmulator`, the shared half of the
families' emulators), `plant_channel` (an emulator's plant, reached by the host), and `registry`
(families found by URI kind, built-in and from Python entry points in the group `crawler.backends`).

The families themselves each have a folder beside this one (`hal.dynamixel`, `hal.odrive`); each
imports this layer, never another family.
"""

from __future__ import annotations

from hal.servo.registry import Backend, backend_for, backend_kinds

__all__ = ["Backend", "backend_for", "backend_kinds"]
