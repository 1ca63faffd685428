"""The action interface: one source for action names, limits and their meaning.

Every agent acts in one of two flavours, chosen by the scenario (``[control] action``):

* ``"continuous"``: ``np.float32 [accel, lane_cmd]``, ``accel`` in m/s^2 clipped to
  ``[accel_min, accel_max]``, ``lane_cmd`` in ``[-1, 1]``: above ``lane_cmd_threshold`` = change
  one lane left, below ``-lane_cmd_threshold`` = change right;
* ``"discrete"``: meta-actions :data:`DISCRETE_ACTIONS` = keep, left, right, faster, slower
  (``0..4``); faster and slower apply ``faster_accel`` / ``slower_accel``.

The env decodes actions with :meth:`ControlConfig.decode`; policies build them with
:meth:`ControlConfig.continuous` and :meth:`ControlConfig.to_discrete`, so the planner, the
env and the backends read the same limits.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from gymnasium import spaces

from refpts_env.config import check_choice, check_range

#: Discrete meta-actions, in action-index order.
DISCRETE_ACTIONS: tuple[str, ...] = ("keep", "left", "right", "faster", "slower")
KEEP, LEFT, RIGHT, FASTER, SLOWER = range(len(DISCRETE_ACTIONS))

#: Lane change of each discrete action: +1 left, -1 right.
_DISCRETE_LANE = np.array([0, 1, -1, 0, 0], np.int8)


@dataclass(frozen=True)
class ControlConfig:
    """Action interface and the vehicle's longitudinal limits.

    Attributes:
        action: ``"discrete"`` meta-actions (keep, left, right, faster, slower) or
            ``"continuous"`` [acceleration m/s^2, lane command in [-1, 1]].
        faster_accel: acceleration of the discrete ``faster`` action, m/s^2.
        slower_accel: deceleration (negative) of the discrete ``slower`` action, m/s^2.
        accel_min: most negative acceleration an agent can command, m/s^2.
        accel_max: largest acceleration an agent can command, m/s^2 (2.6 = a passenger car's
            accel in SUMO's vType; both backends apply it).
        lane_cmd_threshold: a continuous lane command beyond +-this changes lanes.
    """

    action: Literal["discrete", "continuous"] = "discrete"
    faster_accel: float = 1.5
    slower_accel: float = -3.0
    accel_min: float = -8.0
    accel_max: float = 2.6
    lane_cmd_threshold: float = 0.5

    def __post_init__(self) -> None:
        check_choice("control.action", self.action, ("discrete", "continuous"))
        check_range("control.accel_min", self.accel_min, -12.0, 0.0)
        check_range("control.accel_max", self.accel_max, 0.0, 6.0)
        check_range("control.faster_accel", self.faster_accel, 0.0, self.accel_max)
        check_range("control.slower_accel", self.slower_accel, self.accel_min, 0.0)
        check_range("control.lane_cmd_threshold", self.lane_cmd_threshold, 0.0, 1.0, lo_open=True, hi_open=True)

    # ------------------------------------------------------------------ spaces
    def action_space(self) -> spaces.Space:
        """The gymnasium space of one agent's action (build once and cache it)."""
        if self.action == "discrete":
            return spaces.Discrete(len(DISCRETE_ACTIONS))
        return spaces.Box(
            np.array([self.accel_min, -1.0], np.float32), np.array([self.accel_max, 1.0], np.float32), dtype=np.float32
        )

    # ------------------------------------------------------------------ decoding (env side)
    def decode(self, action: Any, who: str = "agent") -> tuple[float, int]:
        """An action of this interface as (acceleration m/s^2, lane change -1/0/+1).

        Raises:
            ValueError: naming ``who``, if the action is not of this interface (a discrete
                action out of range or not an integer; a continuous one not two finite floats).
        """
        if self.action == "discrete":
            ok = np.ndim(action) == 0 and np.issubdtype(np.asarray(action).dtype, np.integer)
            if not ok or not 0 <= int(action) < len(DISCRETE_ACTIONS):
                raise ValueError(f"action for {who!r} must be an int in [0, {len(DISCRETE_ACTIONS)}), got {action!r}")
            k = int(action)
            accel = self.faster_accel if k == FASTER else (self.slower_accel if k == SLOWER else 0.0)
            return accel, int(_DISCRETE_LANE[k])
        try:
            a = np.asarray(action, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):  # strings, ragged lists, None ...
            a = np.full(0, np.nan)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action for {who!r} must be 2 finite floats [accel, lane_cmd], got {action!r}")
        return float(np.clip(a[0], self.accel_min, self.accel_max)), self.lane_change(float(a[1]))

    def lane_change(self, lane_cmd: float) -> int:
        """The lane change (+1 left, -1 right, 0 keep) a continuous lane command asks for."""
        return 1 if lane_cmd > self.lane_cmd_threshold else (-1 if lane_cmd < -self.lane_cmd_threshold else 0)

    # ------------------------------------------------------------------ encoding (policy side)
    def continuous(self, accel: float, lane_change: int = 0) -> np.ndarray:
        """A continuous action ``[accel, lane_cmd]`` (float32), accel clipped to the limits.

        Args:
            accel: m/s^2.
            lane_change: +1 change left, -1 change right, 0 keep.
        """
        if lane_change not in (-1, 0, 1):
            raise ValueError(f"lane_change must be -1, 0 or 1, got {lane_change!r}")
        if not np.isfinite(accel):
            raise ValueError(f"accel must be finite, got {accel!r}")
        return np.array([np.clip(accel, self.accel_min, self.accel_max), float(lane_change)], dtype=np.float32)

    def to_discrete(self, action: np.ndarray | tuple[float, float]) -> int:
        """Map a continuous ``[accel, lane_cmd]`` to the nearest discrete meta-action.

        A lane command beyond the threshold wins (LEFT / RIGHT, as :meth:`decode` reads it);
        otherwise the acceleration goes to the nearest of 0 (KEEP), ``faster_accel`` (FASTER) and
        ``slower_accel`` (SLOWER), ties going to KEEP.

        Raises:
            ValueError: if the action is not two finite numbers.
        """
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"continuous action must be 2 finite floats [accel, lane_cmd], got {action!r}")
        lane = self.lane_change(float(a[1]))
        if lane:
            return LEFT if lane > 0 else RIGHT
        d = np.abs(a[0] - np.array([0.0, self.faster_accel, self.slower_accel]))
        return (KEEP, FASTER, SLOWER)[int(np.argmin(d))]

    def make_action(self, accel: float, lane_change: int = 0) -> np.ndarray | int:
        """An action of this interface's flavour for a wanted acceleration and lane change."""
        act = self.continuous(accel, lane_change)
        return self.to_discrete(act) if self.action == "discrete" else act
