"""The recorder interface and the plumbing every built-in recorder shares."""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

from refpts_env.frame import FrameRecord

if TYPE_CHECKING:
    from refpts_env.scenario import ScenarioConfig

Summary = dict[str, dict[str, float]]


class Recorder(Protocol):
    """Observes frame records; summarizes the episode per evaluated ego."""

    def reset(self, seed: int) -> None:
        """Forget the last episode (``seed`` names the new one)."""
        ...

    def observe(self, record: FrameRecord) -> None:
        """Take one frame (called for the reset frame and after every step, in order)."""
        ...

    def summary(self) -> Summary:
        """``{ego name: {metric: value}}`` over the frames observed since :meth:`reset`."""
        ...


class EgoRecorder:
    """Shared plumbing: the scenario, its evaluated egos and their names."""

    def __init__(self, cfg: ScenarioConfig) -> None:
        self.cfg = cfg
        self.egos = cfg.ego_indices
        self.names = tuple(a.name for a in cfg.agents)
        self.seed = 0

    def reset(self, seed: int) -> None:
        self.seed = seed


__all__ = ["EgoRecorder", "Recorder", "Summary"]
