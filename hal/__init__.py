"""The robot interface trials use, and the ways of reaching a robot.

At the top: the interface (`robot`: `Robot` and what crosses it; `plant`, `direct`, `uri`,
`errors`), the robot over a `Plant` in process (`sim_robot`), the clock every emulated device keeps
(`pacing`) and the raw device end of a link (`device_io`). Then a folder per way of reaching a
robot: `firmware/` (our protocol: links, session, device ports, the virtual firmware,
`DeviceRobot`), `servo/` (what the servo families share, and their registry), `dynamixel/` and
`odrive/` (a family each), and `conformance/`, which grades a firmware.
"""

from __future__ import annotations

from typing import Any

__all__ = ["Plant", "PlantBlock", "PlantState"]


def __getattr__(name: str) -> Any:
    """`hal.Plant` and its kin, imported when first asked for: importing `hal` itself (as every
    command's start does, for `hal.signals`) does not import numpy."""
    if name in __all__:
        from hal import plant

        return getattr(plant, name)
    raise AttributeError(f"module 'hal' has no attribute {name!r}")
