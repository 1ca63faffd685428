"""refpts-env: closed-loop cooperative driving with reference-point sharing over a lossy V2V channel.

Quick start::

    import refpts_env
    env = refpts_env.parallel_env("occluded_stop", fusion="refpts_v")
    obs, infos = env.reset(seed=0)
    rows = refpts_env.rollout(env, "planner", episodes=2, seed=0)

Importing the package registers the Gymnasium single-agent ids (``refpts/OccludedStop-v0``, ...;
:data:`refpts_env.single_agent.ENV_IDS`)::

    import gymnasium as gym
    env = gym.make("refpts/OccludedStop-v0", render_mode="rgb_array")
"""

from __future__ import annotations

__version__ = "0.1.0"

from refpts_env.env import RefPtsParallelEnv, parallel_env

# Bound after the submodule import, so ``refpts_env.rollout`` is the function, not the module.
from refpts_env.rollout import rollout
from refpts_env.scenario import ScenarioConfig, load_scenario
from refpts_env.single_agent import RefPtsSingleAgentEnv, register_envs

register_envs()

__all__ = [
    "RefPtsParallelEnv",
    "RefPtsSingleAgentEnv",
    "ScenarioConfig",
    "__version__",
    "load_scenario",
    "parallel_env",
    "register_envs",
    "rollout",
]
