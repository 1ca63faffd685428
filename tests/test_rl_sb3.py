"""Stable-Baselines3 on the Gymnasium id, and SuperSuit + SB3 parameter sharing on the parallel env (seeded).

Needs ``stable-baselines3`` and ``supersuit`` (skipped without them; CI installs them).
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("supersuit")

import gymnasium as gym
import torch
from stable_baselines3 import PPO

from refpts_env import parallel_env, rollout
from refpts_env.vector import agent_slots, sb3_vec_env
from refpts_env.wrappers import FlatObservationEnv

FAST = {"metrics.recorders": ("safety",)}


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """SB3 on tiny networks is fastest on one thread (and a 2-core CI machine has no more to give)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _params(model: PPO) -> list[torch.Tensor]:
    return [p.detach().clone() for p in model.policy.parameters()]


def test_sb3_ppo_learns_a_few_hundred_steps_on_the_gym_id_and_its_model_runs_in_rollout() -> None:
    env = gym.make("refpts/OccludedStop-v0", duration_s=4.0, **FAST)
    model = PPO("MultiInputPolicy", env, n_steps=128, batch_size=64, n_epochs=2, seed=0, device="cpu")
    before = _params(model)
    model.learn(256)
    assert model.num_timesteps == 256
    assert any(not torch.equal(a, b) for a, b in zip(before, _params(model), strict=True))
    env.close()
    # The model was trained on the env's Dict observation and native action: it drives the ego as it is.
    par = parallel_env("occluded_stop", duration_s=4.0, **FAST)
    try:
        rows = rollout(par, {"ego": model}, episodes=1, seed=0, evaluate_planning=False)
    finally:
        par.close()
    assert rows[0]["policy"] == "PPO" and 0 < rows[0]["frames"] <= 20


@pytest.mark.parametrize("flat", [True, False])
def test_supersuit_sb3_ppo_with_seed_trains_reproducibly_on_the_parallel_env(flat: bool) -> None:
    """``PPO(..., seed=0)`` works (SeededVecEnv) and two seeded runs learn the same weights."""

    def train() -> PPO:
        env = parallel_env("occluded_stop", fixed_agents=True, duration_s=4.0, **FAST)
        venv = sb3_vec_env(FlatObservationEnv(env) if flat else env)
        policy = "MlpPolicy" if flat else "MultiInputPolicy"
        model = PPO(policy, venv, n_steps=64, batch_size=64, n_epochs=2, seed=0, device="cpu")
        model.learn(256)  # 256 vector steps = 128 frames x 2 agents: spans several episodes
        venv.close()
        return model

    a, b = train(), train()
    assert a.num_timesteps == b.num_timesteps == 256
    for x, y in zip(_params(a), _params(b), strict=True):
        torch.testing.assert_close(x, y, rtol=0, atol=0)
    np.testing.assert_array_equal(agent_slots(parallel_env("occluded_stop")), ["ego", "sender"])
    if flat:  # a model trained on flat observations drives in rollout on the Dict env
        par = parallel_env("occluded_stop", duration_s=2.0, **FAST)
        try:
            rows = rollout(par, a, episodes=1, seed=0, evaluate_planning=False, all_agents=True)
        finally:
            par.close()
        assert [r["agent"] for r in rows] == ["ego", "sender"] and all(r["policy"] == "PPO" for r in rows)


def test_sb3_vec_env_refuses_an_env_that_drops_agents() -> None:
    with pytest.raises(ValueError, match="fixed_agents"):
        sb3_vec_env(parallel_env("occluded_stop"))
