"""DetectorBatch's at-once agent checks (``_agents_ok``) against the numpy formula and detect's own errors."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_detect_batch import _world

from refpts_env.perception import PROFILES, Detector
from refpts_env.perception.batch import DetectorBatch
from refpts_env.types import WorldState


def _reference_ok(world: WorldState, agents: list[int], n_det: int) -> bool:
    """The checks as numpy computes them: integer agents in range, present, finite position and yaw."""
    n = min(world.agent_rows.shape[0], n_det)
    if not all(type(a) is int and 0 <= a < n for a in agents):
        return False
    if not agents:
        return True
    r = world.agent_rows[agents]
    if not r.min() >= 0:
        return False
    return bool(np.isfinite(world.pos[r]).all() and np.isfinite(world.yaw[r]).all())


@pytest.mark.parametrize("seed", range(8))
def test_agents_ok_equals_the_numpy_checks(seed: int) -> None:
    rng = np.random.default_rng(seed)
    world = _world(rng, 30, 4, False)
    batch = DetectorBatch([Detector(PROFILES["radar"]) for _ in range(4)])
    for _ in range(40):
        pos, yaw, rows = world.pos.copy(), world.yaw.copy(), world.agent_rows.copy()
        k = int(rng.integers(0, 4))
        what = int(rng.integers(0, 5))
        if what == 0:
            pos[rows[k], int(rng.integers(0, 3))] = rng.choice([np.nan, np.inf, -np.inf])
        elif what == 1:
            yaw[rows[k]] = rng.choice([np.nan, np.inf])
        elif what == 2:
            rows[k] = -1
        elif what == 3:
            pos[rows[k], 0] = -0.0  # finite edge values stay fine
            yaw[rows[k]] = 1e308
        w = replace(world, pos=pos, yaw=yaw, agent_rows=rows)
        agents = [int(a) for a in rng.choice(4, int(rng.integers(0, 5)), replace=False)]
        assert batch._agents_ok(w, agents) == _reference_ok(w, agents, 4)
    assert not batch._agents_ok(world, [0, 4]) and not batch._agents_ok(world, [0, np.int64(1)])  # type: ignore[list-item]


def test_absent_agent_with_finite_poses_raises_detects_error() -> None:
    """An absent agent (row -1) among finite poses: the KeyError of detect, not a batched run on row -1."""
    rng = np.random.default_rng(21)
    world = _world(rng, 25, 3, False)
    batch = DetectorBatch([Detector(PROFILES["radar"]) for _ in range(3)])
    rows = world.agent_rows.copy()
    rows[1] = -1
    g = [np.random.default_rng(k) for k in range(3)]
    with pytest.raises(KeyError, match="agent 1 is not present"):
        batch.detect_all(replace(world, agent_rows=rows), [0, 1, 2], g)
