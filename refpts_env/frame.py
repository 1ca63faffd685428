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
from typing import TYPE_CHECKING, Any, Literal, NamedTuple, TypeVar

import numpy as np

from refpts_env.frozen import frozen_record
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

    @classmethod
    def new(
        cls, made_at: float, accel: float, lane_change: int, plan: np.ndarray | None, reference_plan: np.ndarray | None
    ) -> Decision:
        """``Decision(...)`` of every field, built by :func:`frozen_record` (one per agent and step)."""
        return frozen_record(
            cls, made_at=made_at, accel=accel, lane_change=lane_change, plan=plan, reference_plan=reference_plan
        )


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

    @classmethod
    def new(
        cls,
        alive: bool,
        believed_pose: Pose | None,
        detections: ObjectSet | None,
        sent: tuple[RefPtsMessage, ...],
        received: tuple[ReceivedRefPts, ...],
        fused: FusionResult | None,
        tracks: Tracks | None,
        comm: Mapping[str, Any],
        decision: Decision | None,
    ) -> AgentFrame:
        """``AgentFrame(...)`` of every field, built by :func:`frozen_record` (one per agent and frame)."""
        return frozen_record(
            cls,
            alive=alive,
            believed_pose=believed_pose,
            detections=detections,
            sent=sent,
            received=received,
            fused=fused,
            tracks=tracks,
            comm=comm,
            decision=decision,
        )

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

    @classmethod
    def new(
        cls,
        index: int,
        time: float,
        world: WorldState,
        agents: tuple[AgentFrame, ...],
        pipeline: Literal["full", "ground_truth"],
        channel: ChannelReport | None,
        comm_range_m: float | None,
        episode_seed: int,
    ) -> FrameRecord:
        """``FrameRecord(...)`` of every field, built by :func:`frozen_record` (one per frame)."""
        return frozen_record(
            cls,
            index=index,
            time=time,
            world=world,
            agents=agents,
            pipeline=pipeline,
            channel=channel,
            comm_range_m=comm_range_m,
            episode_seed=episode_seed,
            _derived={},
        )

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

    def columns(self) -> AgentColumns:
        """The world's per-agent state as Python lists (:class:`AgentColumns`), read once per record."""
        # (derived(AgentColumns, ...) inline: read some 25 times per frame, without a closure per read)
        memo = self._derived
        cols = memo.get(AgentColumns)
        if cols is None:
            cols = memo[AgentColumns] = AgentColumns.of(self.world)
        return cols


def _bools(a: np.ndarray) -> list[bool]:
    """``[bool(v) for v in a]``: for a bool array its ``tolist`` (the same values, cheaper)."""
    return a.tolist() if a.dtype == np.bool_ else [bool(v) for v in a]


def _items(a: np.ndarray) -> list[Any]:
    """The items of ``a``: Python ints / floats for int64 / float64 (the same values and arithmetic), else the
    numpy scalars themselves (so ``int()``, ``float()`` and arithmetic on them stay numpy's, errors included)."""
    return a.tolist() if a.dtype == np.float64 or a.dtype == np.int64 else list(a)


class AgentColumns(NamedTuple):
    """Per possible agent, what the infos, rewards, observations and metrics read of a world, as lists.

    Every consumer of a frame reads the same few items of every agent; reading them once per record
    as lists spares a numpy scalar (and a ``np.hypot`` call) per item and consumer. Each entry is
    what ``bool()`` of the array item gives, or the item itself (``rows``, ``lane_index``, ``odometer``,
    ``speed_limit``: see :func:`_items`), so every use computes exactly what it did on the arrays. (A named
    tuple: built once per record, cheaper than a frozen dataclass.)

    Attributes:
        rows: ``world.agent_rows`` (-1: absent).
        present, collided, on_road, route_done: the agents' flags.
        lane_index: the agents' lane indices.
        odometer, speed_limit: the agents' odometers and lane speed limits.
        speed: ``float(np.hypot(*world.vel[rows[i]]))`` for every agent (meaningless where
            ``rows[i] < 0``: read it only for an agent in the world; all 0.0 for an empty world).
    """

    rows: list[Any]
    present: list[bool]
    collided: list[bool]
    on_road: list[bool]
    route_done: list[bool]
    lane_index: list[Any]
    odometer: list[Any]
    speed_limit: list[Any]
    speed: list[float]

    @staticmethod
    def of(world: WorldState) -> AgentColumns:
        """The columns of ``world``."""
        ag, rows = world.agents, world.agent_rows
        if world.vel.shape[0]:
            # One hypot over the agents' rows: the same elementwise values as one call per agent.
            v = world.vel.take(rows, axis=0)
            speed = np.hypot(v[:, 0], v[:, 1]).tolist()
        else:
            speed = [0.0] * rows.shape[0]
        return AgentColumns(
            _items(rows),
            _bools(ag.present),
            _bools(ag.collided),
            _bools(ag.on_road),
            _bools(ag.route_done),
            _items(ag.lane_index),
            _items(ag.odometer),
            _items(ag.speed_limit),
            speed,
        )


__all__ = ["AgentColumns", "AgentFrame", "Decision", "FrameRecord"]
