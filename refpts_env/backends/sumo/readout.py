"""SUMO ground truth -> :class:`WorldState` / :class:`AgentStates`: the one place SUMO's conventions are converted.

SUMO reports a vehicle's *front-bumper* centre, a compass angle in degrees (0 = north,
clockwise) and z at ground level; the project uses box centres, yaw counter-clockwise from
+x in radians and the box's centre height. Per-episode integer ids and the static rows
(size, class, agent index) of every departed vehicle live in a :class:`VehicleTable`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from itertools import chain
from operator import itemgetter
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
from refpts_env.kernels import sumo_kernels
from refpts_env.types import AgentStates, ObjectClass

_TWO_PI = 2.0 * math.pi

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
        size: (capacity, 3) the same three as rows (length, width, height).
        cls: (capacity,) int16 :class:`ObjectClass` by integer id.
        agent: (capacity,) agent index by integer id (-1: not an agent).
    """

    def __init__(self, agent_sids: tuple[str, ...], capacity: int = 256) -> None:
        self._agent_sids = agent_sids
        self.ids: dict[str, int] = {}
        self.length = np.zeros(capacity)
        self.width = np.zeros(capacity)
        self.height = np.zeros(capacity)
        self.size = np.zeros((capacity, 3))
        self.cls = np.zeros(capacity, np.int16)
        self.agent = np.full(capacity, -1, np.int64)
        self._layout: _Layout | None = None

    def add(self, sid: str, vt: VType) -> int:
        """Give vehicle ``sid`` (of vType ``vt``) its integer id and row; returns its agent index (-1: none)."""
        iid = self.ids.get(sid)
        if iid is None:
            iid = len(self.ids)
            self.ids[sid] = iid
        if iid >= self.length.shape[0]:
            cap = 2 * self.length.shape[0]
            for name in ("length", "width", "height", "size", "cls", "agent"):
                old = getattr(self, name)
                new = np.full((cap, *old.shape[1:]), -1 if name == "agent" else 0, old.dtype)
                new[: old.shape[0]] = old
                setattr(self, name, new)
        self.length[iid], self.width[iid], self.height[iid], self.cls[iid] = vt.length, vt.width, vt.height, vt.cls
        self.size[iid] = (vt.length, vt.width, vt.height)
        try:
            a = self._agent_sids.index(sid)
        except ValueError:
            a = -1
        self.agent[iid] = a
        self._layout = None  # a row changed: the next frame's layout is rebuilt
        return a

    def layout(self, res: dict[str, dict[int, Any]]) -> _Layout:
        """The row layout of subscription results ``res``: rebuilt only when its vehicle set has changed.

        SUMO returns the results ordered by SUMO id, rows are ordered by integer id; the permutation
        and the static rows depend only on the set of vehicles, which changes at departures and arrivals.
        """
        keys = tuple(res)
        lay = self._layout
        if lay is not None and lay.keys == keys:
            return lay
        n = len(keys)
        iid = np.fromiter(map(self.ids.__getitem__, keys), np.int64, n)
        order = np.argsort(iid, kind="stable")
        ids = iid[order]
        agent = self.agent[ids]
        agent_rows = np.full(len(self._agent_sids), -1, np.int64)
        rows = np.flatnonzero(agent >= 0)
        agent_rows[agent[rows]] = rows
        if n == 0:
            pick: Callable[[list[Any]], Any] = _no_rows
        elif n == 1:
            pick = _one_row
        else:
            pick = itemgetter(*order.tolist())
        lay = _Layout(keys, pick, ids, self.size[ids], self.cls[ids], agent, agent_rows)
        self._layout = lay
        return lay


def _no_rows(vals: list[Any]) -> tuple[Any, ...]:
    return ()


def _one_row(vals: list[Any]) -> tuple[Any, ...]:
    return (vals[0],)


@dataclass(frozen=True, eq=False)
class _Layout:
    """Rows of one vehicle set (see :meth:`VehicleTable.layout`); its arrays are copied before they leave.

    Attributes:
        keys: the SUMO ids in SUMO's order.
        pick: SUMO-ordered values -> the same values in row order.
        ids, size, cls, agent: per row, as in :class:`Boxes`.
        agent_rows: (A,) row of each agent (-1: absent).
    """

    keys: tuple[str, ...]
    pick: Callable[[list[Any]], tuple[Any, ...]]
    ids: np.ndarray
    size: np.ndarray
    cls: np.ndarray
    agent: np.ndarray
    agent_rows: np.ndarray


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
        agent_rows: (A,) row of each agent (-1: absent).
    """

    ids: np.ndarray
    pos: np.ndarray
    yaw: np.ndarray
    vel: np.ndarray
    size: np.ndarray
    cls: np.ndarray
    agent: np.ndarray
    agent_rows: np.ndarray


def read_boxes(res: dict[str, dict[int, Any]], table: VehicleTable) -> Boxes:
    """Convert subscription results (SUMO id -> variables) into :class:`Boxes`."""
    lay = table.layout(res)
    vals = lay.pick(list(res.values()))
    n = len(vals)
    # One C-level pass per variable (map + fromiter), already in row order.
    xyz = np.fromiter(chain.from_iterable(map(_get_pos, vals)), np.float64, 3 * n).reshape(n, 3)
    ang = np.fromiter(map(_get_angle, vals), np.float64, n)
    spd = np.fromiter(map(_get_speed, vals), np.float64, n)
    size = lay.size.copy()
    # SUMO: front-bumper centre, compass degrees (0 = north, clockwise), z at ground.
    kernels = sumo_kernels()
    yaw = np.empty(n)
    if kernels is None or not kernels.compass_to_yaw(ang, yaw):
        yaw = wrap_angle(np.radians(90.0 - ang))
    c, s = np.cos(yaw), np.sin(yaw)
    pos = np.empty((n, 3))
    vel = np.empty((n, 2))
    if kernels is not None:
        kernels.centre_and_velocity(xyz, size, c, s, spd, pos, vel)
    else:
        half_len = 0.5 * size[:, 0]
        np.subtract(xyz[:, 0], half_len * c, out=pos[:, 0])
        np.subtract(xyz[:, 1], half_len * s, out=pos[:, 1])
        np.add(xyz[:, 2], 0.5 * size[:, 2], out=pos[:, 2])
        np.multiply(spd, c, out=vel[:, 0])
        np.multiply(spd, s, out=vel[:, 1])
    return Boxes(
        ids=lay.ids.copy(),
        pos=pos,
        yaw=yaw,
        vel=vel,
        size=size,
        cls=lay.cls.copy(),
        agent=lay.agent.copy(),
        agent_rows=lay.agent_rows.copy(),
    )


_get_pos = itemgetter(POS3D)
_get_angle = itemgetter(ANGLE)
_get_speed = itemgetter(SPEED)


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
    # Python lists for the few agents, made arrays once (numpy's per-element overhead dominated here).
    lane_index = [-1] * n
    num_lanes = [0] * n
    lane_width = [math.nan] * n
    lat = [math.nan] * n
    head = [math.nan] * n
    on_road = [False] * n
    djunc = [math.inf] * n
    vlim = [math.nan] * n
    collided = np.zeros(n, bool)
    present = agent_rows >= 0
    if pending:
        hit = {x for pair in pending for x in pair}
        collided[:] = [sid in hit for sid in agent_sids]
    for a, row in enumerate(agent_rows.tolist()):
        if row < 0:
            continue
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
        # wrap_angle's float branch on a Python float: Python's float % is numpy's mod (fmod, then the sign fix)
        head[a] = math.pi - (math.pi - (yaw.item(row) - lane_heading(info, lane_pos))) % _TWO_PI
    return AgentStates(
        present=present,
        lane_index=np.array(lane_index, np.int64),
        num_lanes=np.array(num_lanes, np.int64),
        lane_width=np.array(lane_width, np.float64),
        lateral_offset=np.array(lat, np.float64),
        heading_error=np.array(head, np.float64),
        on_road=np.array(on_road, bool),
        collided=collided,
        odometer=odometer.copy(),
        dist_to_junction=np.array(djunc, np.float64),
        route_done=route_done.copy(),
        speed_limit=np.array(vlim, np.float64),
    )
