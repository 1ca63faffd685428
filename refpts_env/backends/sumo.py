"""SUMO traffic backend (libsumo by default, traci for several simulations per process).

The backend runs one SUMO simulation per episode: background traffic from seeded
flows (written per episode from :class:`SumoConfig`), a warm-up, then the
connected agents (and optional scripted vehicles) inserted at their spawn points
with SUMO's own speed and lane-change control removed, so commanded motions are
obeyed even when unsafe. Ground truth is read through variable subscriptions and
converted, here and nowhere else, from SUMO's conventions (front-bumper position,
compass angle in degrees, ground-level z) to the project's (box centre, yaw CCW
from +x in radians, centre height).
"""

from __future__ import annotations

import contextlib
import importlib.resources
import math
import shutil
import tempfile
import time
import uuid
import weakref
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from refpts_env.agent_spec import AgentSpec
from refpts_env.backends.base import AgentControl, BackendError
from refpts_env.config import ConfigError, check_choice, check_range
from refpts_env.geometry import wrap_angle
from refpts_env.rng import SeedStreams
from refpts_env.types import AgentStates, LaneGeometry, ObjectClass, WorldState

# traci variable ids (identical in libsumo and traci.constants).
_POS3D = 0x39
_ANGLE = 0x43
_SPEED = 0x40
_LANE_ID = 0x51
_LANE_INDEX = 0x52
_LANEPOS = 0x56
_LANEPOS_LAT = 0xB8
_DISTANCE = 0x84
_BG_VARS = (_POS3D, _ANGLE, _SPEED)
_AGENT_VARS = (_POS3D, _ANGLE, _SPEED, _LANE_ID, _LANE_INDEX, _LANEPOS, _LANEPOS_LAT, _DISTANCE)

# Speed mode 32: no safe-speed, acceleration, deceleration or right-of-way checks, so a
# commanded speed is applied exactly (collisions are possible, as they must be).
_SPEED_MODE_RAW = 32
# Lane-change mode 0: no autonomous changes; TraCI requests are executed without regard
# for other drivers. Scripted vehicles use 256: TraCI requests avoid immediate collisions.
# SUMO's default speed mode (all checks on), restored when a scripted vehicle is handed back.
_SPEED_MODE_SUMO = 31
_LC_MODE_AGENT = 0
_LC_MODE_SCRIPTED = 256

_VCLASS_TO_CLS: dict[str, ObjectClass] = {
    "passenger": ObjectClass.CAR,
    "private": ObjectClass.CAR,
    "taxi": ObjectClass.CAR,
    "delivery": ObjectClass.CAR,
    "emergency": ObjectClass.CAR,
    "evehicle": ObjectClass.CAR,
    "truck": ObjectClass.TRUCK,
    "trailer": ObjectClass.TRUCK,
    "bus": ObjectClass.BUS,
    "coach": ObjectClass.BUS,
    "motorcycle": ObjectClass.MOTORCYCLE,
    "moped": ObjectClass.MOTORCYCLE,
    "bicycle": ObjectClass.BICYCLE,
    "pedestrian": ObjectClass.PEDESTRIAN,
}
# Node types that make a junction by themselves (control or right-of-way rules).
_CONTROL_NODE_TYPES = frozenset(
    {
        "traffic_light",
        "traffic_light_unregulated",
        "traffic_light_right_on_red",
        "allway_stop",
        "priority_stop",
        "right_before_left",
        "left_before_right",
        "zipper",
    }
)
_DEPART_LANES = ("random", "free", "best", "allowed", "first")
_DEPART_SPEEDS = ("desired", "max", "avg", "random", "speedLimit", "last")
_VTYPES = ("car", "truck", "bus")


def networks_dir() -> Path:
    """Folder holding the shipped SUMO networks (one sub-folder per network)."""
    return Path(str(importlib.resources.files("refpts_env.scenarios"))) / "networks"


def available_networks() -> tuple[str, ...]:
    """Names of the shipped networks."""
    root = networks_dir()
    if not root.is_dir():
        return ()
    return tuple(sorted(p.name for p in root.iterdir() if (p / f"{p.name}.net.xml").is_file()))


def sumo_binary() -> str:
    """Path of the ``sumo`` executable shipped by the eclipse-sumo wheel."""
    import sumo  # (sets SUMO_HOME as a side effect)

    return str(Path(sumo.SUMO_HOME) / "bin" / "sumo")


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
        network: name of a folder under ``scenarios/networks/``.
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
        nets = available_networks()
        check_choice("backend.sumo.network", self.network, nets)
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


class _LibsumoSlot:
    """Who owns the process' single libsumo simulation.

    libsumo keeps one simulation per process (a second start silently replaces the
    first), so this one piece of state is necessarily process-level. Only a weak
    reference is kept: an owner that is garbage collected frees the slot.
    """

    __slots__ = ("_ref",)

    def __init__(self) -> None:
        self._ref: weakref.ref[SumoBackend] | None = None

    def owner(self) -> SumoBackend | None:
        return None if self._ref is None else self._ref()

    def claim(self, backend: SumoBackend) -> None:
        cur = self.owner()
        if cur is not None and cur is not backend:
            raise BackendError(
                "another SumoBackend already holds this process' libsumo simulation (libsumo runs one "
                'simulation per process); close the other env first, or use connection="traci" to run '
                "several in one process"
            )
        self._ref = weakref.ref(backend)

    def release(self, backend: SumoBackend) -> None:
        if self.owner() is backend:
            self._ref = None


_LIBSUMO_SLOT = _LibsumoSlot()


@dataclass(frozen=True, eq=False)
class _LaneInfo:
    num_lanes: int
    width: float
    speed: float
    length: float
    junction: bool  # the lane ends at (or lies inside) a real junction
    internal: bool
    shape: np.ndarray  # (K, 2)
    cum: np.ndarray  # (K,) cumulative shape length


@dataclass(frozen=True)
class _VType:
    length: float
    width: float
    height: float
    cls: int
    accel: float
    decel: float  # braking limit for commands: the larger of decel and emergencyDecel
    vmax: float


@dataclass(frozen=True, eq=False)
class _Spawn:
    sid: str
    vtype: str
    route_id: str  # possibly a route tail "<route>@<k>"
    edge: str
    lane: int
    pos: float
    speed: float


def _read_routes(path: Path) -> dict[str, tuple[str, ...]]:
    root = ET.parse(path).getroot()
    return {r.get("id", ""): tuple((r.get("edges") or "").split()) for r in root.iter("route")}


def _read_vtype_vmax(path: Path) -> dict[str, float]:
    root = ET.parse(path).getroot()
    return {t.get("id", ""): float(t.get("maxSpeed", "55.55")) for t in root.iter("vType")}


def _node_of_internal(lane_id: str) -> str:
    return lane_id[1:].rsplit("_", 2)[0]


def _load_lanes(net_path: Path) -> tuple[dict[str, _LaneInfo], dict[str, float], dict[str, int]]:
    """Static lane table from the .net.xml: per lane info, edge lengths, edge lane counts."""
    import sumolib  # (only needed here)

    net = sumolib.net.readNet(str(net_path), withInternal=True)
    real_junction: dict[str, bool] = {}
    for node in net.getNodes():
        t = node.getType()
        n_in, n_out = len(node.getIncoming()), len(node.getOutgoing())
        targets: list[str] = []
        for e in node.getIncoming():
            for ln in e.getLanes():
                targets += [c.getToLane().getID() for c in ln.getOutgoing()]
        lane_merge = len(targets) != len(set(targets))  # two lanes feed one: a conflict (lane drop)
        real_junction[node.getID()] = t != "dead_end" and (
            n_in >= 2 or n_out >= 2 or t in _CONTROL_NODE_TYPES or lane_merge
        )
    lanes: dict[str, _LaneInfo] = {}
    edge_len: dict[str, float] = {}
    edge_lanes: dict[str, int] = {}
    for edge in net.getEdges(withInternal=True):
        internal = edge.getFunction() == "internal"
        if not internal:
            edge_len[edge.getID()] = float(edge.getLength())
            edge_lanes[edge.getID()] = edge.getLaneNumber()
        for ln in edge.getLanes():
            lid = ln.getID()
            node = _node_of_internal(lid) if internal else edge.getToNode().getID()
            shape = np.asarray(ln.getShape(), dtype=np.float64)[:, :2]
            seg = np.hypot(*np.diff(shape, axis=0).T)
            lanes[lid] = _LaneInfo(
                num_lanes=edge.getLaneNumber(),
                width=float(ln.getWidth()),
                speed=float(ln.getSpeed()),
                length=float(ln.getLength()),
                junction=real_junction.get(node, False),
                internal=internal,
                shape=shape,
                cum=np.concatenate([[0.0], np.cumsum(seg)]),
            )
    return lanes, edge_len, edge_lanes


def _sumo_errors() -> tuple[type[BaseException], ...]:
    import libsumo
    import traci

    return (libsumo.TraCIException, libsumo.FatalTraCIError, traci.TraCIException, traci.FatalTraCIError)


class SumoBackend:
    """SUMO behind the :class:`refpts_env.backends.base.Backend` protocol.

    Args:
        cfg: backend configuration.
        agents: the connected agents (their order is ``possible_agents`` order).
        sim_dt: simulation step, seconds.

    Raises:
        ConfigError: unknown routes, lanes or trigger targets, or a bad ``sim_dt``.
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
        folder = networks_dir() / cfg.network
        self._net_file = folder / f"{cfg.network}.net.xml"
        self._rou_file = folder / f"{cfg.network}.rou.xml"
        self._routes = _read_routes(self._rou_file)
        self._vtype_vmax = _read_vtype_vmax(self._rou_file)
        self._lanes, self._edge_len, self._edge_lanes = _load_lanes(self._net_file)
        self._agent_sids = tuple(f"cav.{n}" for n in names)
        self._scripted_sids = tuple(f"scr.{s.id}" for s in cfg.scripted)
        self._agent_spawns = tuple(
            self._make_spawn(
                sid, a.vtype, a.spawn.route, a.spawn.lane, a.spawn.position_m, a.spawn.speed, f"agent {a.name}"
            )
            for sid, a in zip(self._agent_sids, self.agents, strict=True)
        )
        self._spawns = self._agent_spawns + self._scripted_spawns(np.zeros(len(cfg.scripted)))
        for sign in (-1.0, 1.0):  # every jittered position must be a valid spawn too
            self._scripted_spawns(np.array([sign * s.position_jitter_m for s in cfg.scripted]))
        for f in cfg.flows:
            if f.route not in self._routes:
                raise ConfigError(f"flows.route {f.route!r} is not a route of {cfg.network}: {sorted(self._routes)}")
        known = {s.id: sid for s, sid in zip(cfg.scripted, self._scripted_sids, strict=True)}
        known.update(zip(names, self._agent_sids, strict=True))
        for s in cfg.scripted:
            if s.lane_change_near and s.lane_change_near not in known:
                raise ConfigError(
                    f"scripted.lane_change_near {s.lane_change_near!r} names no agent or scripted vehicle"
                )
        self._near_sid = tuple(known.get(s.lane_change_near, "") for s in cfg.scripted)
        self._occluders = tuple(np.array(p, dtype=np.float64) for p in cfg.occluders)
        for p in self._occluders:
            p.flags.writeable = False  # shared by every WorldState of the backend
        self._label = f"refpts-{uuid.uuid4().hex[:12]}"
        self._sim: Any = None  # libsumo module or a traci connection
        self._tmpdir: Path | None = None
        self._errors = _sumo_errors()
        self._claimed = False
        self._geometry: LaneGeometry | None = None
        self._tmpdir_holder: list[Path] = []  # shared with the finalizer, which must not reference self
        self._reset_episode_state()
        if cfg.connection == "libsumo":
            _LIBSUMO_SLOT.claim(self)
            self._claimed = True
        self._finalizer = weakref.finalize(self, _cleanup, self._tmpdir_holder)

    # ------------------------------------------------------------------ setup

    def _scripted_spawns(self, shift: np.ndarray) -> tuple[_Spawn, ...]:
        """Spawns of the scripted vehicles, each shifted along its route by ``shift`` metres."""
        return tuple(
            self._make_spawn(sid, s.vtype, s.route, s.lane, s.position_m + float(d), s.speed, f"scripted {s.id}")
            for sid, s, d in zip(self._scripted_sids, self.cfg.scripted, shift, strict=True)
        )

    def _draw_episode_script(self, seed: int) -> None:
        """Per-episode jitter of scripted positions and trigger gaps (seeded stream ``"scripted"``)."""
        sc = self.cfg.scripted
        if not sc:
            return
        rng = SeedStreams(seed).generator("scripted")
        u = rng.uniform(-1.0, 1.0, size=(len(sc), 2))
        pos_j = np.array([s.position_jitter_m for s in sc]) * u[:, 0]
        gap_j = np.array([s.lane_change_gap_jitter_m for s in sc]) * u[:, 1]
        self._spawns = self._agent_spawns + self._scripted_spawns(pos_j)
        self._lc_gap = np.maximum(np.array([s.lane_change_gap_m for s in sc]) + gap_j, 0.5)
        self._lc_gap[[not s.lane_change_near for s in sc]] = 0.0

    def _make_spawn(self, sid: str, vtype: str, route: str, lane: int, pos: float, speed: float, who: str) -> _Spawn:
        if route not in self._routes:
            raise ConfigError(
                f"{who}: spawn.route {route!r} is not a route of {self.cfg.network}: {sorted(self._routes)}"
            )
        vmax = self._vtype_vmax.get(vtype)
        if vmax is None:
            raise ConfigError(
                f"{who}: vtype {vtype!r} is not defined by {self.cfg.network}: {sorted(self._vtype_vmax)}"
            )
        if speed > vmax:
            raise ConfigError(f"{who}: spawn speed must be in [0, {vmax:g}] for vtype {vtype!r}, got {speed:g}")
        edges = self._routes[route]
        start = 0.0
        for k, e in enumerate(edges):
            length = self._edge_len[e]
            if pos < start + length or k == len(edges) - 1:
                off = pos - start
                if off > length:
                    raise ConfigError(
                        f"{who}: spawn.position_m {pos} is beyond route {route!r} ({start + length:.1f} m)"
                    )
                nl = self._edge_lanes[e]
                if lane >= nl:
                    raise ConfigError(f"{who}: spawn.lane must be in [0, {nl - 1}] on edge {e!r}, got {lane}")
                return _Spawn(sid, vtype, route if k == 0 else f"{route}@{k}", e, lane, off, speed)
            start += length
        raise ConfigError(f"{who}: route {route!r} has no edges")  # pragma: no cover

    def _reset_episode_state(self) -> None:
        n_agents = len(self.agents)
        self._idmap: dict[str, int] = {}
        cap = 256
        self._st_len = np.zeros(cap)
        self._st_wid = np.zeros(cap)
        self._st_hgt = np.zeros(cap)
        self._st_cls = np.zeros(cap, np.int16)
        self._st_agent = np.full(cap, -1, np.int64)
        self._type_cache: dict[str, _VType] = {}
        self._agent_present = np.zeros(n_agents, bool)
        self._agent_done = np.zeros(n_agents, bool)
        self._agent_removed = np.zeros(n_agents, bool)
        self._agent_odo = np.zeros(n_agents)
        self._agent_limits = np.zeros((n_agents, 3))  # accel, emergency decel, max speed
        self._lc_busy_until = np.full(n_agents, -np.inf)
        self._gone: set[str] = set()
        self._pending_collisions: list[tuple[str, str]] = []
        self._script_done = np.zeros(len(self.cfg.scripted), bool)
        self._script_raw = np.zeros(len(self.cfg.scripted), bool)  # ignore_target: safe-speed checks off now
        self._script_released = np.zeros(len(self.cfg.scripted), bool)  # lane change done: SUMO drives it
        self._lc_gap = np.array([s.lane_change_gap_m for s in self.cfg.scripted], dtype=np.float64)
        self._k = 0
        self._broken = False

    def _flows_xml(self) -> str:
        cfg = self.cfg
        p_truck, p_bus = cfg.truck_fraction, cfg.bus_fraction
        probs = [("car", 1.0 - p_truck - p_bus), ("truck", p_truck), ("bus", p_bus)]
        probs = [(t, p) for t, p in probs if p > 0.0]
        lines = [
            "<routes>",
            f'    <vTypeDistribution id="bg" vTypes="{" ".join(t for t, _ in probs)}" '
            f'probabilities="{" ".join(f"{p:.6f}" for _, p in probs)}"/>',
        ]
        for rid, edges in self._routes.items():
            for k in range(1, len(edges)):
                lines.append(f'    <route id="{rid}@{k}" edges="{" ".join(edges[k:])}"/>')
        for i, f in enumerate(cfg.flows):
            # traffic_scale is applied here, not with SUMO's --scale, which would also thin out the agents.
            if f.veh_per_hour * cfg.traffic_scale > 0.0:
                rate = f.veh_per_hour * cfg.traffic_scale / 3600.0
                lines.append(
                    f'    <flow id="bg{i}_{f.route}" route="{f.route}" type="bg" begin="0" end="1000000" '
                    f'period="exp({rate:.9f})" departLane="{f.depart_lane}" departSpeed="{f.depart_speed}"/>'
                )
            if f.prefill_per_km > 0.0:
                for k, e in enumerate(self._routes[f.route]):
                    n = round(f.prefill_per_km * cfg.traffic_scale * self._edge_len[e] / 1000.0)
                    if n > 0:
                        rid = f.route if k == 0 else f"{f.route}@{k}"
                        lines.append(
                            f'    <flow id="pre{i}_{k}_{f.route}" route="{rid}" type="bg" begin="0" end="1" '
                            f'number="{n}" departPos="random_free" departLane="random" departSpeed="desired"/>'
                        )
        # Agents and scripted vehicles enter at the end of the warm-up without insertion checks
        # (their spot has been cleared one step before; a commanded start must not be delayed).
        depart = round(cfg.warmup_s / self.sim_dt) * self.sim_dt
        for sp in self._spawns:
            lines.append(
                f'    <vehicle id="{sp.sid}" type="{sp.vtype}" route="{sp.route_id}" depart="{depart:.3f}" '
                f'departLane="{sp.lane}" departPos="{sp.pos:.3f}" departSpeed="{sp.speed:.3f}" speedFactor="1" '
                'insertionChecks="none"/>'
            )
        lines.append("</routes>")
        return "\n".join(lines) + "\n"

    def _sumo_args(self, seed: int) -> list[str]:
        assert self._tmpdir is not None
        flows = self._tmpdir / "flows.rou.xml"
        flows.write_text(self._flows_xml())
        cfg = self.cfg
        args = [
            "--net-file", str(self._net_file),
            "--route-files", f"{self._rou_file},{flows}",
            "--step-length", f"{self.sim_dt:.3f}",
            "--seed", str(seed),
            "--random", "false",
            "--begin", "0",
            "--no-step-log", "true",
            "--no-warnings", "true",
            "--duration-log.disable", "true",
            "--xml-validation", "never",
            "--collision.action", cfg.collision_action,
            "--collision.check-junctions", "true",
            "--collision.mingap-factor", f"{cfg.collision_mingap_factor:g}",
            "--time-to-teleport", "-1",
            "--eager-insert", "true",  # a blocked background backlog must not hold back the agents' insertion
            "--device.rerouting.probability", "0",
        ]  # fmt: skip
        if cfg.lanechange_duration_s > 0.0:
            args += ["--lanechange.duration", f"{cfg.lanechange_duration_s:g}"]
        return args + list(cfg.extra_args)

    def _start(self, seed: int, restart: bool) -> None:
        if self._tmpdir is None:
            self._tmpdir = Path(tempfile.mkdtemp(prefix="refpts_sumo_"))
            self._tmpdir_holder.append(self._tmpdir)
        args = self._sumo_args(seed)
        if self.cfg.connection == "libsumo":
            import libsumo

            if not self._claimed:
                _LIBSUMO_SLOT.claim(self)
                self._claimed = True
            if self._sim is not None and not restart and libsumo.isLoaded():
                libsumo.load(args)
            else:
                if libsumo.isLoaded():
                    libsumo.close()
                libsumo.start([sumo_binary(), *args])
            self._sim = libsumo
        else:
            import traci

            if self._sim is not None and not restart:
                self._sim.load(args)
            else:
                self._close_sim()
                traci.start([sumo_binary(), *args], label=self._label)
                self._sim = traci.getConnection(self._label)

    # ------------------------------------------------------------------ protocol

    def reset(self, seed: int) -> WorldState:
        """Start a new episode: warm-up background traffic, then place agents and scripted vehicles.

        Raises:
            BackendError: SUMO failed, or a spawn point could not be used.
        """
        sumo_seed = SeedStreams(seed).int_seed("sumo_traffic")
        restart = self._broken  # after a failure, start a fresh simulation instead of reloading
        self._reset_episode_state()
        self._draw_episode_script(seed)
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
            missing = [s.sid for s in self._spawns if s.sid not in self._idmap]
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
            sim.vehicle.setSpeedMode(sid, _SPEED_MODE_RAW)
            sim.vehicle.setLaneChangeMode(sid, _LC_MODE_AGENT)
            sim.vehicle.setSpeed(sid, self.agents[i].spawn.speed)
            vt = self._vtype_info(self.agents[i].vtype)
            self._agent_limits[i] = (vt.accel, vt.decel, vt.vmax)
            self._agent_present[i] = True
        for s, sid in zip(self.cfg.scripted, self._scripted_sids, strict=True):
            sim.vehicle.setLaneChangeMode(sid, _LC_MODE_SCRIPTED)
            if s.stop:
                sim.vehicle.setSpeedMode(sid, _SPEED_MODE_RAW)
                sim.vehicle.setSpeed(sid, 0.0)
            else:
                sim.vehicle.setSpeed(sid, s.speed)
            if s.lane_change_speed_lat > 0.0:
                sim.vehicle.setMaxSpeedLat(sid, s.lane_change_speed_lat)
        if any(s.ignore_target for s in self.cfg.scripted):
            self._run_scripts()  # the first frame already holds the speed behind the target

    def _vtype_info(self, tid: str) -> _VType:
        """Static parameters of a vType, read once per episode."""
        info = self._type_cache.get(tid)
        if info is None:
            vt = self._sim.vehicletype
            info = _VType(
                length=float(vt.getLength(tid)),
                width=float(vt.getWidth(tid)),
                height=float(vt.getHeight(tid)),
                cls=int(_VCLASS_TO_CLS.get(vt.getVehicleClass(tid), ObjectClass.CAR)),
                accel=float(vt.getAccel(tid)),
                decel=max(float(vt.getDecel(tid)), float(vt.getEmergencyDecel(tid))),
                vmax=float(vt.getMaxSpeed(tid)),
            )
            self._type_cache[tid] = info
        return info

    def _register(self, sid: str) -> None:
        """Give a departed vehicle its integer id, static row and subscription."""
        sim = self._sim
        iid = self._idmap.get(sid)
        if iid is None:
            iid = len(self._idmap)
            self._idmap[sid] = iid
        if iid >= self._st_len.shape[0]:
            cap = 2 * self._st_len.shape[0]
            for name in ("_st_len", "_st_wid", "_st_hgt", "_st_cls", "_st_agent"):
                old = getattr(self, name)
                new = np.full(cap, -1 if name == "_st_agent" else 0, old.dtype)
                new[: old.shape[0]] = old
                setattr(self, name, new)
        vt = self._vtype_info(sim.vehicle.getTypeID(sid))
        self._st_len[iid], self._st_wid[iid], self._st_hgt[iid], self._st_cls[iid] = (
            vt.length,
            vt.width,
            vt.height,
            vt.cls,
        )
        try:
            a = self._agent_sids.index(sid)
        except ValueError:
            a = -1
        self._st_agent[iid] = a
        sim.vehicle.subscribe(sid, _AGENT_VARS if a >= 0 else _BG_VARS)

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
                iid = self._idmap.get(sid)
                if iid is not None and self._st_agent[iid] >= 0:
                    a = int(self._st_agent[iid])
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
        if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
            raise BackendError(f"n_steps must be a positive integer, got {n_steps!r}")
        n_agents = len(self.agents)
        accel = np.asarray(control.accel, dtype=np.float64).reshape(-1)
        lc = np.asarray(control.lane_change).reshape(-1)
        if accel.shape != (n_agents,) or lc.shape != (n_agents,):
            raise BackendError(f"AgentControl must have {n_agents} rows (accel {accel.shape}, lane_change {lc.shape})")
        if not np.all(np.isfinite(accel)):
            raise BackendError(f"AgentControl.accel must be finite, got {accel}")
        if np.any((lc != -1) & (lc != 0) & (lc != 1)):
            raise BackendError(f"AgentControl.lane_change must be -1, 0 or +1, got {lc}")
        lim = self._agent_limits
        acc = np.clip(accel, -lim[:, 1], lim[:, 0])
        try:
            self._pending_collisions.clear()
            veh = self._sim.vehicle
            self._apply_lane_changes(lc)
            active = [(i, sid) for i, sid in enumerate(self._agent_sids) if self._agent_present[i]]
            for _ in range(int(n_steps)):
                for i, sid in active:
                    if self._agent_present[i]:
                        v = veh.getSubscriptionResults(sid)[_SPEED]
                        veh.setSpeed(sid, min(max(v + acc[i] * self.sim_dt, 0.0), lim[i, 2]))
                self._sim.simulationStep()
                self._k += 1
                self._after_step()
                if self.cfg.scripted:
                    self._run_scripts()
            return self._read_world()
        except self._errors as e:
            self._broken = True
            raise BackendError(f"SUMO failed during step: {e}") from e

    def _apply_lane_changes(self, lc: np.ndarray) -> None:
        t = self._k * self.sim_dt
        veh = self._sim.vehicle
        hold = max(self.cfg.lanechange_duration_s, self.sim_dt) + self.sim_dt
        for i in np.flatnonzero(lc):
            if not self._agent_present[i] or t < self._lc_busy_until[i]:
                continue
            sid = self._agent_sids[i]
            res = veh.getSubscriptionResults(sid)
            info = self._lanes.get(res[_LANE_ID])
            if info is None or info.internal:
                continue  # no lane change inside a junction
            target = int(res[_LANE_INDEX]) + int(lc[i])
            if 0 <= target < info.num_lanes:
                veh.changeLane(sid, target, hold)
                self._lc_busy_until[i] = t + self.cfg.lanechange_duration_s

    def _run_scripts(self) -> None:
        veh = self._sim.vehicle
        t = self._k * self.sim_dt
        for j, s in enumerate(self.cfg.scripted):
            sid = self._scripted_sids[j]
            if s.ignore_target and not self._script_released[j] and sid in self._idmap and sid not in self._gone:
                self._hold_past_target(j, s, sid)
            if self._script_done[j] or s.target_lane < 0:
                continue
            fire = 0.0 <= s.lane_change_at_s <= t
            if not fire and s.lane_change_near:
                me, other = veh.getSubscriptionResults(sid), veh.getSubscriptionResults(self._near_sid[j])
                if me and other:
                    d = math.dist(me[_POS3D][:2], other[_POS3D][:2])
                    other_len = self._st_len[self._idmap[self._near_sid[j]]]
                    fire = d - other_len <= self._lc_gap[j]
            if fire:
                veh.changeLane(sid, s.target_lane, 1e5)
                self._script_done[j] = True

    def _hold_past_target(self, j: int, s: ScriptedVehicle, sid: str) -> None:
        """``ignore_target``: no braking for the target while it leads; SUMO drives once the lane change is done."""
        veh = self._sim.vehicle
        if (
            self._script_done[j]
            and veh.getLaneIndex(sid) == s.target_lane
            and abs(veh.getLateralLanePosition(sid)) < 0.3
        ):
            raw = False
            self._script_released[j] = True
        elif self._script_done[j]:
            raw = True  # mid-swerve: SUMO would brake for the target on the shadow lane
        else:
            leader = veh.getLeader(sid, 300.0)
            raw = bool(leader) and leader[0] == self._near_sid[j]
        if raw != self._script_raw[j]:
            veh.setSpeedMode(sid, _SPEED_MODE_RAW if raw else _SPEED_MODE_SUMO)
            self._script_raw[j] = raw
        if raw:
            veh.setSpeed(sid, s.speed)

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
            infos = list(self._lanes.values())
            self._geometry = LaneGeometry(
                centerlines=tuple(i.shape.copy() for i in infos), widths=np.array([i.width for i in infos])
            )
        return self._geometry

    def _close_sim(self) -> None:
        if self._sim is None:
            return
        with contextlib.suppress(Exception):  # closing a dead connection must not raise
            self._sim.close()
        self._sim = None

    def close(self) -> None:
        """Stop SUMO and release the libsumo slot. Idempotent; ``reset`` afterwards starts again."""
        self._close_sim()
        if self._claimed:
            _LIBSUMO_SLOT.release(self)
            self._claimed = False
        _cleanup(self._tmpdir_holder)
        self._tmpdir = None

    # ------------------------------------------------------------------ readout

    def _read_world(self) -> WorldState:
        res = self._sim.vehicle.getAllSubscriptionResults()
        if self._gone:
            res = {k: v for k, v in res.items() if k not in self._gone}
        sids = list(res)
        vals = list(res.values())
        n = len(vals)
        idmap = self._idmap
        ids = np.fromiter((idmap[k] for k in sids), np.int64, n)
        order = np.argsort(ids, kind="stable")
        ids = ids[order]
        xyz = np.array([v[_POS3D] for v in vals], dtype=np.float64).reshape(n, 3)[order]
        ang = np.fromiter((v[_ANGLE] for v in vals), np.float64, n)[order]
        spd = np.fromiter((v[_SPEED] for v in vals), np.float64, n)[order]
        length, width, height = self._st_len[ids], self._st_wid[ids], self._st_hgt[ids]
        # SUMO: front-bumper centre, compass degrees (0 = north, clockwise), z at ground.
        yaw = wrap_angle(np.radians(90.0 - ang))
        c, s = np.cos(yaw), np.sin(yaw)
        pos = np.empty((n, 3))
        pos[:, 0] = xyz[:, 0] - 0.5 * length * c
        pos[:, 1] = xyz[:, 1] - 0.5 * length * s
        pos[:, 2] = xyz[:, 2] + 0.5 * height
        vel = np.stack([spd * c, spd * s], axis=1)
        agent_of_row = self._st_agent[ids]
        is_agent = agent_of_row >= 0
        agent_rows = np.full(len(self.agents), -1, np.int64)
        rows = np.flatnonzero(is_agent)
        agent_rows[agent_of_row[rows]] = rows
        self._agent_present &= agent_rows >= 0
        agents = self._agent_states(res, agent_rows, yaw)
        collisions = self._collision_pairs()
        world = WorldState(
            time=self._k * self.sim_dt,
            ids=ids,
            cls=self._st_cls[ids].copy(),
            pos=pos,
            yaw=yaw,
            vel=vel,
            size=np.stack([length, width, height], axis=1),
            is_agent=is_agent,
            agent_rows=agent_rows,
            agents=agents,
            occluders=self._occluders,
            collisions=collisions,
        )
        return world

    def _collision_pairs(self) -> np.ndarray:
        if not self._pending_collisions:
            return np.zeros((0, 2), np.int64)
        pairs = {
            (self._idmap[a], self._idmap[b])
            for a, b in self._pending_collisions
            if a in self._idmap and b in self._idmap
        }
        return np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)

    def _agent_states(self, res: dict[str, dict[int, Any]], agent_rows: np.ndarray, yaw: np.ndarray) -> AgentStates:
        n = len(self.agents)
        lane_index = np.full(n, -1, np.int64)
        num_lanes = np.zeros(n, np.int64)
        lane_width = np.full(n, np.nan)
        lat = np.full(n, np.nan)
        head = np.full(n, np.nan)
        on_road = np.zeros(n, bool)
        djunc = np.full(n, np.inf)
        vlim = np.full(n, np.nan)
        collided = np.zeros(n, bool)
        present = agent_rows >= 0
        if self._pending_collisions:
            hit = {x for pair in self._pending_collisions for x in pair}
            collided[:] = [sid in hit for sid in self._agent_sids]
        for a in np.flatnonzero(present):
            r = res[self._agent_sids[a]]
            self._agent_odo[a] = r[_DISTANCE]
            info = self._lanes.get(r[_LANE_ID])
            if info is None:
                continue
            on_road[a] = True
            lane_index[a] = r[_LANE_INDEX]
            num_lanes[a] = info.num_lanes
            lane_width[a] = info.width
            lat[a] = r[_LANEPOS_LAT]
            vlim[a] = info.speed
            lane_pos = float(r[_LANEPOS])
            if info.junction:
                djunc[a] = 0.0 if info.internal else max(info.length - lane_pos, 0.0)
            head[a] = float(wrap_angle(yaw[agent_rows[a]] - _lane_heading(info, lane_pos)))
        return AgentStates(
            present=present,
            lane_index=lane_index,
            num_lanes=num_lanes,
            lane_width=lane_width,
            lateral_offset=lat,
            heading_error=head,
            on_road=on_road,
            collided=collided,
            odometer=self._agent_odo.copy(),
            dist_to_junction=djunc,
            route_done=self._agent_done.copy(),
            speed_limit=vlim,
        )

    def __del__(self) -> None:  # best effort: free the slot and SUMO if the owner forgot close()
        try:
            if getattr(self, "_claimed", False) or getattr(self, "_sim", None) is not None:
                self.close()
        except Exception:
            pass


def _lane_heading(info: _LaneInfo, lane_pos: float) -> float:
    """Direction (CCW from +x) of a lane's centre line at ``lane_pos`` metres along it."""
    total = float(info.cum[-1])
    if total <= 0.0:
        return 0.0
    s = lane_pos * total / info.length if info.length > 0.0 else 0.0
    k = int(np.clip(np.searchsorted(info.cum, s, side="right") - 1, 0, info.shape.shape[0] - 2))
    d = info.shape[k + 1] - info.shape[k]
    return math.atan2(d[1], d[0])


def _cleanup(holder: list[Path]) -> None:
    while holder:
        shutil.rmtree(holder.pop(), ignore_errors=True)


def bare_sumo_loop(
    cfg: SumoConfig, agents: tuple[AgentSpec, ...], n_steps: int, seed: int, sim_dt: float = 0.1
) -> float:
    """Baseline for benchmarks: the same simulation stepped with plain libsumo calls.

    The episode is set up by :class:`SumoBackend` (warm-up and spawns), then timed:
    per step ``simulationStep``, subscription of departed vehicles to position, angle
    and speed, and one ``getAllSubscriptionResults`` (raw, no WorldState). Agents keep
    their last commanded speed. Any other live libsumo backend must be closed first.

    Returns:
        simulation steps per second.
    """
    backend = SumoBackend(cfg, agents, sim_dt)
    try:
        backend.reset(seed)
        sim = backend._sim
        veh, simulation = sim.vehicle, sim.simulation
        t0 = time.perf_counter()
        for _ in range(n_steps):
            sim.simulationStep()
            for sid in simulation.getDepartedIDList():
                veh.subscribe(sid, _BG_VARS)
            res = veh.getAllSubscriptionResults()
            _ = [(v[_POS3D], v[_ANGLE], v[_SPEED]) for v in res.values()]
        return n_steps / (time.perf_counter() - t0)
    finally:
        backend.close()
