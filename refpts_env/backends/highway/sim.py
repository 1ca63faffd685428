"""highway-env subclasses: our commanded vehicles and the scene builders (imported lazily: it pulls in highway-env).

Everything here speaks highway-env's own frame (y down the screen, lane ids growing to the
right of travel); conversion to the project frame happens in :mod:`.readout` only. Vehicles
are labelled here with the attributes :mod:`.readout` reads (class, agent index).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from highway_env.envs.highway_env import HighwayEnv
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import AggressiveVehicle, DefensiveVehicle, IDMVehicle, LinearVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from refpts_env.backends.base import BackendError
from refpts_env.backends.highway.readout import AGENT_ATTR, CLS_ATTR
from refpts_env.types import ObjectClass

if TYPE_CHECKING:
    from refpts_env.agent_spec import AgentSpec
    from refpts_env.backends.highway.config import HighwayEnvConfig

BACKGROUND_TYPES: dict[str, type[IDMVehicle]] = {
    "idm": IDMVehicle,
    "linear": LinearVehicle,
    "aggressive": AggressiveVehicle,
    "defensive": DefensiveVehicle,
}


class CommandedVehicle(ControlledVehicle):
    """A highway-env vehicle that takes our commands.

    Longitudinal: the commanded acceleration, clipped to ``[-max_decel, max_accel]`` and so that
    the speed never goes below zero. Lateral: highway-env's own ``steering_control`` toward
    ``target_lane_index``, so lane changes look exactly like highway-env's.
    """

    def __init__(
        self,
        road: Road,
        position: np.ndarray,
        heading: float,
        speed: float,
        *,
        max_accel: float,
        max_decel: float,
        dt: float,
    ) -> None:
        super().__init__(road, position, heading, speed)
        self.command_accel = 0.0
        self.max_accel = max_accel
        self.max_decel = max_decel
        self.dt = dt

    def act(self, action: Any = None) -> None:
        """Steer toward the target lane and apply the commanded acceleration (``action`` is ignored)."""
        self.follow_road()
        steering = self.steering_control(self.target_lane_index)
        accel = min(max(self.command_accel, -self.max_decel), self.max_accel)
        accel = max(accel, -self.speed / self.dt)  # brake to a stop, never reverse
        Vehicle.act(self, {"steering": steering, "acceleration": accel})

    def request_lane_change(self, direction: int) -> bool:
        """Target the lane one to the left (``+1``) or right (``-1``) of the current target lane.

        Returns:
            Whether the request had a reachable target lane (otherwise it is ignored).
        """
        _from, _to, _id = self.target_lane_index
        new_id = _id - direction  # highway-env lane ids grow to the right of travel
        if not 0 <= new_id < len(self.road.network.graph[_from][_to]):
            return False
        idx = (_from, _to, new_id)
        if not self.road.network.get_lane(idx).is_reachable_from(self.position):
            return False
        self.target_lane_index = idx
        return True


@dataclass
class SpawnPlan:
    """What the scene builders need from the backend (set before every highway-env reset)."""

    cfg: HighwayEnvConfig
    agents: tuple[AgentSpec, ...]
    dt: float
    background_cls: type[IDMVehicle]
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    def dress(self, vehicle: Vehicle, truck: bool) -> None:
        """Label a vehicle's class; trucks get the configured length and width (IDM still drives them)."""
        if truck:
            vehicle.LENGTH = self.cfg.truck_length_m
            vehicle.WIDTH = self.cfg.truck_width_m
            vehicle.diagonal = math.hypot(vehicle.LENGTH, vehicle.WIDTH)  # collision pre-check radius
        setattr(vehicle, CLS_ATTR, int(ObjectClass.TRUCK if truck else ObjectClass.CAR))

    def dress_background(self, vehicle: Vehicle) -> None:
        """Make a background vehicle a truck with probability ``truck_fraction`` (own seeded stream)."""
        f = self.cfg.truck_fraction
        self.dress(vehicle, f > 0.0 and self.rng.random() < f)
        if not self.cfg.background_collisions:
            vehicle.check_collisions = False

    def make_agent(
        self, road: Road, index: int, lane_index: tuple[str, str, int], position_m: float
    ) -> CommandedVehicle:
        """Build agent ``index`` on a highway-env lane at ``position_m`` along it."""
        spec = self.agents[index]
        lane = road.network.get_lane(lane_index)
        v = CommandedVehicle(
            road,
            lane.position(position_m, 0.0),
            lane.heading_at(position_m),
            spec.spawn.speed,
            max_accel=self.cfg.agent_max_accel,
            max_decel=self.cfg.agent_max_decel,
            dt=self.dt,
        )
        v.target_lane_index = lane_index
        self.dress(v, spec.vtype == "truck")
        setattr(v, AGENT_ATTR, index)
        return v


def _check_agent_overlap(plan: SpawnPlan, road: Road, agents: list[CommandedVehicle]) -> None:
    for i, a in enumerate(agents):
        for j in range(i + 1, len(agents)):
            b = agents[j]
            if a.lane_index[:2] != b.lane_index[:2] or a.lane_index[2] != b.lane_index[2]:
                continue
            gap = abs(a.lane.local_coordinates(b.position)[0] - a.lane.local_coordinates(a.position)[0])
            if gap < 0.5 * (a.LENGTH + b.LENGTH):
                raise BackendError(
                    f"agents {plan.agents[i].name!r} and {plan.agents[j].name!r} spawn overlapping "
                    f"(same lane, {gap:.1f} m apart); give them different spawn lanes or positions"
                )


class RefptsHighwayEnv(HighwayEnv):
    """highway-env's straight highway with our agents spawned from their ``SpawnSpec``."""

    def __init__(self, plan: SpawnPlan, config: dict[str, Any]) -> None:
        self.plan = plan  # before super().__init__, which resets
        super().__init__(config=config)

    def _create_road(self) -> None:
        c = self.plan.cfg
        self.road = Road(
            network=RoadNetwork.straight_road_network(c.lanes_count, length=c.road_length_m, speed_limit=c.speed_limit),
            np_random=self.np_random,
            record_history=False,
            neighbour_vehicles_connected_lanes=self.config["neighbour_vehicles_connected_lanes"],
        )

    def _create_vehicles(self) -> None:
        plan, road, c = self.plan, self.road, self.plan.cfg
        # Background first (highway-env's create_random stacks each one ahead of the last), then the agents.
        background = []
        for _ in range(c.vehicles_count):
            v = plan.background_cls.create_random(road, spacing=1.0 / c.vehicles_density)
            v.randomize_behavior()
            plan.dress_background(v)
            road.vehicles.append(v)
            background.append(v)
        n = c.lanes_count
        agents = [
            plan.make_agent(road, i, ("0", "1", n - 1 - a.spawn.lane), a.spawn.position_m)
            for i, a in enumerate(plan.agents)
        ]
        _check_agent_overlap(plan, road, agents)
        # Clear background vehicles an agent would spawn into (same lane, bumper gap below the clearance).
        keep = []
        for b in background:
            s_b = b.lane.local_coordinates(b.position)[0]
            blocked = False
            for a in agents:
                if a.lane_index != b.lane_index:
                    continue
                gap = abs(s_b - a.lane.local_coordinates(a.position)[0]) - 0.5 * (a.LENGTH + b.LENGTH)
                if gap < c.spawn_clearance_m:
                    blocked = True
                    break
            if not blocked:
                keep.append(b)
        road.vehicles = [*agents, *keep]
        self.controlled_vehicles = agents


def intersection_background_cls(base: type[IDMVehicle]) -> type[IDMVehicle]:
    """highway-env's intersection tuning as a fresh subclass.

    ``IntersectionEnv._make_vehicles`` writes these constants onto the shared IDM class itself,
    which would change every later highway scene in the process; a subclass keeps them local.
    """
    return type(
        f"Intersection{base.__name__}",
        (base,),
        {"DISTANCE_WANTED": 7.0, "COMFORT_ACC_MAX": 6.0, "COMFORT_ACC_MIN": -3.0},
    )


class RefptsIntersectionEnv(IntersectionEnv):
    """highway-env's four-way intersection with our agents on the approaches their routes name."""

    def __init__(self, plan: SpawnPlan, routes: tuple[tuple[int, int], ...], config: dict[str, Any]) -> None:
        self.plan = plan
        self.routes = routes  # per agent: (approach corner, exit corner)
        super().__init__(config=config)

    def _make_vehicles(self, n_vehicles: int = 10) -> None:
        # highway-env's own sequence (random vehicles, 3 s warm-up, a challenger), minus its class mutation.
        if n_vehicles > 0:
            for t in range(n_vehicles - 1):
                self._spawn_vehicle(np.linspace(0, 80, n_vehicles)[t])
            freq = self.config["simulation_frequency"]
            for _ in range(3 * freq):
                self.road.act()
                self.road.step(1 / freq)
            self._spawn_vehicle(
                60, spawn_probability=1.0, go_straight=True, position_deviation=0.1, speed_deviation=0.0
            )
        plan, road = self.plan, self.road
        agents = []
        for i, (a, (src, dst)) in enumerate(zip(plan.agents, self.routes, strict=True)):
            v = plan.make_agent(road, i, (f"o{src}", f"ir{src}", 0), a.spawn.position_m)
            v.plan_route_to(f"o{dst}")
            agents.append(v)
        _check_agent_overlap(plan, road, agents)
        # Prevent early collisions, as highway-env does: no background vehicle within 20 m of an agent.
        road.vehicles = [
            v for v in road.vehicles if all(np.linalg.norm(v.position - a.position) >= 20.0 for a in agents)
        ]
        road.vehicles = [*agents, *road.vehicles]
        self.controlled_vehicles = agents

    def spawn_tick(self, spawn_probability: float) -> None:
        """What highway-env does once per policy step: drop vehicles that left, then maybe spawn one."""
        self._clear_vehicles()
        self._spawn_vehicle(spawn_probability=spawn_probability)

    def _spawn_vehicle(
        self,
        longitudinal: float = 0,
        position_deviation: float = 1.0,
        speed_deviation: float = 1.0,
        spawn_probability: float = 0.6,
        go_straight: bool = False,
    ) -> Vehicle | None:
        # Same draws in the same order as IntersectionEnv._spawn_vehicle, with our background class and trucks.
        if self.np_random.uniform() > spawn_probability:
            return None
        route = self.np_random.choice(range(4), size=2, replace=False)
        route[1] = (route[0] + 2) % 4 if go_straight else route[1]
        vehicle = self.plan.background_cls.make_on_lane(
            self.road,
            ("o" + str(route[0]), "ir" + str(route[0]), 0),
            longitudinal=(longitudinal + 5.0 + self.np_random.normal() * position_deviation),
            speed=8.0 + self.np_random.normal() * speed_deviation,
        )
        for v in self.road.vehicles:
            if np.linalg.norm(v.position - vehicle.position) < 15:
                return None
        vehicle.plan_route_to("o" + str(route[1]))
        vehicle.randomize_behavior()
        self.plan.dress_background(vehicle)
        self.road.vehicles.append(vehicle)
        return vehicle
