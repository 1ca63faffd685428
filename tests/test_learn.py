"""RL plumbing: flat observations, a torch policy through the common interface, one REINFORCE step."""

from __future__ import annotations

import numpy as np
import pytest

from refpts_env import parallel_env, rollout
from refpts_env.observation import EGO_FEATURES, OBJECT_FEATURES
from refpts_env.wrappers import FlatObservationEnv, flat_size, flatten_obs


def test_flatten_obs_layout_zeroes_padding() -> None:
    m = 3
    obs = {
        "ego": np.arange(len(EGO_FEATURES), dtype=np.float32),
        "objects": np.ones((m, len(OBJECT_FEATURES)), np.float32),
        "mask": np.array([1, 0, 1], np.int8),
    }
    v = flatten_obs(obs)
    assert v.shape == (flat_size(m),) and v.dtype == np.float32
    e, f = len(EGO_FEATURES), len(OBJECT_FEATURES)
    np.testing.assert_array_equal(v[:e], obs["ego"])
    rows = v[e : e + m * f].reshape(m, f)
    assert rows[0].sum() == f and rows[1].sum() == 0 and rows[2].sum() == f, "masked rows must be zero"
    np.testing.assert_array_equal(v[-m:], [1, 0, 1])


def test_flat_env_spaces_and_observations() -> None:
    env = FlatObservationEnv(parallel_env("highway", backend="highway_env", duration_s=1.0))
    try:
        obs, _ = env.reset(seed=3)
        for a, o in obs.items():
            assert env.observation_space(a) is env.observation_space(a)
            assert env.observation_space(a).contains(o)
        obs, *_ = env.step({a: 0 for a in env.agents})
        assert set(obs) == set(env.possible_agents)
    finally:
        env.close()


def test_torch_policy_runs_in_rollout_and_learns_one_step() -> None:
    torch = pytest.importorskip("torch")
    from refpts_env.learn import GaussianMLPPolicy, TorchPolicy, reinforce_update

    torch.manual_seed(0)
    env = parallel_env("highway", backend="highway_env", duration_s=1.0, **{"control.action": "continuous"})
    module = GaussianMLPPolicy(env.cfg.observation.max_objects, hidden=(16,))
    try:
        rows = rollout(env, TorchPolicy(module), episodes=1, seed=0)
        assert rows[0]["frames"] == 5 and rows[0]["policy"] == "TorchPolicy"  # the policy is named in the rows
        obs, _ = env.reset(seed=0)
        a = TorchPolicy(module).predict(obs[env.agents[0]])[0]
        assert a.shape == (2,) and a.dtype == np.float32 and -8.0 <= a[0] <= 3.0
    finally:
        env.close()
    d = flat_size(env.cfg.observation.max_objects)
    rng = np.random.default_rng(0)
    eps = [(rng.normal(size=(6, d)).astype(np.float32), rng.normal(size=(6, 2)).astype(np.float32), rng.normal(size=6))]
    before = [p.detach().clone() for p in module.parameters()]
    loss = reinforce_update(module, torch.optim.SGD(module.parameters(), lr=0.1), eps)
    assert np.isfinite(loss)
    assert any(not torch.equal(b, p) for b, p in zip(before, module.parameters(), strict=True))
