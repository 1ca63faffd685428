"""highway-env ground truth -> :class:`WorldState` / :class:`AgentStates`: the one place its frame is converted.

highway-env's y axis points down the screen and its headings turn clockwise on screen; the
project frame is x east, y north, CCW headings. So ``y -> -y`` and ``yaw = -heading``;
velocities flip the same way. highway-env's lane 0 is the leftmost lane of a road; ours is the
rightmost: ``lane_index = num_lanes - 1 - highway_env_id``. Positions are box centres in both;
``z`` is half the vehicle height (the box centre). Nothing here imports highway-env at module
level: vehicles and lanes are read through their attributes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from refpts_env.backends.highway.config import CAR_HEIGHT_M, TRUCK_HEIGHT_M, Polygon
from refpts_env.geometry import wrap_angle
from refpts_env.types import AgentStates, LaneGeometry, ObjectClass, WorldState

#: Attribute names this backend sets on highway-env vehicle instances (class and agent: by :mod:`.sim`).
ID_ATTR = "_refpts_id"
CLS_ATTR = "_refpts_cls"
AGENT_ATTR = "_refpts_agent"
CRASH_ATTR = "_refpts_crashed"


class VehicleIds:
    """Integer ids of one episode's vehicles, handed out in order of first sight (stored on the vehicle)."""

    def __init__(self) -> None:
        self._next = 0

    def __call__(self, v: Any) -> int:
        """The id of vehicle ``v`` (a new one if it has none yet)."""
        vid = getattr(v, ID_ATTR, None)
        if vid is None:
            vid = self._next
            self._next += 1
            setattr(v, ID_ATTR, vid)
        return vid


def occluders_to_project(polys: Sequence[Polygon]) -> tuple[np.ndarray, ...]:
    """Occluder polygons from highway-env coordinates to the project frame (read-only arrays)."""
    out = tuple(np.asarray(p, dtype=np.float64) * np.array([1.0, -1.0]) for p in polys)
    for o in out:
        o.setflags(write=False)
    return out


def read_world(
    vehicles: Sequence[Any],
    ids: VehicleIds,
    n_agents: int,
    time: float,
    agents: AgentStates,
    occluders: tuple[np.ndarray, ...],
    pairs: list[tuple[int, int]],
) -> WorldState:
    """The road's vehicles as a :class:`WorldState` (``agents`` and collision ``pairs`` given)."""
    n = len(vehicles)
    raw = np.array(
        [(v.position[0], v.position[1], v.heading, v.speed, v.LENGTH, v.WIDTH) for v in vehicles], dtype=np.float64
    ).reshape(n, 6)
    vid = np.fromiter((ids(v) for v in vehicles), np.int64, n)
    cls = np.fromiter((getattr(v, CLS_ATTR, 0) for v in vehicles), np.int16, n)
    agent_of = np.fromiter((getattr(v, AGENT_ATTR, -1) for v in vehicles), np.int64, n)
    height = np.where(cls == ObjectClass.TRUCK, TRUCK_HEIGHT_M, CAR_HEIGHT_M)
    yaw = 0.0 - raw[:, 2]
    out = (yaw > np.pi) | (yaw <= -np.pi)
    if out.any():  # wrap only what needs it: wrap_angle is not exact to the last bit
        yaw[out] = wrap_angle(yaw[out])
    pos = np.column_stack([raw[:, 0], 0.0 - raw[:, 1], 0.5 * height])  # 0.0 - y: no -0.0
    vel = raw[:, 3:4] * np.column_stack([np.cos(yaw), np.sin(yaw)])
    size = np.column_stack([raw[:, 4], raw[:, 5], height])
    is_agent = agent_of >= 0
    agent_rows = np.full(n_agents, -1, np.int64)
    agent_rows[agent_of[is_agent]] = np.flatnonzero(is_agent)
    return WorldState(
        time=time,
        ids=vid,
        cls=cls,
        pos=pos,
        yaw=yaw,
        vel=vel,
        size=size,
        is_agent=is_agent,
        agent_rows=agent_rows,
        agents=agents,
        occluders=occluders,
        collisions=np.array(pairs, dtype=np.int64).reshape(-1, 2),
    )


def read_agents(
    env: Any, agents_v: Sequence[Any | None], intersection: bool, collided: np.ndarray, odometer: np.ndarray
) -> AgentStates:
    """Lane and route state of the agents' vehicles (``None``: removed).

    Args:
        env: the highway-env env (its road network; ``has_arrived`` at the intersection).
        agents_v: per agent its vehicle, or ``None``.
        intersection: the scene is the intersection (junction distance, arrival by route).
        collided: (A,) agents that collided in this step (copied).
        odometer: (A,) distance driven (copied).
    """
    A = len(agents_v)
    f = np.zeros((8, A))  # lane_index, num_lanes, width, lateral, heading_err, dist_junction, speed_limit, present
    flags = np.zeros((2, A), bool)  # on_road, route_done
    f[5] = np.inf
    net = env.road.network
    for i, v in enumerate(agents_v):
        if v is None:
            continue
        lane, (_from, _to, _id) = v.lane, v.lane_index
        long, lat = lane.local_coordinates(v.position)
        n_lanes = len(net.graph[_from][_to])
        f[0, i] = n_lanes - 1 - _id
        f[1, i] = n_lanes
        f[2, i] = lane.width_at(long)
        f[3, i] = 0.0 - lat  # highway-env's lateral axis points right of travel in our frame
        f[4, i] = -lane.local_angle(v.heading, long)
        f[6, i] = np.inf if lane.speed_limit is None else lane.speed_limit
        f[7, i] = 1.0
        flags[0, i] = lane.on_lane(v.position, long, lat)
        if intersection:
            if _from.startswith("o") and _to.startswith("ir"):
                f[5, i] = max(lane.length - long, 0.0)
            elif _from.startswith("ir"):
                f[5, i] = 0.0
            flags[1, i] = env.has_arrived(v)
        else:
            flags[1, i] = long >= lane.length - v.LENGTH
    return AgentStates(
        present=f[7].astype(bool),
        lane_index=f[0].astype(np.int64),
        num_lanes=f[1].astype(np.int64),
        lane_width=f[2],
        lateral_offset=f[3],
        heading_error=wrap_angle(f[4]),
        on_road=flags[0],
        collided=collided.copy(),
        odometer=odometer.copy(),
        dist_to_junction=f[5],
        route_done=flags[1],
        speed_limit=f[6],
    )


def pair_crashes(newly: list[Any], vehicles: Sequence[Any], ids: VehicleIds) -> list[tuple[int, int]]:
    """Pair the vehicles that crashed in this simulation step with the other party (integer id pairs).

    highway-env marks both parties ``crashed`` in the same step but does not record who hit
    whom. Newly crashed vehicles are paired among themselves first, closest pairs first by
    box clearance (centre distance minus half the diagonals); one left over (it hit a vehicle
    that had crashed before) pairs with the closest earlier-crashed vehicle.
    """
    new_ids = {id(v) for v in newly}
    old = [v for v in vehicles if v.crashed and id(v) not in new_ids]
    cand = [*newly, *old]
    pos = np.array([v.position for v in cand]).reshape(-1, 2)
    half_diag = 0.5 * np.array([v.diagonal for v in cand])
    gap = np.hypot(pos[:, None, 0] - pos[None, :, 0], pos[:, None, 1] - pos[None, :, 1])
    gap -= half_diag[:, None] + half_diag[None, :]
    np.fill_diagonal(gap, np.inf)
    m = len(newly)
    out: list[tuple[int, int]] = []
    unpaired = set(range(m))
    sub = gap[:m, :m].copy()
    for flat in np.argsort(sub, axis=None, kind="stable"):
        i, j = divmod(int(flat), m)
        if not np.isfinite(sub[i, j]):
            break
        if i in unpaired and j in unpaired:
            unpaired -= {i, j}
            out.append((i, j))
    for i in sorted(unpaired):
        if len(cand) > m:
            out.append((i, m + int(np.argmin(gap[i, m:]))))
    pairs = []
    for i, j in out:
        a, b = ids(cand[i]), ids(cand[j])
        pairs.append((min(a, b), max(a, b)))
    return pairs


def lane_geometry(network: Any) -> LaneGeometry:
    """Lane centre lines (project frame) and widths of a highway-env road network."""
    from highway_env.road.lane import SineLane, StraightLane

    lines, widths = [], []
    for lane in network.lanes_list():
        straight = isinstance(lane, StraightLane) and not isinstance(lane, SineLane)
        k = 2 if straight else max(2, math.ceil(lane.length / 1.0) + 1)
        s = np.linspace(0.0, lane.length, k)
        pts = np.array([lane.position(si, 0.0) for si in s])
        pts[:, 1] = 0.0 - pts[:, 1]
        lines.append(pts)
        widths.append(float(lane.width_at(0.0)))
    return LaneGeometry(centerlines=tuple(lines), widths=np.array(widths))
