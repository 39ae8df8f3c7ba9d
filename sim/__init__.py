"""The pymunk 2D stand-in for the wedge-slider crawler (imports nothing of ours).

`CrawlerSim` has the `hal.Plant` shape; `SimParams` holds every parameter; `run_crawl` is a small
trial runner for sim-only studies (the real trials go through `hal`).
"""

from __future__ import annotations

from sim.crawl import (
    DEFAULT_AMPLITUDE_M,
    DEFAULT_DISTANCE_M,
    DEFAULT_FREQUENCY_HZ,
    DEFAULT_RAMP_RATE_PER_S,
    CrawlResult,
    run_crawl,
    setpoints,
)
from sim.model import CrawlerSim, SimBlock, SimState, Spine
from sim.params import SimParamError, SimParams, load_params, param_table

__all__ = [
    "DEFAULT_AMPLITUDE_M",
    "DEFAULT_DISTANCE_M",
    "DEFAULT_FREQUENCY_HZ",
    "DEFAULT_RAMP_RATE_PER_S",
    "CrawlResult",
    "CrawlerSim",
    "SimBlock",
    "SimParamError",
    "SimParams",
    "SimState",
    "Spine",
    "load_params",
    "param_table",
    "run_crawl",
    "setpoints",
]
