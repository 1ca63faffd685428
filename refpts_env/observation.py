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
from refpts_env.frame import FrameRecord
from refpts_env.geometry import objects_to_local
from refpts_env.types import ObjectSet, Pose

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


def observation_space(cfg: ObservationConfig) -> spaces.Dict:
    """The (cacheable) gymnasium space of one agent's observation."""
    return spaces.Dict(
        {
            "ego": spaces.Box(-np.inf, np.inf, (len(EGO_FEATURES),), np.float32),
            "objects": spaces.Box(-np.inf, np.inf, (cfg.max_objects, len(OBJECT_FEATURES)), np.float32),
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
    ego = np.zeros(len(EGO_FEATURES), np.float32)
    ego[EGO["speed"]] = float(np.hypot(*world.vel[row]))
    ego[EGO["accel"]] = record.agents[i].accel
    ego[EGO["lane_index"]] = ag.lane_index[i]
    ego[EGO["num_lanes"]] = ag.num_lanes[i]
    ego[EGO["lane_width"]] = ag.lane_width[i]
    ego[EGO["lateral_offset"]] = ag.lateral_offset[i]
    ego[EGO["heading_error"]] = ag.heading_error[i]
    ego[EGO["dist_to_junction"]] = min(float(ag.dist_to_junction[i]), JUNCTION_NONE)
    ego[EGO["speed_limit"]] = ag.speed_limit[i]
    ego[EGO["on_road"]] = float(bool(ag.on_road[i]))
    ego[EGO["length"]] = world.size[row, 0]
    ego[EGO["width"]] = world.size[row, 1]
    return ego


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
    m = cfg.max_objects
    table = np.zeros((m, len(OBJECT_FEATURES)), np.float32)
    mask = np.zeros(m, np.int8)
    if len(objects) == 0:
        return table, mask
    local = objects_to_local(objects, pose)
    d = np.hypot(local.pos[:, 0], local.pos[:, 1])
    if exclude_row >= 0:
        d[exclude_row] = np.inf
    keep = np.flatnonzero(d <= cfg.range_m)
    keep = keep[np.argsort(d[keep], kind="stable")][:m]
    k = keep.size
    table[:k, OBJ["x"]] = local.pos[keep, 0]
    table[:k, OBJ["y"]] = local.pos[keep, 1]
    table[:k, OBJ["vx"]] = local.vel[keep, 0]
    table[:k, OBJ["vy"]] = local.vel[keep, 1]
    table[:k, OBJ["length"]] = objects.size[keep, 0]
    table[:k, OBJ["width"]] = objects.size[keep, 1]
    table[:k, OBJ["yaw"]] = local.yaw[keep]
    table[:k, OBJ["score"]] = objects.score[keep]
    table[:k, OBJ["cls"]] = objects.cls[keep]
    if track_age is not None:
        table[:k, OBJ["track_age"]] = track_age[keep]
    mask[:k] = 1
    return table, mask


def ground_truth_observation(cfg: ObservationConfig, record: FrameRecord, i: int) -> dict[str, np.ndarray]:
    """What agent ``i`` would observe with perfect perception (true frame, every object in range)."""
    world = record.world
    row = int(world.agent_rows[i])
    if row < 0:
        return empty_observation(cfg)
    table, mask = object_table(cfg, world.as_objects(), world.agent_pose(i), None, exclude_row=row)
    return {"ego": ego_vector(record, i), "objects": table, "mask": mask}


def observe(cfg: ObservationConfig, record: FrameRecord, i: int) -> dict[str, np.ndarray]:
    """Agent ``i``'s observation in ``record``: its fused tracks, or ground truth in the perfect-perception pipeline."""
    if record.pipeline == "ground_truth":
        return ground_truth_observation(cfg, record, i)
    a = record.agents[i]
    if record.world.agent_rows[i] < 0 or a.tracks is None:
        return empty_observation(cfg)
    table, mask = object_table(cfg, a.tracks.objects, a.believed_pose, a.tracks.age_s)
    return {"ego": ego_vector(record, i), "objects": table, "mask": mask}
