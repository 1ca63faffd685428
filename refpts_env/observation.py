"""Observation layout: the ego vector and the padded object table every policy sees.

An agent's observation is a dict of three arrays:

* ``"ego"``: (len(EGO_FEATURES),) float32, the agent's own state *as it knows it*;
* ``"objects"``: (max_objects, len(OBJECT_FEATURES)) float32, what it believes is around
  it (ground truth in the perfect-perception stage, fused tracks otherwise), in its own
  frame (x forward, y left), nearest first, zero-padded;
* ``"mask"``: (max_objects,) int8, 1 where a row is a real object.

Column indices are exposed as ``EGO`` and ``OBJ`` so policies index by name.

:func:`observe` builds one agent's observation from a frame record (a pure function: the
record holds everything it reads).
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
from gymnasium import spaces

from refpts_env.config import check_range
from refpts_env.control import ControlConfig
from refpts_env.frame import FrameRecord
from refpts_env.geometry import wrap_angle
from refpts_env.kernels import observation_kernels
from refpts_env.types import ObjectClass, ObjectSet, Pose

EGO_FEATURES: tuple[str, ...] = (
    "speed",  # m/s
    "accel",  # m/s^2, last applied command
    "lane_index",  # 0 = rightmost
    "num_lanes",
    "lane_width",  # m
    "lateral_offset",  # m from lane centre, + left
    "heading_error",  # rad, yaw minus lane direction
    "dist_to_junction",  # m, clipped to 1000 (1000 = none ahead)
    "speed_limit",  # m/s
    "on_road",  # 0/1
    "length",  # m, the vehicle's own length
    "width",  # m, the vehicle's own width
)
OBJECT_FEATURES: tuple[str, ...] = (
    "x",  # m, forward
    "y",  # m, left
    "vx",  # m/s, absolute velocity expressed in the agent frame
    "vy",
    "length",
    "width",
    "yaw",  # rad, relative to the agent heading
    "score",  # confidence in [0, 1]
    "cls",  # ObjectClass code
    "track_age",  # s since the track/object was first seen (0 for ground truth)
)
EGO = MappingProxyType({n: i for i, n in enumerate(EGO_FEATURES)})
OBJ = MappingProxyType({n: i for i, n in enumerate(OBJECT_FEATURES)})
JUNCTION_NONE = 1000.0
_N_OBJ = len(OBJECT_FEATURES)
_F64 = np.dtype(np.float64)
_empty = np.empty
_PI = float(np.pi)
_TWO_PI = 2.0 * _PI
_FOUR_PI = 2.0 * _TWO_PI
_X, _Y, _VX, _VY, _LEN, _WID, _YAW, _SCORE, _CLS, _AGE = (OBJ[f] for f in OBJECT_FEATURES)
#: Most lanes a road may have in the observation space's bounds (lane index < MAX_LANES).
MAX_LANES = 32


@dataclass(frozen=True)
class ObservationConfig:
    """Observation size.

    Attributes:
        max_objects: rows of the object table (extra objects, farthest first, are dropped).
        range_m: objects farther than this from the agent are left out.
    """

    max_objects: int = 32
    range_m: float = 120.0

    def __post_init__(self) -> None:
        check_range("observation.max_objects", self.max_objects, 1, 1024)
        check_range("observation.range_m", self.range_m, 1.0, 1000.0)


def ego_bounds(control: ControlConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature ``(low, high)`` of the ``"ego"`` vector (float32), finite where the value is bounded by construction.

    Bounded: speed >= 0 (a magnitude); the last applied acceleration within the control limits
    (the env clips every command; unbounded without ``control``); lane index and lane count
    (at most :data:`MAX_LANES` lanes); heading error wrapped to [-pi, pi]; junction distance in
    [0, :data:`JUNCTION_NONE`]; on-road flag in [0, 1]; lengths and widths >= 0. Unbounded above:
    speed, lane width, speed limit (highway-env reports no limit as inf), own length and width;
    unbounded both ways: the lateral offset (an agent leaving the road drifts without limit).
    An agent that is not in the simulation observes zeros, which lie in the bounds.
    """
    inf = np.inf
    b = {
        "speed": (0.0, inf),
        "accel": (-inf, inf) if control is None else (control.accel_min, control.accel_max),
        "lane_index": (0.0, MAX_LANES - 1.0),
        "num_lanes": (0.0, float(MAX_LANES)),
        "lane_width": (0.0, inf),
        "lateral_offset": (-inf, inf),
        "heading_error": (-np.pi, np.pi),
        "dist_to_junction": (0.0, JUNCTION_NONE),
        "speed_limit": (0.0, inf),
        "on_road": (0.0, 1.0),
        "length": (0.0, inf),
        "width": (0.0, inf),
    }
    low, high = np.array([b[f] for f in EGO_FEATURES], np.float64).T
    return low.astype(np.float32), high.astype(np.float32)


def object_bounds(cfg: ObservationConfig, max_age_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-column ``(low, high)`` of one object row (float32), finite where the value is bounded by construction.

    Bounded: position within the observation range (``range_m``: objects farther away are left
    out); relative yaw wrapped to [-pi, pi]; score in [0, 1] (tracks' scores are clipped); class
    code among :class:`~refpts_env.types.ObjectClass`; track age in [0, ``max_age_s``] (a track is
    never older than the episode; unbounded without it); length and width >= 0. Unbounded: the
    velocities, which for tracks are filter estimates, not physical speeds. Padded rows (zeros)
    lie in the bounds.
    """
    inf, r = np.inf, float(cfg.range_m)
    b = {
        "x": (-r, r),
        "y": (-r, r),
        "vx": (-inf, inf),
        "vy": (-inf, inf),
        "length": (0.0, inf),
        "width": (0.0, inf),
        "yaw": (-np.pi, np.pi),
        "score": (0.0, 1.0),
        "cls": (0.0, float(max(ObjectClass))),
        "track_age": (0.0, inf if max_age_s is None else float(max_age_s)),
    }
    low, high = np.array([b[f] for f in OBJECT_FEATURES], np.float64).T
    return low.astype(np.float32), high.astype(np.float32)


def observation_space(
    cfg: ObservationConfig, control: ControlConfig | None = None, max_age_s: float | None = None
) -> spaces.Dict:
    """The (cacheable) gymnasium space of one agent's observation.

    Args:
        cfg: table size and range (the object positions' bounds).
        control: the action interface (bounds the ``accel`` feature); None leaves it unbounded.
        max_age_s: the longest a track can live (the episode length); None leaves it unbounded.

    Bounds are finite only where a value cannot leave them (see :func:`ego_bounds` and
    :func:`object_bounds`); the observation values do not depend on them.
    """
    e_lo, e_hi = ego_bounds(control)
    o_lo, o_hi = object_bounds(cfg, max_age_s)
    shape = (cfg.max_objects, len(OBJECT_FEATURES))
    return spaces.Dict(
        {
            "ego": spaces.Box(e_lo, e_hi, (len(EGO_FEATURES),), np.float32),
            "objects": spaces.Box(
                np.tile(o_lo, (cfg.max_objects, 1)), np.tile(o_hi, (cfg.max_objects, 1)), shape, np.float32
            ),
            "mask": spaces.MultiBinary(cfg.max_objects),
        }
    )


def empty_observation(cfg: ObservationConfig) -> dict[str, np.ndarray]:
    """The all-zero observation (an agent that is no longer in the simulation)."""
    m = cfg.max_objects
    return {
        "ego": np.zeros(len(EGO_FEATURES), np.float32),
        "objects": np.zeros((m, len(OBJECT_FEATURES)), np.float32),
        "mask": np.zeros(m, np.int8),
    }


def ego_vector(record: FrameRecord, i: int) -> np.ndarray:
    """Agent ``i``'s own state (the ``"ego"`` entry); it must be present."""
    world = record.world
    ag = world.agents
    row = int(world.agent_rows[i])
    size = world.size[row]
    # In EGO_FEATURES order, one float32 array made from the list: each item converted to float32 as an item
    # assignment converts it (numpy packs both ways alike), without a dozen item assignments.
    return np.array(
        [
            record.columns().speed[i],  # float(np.hypot(*world.vel[row]))
            record.agents[i].accel,
            ag.lane_index[i],
            ag.num_lanes[i],
            ag.lane_width[i],
            ag.lateral_offset[i],
            ag.heading_error[i],
            min(float(ag.dist_to_junction[i]), JUNCTION_NONE),
            ag.speed_limit[i],
            float(bool(ag.on_road[i])),
            size[0],
            size[1],
        ],
        np.float32,
    )


def object_table(
    cfg: ObservationConfig,
    objects: ObjectSet,
    pose: Pose,
    track_age: np.ndarray | None = None,
    exclude_row: int = -1,
) -> tuple[np.ndarray, np.ndarray]:
    """World-frame objects as the padded table in the frame of ``pose``, nearest first.

    Args:
        cfg: table size and range.
        objects: world-frame objects (tracks, or ground truth as an :class:`ObjectSet`).
        pose: the frame of the table (the agent's believed pose for tracks, true pose for ground truth).
        track_age: (N,) seconds since each object was first seen (None = 0).
        exclude_row: a row to leave out (the agent itself in ground truth).

    Returns:
        ``(table, mask)``: (max_objects, len(OBJECT_FEATURES)) float32 and (max_objects,) int8.
    """
    o = objects
    return _table(cfg, o.pos, o.vel, o.size, o.yaw, o.score, o.cls, pose, track_age, exclude_row)


def _table(
    cfg: ObservationConfig,
    pos: np.ndarray,
    vel: np.ndarray,
    size: np.ndarray,
    yaw: np.ndarray,
    score: np.ndarray | None,
    cls: np.ndarray,
    pose: Pose,
    track_age: np.ndarray | None,
    exclude_row: int,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`object_table` of float64 object arrays (``score`` None: every score 1, as ground truth's)."""
    m = cfg.max_objects
    table = np.zeros((m, _N_OBJ), np.float32)
    mask = np.zeros(m, np.int8)
    if pos.shape[0] == 0:
        return table, mask
    # objects_to_local, unrolled: the same float64 operations in the same order (bit-identical), but
    # the velocity and yaw of the kept rows only, and no intermediate ObjectSet.
    c, s = np.cos(pose.yaw), np.sin(pose.yaw)
    kernels = observation_kernels()
    if kernels is not None and (track_age is None or (type(track_age) is np.ndarray and track_age.dtype == _F64)):
        # The same steps compiled (the transcendental functions stay numpy's); -1: a yaw needs np.mod.
        n = pos.shape[0]
        x, y = _empty(n), _empty(n)
        kernels.to_local(pos, float(pose.x), float(pose.y), float(c), float(s), x, y)
        d = np.hypot(x, y)
        if exclude_row >= 0:
            d[exclude_row] = np.inf
        cv, sv = np.cos(-pose.yaw), np.sin(-pose.yaw)
        has_score, has_age = score is not None, track_age is not None
        k = kernels.fill_table(
            x, y, d, vel, size, yaw, score if has_score else d, cls, track_age if has_age else d,
            has_score, has_age, float(cfg.range_m), float(cv), float(sv), float(pose.yaw), table, mask,
        )  # fmt: skip
        if k >= 0:
            return table, mask
    dx = pos[:, 0] - pose.x
    dy = pos[:, 1] - pose.y
    x = c * dx + s * dy
    y = -s * dx + c * dy
    d = np.hypot(x, y)
    if exclude_row >= 0:
        d[exclude_row] = np.inf
    keep = (d <= cfg.range_m).nonzero()[0]
    keep = keep[d[keep].argsort(kind="stable")][:m]
    k = keep.size
    if k == 0:
        return table, mask
    cv, sv = np.cos(-pose.yaw), np.sin(-pose.yaw)  # rotate_xy(vel, -yaw)
    vel = vel.take(keep, axis=0)
    size = size.take(keep, axis=0)
    rows = table[:k]
    rows[:, _X] = x.take(keep)
    rows[:, _Y] = y.take(keep)
    rows[:, _VX] = cv * vel[:, 0] - sv * vel[:, 1]
    rows[:, _VY] = sv * vel[:, 0] + cv * vel[:, 1]
    rows[:, _LEN] = size[:, 0]
    rows[:, _WID] = size[:, 1]
    rows[:, _YAW] = _wrap_few(yaw.take(keep) - pose.yaw)
    rows[:, _SCORE] = 1.0 if score is None else score.take(keep)
    rows[:, _CLS] = cls.take(keep)
    if track_age is not None:
        rows[:, _AGE] = track_age[keep]
    mask[:k] = 1
    return table, mask


def _wrap_few(a: np.ndarray) -> np.ndarray | list[float]:
    """``wrap_angle(a)`` of the few kept rows, element by element in Python floats (bit-identical).

    ``wrap_angle`` computes ``pi - (b + 2 pi, b or b - 2 pi)`` with ``b = pi - a`` when ``b`` lies in
    ``[-2 pi, 4 pi)`` (else ``pi - mod(b, 2 pi)``, which equals it there); the same double operations
    on Python floats cost less than its numpy calls for a table's worth of rows. An element outside
    the range (a huge, infinite or NaN yaw) sends the whole array to ``wrap_angle``.
    """
    out = []
    for v in a.tolist():
        b = _PI - v
        if not -_TWO_PI <= b < _FOUR_PI:
            return wrap_angle(a)
        out.append(_PI - (b + _TWO_PI if b < 0.0 else (b - _TWO_PI if b >= _TWO_PI else b)))
    return out


def ground_truth_observation(cfg: ObservationConfig, record: FrameRecord, i: int) -> dict[str, np.ndarray]:
    """What agent ``i`` would observe with perfect perception (true frame, every object in range)."""
    world = record.world
    row = int(world.agent_rows[i])
    if row < 0:
        return empty_observation(cfg)
    # The arrays of world.as_objects() (float64, score 1) without building the ObjectSet.
    f64 = np.float64
    table, mask = _table(
        cfg,
        np.asarray(world.pos, f64),
        np.asarray(world.vel, f64),
        np.asarray(world.size, f64),
        np.asarray(world.yaw, f64).reshape(-1),
        None,
        world.cls,
        world.agent_pose(i),
        None,
        row,
    )
    return {"ego": ego_vector(record, i), "objects": table, "mask": mask}


def observe(cfg: ObservationConfig, record: FrameRecord, i: int) -> dict[str, np.ndarray]:
    """Agent ``i``'s observation in ``record``: its fused tracks, or ground truth in the perfect-perception pipeline.

    A send-only agent (``role = "send_only"``) has no tracks: its own state and an empty object table.
    """
    if record.pipeline == "ground_truth":
        return ground_truth_observation(cfg, record, i)
    a = record.agents[i]
    if record.world.agent_rows[i] < 0 or not a.alive:
        return empty_observation(cfg)
    if a.tracks is None:
        return {**empty_observation(cfg), "ego": ego_vector(record, i)}
    table, mask = object_table(cfg, a.tracks.objects, a.believed_pose, a.tracks.age_s)
    return {"ego": ego_vector(record, i), "objects": table, "mask": mask}
