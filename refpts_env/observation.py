"""Observation layout: the ego vector and the padded object table every policy sees.

An agent's observation is a dict of three arrays:

* ``"ego"``: (len(EGO_FEATURES),) float32, the agent's own state *as it knows it*;
* ``"objects"``: (max_objects, len(OBJECT_FEATURES)) float32, what it believes is around
  it (ground truth in the perfect-perception stage, fused tracks otherwise), in its own
  frame (x forward, y left), nearest first, zero-padded;
* ``"mask"``: (max_objects,) int8, 1 where a row is a real object.

Column indices are exposed as ``EGO`` and ``OBJ`` so policies index by name.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
from gymnasium import spaces

from refpts_env.config import check_range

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
