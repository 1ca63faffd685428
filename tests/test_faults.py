"""Faults between episodes: SUMO dying under a traci connection must not cost a failed reset."""

from __future__ import annotations

import numpy as np

from refpts_env.agent_spec import AgentSpec, SpawnSpec
from refpts_env.backends.base import AgentControl
from refpts_env.backends.sumo import FlowSpec, SumoBackend, SumoConfig


def test_reset_after_sumo_died_works_the_first_time() -> None:
    """traci: SUMO killed between episodes used to make the next reset() fail once (BackendError
    'Connection closed by SUMO'); only the second worked. Now the first starts a fresh SUMO, and the
    episode is the one the seed names."""
    cfg = SumoConfig(network="occluded_stop", connection="traci", flows=(FlowSpec("main", 1500.0, 10.0),), warmup_s=2.0)
    agents = (AgentSpec("ego", vtype="car", spawn=SpawnSpec("main", 0, 50.0, 10.0)),)  # type: ignore[arg-type]
    b = SumoBackend(cfg, agents, 0.1)
    try:
        first = b.reset(3)
        proc = b.simulation._process  # the SUMO process behind the traci connection
        proc.kill()
        proc.wait(timeout=30)
        again = b.reset(3)  # must not raise
        assert b.simulation._process is not proc and b.simulation._process.poll() is None
        np.testing.assert_array_equal(first.pos, again.pos)
        np.testing.assert_array_equal(first.ids, again.ids)
        b.step(AgentControl.idle(len(b.agent_names)))  # and the new simulation runs
    finally:
        b.close()
