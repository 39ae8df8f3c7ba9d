"""Ways of reaching a robot. Our own firmware over serial or CAN: `links`, `session`, `can_frames`,
`device_ports` and the `virtual_firmware` that emulates it. Off-the-shelf servo families driven from
the host (`dynamixel`, `odrive`), each with its emulator, found by URI kind through a registry that
other packages extend with Python entry points (group `crawler.backends`, see `registry`).

The robot interface itself is `hal.robot.Robot`; `servo_robot.ServoRobot` is that interface over
any `ServoBus`.
"""

from __future__ import annotations

from hal.backends.registry import Backend, backend_for, backend_kinds

__all__ = ["Backend", "backend_for", "backend_kinds"]
