"""SUMO backend configuration: frozen dataclasses validated on construction, without touching the file system.

Importing this module imports neither SUMO nor its Python bindings, so scenarios can be
loaded and validated on a machine without SUMO. Checks that need the network files (does
the network exist, are the routes, lanes and vTypes known) run when the backend is built.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from refpts_env.config import ConfigError, check_choice, check_range

_DEPART_LANES = ("random", "free", "best", "allowed", "first")
_DEPART_SPEEDS = ("desired", "max", "avg", "random", "speedLimit", "last")
_VTYPES = ("car", "truck", "bus")


def _check_id(name: str, value: str) -> None:
    if not value or not value.replace("_", "").replace("-", "").isalnum():
        raise ConfigError(f"{name} must be a non-empty identifier (letters, digits, _ or -), got {value!r}")


@dataclass(frozen=True)
class FlowSpec:
    """Background traffic entering on one route, as a seeded Poisson process.

    Attributes:
        route: route id of the network.
        veh_per_hour: mean arrival rate (before ``SumoConfig.traffic_scale``).
        prefill_per_km: vehicles placed at random free positions along the whole route at
            time 0, so the road is populated without a long warm-up.
        depart_lane: SUMO ``departLane`` keyword.
        depart_speed: SUMO ``departSpeed`` keyword.
    """

    route: str
    veh_per_hour: float = 1000.0
    prefill_per_km: float = 0.0
    depart_lane: str = "best"
    depart_speed: str = "max"

    def __post_init__(self) -> None:
        _check_id("flows.route", self.route)
        check_range("flows.veh_per_hour", self.veh_per_hour, 0.0, 20000.0)
        check_range("flows.prefill_per_km", self.prefill_per_km, 0.0, 400.0)
        check_choice("flows.depart_lane", self.depart_lane, _DEPART_LANES)
        check_choice("flows.depart_speed", self.depart_speed, _DEPART_SPEEDS)


@dataclass(frozen=True)
class ScriptedVehicle:
    """A non-connected vehicle with a scripted behaviour (e.g. a stopped car, a truck that swerves late).

    It is inserted with the agents after the warm-up. SUMO keeps it collision-free
    (car following stays on) unless ``stop`` or ``ignore_target`` is set, but it never
    changes lane on its own; a lane change to ``target_lane`` fires once, at
    ``lane_change_at_s`` after the agents are placed, or as soon as its bumper gap to
    vehicle ``lane_change_near`` (a scripted id or agent name) falls to
    ``lane_change_gap_m``, whichever comes first.

    ``ignore_target`` makes a late cut-out possible: while vehicle ``lane_change_near`` is
    its leader, the vehicle holds ``speed`` with SUMO's safe-speed checks off (a driver who
    has not noticed the obstacle and swerves at the last moment instead of braking); behind
    any other leader, and once its lane change is done, SUMO's car following applies. Per-episode
    variation: ``position_jitter_m`` and ``lane_change_gap_jitter_m`` shift the insertion
    position and the trigger gap by uniform draws in ``[-jitter, +jitter]`` from the
    backend's seeded ``"scripted"`` stream (same seed, same draws).

    Attributes:
        id: unique name.
        vtype: ``"car"``, ``"truck"`` or ``"bus"``.
        route: route id of the network.
        lane: lane index at insertion, 0 = rightmost.
        position_m: front-bumper distance along the route at insertion, metres.
        speed: initial (and desired) speed, m/s.
        stop: stand still for the whole episode.
        lane_change_at_s: time trigger, seconds after placement (negative: none).
        lane_change_near: id of the vehicle the distance trigger watches ("" = none).
        lane_change_gap_m: bumper-gap threshold of the distance trigger, metres.
        target_lane: lane index to change to (-1: no lane change).
        ignore_target: do not brake for ``lane_change_near`` before the lane change.
        lane_change_speed_lat: lateral speed of its lane change, m/s (0: the global
            ``lanechange_duration_s``); e.g. 3.5 m/s moves a 3.5 m lane in 1 s.
        position_jitter_m: half width of the uniform per-episode shift of ``position_m``.
        lane_change_gap_jitter_m: half width of the uniform per-episode shift of
            ``lane_change_gap_m`` (the shifted gap is floored at 0.5 m).
    """

    id: str
    vtype: Literal["car", "truck", "bus"] = "car"
    route: str = ""
    lane: int = 0
    position_m: float = 0.0
    speed: float = 0.0
    stop: bool = False
    lane_change_at_s: float = -1.0
    lane_change_near: str = ""
    lane_change_gap_m: float = 0.0
    target_lane: int = -1
    ignore_target: bool = False
    lane_change_speed_lat: float = 0.0
    position_jitter_m: float = 0.0
    lane_change_gap_jitter_m: float = 0.0

    def __post_init__(self) -> None:
        _check_id("scripted.id", self.id)
        check_choice("scripted.vtype", self.vtype, _VTYPES)
        _check_id("scripted.route", self.route)
        check_range("scripted.lane", self.lane, 0, 16)
        check_range("scripted.position_m", self.position_m, 0.0, 1e5)
        check_range("scripted.speed", self.speed, 0.0, 70.0)
        check_range("scripted.lane_change_at_s", self.lane_change_at_s, -1.0, 1e5)
        check_range("scripted.lane_change_gap_m", self.lane_change_gap_m, 0.0, 1e4)
        check_range("scripted.target_lane", self.target_lane, -1, 16)
        check_range("scripted.lane_change_speed_lat", self.lane_change_speed_lat, 0.0, 10.0)
        check_range("scripted.position_jitter_m", self.position_jitter_m, 0.0, 1e3)
        check_range("scripted.lane_change_gap_jitter_m", self.lane_change_gap_jitter_m, 0.0, 1e3)
        if self.position_jitter_m > self.position_m:
            raise ConfigError(
                f"scripted.position_jitter_m must be in [0, position_m = {self.position_m:g}] ({self.id})"
            )
        if self.lane_change_gap_jitter_m > 0.0 and not self.lane_change_near:
            raise ConfigError(f"scripted.lane_change_gap_jitter_m needs lane_change_near ({self.id})")
        if self.ignore_target and (self.stop or not self.lane_change_near):
            raise ConfigError(f"scripted.ignore_target needs lane_change_near and stop = false ({self.id})")
        triggered = self.lane_change_at_s >= 0.0 or bool(self.lane_change_near)
        if triggered and self.target_lane < 0:
            raise ConfigError(f"scripted.target_lane must be in [0, 16] when a lane change trigger is set ({self.id})")
        if self.lane_change_near and self.lane_change_gap_m <= 0.0:
            raise ConfigError(f"scripted.lane_change_gap_m must be in (0, 1e4] with lane_change_near ({self.id})")
        if self.target_lane >= 0 and not triggered:
            raise ConfigError(f"scripted.target_lane needs lane_change_at_s >= 0 or lane_change_near ({self.id})")


@dataclass(frozen=True)
class SumoConfig:
    """SUMO backend configuration (TOML table ``[backend.sumo]``).

    Attributes:
        network: name of a folder under ``scenarios/networks/`` (its existence is checked when
            the backend is built, by :func:`~refpts_env.backends.sumo.network.load_network`).
        connection: ``"libsumo"`` (fast, one live simulation per process) or ``"traci"``
            (sockets, several per process, about 40x the cost per call).
        flows: background traffic per route.
        traffic_scale: multiplies every flow and prefill (SUMO ``--scale``).
        truck_fraction: share of background vehicles that are trucks.
        bus_fraction: share of background vehicles that are buses.
        warmup_s: seconds of background traffic before the agents are placed.
        collision_action: SUMO ``--collision.action``; ``"warn"`` keeps the vehicles so
            the env sees the collision and removes crashed agents itself.
        collision_mingap_factor: share of minGap that counts as collision (0: only contact).
        spawn_clearance_m: background vehicles closer than this ahead of / behind a spawn
            point on its lane are removed before the insertion, metres.
        lanechange_duration_s: duration of a lane change manoeuvre (0 = instantaneous).
        occluders: static polygons (buildings, walls) in SUMO world coordinates.
        scripted: scripted non-connected vehicles.
        extra_args: extra SUMO command-line arguments.
    """

    network: str = "highway"
    connection: Literal["libsumo", "traci"] = "libsumo"
    flows: tuple[FlowSpec, ...] = ()
    traffic_scale: float = 1.0
    truck_fraction: float = 0.15
    bus_fraction: float = 0.0
    warmup_s: float = 30.0
    collision_action: Literal["warn", "remove", "none"] = "warn"
    collision_mingap_factor: float = 0.0
    spawn_clearance_m: float = 25.0
    lanechange_duration_s: float = 2.0
    occluders: tuple[tuple[tuple[float, float], ...], ...] = ()
    scripted: tuple[ScriptedVehicle, ...] = ()
    extra_args: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        # Only the name's form here: whether the network exists is checked where the backend is built.
        _check_id("backend.sumo.network", self.network)
        check_choice("backend.sumo.connection", self.connection, ("libsumo", "traci"))
        check_range("backend.sumo.traffic_scale", self.traffic_scale, 0.0, 10.0)
        check_range("backend.sumo.truck_fraction", self.truck_fraction, 0.0, 1.0)
        check_range("backend.sumo.bus_fraction", self.bus_fraction, 0.0, 1.0)
        if self.truck_fraction + self.bus_fraction > 1.0:
            raise ConfigError("backend.sumo.truck_fraction + bus_fraction must be in [0, 1]")
        check_range("backend.sumo.warmup_s", self.warmup_s, 0.0, 3600.0)
        check_choice("backend.sumo.collision_action", self.collision_action, ("warn", "remove", "none"))
        check_range("backend.sumo.collision_mingap_factor", self.collision_mingap_factor, 0.0, 1.0)
        check_range("backend.sumo.spawn_clearance_m", self.spawn_clearance_m, 0.0, 500.0)
        check_range("backend.sumo.lanechange_duration_s", self.lanechange_duration_s, 0.0, 10.0)
        for i, poly in enumerate(self.occluders):
            pts = np.asarray(poly, dtype=np.float64)
            if pts.ndim != 2 or pts.shape[0] < 3 or pts.shape[1] != 2 or not np.all(np.isfinite(pts)):
                raise ConfigError(f"backend.sumo.occluders[{i}] must be >= 3 finite (x, y) vertices")
            x, y = pts[:, 0], pts[:, 1]
            if abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))) < 1e-9:
                raise ConfigError(f"backend.sumo.occluders[{i}] has zero area")
        ids = [s.id for s in self.scripted]
        if len(set(ids)) != len(ids):
            raise ConfigError(f"backend.sumo.scripted ids must be unique, got {ids}")
        for a in self.extra_args:
            if not isinstance(a, str) or not a:
                raise ConfigError(f"backend.sumo.extra_args must be non-empty strings, got {a!r}")
