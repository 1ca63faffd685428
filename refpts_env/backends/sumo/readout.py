"""SUMO ground truth -> :class:`WorldState` / :class:`AgentStates`: the one place SUMO's conventions are converted.

SUMO reports a vehicle's *front-bumper* centre, a compass angle in degrees (0 = north,
clockwise) and z at ground level; the project uses box centres, yaw counter-clockwise from
+x in radians and the box's centre height. Per-episode integer ids and the static rows
(size, class, agent index) of every departed vehicle live in a :class:`VehicleTable`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from refpts_env.backends.sumo.connection import (
    ANGLE,
    DISTANCE,
    LANE_ID,
    LANE_INDEX,
    LANEPOS,
    LANEPOS_LAT,
    POS3D,
    SPEED,
)
from refpts_env.backends.sumo.network import LaneInfo, lane_heading
from refpts_env.geometry import wrap_angle
from refpts_env.types import AgentStates, ObjectClass

_VCLASS_TO_CLS: dict[str, ObjectClass] = {
    "passenger": ObjectClass.CAR,
    "private": ObjectClass.CAR,
    "taxi": ObjectClass.CAR,
    "delivery": ObjectClass.CAR,
    "emergency": ObjectClass.CAR,
    "evehicle": ObjectClass.CAR,
    "truck": ObjectClass.TRUCK,
    "trailer": ObjectClass.TRUCK,
    "bus": ObjectClass.BUS,
    "coach": ObjectClass.BUS,
    "motorcycle": ObjectClass.MOTORCYCLE,
    "moped": ObjectClass.MOTORCYCLE,
    "bicycle": ObjectClass.BICYCLE,
    "pedestrian": ObjectClass.PEDESTRIAN,
}


@dataclass(frozen=True)
class VType:
    """Static parameters of a SUMO vType.

    Attributes:
        length: metres.
        width: metres.
        height: metres.
        cls: :class:`ObjectClass` value of its vehicle class.
        accel: maximum acceleration, m/s^2.
        decel: braking limit for commands: the larger of decel and emergencyDecel, m/s^2.
        vmax: maximum speed, m/s.
    """

    length: float
    width: float
    height: float
    cls: int
    accel: float
    decel: float
    vmax: float


def read_vtype(vt: Any, tid: str) -> VType:
    """Read vType ``tid`` through SUMO's vehicletype API ``vt``."""
    return VType(
        length=float(vt.getLength(tid)),
        width=float(vt.getWidth(tid)),
        height=float(vt.getHeight(tid)),
        cls=int(_VCLASS_TO_CLS.get(vt.getVehicleClass(tid), ObjectClass.CAR)),
        accel=float(vt.getAccel(tid)),
        decel=max(float(vt.getDecel(tid)), float(vt.getEmergencyDecel(tid))),
        vmax=float(vt.getMaxSpeed(tid)),
    )


class VehicleTable:
    """Integer ids (in order of departure) and static rows of every vehicle of one episode.

    Args:
        agent_sids: SUMO ids of the connected agents (their index is the agent index).
        capacity: initial rows (doubled as needed).

    Attributes:
        ids: SUMO id -> integer id.
        length, width, height: (capacity,) box size by integer id, metres.
        cls: (capacity,) int16 :class:`ObjectClass` by integer id.
        agent: (capacity,) agent index by integer id (-1: not an agent).
    """

    def __init__(self, agent_sids: tuple[str, ...], capacity: int = 256) -> None:
        self._agent_sids = agent_sids
        self.ids: dict[str, int] = {}
        self.length = np.zeros(capacity)
        self.width = np.zeros(capacity)
        self.height = np.zeros(capacity)
        self.cls = np.zeros(capacity, np.int16)
        self.agent = np.full(capacity, -1, np.int64)

    def add(self, sid: str, vt: VType) -> int:
        """Give vehicle ``sid`` (of vType ``vt``) its integer id and row; returns its agent index (-1: none)."""
        iid = self.ids.get(sid)
        if iid is None:
            iid = len(self.ids)
            self.ids[sid] = iid
        if iid >= self.length.shape[0]:
            cap = 2 * self.length.shape[0]
            for name in ("length", "width", "height", "cls", "agent"):
                old = getattr(self, name)
                new = np.full(cap, -1 if name == "agent" else 0, old.dtype)
                new[: old.shape[0]] = old
                setattr(self, name, new)
        self.length[iid], self.width[iid], self.height[iid], self.cls[iid] = vt.length, vt.width, vt.height, vt.cls
        try:
            a = self._agent_sids.index(sid)
        except ValueError:
            a = -1
        self.agent[iid] = a
        return a


@dataclass(frozen=True, eq=False)
class Boxes:
    """All vehicles of a frame in the project's conventions, rows sorted by integer id.

    Attributes:
        ids: (N,) integer ids.
        pos: (N, 3) box centres.
        yaw: (N,) heading, CCW from +x, radians.
        vel: (N, 2) velocity.
        size: (N, 3) length, width, height.
        cls: (N,) int16 :class:`ObjectClass` values.
        agent: (N,) agent index of the row (-1: not an agent).
    """

    ids: np.ndarray
    pos: np.ndarray
    yaw: np.ndarray
    vel: np.ndarray
    size: np.ndarray
    cls: np.ndarray
    agent: np.ndarray


def read_boxes(res: dict[str, dict[int, Any]], table: VehicleTable) -> Boxes:
    """Convert subscription results (SUMO id -> variables) into :class:`Boxes`."""
    vals = list(res.values())
    n = len(vals)
    idmap = table.ids
    ids = np.fromiter((idmap[k] for k in res), np.int64, n)
    order = np.argsort(ids, kind="stable")
    ids = ids[order]
    xyz = np.array([v[POS3D] for v in vals], dtype=np.float64).reshape(n, 3)[order]
    ang = np.fromiter((v[ANGLE] for v in vals), np.float64, n)[order]
    spd = np.fromiter((v[SPEED] for v in vals), np.float64, n)[order]
    length, width, height = table.length[ids], table.width[ids], table.height[ids]
    # SUMO: front-bumper centre, compass degrees (0 = north, clockwise), z at ground.
    yaw = wrap_angle(np.radians(90.0 - ang))
    c, s = np.cos(yaw), np.sin(yaw)
    pos = np.empty((n, 3))
    pos[:, 0] = xyz[:, 0] - 0.5 * length * c
    pos[:, 1] = xyz[:, 1] - 0.5 * length * s
    pos[:, 2] = xyz[:, 2] + 0.5 * height
    vel = np.stack([spd * c, spd * s], axis=1)
    size = np.stack([length, width, height], axis=1)
    return Boxes(ids=ids, pos=pos, yaw=yaw, vel=vel, size=size, cls=table.cls[ids], agent=table.agent[ids])


def collision_pairs(pending: list[tuple[str, str]], idmap: dict[str, int]) -> np.ndarray:
    """(K, 2) sorted unique integer-id pairs of the collisions SUMO reported (ids it knows only)."""
    if not pending:
        return np.zeros((0, 2), np.int64)
    pairs = {(idmap[a], idmap[b]) for a, b in pending if a in idmap and b in idmap}
    return np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)


def agent_states(
    res: dict[str, dict[int, Any]],
    agent_sids: tuple[str, ...],
    agent_rows: np.ndarray,
    yaw: np.ndarray,
    lanes: dict[str, LaneInfo],
    pending: list[tuple[str, str]],
    odometer: np.ndarray,
    route_done: np.ndarray,
) -> AgentStates:
    """Per-agent lane and route state.

    Args:
        res: subscription results (agents carry the lane variables).
        agent_sids: SUMO ids of the agents.
        agent_rows: (A,) world row of each agent (-1: absent).
        yaw: (N,) world yaw by row (project convention).
        lanes: the network's lane table.
        pending: SUMO id pairs of this step's collisions.
        odometer: (A,) distance driven per agent; updated in place for the present agents.
        route_done: (A,) agents that reached the end of their route (copied).
    """
    n = len(agent_sids)
    lane_index = np.full(n, -1, np.int64)
    num_lanes = np.zeros(n, np.int64)
    lane_width = np.full(n, np.nan)
    lat = np.full(n, np.nan)
    head = np.full(n, np.nan)
    on_road = np.zeros(n, bool)
    djunc = np.full(n, np.inf)
    vlim = np.full(n, np.nan)
    collided = np.zeros(n, bool)
    present = agent_rows >= 0
    if pending:
        hit = {x for pair in pending for x in pair}
        collided[:] = [sid in hit for sid in agent_sids]
    for a in np.flatnonzero(present):
        r = res[agent_sids[a]]
        odometer[a] = r[DISTANCE]
        info = lanes.get(r[LANE_ID])
        if info is None:
            continue
        on_road[a] = True
        lane_index[a] = r[LANE_INDEX]
        num_lanes[a] = info.num_lanes
        lane_width[a] = info.width
        lat[a] = r[LANEPOS_LAT]
        vlim[a] = info.speed
        lane_pos = float(r[LANEPOS])
        if info.junction:
            djunc[a] = 0.0 if info.internal else max(info.length - lane_pos, 0.0)
        head[a] = float(wrap_angle(yaw[agent_rows[a]] - lane_heading(info, lane_pos)))
    return AgentStates(
        present=present,
        lane_index=lane_index,
        num_lanes=num_lanes,
        lane_width=lane_width,
        lateral_offset=lat,
        heading_error=head,
        on_road=on_road,
        collided=collided,
        odometer=odometer.copy(),
        dist_to_junction=djunc,
        route_done=route_done.copy(),
        speed_limit=vlim,
    )
