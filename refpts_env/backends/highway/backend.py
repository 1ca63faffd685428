""":class:`HighwayEnvBackend`: highway-env's roads and IDM/MOBIL traffic, our agents driven by our commands.

The underlying env (``HighwayEnv`` or ``IntersectionEnv``, with ``controlled_vehicles`` = number of
agents) builds the scene on ``reset``; stepping bypasses its observation and reward code and
advances the road the way ``AbstractEnv._simulate`` does (``road.act(); road.step(dt)``), so a
frame costs the traffic simulation and little else. highway-env is imported on the first
``reset`` (:mod:`.sim`); its frame is converted to the project's in :mod:`.readout` only.

Intersection routes (``SpawnSpec.route``): ``"<approach>"`` or ``"<approach>:<turn>"`` with
approach ``south | west | north | east`` (where the agent comes from: ``south`` starts on
highway-env's ``o0`` driving north) and turn ``straight`` (default) ``| left | right``. The exit
is planned with highway-env's ``plan_route_to``, which then also drives the turn; ``position_m``
runs along the 100 m approach lane from its outer end (the junction entry is at 100 m). An empty
route takes approach ``south, west, north, east`` by agent index, straight on.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from refpts_env.backends.base import AgentControl, BackendError
from refpts_env.backends.highway.config import APPROACHES, INTERSECTION_BUILDINGS, TURNS, HighwayEnvConfig, env_config
from refpts_env.backends.highway.readout import (
    AGENT_ATTR,
    CRASH_ATTR,
    VehicleIds,
    lane_geometry,
    occluders_to_project,
    pair_crashes,
    read_agents,
    read_world,
)
from refpts_env.rng import SeedStreams
from refpts_env.types import LaneGeometry, WorldState

if TYPE_CHECKING:
    from highway_env.road.road import Road

    from refpts_env.agent_spec import AgentSpec


def _parse_route(name: str, route: str, index: int) -> tuple[int, int]:
    """Intersection route string -> (approach corner, exit corner) in highway-env's numbering."""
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
        from refpts_env.agent_spec import AgentSpec  # here: agent_spec may import the backend registry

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
        self._occluders = occluders_to_project(polys)
        self._spawn_every = max(1, round(cfg.spawn_period_s / self.sim_dt))
        self._env: Any = None
        self._plan: Any = None
        self._agents_v: list[Any] = []
        self._ids = VehicleIds()
        self._broken = False
        self._lanes: LaneGeometry | None = None

    # ------------------------------------------------------------------ lifecycle
    def _build_env(self) -> None:
        from refpts_env.backends.highway import sim

        base = sim.BACKGROUND_TYPES[self.cfg.other_vehicles_type]
        bg = sim.intersection_background_cls(base) if self.cfg.scene == "intersection" else base
        self._plan = sim.SpawnPlan(self.cfg, self.agents, self.sim_dt, bg)
        conf = env_config(self.cfg, len(self.agents), self._hz, 1.0)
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
        self._agents_v = list(self._env.controlled_vehicles)
        self._ids = VehicleIds()
        for v in self._agents_v:  # agents get ids 0..A-1
            self._ids(v)
        for v in self._env.road.vehicles:
            self._ids(v)
            if v.crashed:  # crashed during highway-env's warm-up: not a collision of this episode
                setattr(v, CRASH_ATTR, True)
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
                newly = [v for v in road.vehicles if v.crashed and not getattr(v, CRASH_ATTR, False)]
                if newly:
                    pairs.extend(pair_crashes(newly, road.vehicles, self._ids))
                    for v in newly:
                        setattr(v, CRASH_ATTR, True)
                        a = getattr(v, AGENT_ATTR, -1)
                        if a >= 0:
                            collided[a] = True
                if self.cfg.scene == "intersection" and self._steps % self._spawn_every == 0:
                    env.spawn_tick(self.cfg.spawn_probability)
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
        env = self._require_env()
        if self._lanes is None:
            self._lanes = lane_geometry(env.road.network)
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
        env = self._env
        agents = read_agents(env, self._agents_v, self.cfg.scene == "intersection", collided, self._odometer)
        return read_world(
            env.road.vehicles, self._ids, len(self.agents), self._steps / self._hz, agents, self._occluders, pairs
        )
