""":class:`SumoBackend`: one SUMO simulation per episode behind the backend protocol.

Background traffic comes from seeded flows (written per episode, :mod:`.traffic`), then a
warm-up, then the connected agents (and optional scripted vehicles, :mod:`.scripted`) are
inserted at their spawn points with SUMO's own speed and lane-change control removed, so
commanded motions are obeyed even when unsafe. Ground truth is read through variable
subscriptions and converted in :mod:`.readout`, and nowhere else.
"""

from __future__ import annotations

import math
import shutil
import tempfile
import uuid
import weakref
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from refpts_env.backends.base import AgentControl, BackendError
from refpts_env.backends.sumo.config import SumoConfig
from refpts_env.backends.sumo.connection import (
    AGENT_VARS,
    BG_VARS,
    LANE_ID,
    LANE_INDEX,
    LC_MODE_AGENT,
    LIBSUMO_SLOT,
    SPEED,
    SPEED_MODE_RAW,
    close_simulation,
    open_simulation,
    sumo_args,
    sumo_errors,
)
from refpts_env.backends.sumo.network import load_network
from refpts_env.backends.sumo.readout import VehicleTable, VType, agent_states, collision_pairs, read_boxes, read_vtype
from refpts_env.backends.sumo.scripted import ScriptedDrivers
from refpts_env.backends.sumo.traffic import Spawn, check_flow_routes, flows_xml, make_spawn
from refpts_env.config import ConfigError, check_range
from refpts_env.rng import SeedStreams
from refpts_env.types import LaneGeometry, WorldState

if TYPE_CHECKING:
    from refpts_env.agent_spec import AgentSpec


class SumoBackend:
    """SUMO behind the :class:`refpts_env.backends.base.Backend` protocol.

    Args:
        cfg: backend configuration.
        agents: the connected agents (their order is ``possible_agents`` order).
        sim_dt: simulation step, seconds.

    Raises:
        ConfigError: unknown network, routes, lanes or trigger targets, or a bad ``sim_dt``.
        BackendError: another live libsumo backend exists in this process.
    """

    def __init__(self, cfg: SumoConfig, agents: tuple[AgentSpec, ...], sim_dt: float = 0.1) -> None:
        check_range("sim_dt", sim_dt, 0.001, 1.0)
        if abs(sim_dt * 1000.0 - round(sim_dt * 1000.0)) > 1e-6:
            raise ConfigError(f"sim_dt must be a whole number of milliseconds, got {sim_dt!r}")
        names = [a.name for a in agents]
        if len(set(names)) != len(names):
            raise ConfigError(f"agent names must be unique, got {names}")
        clash = set(names) & {s.id for s in cfg.scripted}
        if clash:
            raise ConfigError(f"scripted vehicle ids clash with agent names: {sorted(clash)}")
        self.cfg = cfg
        self.agents = tuple(agents)
        self.agent_names: tuple[str, ...] = tuple(names)
        self.sim_dt = float(sim_dt)
        self._net = load_network(cfg.network)
        self._agent_sids = tuple(f"cav.{n}" for n in names)
        self._scripted_sids = tuple(f"scr.{s.id}" for s in cfg.scripted)
        self._agent_spawns = tuple(
            make_spawn(
                self._net,
                sid,
                a.vtype,
                a.spawn.route,
                a.spawn.lane,
                a.spawn.position_m,
                a.spawn.speed,
                f"agent {a.name}",
            )
            for sid, a in zip(self._agent_sids, self.agents, strict=True)
        )
        self._spawns = self._agent_spawns + self._scripted_spawns(np.zeros(len(cfg.scripted)))
        for sign in (-1.0, 1.0):  # every jittered position must be a valid spawn too
            self._scripted_spawns(np.array([sign * s.position_jitter_m for s in cfg.scripted]))
        check_flow_routes(cfg, self._net)
        self._scripts = ScriptedDrivers(cfg.scripted, self._scripted_sids, self._near_sids(names))
        self._occluders = tuple(np.array(p, dtype=np.float64) for p in cfg.occluders)
        for p in self._occluders:
            p.flags.writeable = False  # shared by every WorldState of the backend
        self._label = f"refpts-{uuid.uuid4().hex[:12]}"
        self._sim: Any = None  # libsumo module or a traci connection
        self._tmpdir: Path | None = None
        self._errors = sumo_errors()
        self._claimed = False
        self._geometry: LaneGeometry | None = None
        self._tmpdir_holder: list[Path] = []  # shared with the finalizer, which must not reference self
        self._reset_episode_state()
        if cfg.connection == "libsumo":
            LIBSUMO_SLOT.claim(self)
            self._claimed = True
        self._finalizer = weakref.finalize(self, _cleanup, self._tmpdir_holder)

    # ------------------------------------------------------------------ setup

    def _near_sids(self, names: list[str]) -> tuple[str, ...]:
        """SUMO id of each scripted vehicle's ``lane_change_near`` ("" = none)."""
        known = dict(zip((s.id for s in self.cfg.scripted), self._scripted_sids, strict=True))
        known.update(zip(names, self._agent_sids, strict=True))
        for s in self.cfg.scripted:
            if s.lane_change_near and s.lane_change_near not in known:
                raise ConfigError(
                    f"scripted.lane_change_near {s.lane_change_near!r} names no agent or scripted vehicle"
                )
        return tuple(known.get(s.lane_change_near, "") for s in self.cfg.scripted)

    def _scripted_spawns(self, shift: np.ndarray) -> tuple[Spawn, ...]:
        """Spawns of the scripted vehicles, each shifted along its route by ``shift`` metres."""
        return tuple(
            make_spawn(self._net, sid, s.vtype, s.route, s.lane, s.position_m + float(d), s.speed, f"scripted {s.id}")
            for sid, s, d in zip(self._scripted_sids, self.cfg.scripted, shift, strict=True)
        )

    def _reset_episode_state(self) -> None:
        n_agents = len(self.agents)
        self._vehicles = VehicleTable(self._agent_sids)
        self._type_cache: dict[str, VType] = {}
        self._agent_present = np.zeros(n_agents, bool)
        self._agent_done = np.zeros(n_agents, bool)
        self._agent_removed = np.zeros(n_agents, bool)
        self._agent_odo = np.zeros(n_agents)
        # Per agent: command limits as Python floats (step's arithmetic): -decel, accel, max speed.
        self._lim_lo, self._lim_hi, self._lim_vmax = [0.0] * n_agents, [0.0] * n_agents, [0.0] * n_agents
        self._lc_busy_until = np.full(n_agents, -np.inf)
        self._gone: set[str] = set()
        self._pending_collisions: list[tuple[str, str]] = []
        self._last_res: dict[str, dict[int, Any]] = {}  # the last readout's subscription results
        self._scripts.new_episode()
        self._k = 0
        self._broken = False

    def _start(self, seed: int, restart: bool) -> None:
        if self._tmpdir is None:
            self._tmpdir = Path(tempfile.mkdtemp(prefix="refpts_sumo_"))
            self._tmpdir_holder.append(self._tmpdir)
        flows = self._tmpdir / "flows.rou.xml"
        flows.write_text(flows_xml(self.cfg, self._net, self._spawns, self.sim_dt))
        args = sumo_args(self.cfg, self._net.net_file, f"{self._net.rou_file},{flows}", seed, self.sim_dt)
        if self.cfg.connection == "libsumo" and not self._claimed:
            LIBSUMO_SLOT.claim(self)
            self._claimed = True
        reload = self._sim is not None and not restart
        if not reload and self.cfg.connection == "traci":
            self._close_sim()  # a fresh connection replaces the old one
        self._sim = open_simulation(self.cfg.connection, self._sim if reload else None, args, self._label)

    # ------------------------------------------------------------------ protocol

    def reset(self, seed: int) -> WorldState:
        """Start a new episode: warm-up background traffic, then place agents and scripted vehicles.

        Raises:
            BackendError: SUMO failed, or a spawn point could not be used.
        """
        sumo_seed = SeedStreams(seed).int_seed("sumo_traffic")
        restart = self._broken  # after a failure, start a fresh simulation instead of reloading
        self._reset_episode_state()
        if self.cfg.scripted:
            self._spawns = self._agent_spawns + self._scripted_spawns(self._scripts.draw_jitter(seed))
        try:
            self._start(sumo_seed, restart)
            sim = self._sim
            n_warm = round(self.cfg.warmup_s / self.sim_dt)
            for _ in range(n_warm):
                sim.simulationStep()
                self._after_step()
            self._pending_collisions.clear()
            self._clear_spawns()
            sim.simulationStep()
            self._after_step()
            self._pending_collisions.clear()
            missing = [s.sid for s in self._spawns if s.sid not in self._vehicles.ids]
            if missing:
                raise BackendError(f"could not insert {missing} at their spawn points (blocked or invalid)")
            self._configure_spawned()
            self._k = 0
            return self._read_world()
        except self._errors as e:
            self._broken = True
            raise BackendError(f"SUMO failed during reset: {e}") from e
        except BackendError:
            self._broken = True
            raise

    def _clear_spawns(self) -> None:
        """Remove background vehicles too close to a spawn point (the spawns enter in the next step)."""
        sim = self._sim
        mine = set(self._agent_sids) | set(self._scripted_sids)
        for sp in self._spawns:
            lane_id = f"{sp.edge}_{sp.lane}"
            length = self._vtype_info(sp.vtype).length
            lo, hi = sp.pos - length - self.cfg.spawn_clearance_m, sp.pos + self.cfg.spawn_clearance_m
            for vid in sim.lane.getLastStepVehicleIDs(lane_id):
                if vid in mine:
                    continue
                p = sim.vehicle.getLanePosition(vid)
                if lo <= p <= hi + self._vtype_info(sim.vehicle.getTypeID(vid)).length:
                    sim.vehicle.unsubscribe(vid)  # a removed vehicle's subscription fails the next step
                    sim.vehicle.remove(vid)

    def _configure_spawned(self) -> None:
        sim = self._sim
        for i, sid in enumerate(self._agent_sids):
            sim.vehicle.setSpeedMode(sid, SPEED_MODE_RAW)
            sim.vehicle.setLaneChangeMode(sid, LC_MODE_AGENT)
            sim.vehicle.setSpeed(sid, self.agents[i].spawn.speed)
            vt = self._vtype_info(self.agents[i].vtype)
            self._lim_lo[i], self._lim_hi[i], self._lim_vmax[i] = -vt.decel, vt.accel, vt.vmax
            self._agent_present[i] = True
        self._scripts.configure(sim.vehicle)
        if any(s.ignore_target for s in self.cfg.scripted):
            self._run_scripts()  # the first frame already holds the speed behind the target

    def _vtype_info(self, tid: str) -> VType:
        """Static parameters of a vType, read once per episode."""
        info = self._type_cache.get(tid)
        if info is None:
            info = read_vtype(self._sim.vehicletype, tid)
            self._type_cache[tid] = info
        return info

    def _register(self, sid: str) -> None:
        """Give a departed vehicle its integer id, static row and subscription."""
        veh = self._sim.vehicle
        a = self._vehicles.add(sid, self._vtype_info(veh.getTypeID(sid)))
        veh.subscribe(sid, AGENT_VARS if a >= 0 else BG_VARS)

    def _after_step(self) -> None:
        sim = self._sim.simulation
        for sid in sim.getDepartedIDList():
            self._register(sid)
        crashed = [(c.collider, c.victim) for c in sim.getCollisions()]
        self._pending_collisions += crashed
        arrived = sim.getArrivedIDList()
        if arrived:
            hit = {x for pair in crashed for x in pair}  # collision_action "remove" also makes arrivals
            for sid in arrived:
                iid = self._vehicles.ids.get(sid)
                if iid is not None and self._vehicles.agent[iid] >= 0:
                    a = int(self._vehicles.agent[iid])
                    if not self._agent_removed[a] and sid not in hit:
                        self._agent_done[a] = True
                    self._agent_present[a] = False

    def step(self, control: AgentControl, n_steps: int = 1) -> WorldState:
        """Apply ``control`` for ``n_steps`` steps and return the world after them.

        Raises:
            BackendError: not reset, bad control shapes, or SUMO failed.
        """
        if self._sim is None or self._broken:
            raise BackendError("SumoBackend.step called before a successful reset()")
        accel, lc = self._check_control(control, n_steps)
        # Python floats from here on: the same IEEE operations as on numpy scalars, without their overhead.
        acc = [_clip(a, lo, hi) for a, lo, hi in zip(accel.tolist(), self._lim_lo, self._lim_hi, strict=True)]
        vmax = self._lim_vmax
        dt = self.sim_dt
        try:
            self._pending_collisions.clear()
            veh = self._sim.vehicle
            self._apply_lane_changes(lc)
            present = self._agent_present.tolist()
            active = [(i, sid) for i, sid in enumerate(self._agent_sids) if present[i]]
            # The first step's speeds are those the last readout holds: libsumo and traci return the same stored
            # subscription results until the next simulationStep (the backend's own: stepping SUMO through
            # ``simulation`` bypasses its bookkeeping), so the per-agent call is needed from the second step on.
            held = self._last_res
            for k in range(int(n_steps)):
                for i, sid in active:
                    if present[i]:
                        v = (held[sid] if k == 0 else veh.getSubscriptionResults(sid))[SPEED]
                        veh.setSpeed(sid, min(max(v + acc[i] * dt, 0.0), vmax[i]))
                self._sim.simulationStep()
                self._k += 1
                self._after_step()
                present = self._agent_present.tolist()
                if self.cfg.scripted:
                    self._run_scripts()
            return self._read_world()
        except self._errors as e:
            self._broken = True
            raise BackendError(f"SUMO failed during step: {e}") from e

    def _check_control(self, control: AgentControl, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
        """``control``'s (accel, lane_change) rows, validated with ``n_steps``."""
        if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
            raise BackendError(f"n_steps must be a positive integer, got {n_steps!r}")
        n_agents = len(self.agents)
        accel = np.asarray(control.accel, dtype=np.float64).reshape(-1)
        lc = np.asarray(control.lane_change).reshape(-1)
        if accel.shape != (n_agents,) or lc.shape != (n_agents,):
            raise BackendError(f"AgentControl must have {n_agents} rows (accel {accel.shape}, lane_change {lc.shape})")
        # (element by element in Python: a handful of agents, where numpy's per-call overhead dominated)
        if not all(map(math.isfinite, accel.tolist())):
            raise BackendError(f"AgentControl.accel must be finite, got {accel}")
        if any(x != -1 and x != 0 and x != 1 for x in lc.tolist()):
            raise BackendError(f"AgentControl.lane_change must be -1, 0 or +1, got {lc}")
        return accel, lc

    def _apply_lane_changes(self, lc: np.ndarray) -> None:
        if not lc.any():
            return
        t = self._k * self.sim_dt
        veh = self._sim.vehicle
        hold = max(self.cfg.lanechange_duration_s, self.sim_dt) + self.sim_dt
        for i in np.flatnonzero(lc):
            if not self._agent_present[i] or t < self._lc_busy_until[i]:
                continue
            sid = self._agent_sids[i]
            res = veh.getSubscriptionResults(sid)
            info = self._net.lanes.get(res[LANE_ID])
            if info is None or info.internal:
                continue  # no lane change inside a junction
            target = int(res[LANE_INDEX]) + int(lc[i])
            if 0 <= target < info.num_lanes:
                veh.changeLane(sid, target, hold)
                self._lc_busy_until[i] = t + self.cfg.lanechange_duration_s

    def _run_scripts(self) -> None:
        v = self._vehicles
        self._scripts.run(self._sim.vehicle, self._k * self.sim_dt, v.ids, v.length, self._gone)

    def remove_agent(self, index: int) -> None:
        """Remove agent ``index`` from the simulation; it stays absent for the rest of the episode."""
        if not 0 <= index < len(self.agents):
            raise BackendError(f"agent index must be in [0, {len(self.agents) - 1}], got {index}")
        if self._sim is None or not self._agent_present[index]:
            return
        sid = self._agent_sids[index]
        try:
            self._sim.vehicle.unsubscribe(sid)  # a removed vehicle's subscription fails the next step
            self._sim.vehicle.remove(sid)
        except self._errors as e:
            raise BackendError(f"could not remove agent {self.agent_names[index]}: {e}") from e
        self._gone.add(sid)
        self._agent_present[index] = False
        self._agent_removed[index] = True

    def lane_geometry(self) -> LaneGeometry:
        """Centre lines and widths of every lane (internal junction lanes included)."""
        if self._geometry is None:
            infos = list(self._net.lanes.values())
            self._geometry = LaneGeometry(
                centerlines=tuple(i.shape.copy() for i in infos), widths=np.array([i.width for i in infos])
            )
        return self._geometry

    def object_id(self, sumo_id: str) -> int:
        """The ``WorldState.ids`` value of SUMO vehicle ``sumo_id`` in this episode (e.g. ``"scr.stopped"``).

        Raises:
            KeyError: naming the vehicle, if it has not departed in this episode.
        """
        iid = self._vehicles.ids.get(sumo_id)
        if iid is None:
            raise KeyError(f"SUMO vehicle {sumo_id!r} has not departed in this episode")
        return iid

    @property
    def simulation(self) -> Any:
        """The running simulation: the ``libsumo`` module or a traci connection (for tests and tools).

        It speaks SUMO's own conventions (front bumper, compass angle) and SUMO vehicle ids
        (``"cav.<agent name>"``, ``"scr.<scripted id>"``). Driving vehicles through it bypasses the
        backend's bookkeeping.

        Raises:
            BackendError: no simulation is running (call ``reset(seed)`` first).
        """
        if self._sim is None:
            raise BackendError("SumoBackend is not running: call reset(seed) first")
        return self._sim

    def _close_sim(self) -> None:
        close_simulation(self._sim)
        self._sim = None

    def close(self) -> None:
        """Stop SUMO and release the libsumo slot. Idempotent; ``reset`` afterwards starts again."""
        self._close_sim()
        if self._claimed:
            LIBSUMO_SLOT.release(self)
            self._claimed = False
        _cleanup(self._tmpdir_holder)
        self._tmpdir = None

    # ------------------------------------------------------------------ readout

    def _read_world(self) -> WorldState:
        res = self._sim.vehicle.getAllSubscriptionResults()
        if self._gone:
            res = {k: v for k, v in res.items() if k not in self._gone}
        self._last_res = res
        boxes = read_boxes(res, self._vehicles)
        is_agent = boxes.agent >= 0
        agent_rows = boxes.agent_rows
        self._agent_present &= agent_rows >= 0
        pending = self._pending_collisions
        agents = agent_states(
            res, self._agent_sids, agent_rows, boxes.yaw, self._net.lanes, pending, self._agent_odo, self._agent_done
        )
        return WorldState(
            time=self._k * self.sim_dt,
            ids=boxes.ids,
            cls=boxes.cls,
            pos=boxes.pos,
            yaw=boxes.yaw,
            vel=boxes.vel,
            size=boxes.size,
            is_agent=is_agent,
            agent_rows=agent_rows,
            agents=agents,
            occluders=self._occluders,
            collisions=collision_pairs(pending, self._vehicles.ids),
        )

    def __del__(self) -> None:  # best effort: free the slot and SUMO if the owner forgot close()
        try:
            if getattr(self, "_claimed", False) or getattr(self, "_sim", None) is not None:
                self.close()
        except Exception:
            pass


def _clip(a: float, lo: float, hi: float) -> float:
    """``np.clip(a, lo, hi)`` of floats, as numpy computes it (``max`` by ``>``, then ``min`` by ``<``; signed
    zeros included): ``a`` is finite (checked), ``lo`` and ``hi`` are finite vType limits."""
    m = a if a > lo else lo
    return m if m < hi else hi


def _cleanup(holder: list[Path]) -> None:
    while holder:
        shutil.rmtree(holder.pop(), ignore_errors=True)
