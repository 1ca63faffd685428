"""The policy interface every driver implements, and the registry of named policies.

Every driving policy (rule-based planner, oracle, RL model, a user's planner) is used by the
runner through one shape: ``policy(obs) -> PolicyOutput`` plus ``policy.reset()``. The
observation is the dict documented in :mod:`refpts_env.observation`; the action is of the
scenario's flavour (:mod:`refpts_env.control`). The planned trajectory, when a policy has one,
is ``(len(PLAN_TIMES), 2)`` waypoints in the agent frame (x forward, y left) at
:data:`PLAN_TIMES` s after the plan is made.

A policy that wants ground truth instead of its own observation (an oracle) says so with an
attribute ``observation_source = "ground_truth"``; the runner then feeds it
``env.oracle_observation(agent)``.

A send-only agent (``role = "send_only"``) fuses and tracks nothing: with the full pipeline its
observation is its own state with an empty object table. :func:`make_policy` refuses to build a named
policy that acts on the agent's own observation for it (the rule planner would drive blind); drive it
with a ground-truth policy such as ``"oracle"``, or pass a policy object, which is used as given.

Named policies (``"planner"``, ``"oracle"``, and any a package adds) are plugins: entry points
in the group ``refpts_env.policies``, each a factory ``factory(cfg: ScenarioConfig, agent: str)
-> Policy``. The built-in rule planner registers itself there from the ``refpts_agents``
package; this module never imports it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import metadata
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from refpts_env.types import PLAN_TIMES

if TYPE_CHECKING:
    from refpts_env.scenario import ScenarioConfig

#: Entry-point group of named policies.
ENTRY_POINT_GROUP = "refpts_env.policies"

PolicyFactory = Callable[["ScenarioConfig", str], "Policy"]


@dataclass(frozen=True, eq=False)
class PolicyOutput:
    """What a policy returns each frame.

    Attributes:
        action: continuous ``np.float32 (2,)`` or a discrete ``int``.
        plan: ``(6, 2)`` planned waypoints in the agent frame at :data:`PLAN_TIMES`, or None.
    """

    action: np.ndarray | int
    plan: np.ndarray | None = None


@runtime_checkable
class Policy(Protocol):
    """A driving policy: ``policy(obs) -> PolicyOutput`` and ``policy.reset()`` between episodes."""

    def __call__(self, obs: Mapping[str, np.ndarray]) -> PolicyOutput:
        """Act on one observation."""
        ...

    def reset(self) -> None:
        """Forget per-episode state."""
        ...


def observes_ground_truth(policy: Any) -> bool:
    """Whether ``policy`` asks for ground truth (``observation_source = "ground_truth"``)."""
    return getattr(policy, "observation_source", "own") == "ground_truth"


def _normalize(out: Any) -> PolicyOutput:
    if isinstance(out, PolicyOutput):
        return out
    if isinstance(out, (bool, np.bool_)):
        raise TypeError(f"policy returned a bool ({out!r}); expected an action")
    if isinstance(out, (int, np.integer)):
        return PolicyOutput(int(out))
    arr = np.asarray(out)
    if arr.ndim == 0 and np.issubdtype(arr.dtype, np.integer):
        return PolicyOutput(int(arr))
    if arr.dtype.kind in "fiu" and arr.size == 2:
        return PolicyOutput(arr.astype(np.float32).reshape(2))
    raise TypeError(f"policy returned {type(out).__name__} {arr.shape}; expected an int, a (2,) array or PolicyOutput")


class _Wrapped:
    """Adapter giving a plain callable or an SB3-style model the :class:`Policy` shape."""

    def __init__(
        self, fn: Callable[[Mapping[str, np.ndarray]], Any], reset: Callable[[], None] | None, source: str = "own"
    ) -> None:
        self._fn = fn
        self._reset = reset
        self.observation_source = source

    def __call__(self, obs: Mapping[str, np.ndarray]) -> PolicyOutput:
        return _normalize(self._fn(obs))

    def reset(self) -> None:
        if self._reset is not None:
            self._reset()


def as_policy(obj: Any) -> Policy:
    """Wrap anything that acts into a :class:`Policy`.

    Accepted:
        * a :class:`Policy` (calls and resets are forwarded);
        * an SB3-style model with ``predict(obs, deterministic=...) -> (action, state)``
          (called deterministically; ``predict(obs)`` if the keyword is not accepted);
        * any callable returning an action (int, (2,) array) or a :class:`PolicyOutput`; its
          ``reset()`` is called on reset if it has one.

    Raises:
        TypeError: if ``obj`` is neither callable nor has ``predict``; at call time, if the
            returned action has the wrong type or shape.
    """
    source = getattr(obj, "observation_source", "own")
    if hasattr(obj, "predict") and callable(obj.predict) and not isinstance(obj, _Wrapped):
        model = obj

        def _predict(obs: Mapping[str, np.ndarray]) -> Any:
            try:
                out = model.predict(obs, deterministic=True)
            except TypeError:
                out = model.predict(obs)
            # SB3 returns (action, recurrent_state); plain models may return only the action.
            if isinstance(out, tuple) and len(out) == 2 and not (np.isscalar(out[0]) and np.isscalar(out[1])):
                out = out[0]
            arr = np.asarray(out)
            if arr.ndim == 1 and arr.size == 1 and np.issubdtype(arr.dtype, np.integer):
                return int(arr[0])
            return out

        reset = getattr(model, "reset", None)
        return _Wrapped(_predict, reset if callable(reset) else None, source)
    if isinstance(obj, _Wrapped):
        return obj
    if callable(obj):  # PolicyOutput-returning policies pass through _normalize unchanged
        reset = getattr(obj, "reset", None)
        return _Wrapped(obj, reset if callable(reset) else None, source)
    raise TypeError(f"cannot use {type(obj).__name__} as a policy: it is not callable and has no predict()")


@functools.cache
def registered_policies() -> Mapping[str, metadata.EntryPoint]:
    """The named policies installed (entry points of :data:`ENTRY_POINT_GROUP`), by name."""
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def make_policy(name: str, cfg: ScenarioConfig, agent: str) -> Policy:
    """Build the named policy ``name`` for ``agent`` of scenario ``cfg``.

    Raises:
        ValueError: naming the installed policies, if ``name`` is not one of them; naming the agent, if
            it is send-only and the policy acts on the agent's own observation (which has no objects).
    """
    eps = registered_policies()
    if name not in eps:
        known = ", ".join(sorted(eps)) or "none (is refpts-env installed? `pip install .`)"
        raise ValueError(f"unknown policy name {name!r}; installed policies: {known}; or pass a policy object")
    factory: PolicyFactory = eps[name].load()
    policy = factory(cfg, agent)
    spec = next((a for a in cfg.agents if a.name == agent), None)
    blind = spec is not None and not spec.receives and cfg.perception.pipeline == "full"
    if blind and not observes_ground_truth(policy):
        raise ValueError(
            f"policy {name!r} acts on the agent's own observation, but agent {agent!r} is send-only "
            f"(role = 'send_only': no fusion, no tracks, an empty object table); drive it with a ground-truth "
            f"policy such as 'oracle' (e.g. rollout(env, {{{agent!r}: 'oracle'}})) or pass a policy object"
        )
    return policy


__all__ = [
    "ENTRY_POINT_GROUP",
    "PLAN_TIMES",
    "Policy",
    "PolicyOutput",
    "as_policy",
    "make_policy",
    "observes_ground_truth",
    "registered_policies",
]
