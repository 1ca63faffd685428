"""The frame record: everything one frame produced, as one typed value.

The pipeline emits one :class:`FrameRecord` per frame (at ``reset`` and after every ``step``).
Everything downstream is a function of records: the observation
(:mod:`refpts_env.observation`), the reward and terminations (:mod:`refpts_env.reward`), the
``infos`` (:mod:`refpts_env.infos`), every metric (the recorders of
:mod:`refpts_env.metrics.recorders`) and the picture (:mod:`refpts_env.render`). Nothing reads
the env's private state.

A record holds ground truth (``world``) beside what each agent had: metrics and rendering may
read both; observations read only what the agent itself has (its own state, its tracks).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, TypeVar

import numpy as np

from refpts_env.types import ObjectSet, Pose, WorldState

if TYPE_CHECKING:
    from refpts_env.comm.channel import ChannelReport
    from refpts_env.comm.message import RefPtsMessage
    from refpts_env.fusion import FusionResult, ReceivedRefPts
    from refpts_env.tracking import Tracks

_T = TypeVar("_T")


@dataclass(frozen=True, eq=False)
class Decision:
    """What an agent decided on the previous frame, and which the step that led here carried out.

    Attributes:
        made_at: simulation time of the frame the decision was made on, s.
        accel: acceleration command applied during the step, m/s^2 (after the control limits).
        lane_change: lane change asked for: +1 left, -1 right, 0 keep.
        plan: ``(K, 2)`` trajectory the policy planned, in the agent frame at ``made_at``
            (None if the policy reported none).
        reference_plan: ``(K, 2)`` the reference (oracle) plan from the same state, for the
            planning metrics (None if the runner computed none).
    """

    made_at: float
    accel: float
    lane_change: int = 0
    plan: np.ndarray | None = None
    reference_plan: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class AgentFrame:
    """One agent in one frame.

    Attributes:
        alive: the agent takes part in this frame (present and not yet terminated).
        believed_pose: its pose as it believes it (self-localization with noise); None if not alive.
        detections: its own detections, in its true sensor frame; None if not alive or without detectors.
        sent: the messages it broadcast this frame (before the channel).
        received: the reference points it accepted this frame (after channel and receiver); empty for a
            send-only agent, which decodes nothing.
        fused: its fusion output (own frame); None if not alive, without the full pipeline or send-only.
        tracks: its tracks (world frame, believed); None if not alive, without the full pipeline or send-only.
        comm: communication counters of this frame (the ``infos[agent]["comm"]`` dict).
        decision: the decision the last step carried out (None at reset).
    """

    alive: bool
    believed_pose: Pose | None = None
    detections: ObjectSet | None = None
    sent: tuple[RefPtsMessage, ...] = ()
    received: tuple[ReceivedRefPts, ...] = ()
    fused: FusionResult | None = None
    tracks: Tracks | None = None
    comm: Mapping[str, Any] = field(default_factory=dict)
    decision: Decision | None = None

    @property
    def accel(self) -> float:
        """The acceleration command applied during the last step (0 at reset)."""
        return 0.0 if self.decision is None else self.decision.accel


@dataclass(frozen=True, eq=False)
class FrameRecord:
    """Everything one frame produced.

    Attributes:
        index: frame number since reset (0 = the reset frame).
        time: simulation time, s.
        world: ground truth (world frame).
        agents: one :class:`AgentFrame` per possible agent, in ``possible_agents`` order.
        pipeline: ``"full"`` (detectors, V2V, fusion, tracking) or ``"ground_truth"``.
        channel: the channel's report of this frame (None without V2V).
        comm_range_m: communication range, m (None without V2V or without a range limit).
        episode_seed: root seed of the episode (names the episode in the metrics).
    """

    index: int
    time: float
    world: WorldState
    agents: tuple[AgentFrame, ...]
    pipeline: Literal["full", "ground_truth"] = "full"
    channel: ChannelReport | None = None
    comm_range_m: float | None = None
    episode_seed: int = 0
    _derived: dict[Any, Any] = field(default_factory=dict, init=False, repr=False, compare=False)

    def derived(self, key: Any, compute: Callable[[], _T]) -> _T:
        """``compute()``, computed once per record and ``key``: a quantity several consumers derive from this frame.

        The recorders share per-frame derived quantities through this (e.g. the ground truth within
        the evaluation range of an ego, used by the tracking and the detection metrics), instead of
        each recomputing them. ``key`` must name everything the value depends on besides the record;
        the value must not be mutated by its users.
        """
        memo = self._derived
        try:
            return memo[key]
        except KeyError:
            value = memo[key] = compute()
            return value

    def true_pose(self, i: int) -> Pose | None:
        """True pose of agent ``i`` (None when it is not in the simulation)."""
        return self.world.agent_pose(i) if self.world.agent_rows[i] >= 0 else None


__all__ = ["AgentFrame", "Decision", "FrameRecord"]
