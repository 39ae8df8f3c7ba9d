"""The robot interface trials use, its backends (sim, serial, CAN), and the virtual firmware."""

from __future__ import annotations

from hal.plant import Plant, PlantBlock, PlantState

__all__ = ["Plant", "PlantBlock", "PlantState"]
