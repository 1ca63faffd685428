"""Several envs in subprocesses behind one batched step: Gymnasium's vector API for RL and sweeps.

:func:`make_vector_env` runs ``num_envs`` copies of the Gymnasium single-agent env
(:class:`~refpts_env.single_agent.RefPtsSingleAgentEnv`, the full cooperative pipeline behind one
learner) in worker processes, as a :class:`gymnasium.vector.AsyncVectorEnv`: ``reset(seed=s)``
seeds env ``k`` with ``s + k`` (Gymnasium's rule), so env ``k`` of the vector replays a plain env
reset with ``s + k`` bit for bit, later episodes included (each env draws its next seeds from its
own seed source). One process per env is also what libsumo needs (one simulation per process).

:class:`RefPtsVectorEnv` adds to ``AsyncVectorEnv``: an error raised in a worker surfaces as a
:class:`VectorEnvError` naming the env index (Gymnasium re-raises the bare exception, without the
index), and ``close()`` is idempotent and also runs on garbage collection and as a context manager.

For SB3 + SuperSuit parameter sharing over the multi-agent env, see :mod:`refpts_env.vector`
(``sb3_vec_env(..., num_cpus=n)``); this module is the Gymnasium-native path (CleanRL, RLlib's
Gymnasium vector envs, custom sweep loops).

Example::

    with make_vector_env("highway", num_envs=2, observation="flat") as venv:
        obs, infos = venv.reset(seed=0)
        obs, rew, term, trunc, infos = venv.step(venv.action_space.sample())
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import gymnasium as gym
from gymnasium.vector import AsyncVectorEnv
from gymnasium.vector.async_vector_env import AsyncState

from refpts_env.scenario import ScenarioConfig


class VectorEnvError(RuntimeError):
    """An exception raised inside worker ``index`` of a :class:`RefPtsVectorEnv`.

    Attributes:
        index: the env index (0-based) whose worker raised.
        exc_type: the original exception's class name.
        message: the original exception's message.
        worker_traceback: the worker's formatted traceback.
    """

    def __init__(self, index: int, exc_type: str, message: str, worker_traceback: str = "") -> None:
        super().__init__(f"env {index}: {exc_type}: {message}")
        self.index = index
        self.exc_type = exc_type
        self.message = message
        self.worker_traceback = worker_traceback


class RefPtsVectorEnv(AsyncVectorEnv):
    """:class:`gymnasium.vector.AsyncVectorEnv` whose worker errors name the env index.

    Args:
        env_fns: one factory per env (each called in its own worker process).
        context: multiprocessing start method (``"spawn"``: fresh interpreters, nothing inherited;
            ``"fork"`` starts faster on Linux but inherits the parent's state, libsumo's included).
        **kwargs: passed to ``AsyncVectorEnv`` (``shared_memory``, ``copy``, ``autoreset_mode``, ...).
    """

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], context: str | None = "spawn", **kwargs: Any) -> None:
        super().__init__(env_fns, context=context, **kwargs)

    def _raise_if_errors(self, successes: Iterable[bool]) -> None:
        """Collect every worker error of this call; raise the lowest env index's as :class:`VectorEnvError`.

        The failed workers' pipes are closed (as Gymnasium does); the others keep running until ``close``.
        """
        successes = list(successes)
        if all(successes):
            return
        errors = []
        for _ in range(len(successes) - sum(successes)):
            index, exctype, value, trace = self.error_queue.get()
            pipe = self.parent_pipes[index]
            if pipe is not None:
                pipe.close()
                self.parent_pipes[index] = None
            errors.append((int(index), getattr(exctype, "__name__", str(exctype)), str(value), str(trace)))
        self._state = AsyncState.DEFAULT
        raise VectorEnvError(*min(errors))

    def close(self, **kwargs: Any) -> None:
        """Stop the workers (idempotent)."""
        if not getattr(self, "closed", True):
            super().close(**kwargs)

    def __enter__(self) -> RefPtsVectorEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close(terminate=exc[0] is not None)


class _EnvFactory:
    """Picklable factory of one :class:`RefPtsSingleAgentEnv` (``spawn`` workers unpickle it)."""

    def __init__(self, scenario: str | ScenarioConfig | Mapping[str, Any], kwargs: Mapping[str, Any]) -> None:
        self.scenario = scenario
        self.kwargs = dict(kwargs)

    def __call__(self) -> gym.Env:
        from refpts_env.single_agent import RefPtsSingleAgentEnv

        return RefPtsSingleAgentEnv(self.scenario, **self.kwargs)


def make_vector_env(
    scenario: str | ScenarioConfig | Mapping[str, Any] = "highway",
    num_envs: int = 2,
    *,
    context: str | None = "spawn",
    vector_kwargs: Mapping[str, Any] | None = None,
    **env_kwargs: Any,
) -> RefPtsVectorEnv:
    """``num_envs`` copies of the single-agent env of ``scenario`` in worker processes, one batched step.

    Args:
        scenario: built-in name, TOML path, mapping or config (as for ``RefPtsSingleAgentEnv``).
        num_envs: number of envs (= worker processes), at least 1.
        context: multiprocessing start method (see :class:`RefPtsVectorEnv`).
        vector_kwargs: extra ``AsyncVectorEnv`` arguments (``shared_memory``, ``autoreset_mode``, ...).
        **env_kwargs: ``RefPtsSingleAgentEnv`` arguments (``observation="flat"``, ``action=...``,
            ``others=...``) and scenario overrides (``fusion="none"``, ``duration_s=20``, ...).

    Raises:
        ValueError: ``num_envs`` below 1.
    """
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
    fns = [_EnvFactory(scenario, env_kwargs) for _ in range(num_envs)]
    return RefPtsVectorEnv(fns, context=context, **dict(vector_kwargs or {}))


__all__ = ["RefPtsVectorEnv", "VectorEnvError", "make_vector_env"]
