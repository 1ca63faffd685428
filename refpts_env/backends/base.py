"""The backend protocol: one small interface both traffic simulators implement."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from refpts_env.types import LaneGeometry, WorldState


class BackendError(RuntimeError):
    """A traffic backend failed or was used wrongly (the message says how)."""


@dataclass(frozen=True, eq=False)
class AgentControl:
    """Commands for the connected agents, one row per ``possible_agents`` entry.

    Attributes:
        accel: (A,) longitudinal acceleration command, m/s^2 (clipped by the backend to
            the vehicle's limits).
        lane_change: (A,) int8, +1 = change one lane to the left, -1 = right, 0 = keep.
            A request that has no target lane is ignored.
    """

    accel: np.ndarray
    lane_change: np.ndarray

    @staticmethod
    def idle(n: int) -> AgentControl:
        """Zero acceleration, keep lane, for ``n`` agents."""
        return AgentControl(np.zeros(n), np.zeros(n, np.int8))


@runtime_checkable
class Backend(Protocol):
    """A traffic simulator seen through ground truth.

    ``step(control, n_steps)`` applies the control for ``n_steps`` simulation steps of
    ``sim_dt`` seconds and returns the world after them; ``WorldState.collisions`` and
    ``AgentStates.collided`` cover all those steps.
    """

    agent_names: tuple[str, ...]
    sim_dt: float

    def reset(self, seed: int) -> WorldState:
        """Start a new episode (deterministic in ``seed``) and return its first state."""
        ...

    def step(self, control: AgentControl, n_steps: int = 1) -> WorldState:
        """Advance the simulation and return the new ground truth."""
        ...

    def remove_agent(self, index: int) -> None:
        """Take agent ``index`` out of the simulation (after it terminated)."""
        ...

    def lane_geometry(self) -> LaneGeometry:
        """Static lane centre lines and widths (for rendering)."""
        ...

    def close(self) -> None:
        """Release the simulator. Idempotent."""
        ...
