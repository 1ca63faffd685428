"""highway-env backend: highway-env's roads and IDM/MOBIL traffic, our agents driven by our commands.

The underlying env (``HighwayEnv`` or ``IntersectionEnv``, with ``controlled_vehicles`` = number of
agents) builds the scene on ``reset``; stepping bypasses its observation and reward code and
advances the road the way ``AbstractEnv._simulate`` does (``road.act(); road.step(dt)``), so a
frame costs the traffic simulation and little else.

Frame conversion (done here and nowhere else): highway-env's y axis points down the screen and
its headings turn clockwise on screen; the project frame is x east, y north, CCW headings. So
``y -> -y`` and ``yaw = -heading``; velocities flip the same way. highway-env's lane 0 is the
leftmost lane of a road; ours is the rightmost: ``lane_index = num_lanes - 1 - highway_env_id``.
Positions are box centres in both; ``z`` is half the vehicle height (the box centre).

Intersection routes (``SpawnSpec.route``): ``"<approach>"`` or ``"<approach>:<turn>"`` with
approach ``south | west | north | east`` (where the agent comes from: ``south`` starts on
highway-env's ``o0`` driving north) and turn ``straight`` (default) ``| left | right``. The exit
is planned with highway-env's ``plan_route_to``, which then also drives the turn; ``position_m``
runs along the 100 m approach lane from its outer end (the junction entry is at 100 m). An empty
route takes approach ``south, west, north, east`` by agent index, straight on.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from refpts_env.agent_spec import AgentSpec
from refpts_env.backends.base import AgentControl, BackendError
from refpts_env.config import ConfigError, check_range
from refpts_env.geometry import wrap_angle
from refpts_env.rng import SeedStreams
from refpts_env.types import AgentStates, LaneGeometry, ObjectClass, WorldState

if TYPE_CHECKING:
    from highway_env.road.road import Road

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

_BACKGROUND_PATHS = {
    "idm": "highway_env.vehicle.behavior.IDMVehicle",
    "linear": "highway_env.vehicle.behavior.LinearVehicle",
    "aggressive": "highway_env.vehicle.behavior.AggressiveVehicle",
    "defensive": "highway_env.vehicle.behavior.DefensiveVehicle",
}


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
        if self.other_vehicles_type not in _BACKGROUND_PATHS:
            raise ConfigError(
                f"highway_env.other_vehicles_type must be one of {', '.join(map(repr, _BACKGROUND_PATHS))}; "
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


def _parse_route(name: str, route: str, index: int) -> tuple[int, int]:
    """Intersection route string -> (approach corner, exit corner) in highway-env's numbering."""
    from refpts_env.backends._highway_sim import APPROACHES, TURNS

    if not route:
        src, turn = index % 4, "straight"
    else:
        approach, _, turn = route.partition(":")
        turn = turn or "straight"
        if approach not in APPROACHES or turn not in TURNS:
            raise BackendError(
                f"agent {name!r}: intersection route must be '<approach>' or '<approach>:<turn>' with approach in "
                f"{', '.join(APPROACHES)} and turn in {', '.join(TURNS)}; got {route!r}"
            )
        src = APPROACHES[approach]
    return src, (src + TURNS[turn]) % 4


def _hz(sim_dt: float) -> int:
    if isinstance(sim_dt, bool) or not isinstance(sim_dt, (int, float)) or not 0.0 < sim_dt <= 0.5:
        raise BackendError(f"sim_dt must be in (0, 0.5] seconds, got {sim_dt!r}")
    hz = round(1.0 / sim_dt)
    if abs(hz * sim_dt - 1.0) > 1e-9:
        raise BackendError(f"sim_dt must be 1/N seconds for an integer N (highway-env counts Hz), got {sim_dt!r}")
    return hz


def _env_config(cfg: HighwayEnvConfig, n_agents: int, hz: int, policy_hz: float) -> dict[str, Any]:
    """highway-env config dict for ``cfg`` (shared by the backend and the bare baseline)."""
    d: dict[str, Any] = {
        "controlled_vehicles": n_agents,
        "vehicles_count": cfg.vehicles_count,
        "simulation_frequency": hz,
        "policy_frequency": policy_hz,
        "other_vehicles_type": _BACKGROUND_PATHS[cfg.other_vehicles_type],
    }
    if cfg.scene == "highway":
        d.update(lanes_count=cfg.lanes_count, vehicles_density=cfg.vehicles_density)
    else:
        d.update(initial_vehicle_count=cfg.vehicles_count, spawn_probability=cfg.spawn_probability)
    return d


class HighwayEnvBackend:
    """The :class:`~refpts_env.backends.base.Backend` protocol on highway-env.

    Args:
        cfg: scene settings.
        agents: the connected agents, spawned from their ``SpawnSpec`` (``lane`` 0 = rightmost,
            ``position_m`` along the road or approach lane, ``speed``; ``route`` on the intersection).
        sim_dt: simulation step, seconds (1/N for an integer N).

    Raises:
        BackendError: bad agents, spawn specs or ``sim_dt`` (the message names what was wrong).
    """

    def __init__(self, cfg: HighwayEnvConfig, agents: tuple[AgentSpec, ...], sim_dt: float = 0.1) -> None:
        if not isinstance(cfg, HighwayEnvConfig):
            raise BackendError(f"cfg must be a HighwayEnvConfig, got {type(cfg).__name__}")
        agents = tuple(agents)
        if not agents or not all(isinstance(a, AgentSpec) for a in agents):
            raise BackendError("agents must be a non-empty tuple of AgentSpec (highway-env needs a controlled vehicle)")
        names = [a.name for a in agents]
        if len(set(names)) != len(names):
            raise BackendError(f"agent names must be unique, got {names}")
        self._hz = _hz(sim_dt)
        self.sim_dt = float(sim_dt)
        self.cfg = cfg
        self.agents = agents
        self.agent_names: tuple[str, ...] = tuple(names)
        for a in agents:
            s = a.spawn
            if cfg.scene == "highway":
                if s.lane >= cfg.lanes_count:
                    raise BackendError(f"agent {a.name!r}: spawn.lane {s.lane} outside the {cfg.lanes_count} lanes")
                if s.position_m >= cfg.road_length_m:
                    raise BackendError(
                        f"agent {a.name!r}: spawn.position_m {s.position_m} beyond road_length_m {cfg.road_length_m}"
                    )
            else:
                if s.lane != 0:
                    raise BackendError(f"agent {a.name!r}: intersection approaches have one lane; spawn.lane must be 0")
                if s.position_m >= 100.0:
                    raise BackendError(f"agent {a.name!r}: spawn.position_m must be < 100 m (approach lane length)")
        self._routes = (
            tuple(_parse_route(a.name, a.spawn.route, i) for i, a in enumerate(agents))
            if cfg.scene == "intersection"
            else ()
        )
        polys = (
            cfg.occluders
            if cfg.occluders is not None
            else (INTERSECTION_BUILDINGS if cfg.scene == "intersection" else ())
        )
        self._occluders = tuple(np.asarray(p, dtype=np.float64) * np.array([1.0, -1.0]) for p in polys)
        for o in self._occluders:
            o.setflags(write=False)
        self._spawn_every = max(1, round(cfg.spawn_period_s / self.sim_dt))
        self._env: Any = None
        self._plan: Any = None
        self._agents_v: list[Any] = []
        self._broken = False
        self._lanes: LaneGeometry | None = None

    # ------------------------------------------------------------------ lifecycle
    def _build_env(self) -> None:
        from refpts_env.backends import _highway_sim as sim

        base = sim.BACKGROUND_TYPES[self.cfg.other_vehicles_type]
        bg = sim.intersection_background_cls(base) if self.cfg.scene == "intersection" else base
        self._plan = sim.SpawnPlan(self.cfg, self.agents, self.sim_dt, bg)
        conf = _env_config(self.cfg, len(self.agents), self._hz, 1.0)
        if self.cfg.scene == "highway":
            self._env = sim.RefptsHighwayEnv(self._plan, conf)
        else:
            self._env = sim.RefptsIntersectionEnv(self._plan, self._routes, conf)

    def reset(self, seed: int) -> WorldState:
        """Build a new episode, deterministic in ``seed``, and return its first state."""
        streams = SeedStreams(seed)  # validates the seed
        try:
            if self._env is None or self._broken:
                self._drop_env()
                self._build_env()
            self._plan.rng = streams.generator("highway_env.trucks")
            self._env.reset(seed=streams.int_seed("highway_env"))
        except BackendError:
            self._drop_env()
            raise
        except Exception as e:
            self._drop_env()
            raise BackendError(f"highway-env reset failed: {type(e).__name__}: {e}") from e
        from refpts_env.backends import _highway_sim as sim

        self._agents_v = list(self._env.controlled_vehicles)
        self._next_id = 0
        for v in self._agents_v:  # agents get ids 0..A-1
            self._vid(v)
        for v in self._env.road.vehicles:
            self._vid(v)
            if v.crashed:  # crashed during highway-env's warm-up: not a collision of this episode
                setattr(v, sim.CRASH_ATTR, True)
        self._odometer = np.zeros(len(self.agents))
        self._steps = 0
        self._lanes = None
        return self._state(np.zeros(len(self.agents), bool), [])

    def step(self, control: AgentControl, n_steps: int = 1) -> WorldState:
        """Apply ``control`` for ``n_steps`` simulation steps and return the world after them.

        Lane-change requests are applied once, at the start; the acceleration command holds
        for all steps. ``collisions`` and ``agents.collided`` cover all the steps.
        """
        env = self._require_env()
        from refpts_env.backends import _highway_sim as sim

        accel, lane = self._check_control(control)
        if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
            raise BackendError(f"n_steps must be a positive integer, got {n_steps!r}")
        for i, v in enumerate(self._agents_v):
            if v is None:
                continue
            v.command_accel = float(accel[i])
            if lane[i]:
                v.request_lane_change(int(lane[i]))
        collided = np.zeros(len(self.agents), bool)
        pairs: list[tuple[int, int]] = []
        road = env.road
        dt = self.sim_dt
        try:
            for _ in range(int(n_steps)):
                before = [None if v is None else v.position.copy() for v in self._agents_v]
                road.act()
                road.step(dt)
                self._steps += 1
                for i, v in enumerate(self._agents_v):
                    if v is not None:
                        self._odometer[i] += math.hypot(*(v.position - before[i]))
                newly = [v for v in road.vehicles if v.crashed and not getattr(v, sim.CRASH_ATTR, False)]
                if newly:
                    pairs.extend(self._pair_crashes(newly, road.vehicles))
                    for v in newly:
                        setattr(v, sim.CRASH_ATTR, True)
                        a = getattr(v, sim.AGENT_ATTR, -1)
                        if a >= 0:
                            collided[a] = True
                if self.cfg.scene == "intersection" and self._steps % self._spawn_every == 0:
                    env._clear_vehicles()
                    env._spawn_vehicle(spawn_probability=self.cfg.spawn_probability)
        except Exception as e:
            self._broken = True
            raise BackendError(f"highway-env step failed: {type(e).__name__}: {e}") from e
        return self._state(collided, list(dict.fromkeys(pairs)))

    def remove_agent(self, index: int) -> None:
        """Take agent ``index`` off the road (a no-op if it is already gone)."""
        self._require_env()
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < len(self.agents):
            raise BackendError(f"agent index must be in [0, {len(self.agents)}), got {index!r}")
        v = self._agents_v[index]
        if v is None:
            return
        road = self._env.road
        road.vehicles = [u for u in road.vehicles if u is not v]
        self._agents_v[index] = None

    def lane_geometry(self) -> LaneGeometry:
        """Lane centre lines (project frame) and widths of the current road network."""
        from highway_env.road.lane import SineLane, StraightLane

        env = self._require_env()
        if self._lanes is None:
            lines, widths = [], []
            for lane in env.road.network.lanes_list():
                straight = isinstance(lane, StraightLane) and not isinstance(lane, SineLane)
                k = 2 if straight else max(2, math.ceil(lane.length / 1.0) + 1)
                s = np.linspace(0.0, lane.length, k)
                pts = np.array([lane.position(si, 0.0) for si in s])
                pts[:, 1] = 0.0 - pts[:, 1]
                lines.append(pts)
                widths.append(float(lane.width_at(0.0)))
            self._lanes = LaneGeometry(centerlines=tuple(lines), widths=np.array(widths))
        return self._lanes

    def close(self) -> None:
        """Release highway-env (idempotent; ``reset`` works again afterwards)."""
        self._drop_env()

    def _drop_env(self) -> None:
        env, self._env = self._env, None
        self._agents_v = []
        self._broken = False
        self._lanes = None
        if env is not None:
            env.close()

    def _require_env(self) -> Any:
        if self._env is None:
            raise BackendError("highway-env backend is not running: call reset(seed) first")
        if self._broken:
            raise BackendError("highway-env failed during an earlier step: call reset(seed)")
        return self._env

    # ------------------------------------------------------------------ state
    @property
    def road(self) -> Road:
        """The underlying highway-env ``Road`` (for tests and tools; its frame is highway-env's)."""
        return self._require_env().road

    def state(self) -> WorldState:
        """The current world without stepping (``collided`` all false, no collisions)."""
        self._require_env()
        return self._state(np.zeros(len(self.agents), bool), [])

    def _vid(self, v: Any) -> int:
        from refpts_env.backends._highway_sim import ID_ATTR

        vid = getattr(v, ID_ATTR, None)
        if vid is None:
            vid = self._next_id
            self._next_id += 1
            setattr(v, ID_ATTR, vid)
        return vid

    def _pair_crashes(self, newly: list[Any], vehicles: list[Any]) -> list[tuple[int, int]]:
        """Pair the vehicles that crashed in this simulation step with the other party.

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
            a, b = self._vid(cand[i]), self._vid(cand[j])
            pairs.append((min(a, b), max(a, b)))
        return pairs

    def _check_control(self, control: AgentControl) -> tuple[np.ndarray, np.ndarray]:
        n = len(self.agents)
        if not isinstance(control, AgentControl):
            raise BackendError(f"control must be an AgentControl, got {type(control).__name__}")
        accel = np.asarray(control.accel, dtype=np.float64).reshape(-1)
        lane = np.asarray(control.lane_change).reshape(-1)
        if accel.shape != (n,) or lane.shape != (n,):
            raise BackendError(
                f"control needs one entry per agent ({n}); got accel {accel.shape}, lane_change {lane.shape}"
            )
        if not np.all(np.isfinite(accel)):
            raise BackendError(f"control.accel must be finite, got {accel}")
        if not np.all(np.isin(lane, (-1, 0, 1))):
            raise BackendError(f"control.lane_change entries must be -1, 0 or +1, got {lane}")
        return accel, lane.astype(np.int8)

    def _state(self, collided: np.ndarray, pairs: list[tuple[int, int]]) -> WorldState:
        from refpts_env.backends._highway_sim import AGENT_ATTR, CLS_ATTR

        env = self._env
        vehicles = env.road.vehicles
        n, A = len(vehicles), len(self.agents)
        raw = np.array(
            [(v.position[0], v.position[1], v.heading, v.speed, v.LENGTH, v.WIDTH) for v in vehicles], dtype=np.float64
        ).reshape(n, 6)
        ids = np.fromiter((self._vid(v) for v in vehicles), np.int64, n)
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
        agent_rows = np.full(A, -1, np.int64)
        agent_rows[agent_of[is_agent]] = np.flatnonzero(is_agent)
        return WorldState(
            time=self._steps / self._hz,
            ids=ids,
            cls=cls,
            pos=pos,
            yaw=yaw,
            vel=vel,
            size=size,
            is_agent=is_agent,
            agent_rows=agent_rows,
            agents=self._agent_states(collided),
            occluders=self._occluders,
            collisions=np.array(pairs, dtype=np.int64).reshape(-1, 2),
        )

    def _agent_states(self, collided: np.ndarray) -> AgentStates:
        A = len(self.agents)
        f = np.zeros((8, A))  # lane_index, num_lanes, width, lateral, heading_err, dist_junction, speed_limit, present
        flags = np.zeros((2, A), bool)  # on_road, route_done
        f[5] = np.inf
        net = self._env.road.network
        intersection = self.cfg.scene == "intersection"
        for i, v in enumerate(self._agents_v):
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
                flags[1, i] = self._env.has_arrived(v)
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
            odometer=self._odometer.copy(),
            dist_to_junction=f[5],
            route_done=flags[1],
            speed_limit=f[6],
        )


# ---------------------------------------------------------------------- speed baselines
def bare_highway_loop(
    cfg: HighwayEnvConfig, n_agents: int, n_frames: int, steps_per_frame: int, seed: int, multi_agent_obs: bool = True
) -> float:
    """Frames per second of plain highway-env on the same scene: the baseline for benchmarks.

    A ``gym.make`` env (``highway-v0`` / ``intersection-v0``) with ``cfg``'s traffic,
    ``controlled_vehicles = n_agents``, 1/sim_dt = 10 Hz simulation and ``10 / steps_per_frame`` Hz
    policy, stepped with idle actions, reading positions, headings and speeds of every road
    vehicle each frame.

    Args:
        cfg: the scene.
        n_agents: controlled vehicles.
        n_frames: frames timed (after the reset).
        steps_per_frame: simulation steps per frame (10 must be divisible by it).
        seed: reset seed.
        multi_agent_obs: use highway-env's multi-agent action/observation (one Kinematics observation per
            controlled vehicle, its documented multi-agent setup); False = its single-agent default.
    """
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the envs)

    if steps_per_frame < 1 or 10 % steps_per_frame:
        raise ValueError(f"steps_per_frame must divide 10, got {steps_per_frame}")
    conf = _env_config(cfg, n_agents, 10, 10 // steps_per_frame)
    meta = {"type": "DiscreteMetaAction"}
    if cfg.scene == "intersection":
        meta = {"type": "DiscreteMetaAction", "lateral": False, "longitudinal": True, "target_speeds": [0, 4.5, 9]}
    if multi_agent_obs:
        conf["action"] = {"type": "MultiAgentAction", "action_config": meta}
        conf["observation"] = {"type": "MultiAgentObservation", "observation_config": {"type": "Kinematics"}}
    env = gym.make("highway-v0" if cfg.scene == "highway" else "intersection-v0", config=conf)
    try:
        env.reset(seed=seed)
        road_of = env.unwrapped
        idle = tuple([1] * n_agents) if multi_agent_obs else 1
        t0 = time.perf_counter()
        for _ in range(n_frames):
            env.step(idle)
            gt = np.array([(v.position[0], v.position[1], v.heading, v.speed) for v in road_of.road.vehicles])
            del gt
        return n_frames / (time.perf_counter() - t0)
    finally:
        env.close()


def backend_loop(
    cfg: HighwayEnvConfig, agents: tuple[AgentSpec, ...], n_frames: int, steps_per_frame: int, seed: int
) -> float:
    """Frames per second of :class:`HighwayEnvBackend` on the same loop (idle control, a WorldState per frame)."""
    backend = HighwayEnvBackend(cfg, agents, 0.1)
    try:
        backend.reset(seed)
        idle = AgentControl.idle(len(agents))
        t0 = time.perf_counter()
        for _ in range(n_frames):
            backend.step(idle, steps_per_frame)
        return n_frames / (time.perf_counter() - t0)
    finally:
        backend.close()
