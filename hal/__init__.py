"""The robot interface trials use, and the ways of reaching a robot.

At the top: the interface (`robot`: `Robot` and what crosses it; `plant`, `direct`, `uri`,
`errors`), the robot over a `Plant` in process (`sim_robot`), the clock every emulated device keeps
(`pacing`) and the raw device end of a link (`device_io`). Then a folder per way of reaching a
robot: `firmware/` (our protocol: links, session, device ports, the virtual firmware,
`DeviceRobot`), `servo/` (what the servo families share, and their registry), `dynamixel/` and
`odrive/` (a family each), and `conformance/`, which grades a firmware.
"""

from __future__ import annotations

from hal.plant import Plant, PlantBlock, PlantState

__all__ = ["Plant", "PlantBlock", "PlantState"]
