"""Deprecated: where the servo families' plugin API lived before `hal` became a folder per way of
reaching a robot. A plugin written against it keeps working; import from the new homes instead:

    hal.backends.Backend, backend_for, backend_kinds   →  hal.servo.registry
    hal.backends.servo_robot (ServoBus, ServoRobot, …)  →  hal.servo.bus, hal.servo.robot
    hal.backends.emulation.ServoEmulator               →  hal.servo.emulator
"""

from __future__ import annotations

import warnings

from hal.servo.registry import Backend, backend_for, backend_kinds

__all__ = ["Backend", "backend_for", "backend_kinds"]

warnings.warn(
    "hal.backends is deprecated: import Backend from hal.servo.registry, the servo layer from "
    "hal.servo.bus, hal.servo.robot and hal.servo.emulator",
    DeprecationWarning,
    stacklevel=2,
)
