"""SUMO traffic backend (libsumo by default, traci for several simulations per process).

Modules, one job each: :mod:`.config` (frozen configs, no file system, no SUMO import),
:mod:`.network` (shipped networks and their lane table), :mod:`.traffic` (spawns and the
per-episode route file), :mod:`.connection` (starting SUMO, TraCI ids, the libsumo slot),
:mod:`.scripted` (scripted-vehicle behaviour), :mod:`.readout` (SUMO conventions -> WorldState,
the only conversion point; its arithmetic compiled in :mod:`._kernels` where numba is installed) and
:mod:`.backend` (:class:`SumoBackend`, composing them).
Importing this package does not import libsumo, traci or sumolib.
"""

from __future__ import annotations

from refpts_env.backends.sumo.backend import SumoBackend
from refpts_env.backends.sumo.baseline import bare_sumo_loop
from refpts_env.backends.sumo.config import FlowSpec, ScriptedVehicle, SumoConfig
from refpts_env.backends.sumo.connection import sumo_binary
from refpts_env.backends.sumo.network import available_networks, load_network, networks_dir

__all__ = [
    "FlowSpec",
    "ScriptedVehicle",
    "SumoBackend",
    "SumoConfig",
    "available_networks",
    "bare_sumo_loop",
    "load_network",
    "networks_dir",
    "sumo_binary",
]
