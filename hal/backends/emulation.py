"""Deprecated alias of `hal.servo.emulator` (see `hal.backends`)."""

from __future__ import annotations

from hal.servo.emulator import PlantFactory, ServoEmulator

__all__ = ["PlantFactory", "ServoEmulator"]
