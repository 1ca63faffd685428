"""RLlib PPO, one training iteration, on ``ParallelPettingZooEnv`` over the flat, fixed-agents parallel env.

Needs ``ray[rllib]`` (skipped without it; CI installs it in its own lane, with the gymnasium it pins).
"""

from __future__ import annotations

import pytest

pytest.importorskip("ray.rllib")

import ray
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
from ray.tune.registry import register_env

from refpts_env import parallel_env
from refpts_env.wrappers import FlatObservationEnv


def _make(_cfg: dict) -> ParallelPettingZooEnv:
    env = parallel_env("occluded_stop", fixed_agents=True, duration_s=6.0, **{"metrics.recorders": ("safety",)})
    return ParallelPettingZooEnv(FlatObservationEnv(env))


def test_rllib_ppo_trains_one_iteration_with_a_shared_policy() -> None:
    register_env("refpts_occluded_stop", _make)
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
    try:
        config = (
            PPOConfig()
            .environment("refpts_occluded_stop")
            .env_runners(num_env_runners=0, rollout_fragment_length=100)
            .training(train_batch_size_per_learner=200, minibatch_size=100, num_epochs=1)
            .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent_id, *args, **kwargs: "shared")
            .debugging(seed=0)
        )
        algo = config.build_algo()
        try:
            result = algo.train()
        finally:
            algo.stop()
    finally:
        ray.shutdown()
    runners = result["env_runners"]
    assert runners["num_env_steps_sampled"] >= 200
    # Both agents stepped every frame (fixed_agents), into the one shared module.
    steps = runners["num_agent_steps_sampled"]
    assert steps["ego"] == steps["sender"] == runners["num_env_steps_sampled"]
    assert runners["num_episodes"] >= 1  # 30-frame episodes: the batch spans episode ends and resets
