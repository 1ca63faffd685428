"""The common policy interface: action constants, :class:`PolicyOutput`, :class:`Policy` and :func:`as_policy`.

Every driving policy (rule-based planner, oracle, RL model) is used by the env's runner
through one shape: ``policy(obs) -> PolicyOutput`` plus ``policy.reset()``. The observation
is the dict documented in :mod:`refpts_env.observation`. Actions come in the env's two
flavours:

* continuous: ``np.float32 [accel, lane_cmd]``, ``accel`` in ``[ACCEL_MIN, ACCEL_MAX]`` m/s^2,
  ``lane_cmd`` in ``[-1, 1]`` (``> LANE_CMD_THRESHOLD`` = change left, ``< -LANE_CMD_THRESHOLD``
  = change right);
* discrete meta-actions: ``KEEP, LEFT, RIGHT, FASTER, SLOWER`` = ``0..4`` (the env's order).

The planned trajectory, when a policy has one, is ``(6, 2)`` waypoints in the agent frame
(x forward, y left) at :data:`PLAN_TIMES` = 0.5, 1.0, ..., 3.0 s.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

ACCEL_MIN: float = -8.0
ACCEL_MAX: float = 3.0
LANE_CMD_THRESHOLD: float = 0.5

KEEP: int = 0
LEFT: int = 1
RIGHT: int = 2
FASTER: int = 3
SLOWER: int = 4
DISCRETE_ACTION_NAMES: tuple[str, ...] = ("keep", "left", "right", "faster", "slower")

#: Times (s after the plan is made) of the planned waypoints.
PLAN_TIMES: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)

#: Accelerations the env applies for the discrete FASTER / SLOWER actions (its ControlConfig defaults).
DEFAULT_FASTER_ACCEL: float = 1.5
DEFAULT_SLOWER_ACCEL: float = -3.0


def continuous_action(accel: float, lane_change: int = 0) -> np.ndarray:
    """A continuous action ``[accel, lane_cmd]`` (float32), accel clipped to the action limits.

    Args:
        accel: m/s^2.
        lane_change: +1 change left, -1 change right, 0 keep.
    """
    if lane_change not in (-1, 0, 1):
        raise ValueError(f"lane_change must be -1, 0 or 1, got {lane_change!r}")
    if not np.isfinite(accel):
        raise ValueError(f"accel must be finite, got {accel!r}")
    return np.array([np.clip(accel, ACCEL_MIN, ACCEL_MAX), float(lane_change)], dtype=np.float32)


def to_discrete(
    action: np.ndarray | tuple[float, float],
    faster_accel: float = DEFAULT_FASTER_ACCEL,
    slower_accel: float = DEFAULT_SLOWER_ACCEL,
) -> int:
    """Map a continuous ``[accel, lane_cmd]`` to the nearest discrete meta-action.

    A lane command beyond :data:`LANE_CMD_THRESHOLD` wins (LEFT / RIGHT, as the env would read
    it); otherwise the acceleration goes to the nearest of ``0`` (KEEP), ``faster_accel``
    (FASTER) and ``slower_accel`` (SLOWER), ties going to KEEP.

    Raises:
        ValueError: if the action is not two finite numbers.
    """
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        raise ValueError(f"continuous action must be 2 finite floats [accel, lane_cmd], got {action!r}")
    if a[1] > LANE_CMD_THRESHOLD:
        return LEFT
    if a[1] < -LANE_CMD_THRESHOLD:
        return RIGHT
    d = np.abs(a[0] - np.array([0.0, faster_accel, slower_accel]))
    return (KEEP, FASTER, SLOWER)[int(np.argmin(d))]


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

    def __init__(self, fn: Callable[[Mapping[str, np.ndarray]], Any], reset: Callable[[], None] | None) -> None:
        self._fn = fn
        self._reset = reset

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
        return _Wrapped(_predict, reset if callable(reset) else None)
    if isinstance(obj, _Wrapped):
        return obj
    if callable(obj):  # PolicyOutput-returning policies pass through _normalize unchanged
        reset = getattr(obj, "reset", None)
        return _Wrapped(obj, reset if callable(reset) else None)
    raise TypeError(f"cannot use {type(obj).__name__} as a policy: it is not callable and has no predict()")
