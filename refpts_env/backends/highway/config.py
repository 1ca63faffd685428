"""highway-env backend configuration and scene constants (importing this module does not import highway-env)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from refpts_env.config import ConfigError, check_range

Polygon = tuple[tuple[float, float], ...]

#: Box heights by class, metres (highway-env is 2-D).
CAR_HEIGHT_M = 1.5
TRUCK_HEIGHT_M = 3.5

#: highway-env's intersection geometry: lane width 4 m, right-turn radius 9 m, so a corner's kerb
#: lies within 7 m of (11, 11) and the approach roads span |x| <= 4. These squares keep 3 m clear.
INTERSECTION_BUILDINGS: tuple[Polygon, ...] = tuple(
    ((sx * 7.0, sy * 7.0), (sx * 40.0, sy * 7.0), (sx * 40.0, sy * 40.0), (sx * 7.0, sy * 40.0))
    for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))
)

#: Background driver model name -> highway-env class path (the classes themselves: ``sim.BACKGROUND_TYPES``).
BACKGROUND_PATHS = {
    "idm": "highway_env.vehicle.behavior.IDMVehicle",
    "linear": "highway_env.vehicle.behavior.LinearVehicle",
    "aggressive": "highway_env.vehicle.behavior.AggressiveVehicle",
    "defensive": "highway_env.vehicle.behavior.DefensiveVehicle",
}

#: Intersection approaches: name -> highway-env corner index (its node ``o<k>``).
APPROACHES: dict[str, int] = {"south": 0, "west": 1, "north": 2, "east": 3}
#: Turn -> corner offset of the exit, as highway-env's intersection network builds it.
TURNS: dict[str, int] = {"straight": 2, "left": 1, "right": -1}


@dataclass(frozen=True)
class HighwayEnvConfig:
    """highway-env scene settings (TOML table ``[backend.highway_env]``).

    Attributes:
        scene: ``"highway"`` (straight multi-lane road) or ``"intersection"`` (highway-env's four-way
            junction, one lane per approach, 10 m/s limit).
        lanes_count: highway lanes (highway only).
        vehicles_count: background vehicles: highway, placed before the agents (those an agent would
            spawn into are dropped); intersection, highway-env's ``initial_vehicle_count``.
        vehicles_density: highway-env's density factor (spacing = 1 / density, highway only).
        truck_fraction: share of background vehicles made trucks (longer, wider; IDM still drives them).
        truck_length_m: truck length.
        truck_width_m: truck width.
        other_vehicles_type: background driver model: highway-env's ``IDMVehicle``, ``LinearVehicle``,
            ``AggressiveVehicle`` or ``DefensiveVehicle``.
        road_length_m: highway length.
        speed_limit: highway lane speed limit, m/s.
        spawn_probability: intersection: chance of a new background vehicle per spawn attempt.
        spawn_period_s: intersection: seconds between spawn attempts and clean-ups of vehicles that left
            (highway-env does both once per policy step, 1 s by default).
        spawn_clearance_m: highway: background vehicles closer than this bumper gap to an agent in the
            same lane at reset are removed.
        agent_max_accel: largest acceleration an agent can apply, m/s^2.
        agent_max_decel: largest deceleration an agent can apply (positive), m/s^2.
        background_collisions: detect collisions between background vehicles too (highway-env's
            ``highway-fast`` turns this off); agent collisions are always detected.
        occluders: static occluder polygons in highway-env world coordinates (y down); ``None`` (key
            omitted) = scene default: none on the highway, :data:`INTERSECTION_BUILDINGS` at the
            intersection; ``[]`` = none.
    """

    scene: Literal["highway", "intersection"] = "highway"
    lanes_count: int = 4
    vehicles_count: int = 50
    vehicles_density: float = 1.0
    truck_fraction: float = 0.0
    truck_length_m: float = 12.0
    truck_width_m: float = 2.5
    other_vehicles_type: Literal["idm", "linear", "aggressive", "defensive"] = "idm"
    road_length_m: float = 10000.0
    speed_limit: float = 30.0
    spawn_probability: float = 0.6
    spawn_period_s: float = 1.0
    spawn_clearance_m: float = 10.0
    agent_max_accel: float = 2.6
    agent_max_decel: float = 9.0
    background_collisions: bool = True
    occluders: tuple[Polygon, ...] | None = None

    def __post_init__(self) -> None:
        if self.scene not in ("highway", "intersection"):
            raise ConfigError(f"highway_env.scene must be one of 'highway', 'intersection'; got {self.scene!r}")
        if self.other_vehicles_type not in BACKGROUND_PATHS:
            raise ConfigError(
                f"highway_env.other_vehicles_type must be one of {', '.join(map(repr, BACKGROUND_PATHS))}; "
                f"got {self.other_vehicles_type!r}"
            )
        for name, lo, hi in (("lanes_count", 1, 8), ("vehicles_count", 0, 300)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"highway_env.{name} must be an integer, got {v!r}")
            check_range(f"highway_env.{name}", v, lo, hi)
        check_range("highway_env.vehicles_density", self.vehicles_density, 0.05, 5.0)
        check_range("highway_env.truck_fraction", self.truck_fraction, 0.0, 1.0)
        check_range("highway_env.truck_length_m", self.truck_length_m, 6.0, 20.0)
        check_range("highway_env.truck_width_m", self.truck_width_m, 2.0, 3.5)
        check_range("highway_env.road_length_m", self.road_length_m, 100.0, 1e5)
        check_range("highway_env.speed_limit", self.speed_limit, 0.0, 70.0, lo_open=True)
        check_range("highway_env.spawn_probability", self.spawn_probability, 0.0, 1.0)
        check_range("highway_env.spawn_period_s", self.spawn_period_s, 0.0, 60.0, lo_open=True)
        check_range("highway_env.spawn_clearance_m", self.spawn_clearance_m, 0.0, 500.0)
        check_range("highway_env.agent_max_accel", self.agent_max_accel, 0.0, 15.0, lo_open=True)
        check_range("highway_env.agent_max_decel", self.agent_max_decel, 0.0, 15.0, lo_open=True)
        if not isinstance(self.background_collisions, bool):
            raise ConfigError(
                f"highway_env.background_collisions must be true or false, got {self.background_collisions!r}"
            )
        for k, poly in enumerate(self.occluders or ()):
            arr = np.asarray(poly, dtype=np.float64) if len(poly) else np.zeros((0, 2))
            if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 3 or not np.all(np.isfinite(arr)):
                raise ConfigError(
                    f"highway_env.occluders[{k}] must be a polygon of at least 3 finite [x, y] points, got {poly!r}"
                )


def env_config(cfg: HighwayEnvConfig, n_agents: int, hz: int, policy_hz: float) -> dict[str, Any]:
    """highway-env config dict for ``cfg`` (shared by the backend and the bare baseline)."""
    d: dict[str, Any] = {
        "controlled_vehicles": n_agents,
        "vehicles_count": cfg.vehicles_count,
        "simulation_frequency": hz,
        "policy_frequency": policy_hz,
        "other_vehicles_type": BACKGROUND_PATHS[cfg.other_vehicles_type],
    }
    if cfg.scene == "highway":
        d.update(lanes_count=cfg.lanes_count, vehicles_density=cfg.vehicles_density)
    else:
        d.update(initial_vehicle_count=cfg.vehicles_count, spawn_probability=cfg.spawn_probability)
    return d
