"""highway-env traffic backend: highway-env's roads and IDM/MOBIL traffic, our agents driven by our commands.

Modules, one job each: :mod:`.config` (frozen config and scene constants, no highway-env
import), :mod:`.sim` (highway-env subclasses: commanded vehicles, scene builders; imported on
the first reset), :mod:`.readout` (highway-env frame -> WorldState, the only conversion point),
:mod:`.backend` (:class:`HighwayEnvBackend`) and :mod:`.baseline` (plain highway-env for
benchmarks). Importing this package does not import highway-env.
"""

from __future__ import annotations

from refpts_env.backends.highway.backend import HighwayEnvBackend
from refpts_env.backends.highway.baseline import bare_highway_loop
from refpts_env.backends.highway.config import (
    CAR_HEIGHT_M,
    INTERSECTION_BUILDINGS,
    TRUCK_HEIGHT_M,
    HighwayEnvConfig,
    Polygon,
)

__all__ = [
    "CAR_HEIGHT_M",
    "INTERSECTION_BUILDINGS",
    "TRUCK_HEIGHT_M",
    "HighwayEnvBackend",
    "HighwayEnvConfig",
    "Polygon",
    "bare_highway_loop",
]
