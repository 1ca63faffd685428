"""Core data types shared by every pipeline stage.

Object sets are structure-of-arrays numpy containers: one array per attribute,
one row per object. Nothing on a hot path holds a Python object per vehicle.
Conventions (see DESIGN.md): SI units, world frame x east / y north / z up,
heading counter-clockwise from +x, positions are box centres, sizes are
length/width/height.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, fields, replace

import numpy as np


class ObjectClass(enum.IntEnum):
    """Object classes, named as in the nuScenes tracking benchmark."""

    CAR = 0
    TRUCK = 1
    BUS = 2
    TRAILER = 3
    MOTORCYCLE = 4
    BICYCLE = 5
    PEDESTRIAN = 6


#: Times (s after the plan is made) of the waypoints of a planned trajectory (the policy interface's plan format).
PLAN_TIMES: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)

#: nuScenes class names indexed by :class:`ObjectClass` value.
CLASS_NAMES: tuple[str, ...] = tuple(c.name.lower() for c in ObjectClass)


def _as(a: object, shape_tail: tuple[int, ...], dtype: type | np.dtype) -> np.ndarray:
    arr = np.asarray(a, dtype=dtype)
    if arr.ndim == 0 or arr.shape[1:] != shape_tail:
        raise ValueError(f"expected shape (N, {', '.join(map(str, shape_tail))}), got {arr.shape}")
    return arr


@dataclass(frozen=True, eq=False)
class ObjectSet:
    """A set of objects (detections, reference points or fused points) in one frame.

    Attributes:
        pos: (N, 3) box centres.
        vel: (N, 2) planar velocity, same frame as ``pos``.
        size: (N, 3) length, width, height.
        yaw: (N,) heading, CCW from the frame's +x.
        score: (N,) confidence in [0, 1].
        cls: (N,) :class:`ObjectClass` codes (int16).
        query: optional (N, D) float32 feature queries (homogeneous senders only).
        gt_id: (N,) ground-truth id of the object a row came from, -1 for a false
            alarm. Only detectors and metrics may read it: fusion, tracking and
            planning must not (DESIGN.md: "nothing but the metrics sees
            ground-truth identities"). The codec never transmits it.
        source: (N,) int16 index of the agent that produced the row (-1 unknown).
        age: (N,) float seconds since the row was measured (0 = this frame).
    """

    pos: np.ndarray
    vel: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    score: np.ndarray
    cls: np.ndarray
    query: np.ndarray | None = None
    gt_id: np.ndarray = field(default=None)  # type: ignore[assignment]
    source: np.ndarray = field(default=None)  # type: ignore[assignment]
    age: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        pos = _as(self.pos, (3,), np.float64)
        n = pos.shape[0]
        object.__setattr__(self, "pos", pos)
        object.__setattr__(self, "vel", _as(self.vel, (2,), np.float64))
        object.__setattr__(self, "size", _as(self.size, (3,), np.float64))
        object.__setattr__(self, "yaw", np.asarray(self.yaw, dtype=np.float64).reshape(-1))
        object.__setattr__(self, "score", np.asarray(self.score, dtype=np.float64).reshape(-1))
        object.__setattr__(self, "cls", np.asarray(self.cls, dtype=np.int16).reshape(-1))
        for name, fill, dt in (("gt_id", -1, np.int64), ("source", -1, np.int16), ("age", 0.0, np.float64)):
            v = getattr(self, name)
            arr = np.full(n, fill, dtype=dt) if v is None else np.asarray(v, dtype=dt).reshape(-1)
            object.__setattr__(self, name, arr)
        if self.query is not None:
            q = np.asarray(self.query, dtype=np.float32)
            if q.ndim != 2 or q.shape[0] != n:
                raise ValueError(f"query must be (N, D) with N={n}, got {q.shape}")
            object.__setattr__(self, "query", q)
        for f in fields(self):
            v = getattr(self, f.name)
            if v is not None and v.shape[0] != n:
                raise ValueError(f"ObjectSet.{f.name} has {v.shape[0]} rows, pos has {n}")

    def __len__(self) -> int:
        return int(self.pos.shape[0])

    @staticmethod
    def from_canonical(arrays: dict[str, np.ndarray | None]) -> ObjectSet:
        """Build from arrays that are already canonical, without copies or checks.

        For hot paths only: the caller guarantees every field of :class:`ObjectSet` is present,
        has the canonical dtype (float64 ``pos``/``vel``/``size``/``yaw``/``score``/``age``, int16
        ``cls``/``source``, int64 ``gt_id``, float32 ``query`` or None) and the same number of
        rows. Re-validating arrays that came out of a valid set costs more than the operation.
        """
        obj = object.__new__(ObjectSet)
        # The instance state a frozen dataclass's __init__ leaves, written straight into the instance
        # dict (one store per field instead of one object.__setattr__ call each); a missing field raises.
        state = obj.__dict__
        for name in _FIELD_NAMES:
            state[name] = arrays[name]
        return obj

    def updated(self, **changes: np.ndarray | None) -> ObjectSet:
        """A copy with some attributes replaced by canonical arrays of the same length (no checks).

        The fast sibling of :meth:`with_` for hot paths; see :meth:`from_canonical` for what the
        caller guarantees.
        """
        for name in changes:
            if name not in _FIELD_SET:
                raise TypeError(f"ObjectSet has no field {name!r}; fields: {', '.join(_FIELD_NAMES)}")
        obj = object.__new__(ObjectSet)
        state = obj.__dict__
        state.update(self.__dict__)
        state.update(changes)
        return obj

    def take(self, idx: np.ndarray) -> ObjectSet:
        """Rows ``idx`` (an integer index array) as a new set, without re-validation.

        ``take`` along axis 0 copies the same rows as fancy indexing, several times faster for
        2-D attributes.
        """
        # from_canonical's instance state, written straight from this set's (no intermediate dict, no getattr).
        src = self.__dict__
        obj = object.__new__(ObjectSet)
        state = obj.__dict__
        for name in _FIELD_NAMES:
            v = src[name]
            state[name] = None if v is None else v.take(idx, axis=0)
        return obj

    @classmethod
    def empty(cls, query_dim: int | None = None) -> ObjectSet:
        """An empty set (optionally with a (0, D) query array)."""
        return cls(
            pos=np.zeros((0, 3)),
            vel=np.zeros((0, 2)),
            size=np.zeros((0, 3)),
            yaw=np.zeros(0),
            score=np.zeros(0),
            cls=np.zeros(0, np.int16),
            query=None if query_dim is None else np.zeros((0, query_dim), np.float32),
        )

    def select(self, idx: np.ndarray) -> ObjectSet:
        """Rows ``idx`` (an index or boolean array) as a new set."""
        idx = np.asarray(idx)
        if idx.ndim != 1 or (idx.dtype == bool and idx.shape[0] != len(self)):
            raise ValueError(f"select needs a 1-D index or a boolean mask of {len(self)} rows, got {idx.shape}")
        if idx.dtype == bool:
            idx = idx.nonzero()[0]
        if idx.dtype.kind in "iu":  # the same rows as fancy indexing (negative indices too), several times faster
            return self.take(idx)
        kw = {n: (None if getattr(self, n) is None else getattr(self, n)[idx]) for n in _FIELD_NAMES}
        return ObjectSet.from_canonical(kw)  # (other index types: numpy's indexing decides, and its errors)

    def with_(self, **changes: object) -> ObjectSet:
        """A copy with some attributes replaced."""
        return replace(self, **changes)

    @staticmethod
    def concat(sets: list[ObjectSet]) -> ObjectSet:
        """Concatenate sets; queries are kept only if every set has them (and agree on D)."""
        if not sets:
            return ObjectSet.empty()
        has_q = all(s.query is not None for s in sets) and len({s.query.shape[1] for s in sets}) == 1  # type: ignore[union-attr]
        kw: dict[str, np.ndarray | None] = {}
        for name in _FIELD_NAMES:
            if name == "query":
                kw["query"] = np.concatenate([s.query for s in sets]) if has_q else None  # type: ignore[misc]
            else:
                kw[name] = np.concatenate([getattr(s, name) for s in sets])
        return ObjectSet.from_canonical(kw)


_FIELD_NAMES: tuple[str, ...] = tuple(f.name for f in fields(ObjectSet))
_FIELD_SET: frozenset[str] = frozenset(_FIELD_NAMES)


@dataclass(frozen=True, eq=False)
class Pose:
    """A planar pose: position of the box centre and heading (CCW from +x)."""

    x: float
    y: float
    yaw: float
    z: float = 0.0


@dataclass(frozen=True, eq=False)
class AgentStates:
    """Per connected agent state the backend knows, one row per ``possible_agents`` entry.

    Attributes:
        present: (A,) agent currently exists in the simulation.
        lane_index: (A,) lane index on its current road, 0 = rightmost.
        num_lanes: (A,) lanes on its current road.
        lane_width: (A,) metres.
        lateral_offset: (A,) offset from its lane centre, + to the left, metres.
        heading_error: (A,) yaw minus lane direction, radians in (-pi, pi].
        on_road: (A,) whether the vehicle is on a drivable lane.
        collided: (A,) collided during the last ``step``.
        odometer: (A,) metres driven since reset.
        dist_to_junction: (A,) metres to the next junction/stop line along the route (inf if none).
        route_done: (A,) reached the end of its route.
        speed_limit: (A,) m/s on the current lane.
    """

    present: np.ndarray
    lane_index: np.ndarray
    num_lanes: np.ndarray
    lane_width: np.ndarray
    lateral_offset: np.ndarray
    heading_error: np.ndarray
    on_road: np.ndarray
    collided: np.ndarray
    odometer: np.ndarray
    dist_to_junction: np.ndarray
    route_done: np.ndarray
    speed_limit: np.ndarray


@dataclass(frozen=True, eq=False)
class WorldState:
    """Ground truth of one simulation instant, in the world frame.

    Attributes:
        time: simulation time, seconds since reset.
        ids: (N,) stable integer object ids (unique over an episode).
        cls: (N,) :class:`ObjectClass` codes.
        pos: (N, 3) box centres.
        yaw: (N,) heading, CCW from +x (east).
        vel: (N, 2) world-frame velocity.
        size: (N, 3) length, width, height.
        is_agent: (N,) row belongs to a connected (controlled) agent.
        agent_rows: (A,) row of each possible agent in the object arrays, -1 if absent.
        agents: per-agent road state.
        occluders: static occluder polygons (each (M, 2), world frame).
        collisions: (K, 2) pairs of object ids that collided during the last step.
    """

    time: float
    ids: np.ndarray
    cls: np.ndarray
    pos: np.ndarray
    yaw: np.ndarray
    vel: np.ndarray
    size: np.ndarray
    is_agent: np.ndarray
    agent_rows: np.ndarray
    agents: AgentStates
    occluders: tuple[np.ndarray, ...] = ()
    collisions: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def agent_pose(self, a: int) -> Pose:
        """True pose of possible agent ``a`` (it must be present)."""
        r = int(self.agent_rows[a])
        if r < 0:
            raise KeyError(f"agent {a} is not present")
        return Pose(float(self.pos[r, 0]), float(self.pos[r, 1]), float(self.yaw[r]), float(self.pos[r, 2]))

    def as_objects(self) -> ObjectSet:
        """Ground truth as an :class:`ObjectSet` (score 1, ``gt_id`` = ids)."""
        n = len(self)
        return ObjectSet(
            pos=self.pos, vel=self.vel, size=self.size, yaw=self.yaw, score=np.ones(n), cls=self.cls, gt_id=self.ids
        )


@dataclass(frozen=True, eq=False)
class LaneGeometry:
    """Static road description for rendering and maps.

    Attributes:
        centerlines: lane centre polylines, each (K, 2) world frame.
        widths: (L,) lane widths in metres.
    """

    centerlines: tuple[np.ndarray, ...]
    widths: np.ndarray
