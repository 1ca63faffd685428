"""Per-agent reward, terminations and their inputs, as pure functions of two frame records.

``reward = progress * (metres advanced / (speed limit * frame dt)) + collision (if it collided)
+ offroad (if it left the road) - comfort * (accel / accel_scale)^2 - jerk * (jerk / jerk_scale)^2``.

An agent *collides* when the backend reports a collision, or when it vanished from the
simulation without finishing its route; it is *off road* when present and not on a drivable
lane; it *terminates* on a collision, off road or at the end of its route.
"""

from __future__ import annotations

from dataclasses import dataclass

from refpts_env.config import check_range
from refpts_env.frame import FrameRecord
from refpts_env.frozen import frozen_record


@dataclass(frozen=True)
class RewardConfig:
    """Per-agent reward weights and normalisers (see the module docstring for the formula).

    Attributes:
        progress: weight of the normalised progress (1 = driving at the speed limit all frame).
        collision: reward of a collision (negative).
        offroad: reward of leaving the road (negative).
        comfort: weight of the squared normalised acceleration.
        jerk: weight of the squared normalised jerk.
        accel_scale: acceleration that costs ``comfort`` per frame, m/s^2.
        jerk_scale: jerk that costs ``jerk`` per frame, m/s^3.
    """

    progress: float = 1.0
    collision: float = -20.0
    offroad: float = -10.0
    comfort: float = 0.05
    jerk: float = 0.02
    accel_scale: float = 3.0
    jerk_scale: float = 10.0

    def __post_init__(self) -> None:
        check_range("reward.progress", self.progress, 0.0, 100.0)
        check_range("reward.collision", self.collision, -1e4, 0.0)
        check_range("reward.offroad", self.offroad, -1e4, 0.0)
        check_range("reward.comfort", self.comfort, 0.0, 100.0)
        check_range("reward.jerk", self.jerk, 0.0, 100.0)
        check_range("reward.accel_scale", self.accel_scale, 0.0, 100.0, lo_open=True)
        check_range("reward.jerk_scale", self.jerk_scale, 0.0, 1000.0, lo_open=True)


@dataclass(frozen=True, eq=False)
class Outcome:
    """What happened to one agent in one step (the inputs of its reward and termination).

    Attributes:
        present: the agent is still in the simulation.
        collided: it collided (or vanished without finishing its route).
        offroad: it is present and off any drivable lane.
        route_done: it reached the end of its route.
        progress_m: metres advanced during the step.
    """

    present: bool
    collided: bool
    offroad: bool
    route_done: bool
    progress_m: float

    @property
    def terminated(self) -> bool:
        """The agent's episode ends (collision, off road, or route done)."""
        return self.collided or self.offroad or self.route_done


def outcome(prev: FrameRecord, cur: FrameRecord, i: int) -> Outcome:
    """Agent ``i``'s outcome of the step from ``prev`` to ``cur``."""
    col = cur.columns()
    present = col.present[i]
    # SUMO removes a vehicle at the end of its route: gone *and* arrived is not a crash.
    done_route = col.route_done[i]
    collided = col.collided[i] or not (present or done_route)
    offroad = present and not col.on_road[i]
    progress = float(col.odometer[i] - float(prev.columns().odometer[i])) if present else 0.0
    # (Outcome(...) of every field, in their order: a frozen dataclass without __post_init__, one per agent and step)
    return frozen_record(
        Outcome, present=present, collided=collided, offroad=offroad, route_done=done_route, progress_m=progress
    )


def reward(cfg: RewardConfig, frame_dt: float, prev: FrameRecord, cur: FrameRecord, i: int, out: Outcome) -> float:
    """Agent ``i``'s reward for the step from ``prev`` to ``cur`` (``out`` = :func:`outcome` of it)."""
    vref = max(float(cur.columns().speed_limit[i]) if out.present else 1.0, 1.0) * frame_dt
    accel = cur.agents[i].accel
    jerk = (accel - prev.agents[i].accel) / frame_dt
    return float(
        cfg.progress * out.progress_m / vref
        + (cfg.collision if out.collided else 0.0)
        + (cfg.offroad if out.offroad else 0.0)
        - cfg.comfort * (accel / cfg.accel_scale) ** 2
        - cfg.jerk * (jerk / cfg.jerk_scale) ** 2
    )


__all__ = ["Outcome", "RewardConfig", "outcome", "reward"]
