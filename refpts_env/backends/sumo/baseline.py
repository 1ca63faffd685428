"""Speed baseline for benchmarks: the backend's simulation stepped with plain libsumo calls."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

from refpts_env.backends.sumo.backend import SumoBackend
from refpts_env.backends.sumo.config import SumoConfig
from refpts_env.backends.sumo.connection import ANGLE, BG_VARS, POS3D, SPEED

if TYPE_CHECKING:
    from refpts_env.agent_spec import AgentSpec


def bare_sumo_loop(
    cfg: SumoConfig, agents: tuple[AgentSpec, ...], n_steps: int, seed: int, sim_dt: float = 0.1
) -> float:
    """Baseline for benchmarks: the same simulation stepped with plain libsumo calls.

    The episode is set up by :class:`SumoBackend` (warm-up and spawns), then timed:
    per step ``simulationStep``, subscription of departed vehicles to position, angle
    and speed, and one ``getAllSubscriptionResults`` (raw, no WorldState). Agents keep
    their last commanded speed. Any other live libsumo backend must be closed first.

    Returns:
        simulation steps per second.
    """
    backend = SumoBackend(cfg, agents, sim_dt)
    try:
        backend.reset(seed)
        t0 = time.perf_counter()
        bare_steps(backend.simulation, n_steps)
        return n_steps / (time.perf_counter() - t0)
    finally:
        backend.close()


def bare_steps(sim: Any, n_steps: int) -> None:
    """The bare loop's ``n_steps`` steps on the running simulation ``sim`` (libsumo or a traci connection).

    Per step: ``simulationStep``, subscription of the departed vehicles to position, angle and speed, and
    one ``getAllSubscriptionResults`` read into tuples.
    """
    veh, simulation = sim.vehicle, sim.simulation
    for _ in range(n_steps):
        sim.simulationStep()
        for sid in simulation.getDepartedIDList():
            veh.subscribe(sid, BG_VARS)
        res = veh.getAllSubscriptionResults()
        _ = [(v[POS3D], v[ANGLE], v[SPEED]) for v in res.values()]
