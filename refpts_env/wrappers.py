"""Wrappers for learning libraries: flat vector observations.

RL libraries (SB3 via SuperSuit, RLlib, CleanRL) want a flat ``Box`` observation. The
env's observation is a dict (``ego``, padded ``objects``, ``mask``); :func:`flatten_obs`
turns it into one float32 vector (ego features, then every object row multiplied by its
mask, then the mask), and :class:`FlatObservationEnv` wraps a parallel env to expose it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from refpts_env.observation import EGO_FEATURES, OBJECT_FEATURES


def flat_size(max_objects: int) -> int:
    """Length of a flattened observation with ``max_objects`` rows."""
    return len(EGO_FEATURES) + max_objects * (len(OBJECT_FEATURES) + 1)


def flatten_obs(obs: Mapping[str, np.ndarray]) -> np.ndarray:
    """One agent's dict observation as a float32 vector (padded rows are zeros)."""
    objects = np.asarray(obs["objects"], np.float32)
    mask = np.asarray(obs["mask"], np.float32)
    return np.concatenate([np.asarray(obs["ego"], np.float32), (objects * mask[:, None]).ravel(), mask])


class FlatObservationEnv(ParallelEnv):
    """A parallel env whose observations are :func:`flatten_obs` vectors (everything else passes through).

    Args:
        env: a :class:`~refpts_env.env.RefPtsParallelEnv` (or any env with the same dict observations).
    """

    def __init__(self, env: Any) -> None:
        self.env = env
        self.metadata = env.metadata
        self.possible_agents = list(env.possible_agents)
        m = env.cfg.observation.max_objects
        self._spaces = {a: spaces.Box(-np.inf, np.inf, (flat_size(m),), np.float32) for a in self.possible_agents}

    @property
    def agents(self) -> list[str]:  # type: ignore[override]
        return self.env.agents

    @property
    def render_mode(self) -> str | None:  # type: ignore[override]
        return self.env.render_mode

    def observation_space(self, agent: str) -> spaces.Space:
        """Flat Box space of ``agent`` (the same object every call)."""
        return self._spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        """Action space of the wrapped env."""
        return self.env.action_space(agent)

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Reset the wrapped env and flatten its observations."""
        obs, infos = self.env.reset(seed=seed, options=options)
        return {a: flatten_obs(o) for a, o in obs.items()}, infos

    def step(self, actions: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Step the wrapped env and flatten its observations."""
        obs, rew, term, trunc, infos = self.env.step(actions)
        return {a: flatten_obs(o) for a, o in obs.items()}, rew, term, trunc, infos

    def render(self) -> np.ndarray | None:
        """Render the wrapped env."""
        return self.env.render()

    def close(self) -> None:
        """Close the wrapped env."""
        self.env.close()
