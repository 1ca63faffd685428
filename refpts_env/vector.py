"""SuperSuit + Stable-Baselines3 parameter sharing on the parallel env, with working seeds.

Needs ``pip install stable-baselines3 supersuit``. SuperSuit turns a PettingZoo parallel env
into a vector env with one slot per possible agent (``pettingzoo_env_to_vec_env_v1``), so one
SB3 policy drives every agent; that needs every agent in every step, which is what
``parallel_env(..., fixed_agents=True)`` provides. Two gaps of SuperSuit 3.11 are closed here:
SB3 seeds a vector env through ``VecEnv.seed`` (``PPO(..., seed=0)``), which SuperSuit's
``ConcatVecEnv`` lacks (``'ConcatVecEnv' object has no attribute 'seed'``), and its SB3 wrapper
drops the seed on ``reset``. :class:`SeededVecEnv` keeps the seed SB3 sets and hands it to the
next reset; later episodes draw their seeds from each env's own seed source, so a seeded run is
reproducible::

    env = FlatObservationEnv(parallel_env("occluded_stop", fixed_agents=True))  # or the Dict env
    venv = sb3_vec_env(env)
    model = PPO("MlpPolicy", venv, seed=0).learn(2048)

libsumo runs one simulation per process: with the SUMO backend, more than one copy of the env
(``num_vec_envs > 1``) needs one process each (``num_cpus = num_vec_envs``) or
``backend.sumo.connection = "traci"``.

For Gymnasium's own vector API (``AsyncVectorEnv``: one worker process per env, per-env seeds
``seed + k``, worker errors naming the env index), without SB3 or SuperSuit, see
:func:`refpts_env.vector_env.make_vector_env`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import supersuit as ss
from supersuit.vector.sb3_vector_wrapper import SB3VecEnvWrapper


class SeededVecEnv(SB3VecEnvWrapper):
    """SuperSuit's SB3 wrapper with ``seed()``: the seed goes to the next ``reset``.

    Args:
        venv: a SuperSuit gymnasium vector env (``concat_vec_envs_v1(..., base_class="gymnasium")``).
    """

    def __init__(self, venv: Any) -> None:
        super().__init__(venv)
        self._next_seed: int | None = None

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed the next reset: env copy ``i`` gets ``seed + i`` (as SB3's own vector envs do)."""
        self._next_seed = None if seed is None else int(seed)
        return [None if seed is None else int(seed) + i for i in range(self.num_envs)]

    def reset(self, seed: int | None = None, options: dict | None = None) -> Any:
        """Reset every copy, with the pending seed if one was set."""
        if seed is not None:
            self._next_seed = int(seed)
        observations, self.reset_infos = self.venv.reset(seed=self._next_seed, options=options)
        self._next_seed = None
        return observations


def sb3_vec_env(env: Any, num_vec_envs: int = 1, num_cpus: int = 0) -> SeededVecEnv:
    """An SB3 vector env over a parallel env's agents (one shared policy), seedable by SB3.

    Args:
        env: a parallel env made with ``fixed_agents=True`` (Dict or flat observations).
        num_vec_envs: copies of the env (each contributes one slot per possible agent).
        num_cpus: processes for the copies (0 or 1: all in this process).

    Raises:
        ValueError: if the env may drop agents mid-episode (``fixed_agents`` not set).
    """
    if not getattr(env.unwrapped, "fixed_agents", False):
        raise ValueError("the env must keep every agent until the episode ends: make it with fixed_agents=True")
    venv = ss.pettingzoo_env_to_vec_env_v1(env)
    venv = ss.concat_vec_envs_v1(venv, num_vec_envs, num_cpus=num_cpus, base_class="gymnasium")
    return SeededVecEnv(venv)


def agent_slots(env: Any, num_vec_envs: int = 1) -> np.ndarray:
    """Names of the vector env's slots, in order (copy-major, then ``possible_agents``)."""
    return np.array([a for _ in range(num_vec_envs) for a in env.possible_agents])


__all__ = ["SeededVecEnv", "agent_slots", "sb3_vec_env"]
