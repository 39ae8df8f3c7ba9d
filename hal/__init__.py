"""The robot interface trials use, and the ways of reaching a robot.

At the top: the interface (`robot`: `Robot`, its sim and firmware implementations; `plant`, `direct`,
`uri`, `errors`). In `backends/`: one way of reaching a robot each — our firmware's link, session,
device ports and virtual firmware, and the Dynamixel and ODrive servo families. `conformance/`
grades a firmware.
"""

from __future__ import annotations

from hal.plant import Plant, PlantBlock, PlantState

__all__ = ["Plant", "PlantBlock", "PlantState"]
