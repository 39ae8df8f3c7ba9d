"""Deprecated alias of `hal.servo.registry` (see `hal.backends`)."""

from __future__ import annotations

from hal.servo.registry import ENTRY_POINT_GROUP, Backend, backend_for, backend_kinds

__all__ = ["ENTRY_POINT_GROUP", "Backend", "backend_for", "backend_kinds"]
