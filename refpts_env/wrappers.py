"""Wrappers for learning libraries: flat vector observations.

RL libraries (SB3 via SuperSuit, RLlib, CleanRL) often want a flat ``Box`` observation. The
env's observation is a dict (``ego``, padded ``objects``, ``mask``); :func:`flatten_obs`
turns it into one float32 vector (ego features, then every object row multiplied by its
mask, then the mask), :func:`flat_space` is the matching bounded ``Box``, and
:class:`FlatObservationEnv` wraps a parallel env to expose it (everything else, such as
``cfg``, ``episode_metrics``, ``state`` and ``unwrapped``, passes through).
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


def flat_space(space: spaces.Dict) -> spaces.Box:
    """The ``Box`` of :func:`flatten_obs` vectors of observations in ``space`` (its bounds, flattened).

    Every object column's bounds contain 0, so masked-out (zeroed) rows stay inside.
    """
    ego, objects = space["ego"], space["objects"]
    m = objects.shape[0]
    low = np.concatenate([ego.low, objects.low.ravel(), np.zeros(m, np.float32)])
    high = np.concatenate([ego.high, objects.high.ravel(), np.ones(m, np.float32)])
    return spaces.Box(low, high, low.shape, np.float32)


class FlatObservationEnv(ParallelEnv):
    """A parallel env whose observations are :func:`flatten_obs` vectors (everything else passes through).

    Attributes the wrapper does not define (``cfg``, ``episode_metrics``, ``record``,
    ``oracle_observation``, ``ego_agents``, ...) are the wrapped env's; ``unwrapped`` is the
    innermost env.

    Args:
        env: a :class:`~refpts_env.env.RefPtsParallelEnv` (or any env with the same dict observations).
    """

    def __init__(self, env: Any) -> None:
        self.env = env
        self.metadata = env.metadata
        self.possible_agents = list(env.possible_agents)
        self._spaces = {a: flat_space(env.observation_space(a)) for a in self.possible_agents}

    def __getattr__(self, name: str) -> Any:
        # Only reached for names this class does not define; private names are not forwarded (pickle, copy).
        env = self.__dict__.get("env")
        if env is None or name.startswith("_"):
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        return getattr(env, name)

    @property
    def unwrapped(self) -> Any:  # type: ignore[override]
        """The innermost env (the :class:`~refpts_env.env.RefPtsParallelEnv`)."""
        return self.env.unwrapped

    @property
    def agents(self) -> list[str]:  # type: ignore[override]
        return self.env.agents

    @property
    def render_mode(self) -> str | None:  # type: ignore[override]
        return self.env.render_mode

    @property
    def state_space(self) -> spaces.Space:
        """The wrapped env's state space."""
        return self.env.state_space

    def state(self) -> np.ndarray:
        """The wrapped env's global state."""
        return self.env.state()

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
