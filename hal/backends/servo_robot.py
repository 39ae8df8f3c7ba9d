"""Deprecated alias of `hal.servo.bus` and `hal.servo.robot` (see `hal.backends`)."""

from __future__ import annotations

from hal.servo.bus import BusFacts, Feedback, FloatArray, ServoBus, SliderMapping, floats, parse_query
from hal.servo.robot import ServoRobot, StreamStats

__all__ = [
    "BusFacts",
    "Feedback",
    "FloatArray",
    "ServoBus",
    "ServoRobot",
    "SliderMapping",
    "StreamStats",
    "floats",
    "parse_query",
]
