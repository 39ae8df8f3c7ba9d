"""The pymunk 2D stand-in for the wedge-slider crawler (imports nothing of ours).

`CrawlerSim` (the line model) and `CrawlerSim2D` (bodies on contacts, pitch, terrain) have the
`hal.Plant` shape, and `make_plant` picks the one `SimParams.model` names; `SimParams` holds every
parameter; `run_crawl` is a small trial runner for sim-only studies (the real trials go through `hal`).
"""

from __future__ import annotations

from sim.crawl import (
    DEFAULT_AMPLITUDE_M,
    DEFAULT_DISTANCE_M,
    DEFAULT_FREQUENCY_HZ,
    DEFAULT_RAMP_RATE_PER_S,
    CrawlResult,
    make_plant,
    run_crawl,
    setpoints,
)
from sim.model import CrawlerSim, SimBlock, SimState, Spine
from sim.model2d import CrawlerSim2D, Sim2DBlock
from sim.params import SimModel, SimParamError, SimParams, load_params, param_table
from sim.terrain import Terrain, load_terrain

__all__ = [
    "DEFAULT_AMPLITUDE_M",
    "DEFAULT_DISTANCE_M",
    "DEFAULT_FREQUENCY_HZ",
    "DEFAULT_RAMP_RATE_PER_S",
    "CrawlResult",
    "CrawlerSim",
    "CrawlerSim2D",
    "Sim2DBlock",
    "SimBlock",
    "SimModel",
    "SimParamError",
    "SimParams",
    "SimState",
    "Spine",
    "Terrain",
    "load_params",
    "load_terrain",
    "make_plant",
    "param_table",
    "run_crawl",
    "setpoints",
]
