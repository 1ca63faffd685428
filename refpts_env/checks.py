"""A multi-step seed test for PettingZoo parallel and Gymnasium envs.

PettingZoo's ``parallel_seed_test`` stops after one step (it tests ``any()`` of the dicts' keys).
:func:`seed_test` runs an env for ``frames`` frames (resetting without a seed when an episode
ends, so later episodes come from the env's own seed source), with actions sampled from seeded
action spaces, twice, and requires every observation, reward, flag and info to agree bit for bit
(NaN equals NaN; dtypes and shapes must match). The two runs are sequential, so SUMO over libsumo
(one simulation per process) is tested as it is used.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np


def assert_same(a: Any, b: Any, path: str = "") -> None:
    """Nested dicts, sequences, arrays and scalars equal bit for bit (NaN == NaN), else AssertionError naming where."""
    where = path or "<root>"
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
            raise AssertionError(f"{where}: {type(a).__name__} vs {type(b).__name__}")
        if a.dtype != b.dtype or a.shape != b.shape or a.tobytes() != b.tobytes():
            raise AssertionError(f"{where}: arrays differ ({a.dtype}{a.shape} vs {b.dtype}{b.shape})")
        return
    if type(a) is not type(b):
        raise AssertionError(f"{where}: type {type(a).__name__} vs {type(b).__name__}")
    if isinstance(a, Mapping):
        if list(a) != list(b):
            raise AssertionError(f"{where}: keys {list(a)} vs {list(b)}")
        for k in a:
            assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        if len(a) != len(b):
            raise AssertionError(f"{where}: length {len(a)} vs {len(b)}")
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, float):
        if not (a == b or (math.isnan(a) and math.isnan(b))):
            raise AssertionError(f"{where}: {a!r} vs {b!r}")
    elif a != b:
        raise AssertionError(f"{where}: {a!r} vs {b!r}")


def record_run(env: Any, frames: int, seed: int, action_seed: int = 0) -> tuple[list[Any], int]:
    """Everything ``env`` returns over ``frames`` frames from ``reset(seed)``, and the number of episodes.

    Actions are sampled from the action spaces, seeded with ``action_seed`` (per agent, in
    ``possible_agents`` order, for a parallel env); the env is closed afterwards.
    """
    parallel = not isinstance(env, gym.Env)
    try:
        out: list[Any] = [env.reset(seed=seed)]
        episodes = 1
        if parallel:
            for k, a in enumerate(env.possible_agents):
                env.action_space(a).seed(action_seed + k)
        else:
            env.action_space.seed(action_seed)
        done = False
        for _ in range(frames):
            if done:
                out.append(("reset", env.reset()))
                episodes += 1
            if parallel:
                res = env.step({a: env.action_space(a).sample() for a in env.agents})
                done = not env.agents
            else:
                res = env.step(env.action_space.sample())
                done = bool(res[2] or res[3])
            out.append(res)
        return out, episodes
    finally:
        env.close()


def seed_test(env_fn: Callable[[], Any], frames: int = 200, seed: int = 42, action_seed: int = 0) -> int:
    """Run two envs from ``env_fn`` (one after the other) for ``frames`` frames each; require identical runs.

    Args:
        env_fn: makes a fresh env (PettingZoo parallel or Gymnasium).
        frames: steps per run (episodes that end are followed by a seedless reset).
        seed: the first reset's seed.
        action_seed: seed of the sampled actions.

    Returns:
        The number of episodes each run went through.

    Raises:
        AssertionError: naming the first differing value.
    """
    first, episodes = record_run(env_fn(), frames, seed, action_seed)
    second, _ = record_run(env_fn(), frames, seed, action_seed)
    assert_same(first, second)
    return episodes


__all__ = ["assert_same", "record_run", "seed_test"]
