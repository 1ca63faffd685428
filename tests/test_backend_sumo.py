"""SUMO backend against real SUMO (libsumo and traci): conversions, control, collisions, determinism."""

from __future__ import annotations

import gc
import importlib.util
import math
import subprocess
import sys
import tomllib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from refpts_env.agent_spec import AgentSpec, SpawnSpec
from refpts_env.backends import BACKEND_NAMES, BACKENDS, make_backend
from refpts_env.backends.base import AgentControl, Backend, BackendError
from refpts_env.backends.highway import HighwayEnvConfig
from refpts_env.backends.sumo import (
    FlowSpec,
    ScriptedVehicle,
    SumoBackend,
    SumoConfig,
    bare_sumo_loop,
    networks_dir,
)
from refpts_env.config import ConfigError, build
from refpts_env.types import ObjectClass, WorldState

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
SCENARIO_NAMES = ("highway", "merge", "intersection", "occluded_stop")


def _agent(name: str, route: str, lane: int, pos: float, speed: float, vtype: str = "car") -> AgentSpec:
    return AgentSpec(name, vtype=vtype, spawn=SpawnSpec(route, lane, pos, speed))  # type: ignore[arg-type]


def _empty(network: str, **kw: object) -> SumoConfig:
    """A network without background traffic."""
    return SumoConfig(network=network, flows=(), warmup_s=0.0, **kw)  # type: ignore[arg-type]


def _load(name: str) -> tuple[dict, SumoConfig, tuple[AgentSpec, ...]]:
    with open(SCENARIOS / f"{name}.toml", "rb") as f:
        d = tomllib.load(f)
    return d, build(SumoConfig, d["backend"]["sumo"]), tuple(build(AgentSpec, a) for a in d["agents"])


def _idle(b: SumoBackend) -> AgentControl:
    return AgentControl.idle(len(b.agent_names))


def _speed(w: WorldState, a: int) -> float:
    return float(np.hypot(*w.vel[w.agent_rows[a]]))


@pytest.fixture
def make():
    """Backends created through this fixture are closed after the test (even on failure)."""
    made: list[SumoBackend] = []

    def _make(cfg: SumoConfig, agents: tuple[AgentSpec, ...], sim_dt: float = 0.1) -> SumoBackend:
        b = SumoBackend(cfg, agents, sim_dt)
        made.append(b)
        return b

    yield _make
    for b in made:
        b.close()


# --------------------------------------------------------------------------- conversions


def test_front_bumper_and_compass_converted_to_centre_and_ccw_yaw(make) -> None:
    # North- and west-bound cars on the crossing's straight approach lanes (x = 4.8 / y = 4.8).
    b = make(_empty("intersection"), (_agent("n", "s2n", 0, 100.0, 5.0), _agent("w", "e2w", 0, 100.0, 0.0)))
    assert isinstance(b, Backend)
    w = b.reset(0)
    rn, rw = w.agent_rows
    # front at (4.8, -250 + 100): the centre is 2.3 m (half a 4.6 m car) behind it.
    np.testing.assert_allclose(w.pos[rn], [4.8, -152.3, 0.8], atol=1e-9)
    np.testing.assert_allclose(w.yaw[rn], math.pi / 2, atol=1e-12)
    np.testing.assert_allclose(w.vel[rn], [0.0, 5.0], atol=1e-9)
    np.testing.assert_allclose(w.pos[rw], [150.0 + 2.3, 4.8, 0.8], atol=1e-9)
    assert abs(abs(float(w.yaw[rw])) - math.pi) < 1e-12
    np.testing.assert_allclose(w.size[rn], [4.6, 1.9, 1.6])
    assert w.cls[rn] == ObjectClass.CAR and w.is_agent.all()


def test_conversion_on_an_oblique_ramp_matches_lane_geometry(make) -> None:
    import sumolib

    b = make(_empty("merge"), (_agent("r", "ramp", 0, 100.0, 0.0, vtype="truck"),))
    w = b.reset(0)
    lane = sumolib.net.readNet(str(networks_dir() / "merge" / "merge.net.xml")).getLane("ramp_0")
    p0, p1 = np.array(lane.getShape()[0]), np.array(lane.getShape()[1])
    u = (p1 - p0) / np.linalg.norm(p1 - p0)
    front = p0 + 100.0 * lane.getLength() / sumolib.geomhelper.polyLength(lane.getShape()) * u
    r = w.agent_rows[0]
    # SUMO keeps geometry at 0.01 m, so its own heading of the oblique lane differs by ~1e-4 rad.
    np.testing.assert_allclose(w.pos[r, :2], front - 6.0 * u, atol=2e-3)  # 12 m truck
    np.testing.assert_allclose(w.pos[r, 2], 1.9, atol=1e-9)  # 3.8 m high
    np.testing.assert_allclose(w.yaw[r], math.atan2(u[1], u[0]), atol=3e-4)
    # and exactly: centre + half length along yaw is SUMO's front bumper
    raw = np.array(b.simulation.vehicle.getPosition("cav.r"))
    np.testing.assert_allclose(w.pos[r, :2] + 6.0 * np.array([math.cos(w.yaw[r]), math.sin(w.yaw[r])]), raw, atol=1e-9)
    assert w.yaw[r] == pytest.approx(math.radians(90.0 - b.simulation.vehicle.getAngle("cav.r")), abs=1e-12)
    assert w.cls[r] == ObjectClass.TRUCK
    assert abs(w.agents.heading_error[0]) < 3e-4 and abs(w.agents.lateral_offset[0]) < 1e-9
    assert w.agents.dist_to_junction[0] == pytest.approx(lane.getLength() - 100.0, abs=1e-6)


# --------------------------------------------------------------------------- control


def test_accel_command_is_followed_and_clipped_to_vtype_limits(make) -> None:
    b = make(_empty("occluded_stop"), (_agent("a", "main", 1, 100.0, 10.0),))
    w = b.reset(0)
    w = b.step(AgentControl(np.array([1.5]), np.zeros(1, np.int8)), n_steps=10)
    w = b.step(AgentControl(np.array([1.5]), np.zeros(1, np.int8)), n_steps=10)
    assert _speed(w, 0) == pytest.approx(13.0, abs=1e-9)
    # Euler: position advances by the new speed each 0.1 s step.
    assert w.agents.odometer[0] == pytest.approx(sum((10 + 0.15 * k) * 0.1 for k in range(1, 21)), abs=1e-6)
    assert w.time == pytest.approx(2.0)
    w = b.step(AgentControl(np.array([-50.0]), np.zeros(1, np.int8)))  # emergencyDecel 9
    assert _speed(w, 0) == pytest.approx(13.0 - 0.9, abs=1e-9)
    w = b.step(AgentControl(np.array([50.0]), np.zeros(1, np.int8)))  # accel 2.6
    assert _speed(w, 0) == pytest.approx(12.1 + 0.26, abs=1e-9)
    w = b.step(AgentControl(np.array([-9.0]), np.zeros(1, np.int8)), n_steps=30)
    assert _speed(w, 0) == 0.0  # never negative


def test_control_is_validated(make) -> None:
    b = make(_empty("occluded_stop"), (_agent("a", "main", 1, 100.0, 10.0),))
    with pytest.raises(BackendError, match="before a successful reset"):
        b.step(_idle(b))
    b.reset(0)
    with pytest.raises(BackendError, match="1 rows"):
        b.step(AgentControl.idle(2))
    with pytest.raises(BackendError, match="finite"):
        b.step(AgentControl(np.array([np.nan]), np.zeros(1, np.int8)))
    with pytest.raises(BackendError, match="-1, 0 or"):
        b.step(AgentControl(np.zeros(1), np.array([2], np.int8)))
    with pytest.raises(BackendError, match="n_steps"):
        b.step(_idle(b), n_steps=0)


@pytest.mark.parametrize("duration", [0.0, 2.0])
def test_lane_change_command_moves_lane_index(make, duration: float) -> None:
    b = make(
        _empty("occluded_stop", lanechange_duration_s=duration),
        (_agent("a", "main", 1, 100.0, 15.0), _agent("b", "main", 0, 200.0, 15.0)),
    )
    b.reset(0)
    w = b.step(AgentControl(np.zeros(2), np.array([1, -1], np.int8)))  # b has no lane to its right
    if duration == 0.0:
        assert list(w.agents.lane_index) == [2, 0]
    else:
        assert w.agents.lane_index[0] == 1 and w.agents.lateral_offset[0] > 0.1  # drifting left
        assert w.agents.heading_error[0] > 0.0
        w = b.step(AgentControl(np.zeros(2), np.array([1, 0], np.int8)), n_steps=25)  # busy: ignored
        assert list(w.agents.lane_index) == [2, 0]
        w = b.step(_idle(b), n_steps=10)
    assert list(w.agents.lane_index) == [2, 0]
    assert abs(w.agents.lateral_offset[0]) < 1e-6
    assert w.pos[w.agent_rows[0], 1] == pytest.approx(-1.75, abs=0.05)  # lane 2 centre
    w = b.step(AgentControl(np.zeros(2), np.array([1, 0], np.int8)), n_steps=30)  # no lane left of 2
    assert list(w.agents.lane_index) == [2, 0]


def test_forced_collision_with_a_stopped_car_is_reported(make) -> None:
    stopped = ScriptedVehicle(id="stopped", route="main", lane=1, position_m=160.0, stop=True)
    b = make(_empty("occluded_stop", scripted=(stopped,)), (_agent("a", "main", 1, 100.0, 15.0),))
    w = b.reset(0)
    sid = int(w.ids[~w.is_agent][0])
    aid = int(w.ids[w.agent_rows[0]])
    first = None
    for k in range(1, 60):
        w = b.step(_idle(b))
        if w.agents.collided[0]:
            first = k
            break
        assert len(w.collisions) == 0
    # front 100 + 15 t reaches the stopped car's rear (160 - 4.6) between 3.6 s and 3.7 s.
    assert first == 37
    assert w.collisions.tolist() == [[aid, sid]]
    assert np.hypot(*w.vel[~w.is_agent][0]) == 0.0


def test_remove_agent_and_route_end(make) -> None:
    b = make(_empty("occluded_stop"), (_agent("a", "main", 1, 100.0, 10.0), _agent("b", "main", 0, 1480.0, 20.0)))
    w = b.reset(0)
    aid = int(w.ids[w.agent_rows[0]])
    b.remove_agent(0)
    w = b.step(_idle(b), n_steps=15)  # b: 1480 + 20 * 1.5 m > 1500 m
    assert w.agent_rows[0] == -1 and not w.agents.present[0] and aid not in w.ids
    assert not w.agents.route_done[0]
    assert w.agents.route_done[1] and not w.agents.present[1] and w.agent_rows[1] == -1  # drove off the end
    assert len(w) == 0
    w = b.step(_idle(b))  # stepping with absent agents is fine
    with pytest.raises(BackendError, match="agent index"):
        b.remove_agent(5)


# --------------------------------------------------------------------------- episodes


def _trace(b: SumoBackend, seed: int, frames: int = 25) -> list[WorldState]:
    out = [b.reset(seed)]
    ctl = AgentControl(np.linspace(-1.0, 1.0, len(b.agent_names)), np.zeros(len(b.agent_names), np.int8))
    out += [b.step(ctl, n_steps=2) for _ in range(frames)]
    return out


def _same(a: list[WorldState], b: list[WorldState]) -> bool:
    if len(a) != len(b):
        return False
    keys = ("ids", "cls", "pos", "yaw", "vel", "size", "agent_rows")
    return all(
        len(x) == len(y) and all(np.array_equal(getattr(x, k), getattr(y, k)) for k in keys)
        for x, y in zip(a, b, strict=True)
    )


def test_same_seed_is_bit_identical_and_other_seed_differs(make) -> None:
    _, cfg, agents = _load("highway")
    b = make(cfg, agents)
    t1 = _trace(b, 7)
    t2 = _trace(b, 7)
    assert _same(t1, t2)
    assert all(np.array_equal(x.agents.odometer, y.agents.odometer) for x, y in zip(t1, t2, strict=True))
    assert not _same(t1, _trace(b, 8))
    # ids: unique per frame, first-seen order, stable for the agents
    for w in t1:
        assert len(np.unique(w.ids)) == len(w) and np.all(np.diff(w.ids) > 0)
    assert all(np.array_equal(w.ids[w.agent_rows], t1[0].ids[t1[0].agent_rows]) for w in t1)


def test_second_live_libsumo_backend_is_refused(make) -> None:
    cfg = _empty("occluded_stop")
    agents = (_agent("a", "main", 1, 100.0, 10.0),)
    first = make(cfg, agents)
    first.reset(0)
    with pytest.raises(BackendError, match=r'close the other env.*connection="traci"'):
        SumoBackend(cfg, agents)
    first.close()
    first.close()  # idempotent
    second = make(cfg, agents)
    assert len(second.reset(0)) == 1
    with pytest.raises(BackendError, match="close the other env"):
        first.reset(0)  # the closed one cannot take the slot back while the second lives
    second.close()
    assert len(first.reset(0)) == 1  # reset after close works
    first.close()
    ghost = SumoBackend(cfg, agents)  # not kept by the fixture
    ghost.reset(0)
    del ghost
    gc.collect()  # an owner that is garbage collected frees the slot
    third = make(cfg, agents)
    assert len(third.reset(0)) == 1


def test_two_traci_backends_run_side_by_side(make) -> None:
    cfg = SumoConfig(network="occluded_stop", connection="traci", flows=(FlowSpec("main", 1500.0, 10.0),), warmup_s=5.0)
    agents = (_agent("a", "main", 1, 300.0, 15.0),)
    b1, b2, b3 = make(cfg, agents), make(cfg, agents), make(cfg, agents)
    w1, w2, w3 = b1.reset(3), b2.reset(3), b3.reset(4)
    ctl = AgentControl(np.array([0.5]), np.zeros(1, np.int8))
    for _ in range(10):
        w1, w2, w3 = b1.step(ctl, 2), b2.step(ctl, 2), b3.step(ctl, 2)
        assert np.array_equal(w1.pos, w2.pos) and np.array_equal(w1.ids, w2.ids)
    assert not (len(w1) == len(w3) and np.array_equal(w1.pos, w3.pos))
    assert _speed(w1, 0) == pytest.approx(15.0 + 0.5 * 2.0, abs=1e-9)
    b1.close()
    b1.close()
    assert len(b2.step(ctl)) == len(w2)  # the other connection lives on


@pytest.mark.parametrize("connection", ["libsumo", "traci"])
def test_reset_after_an_error_works(make, connection: str) -> None:
    b = make(_empty("occluded_stop", connection=connection), (_agent("a", "main", 1, 100.0, 10.0),))
    b.reset(0)
    b.simulation.close()  # the simulation dies behind the backend's back
    with pytest.raises(BackendError, match="SUMO failed"):
        b.step(_idle(b))
    with pytest.raises(BackendError):
        b.step(_idle(b))
    w = b.reset(1)
    assert len(b.step(_idle(b))) == len(w) == 1


def test_static_info_geometry_and_junction_distance(make) -> None:
    _, cfg, agents = _load("intersection")
    b = make(cfg, agents)
    geo = b.lane_geometry()
    assert len(geo.centerlines) == len(geo.widths) and np.all(geo.widths == 3.2)
    w0 = b.reset(0)
    assert len(w0.occluders) == 4 and all(p.shape == (4, 2) for p in w0.occluders)
    # ego (s2n) is 239.6 - 150 m from the stop line; at its spawn speed it closes v * 0.2 s per frame.
    v = agents[0].spawn.speed
    assert w0.agents.dist_to_junction[0] == pytest.approx(89.6, abs=1e-6)
    w1 = b.step(_idle(b), 2)
    assert w1.agents.dist_to_junction[0] == pytest.approx(89.6 - 0.2 * v, abs=1e-6)
    assert w1.agents.speed_limit[0] == pytest.approx(13.89)
    assert list(w1.agents.num_lanes) == [2, 2, 2] and list(w1.agents.lane_index) == [a.spawn.lane for a in agents]


# --------------------------------------------------------------------------- scenarios


@pytest.mark.parametrize("name", SCENARIO_NAMES)
def test_scenario_builds_resets_and_steps(make, name: str) -> None:
    d, cfg, agents = _load(name)
    assert set(d) >= {"name", "description", "duration_s", "backend", "agents"} and d["backend"]["kind"] == "sumo"
    b = make(cfg, agents)
    w = b.reset(0)
    assert w.agents.present.all() and np.all(w.agent_rows >= 0)
    assert len(w.occluders) == len(cfg.occluders)
    for _ in range(10):
        w = b.step(_idle(b), 2)
    assert w.time == pytest.approx(2.0)
    assert w.agents.present.all() and w.agents.on_road.all() and not w.agents.collided.any()
    if name == "highway":
        assert 80 <= len(w) <= 130
        assert len(set(w.agents.lane_index.tolist())) == 4
        ax = w.pos[w.agent_rows, 0]
        assert ax.max() - ax.min() < 130
        assert np.all(np.isinf(w.agents.dist_to_junction))


def test_truck_share_matches_config(make) -> None:
    cfg = SumoConfig(
        network="highway", flows=(FlowSpec("main", 3000.0, 60.0),), truck_fraction=0.3, bus_fraction=0.1, warmup_s=0.0
    )
    b = make(cfg, ())
    seen: dict[int, int] = {}
    w = b.reset(5)
    for _ in range(30):
        seen.update(zip(w.ids.tolist(), w.cls.tolist(), strict=True))
        w = b.step(AgentControl.idle(0), 5)
    cls = np.array(list(seen.values()))
    n = len(cls)
    assert n > 150
    for c, p in ((ObjectClass.TRUCK, 0.3), (ObjectClass.BUS, 0.1)):
        assert abs(np.mean(cls == c) - p) < 4 * math.sqrt(p * (1 - p) / n)


def test_occluded_stop_truck_swerves_late(make) -> None:
    d, cfg, agents = _load("occluded_stop")
    truck_cfg = next(s for s in cfg.scripted if s.id == "truck")
    stop_cfg = next(s for s in cfg.scripted if s.id == "stopped")
    b = make(cfg, agents)
    w = b.reset(0)
    truck = b.object_id("scr.truck")
    stopped_rear = stop_cfg.position_m - 4.6
    prev_gap = None
    for _ in range(150):
        w = b.step(AgentControl(np.array([-0.3, 0.0]), np.zeros(2, np.int8)))  # ego drops back a little
        r = int(np.flatnonzero(w.ids == truck)[0])
        gap = stopped_rear - (w.pos[r, 0] + 6.0 * math.cos(w.yaw[r]))
        if w.pos[r, 1] < -5.25 - 0.01:  # started moving right
            hi = truck_cfg.lane_change_gap_m + truck_cfg.lane_change_gap_jitter_m
            lo = truck_cfg.lane_change_gap_m - truck_cfg.lane_change_gap_jitter_m
            # fired within one step (2.4 m at 24 m/s) of crossing its jittered trigger gap
            assert prev_gap is not None and lo - 2.5 < gap <= hi + 1e-6 and prev_gap > lo
            assert _speed_of(w, truck) == pytest.approx(truck_cfg.speed, abs=0.05)  # it never braked
            break
        prev_gap = gap
    else:
        pytest.fail("truck never changed lane")
    assert not np.any(w.collisions == b.object_id("scr.stopped"))
    assert d["control"]["action"] == "continuous"


def _speed_of(w: WorldState, iid: int) -> float:
    return float(np.hypot(*w.vel[np.flatnonzero(w.ids == iid)[0]]))


def _cut_out(ignore: bool, **kw: object) -> tuple[ScriptedVehicle, ...]:
    return (
        ScriptedVehicle(id="stopped", route="main", lane=1, position_m=300.0, stop=True),
        ScriptedVehicle(
            id="truck",
            vtype="truck",
            route="main",
            lane=1,
            position_m=150.0,
            speed=20.0,
            lane_change_near="stopped",
            lane_change_gap_m=15.0,
            target_lane=0,
            ignore_target=ignore,
            lane_change_speed_lat=4.0,
            **kw,  # type: ignore[arg-type]
        ),
    )


@pytest.mark.parametrize("ignore", [False, True])
def test_ignore_target_holds_speed_until_the_swerve_then_sumo_drives(make, ignore: bool) -> None:
    b = make(_empty("occluded_stop", scripted=_cut_out(ignore)), ())
    b.reset(0)
    truck, stopped = b.object_id("scr.truck"), b.object_id("scr.stopped")
    v_at_swerve = ys = None
    speeds = []
    for _ in range(120):
        w = b.step(_idle(b))
        r = int(np.flatnonzero(w.ids == truck)[0])
        speeds.append(_speed_of(w, truck))
        if v_at_swerve is None and w.pos[r, 1] < -5.25 - 0.01:
            v_at_swerve = speeds[-1]
        ys = w.pos[r, 1]
        assert not np.any(w.collisions == stopped)
    assert v_at_swerve is not None
    if ignore:
        assert v_at_swerve == pytest.approx(20.0, abs=0.05)  # no braking for the stopped car
        assert ys == pytest.approx(-8.75, abs=0.05)  # in the right lane
        assert b._scripts.released[1] and not b._scripts.raw[1]  # back under SUMO's car following
        assert speeds[-1] == pytest.approx(20.0, abs=0.5)
    else:
        assert v_at_swerve < 17.0  # SUMO's car following brakes for the stopped car first


def test_scripted_jitter_is_seeded_and_bounded(make) -> None:
    b = make(_empty("occluded_stop", scripted=_cut_out(True, position_jitter_m=5.0, lane_change_gap_jitter_m=3.0)), ())

    def draw(seed: int) -> tuple[float, float]:
        w = b.reset(seed)
        r = int(np.flatnonzero(w.ids == b.object_id("scr.truck"))[0])
        return float(w.pos[r, 0] + 6.0), float(b._scripts.lc_gap[1])

    a0, a0b, a1, a2 = draw(0), draw(0), draw(1), draw(2)
    assert a0 == a0b  # same seed, same draw
    assert len({a0, a1, a2}) == 3  # episodes are not copies
    for front, gap in (a0, a1, a2):
        assert 145.0 - 1e-6 <= front <= 155.0 + 1e-6 and 12.0 <= gap <= 18.0
    assert b._scripts.lc_gap[0] == 0.0  # the stopped car has no trigger


# --------------------------------------------------------------------------- config


def test_network_is_checked_where_the_backend_is_built_not_in_the_config() -> None:
    cfg = SumoConfig(network="nowhere")  # the config does not look at the file system
    assert cfg.network == "nowhere"
    with pytest.raises(ConfigError, match=r"backend\.sumo\.network must be one of .*'highway'.*; got 'nowhere'"):
        SumoBackend(cfg, ())
    with pytest.raises(ConfigError, match=r"backend\.sumo\.network must be a non-empty identifier"):
        SumoConfig(network="../highway")
    with pytest.raises(ConfigError, match=r"backend\.sumo\.network"):
        SumoConfig(network="")


def test_config_errors_name_the_field() -> None:
    with pytest.raises(ConfigError, match="truck_fraction"):
        SumoConfig(truck_fraction=1.5)
    with pytest.raises(ConfigError, match="truck_fraction \\+ bus_fraction"):
        SumoConfig(truck_fraction=0.6, bus_fraction=0.6)
    with pytest.raises(ConfigError, match="occluders\\[0\\]"):
        SumoConfig(occluders=(((0.0, 0.0), (1.0, 1.0)),))
    with pytest.raises(ConfigError, match="unknown key"):
        build(SumoConfig, {"network": "highway", "density": 3})
    with pytest.raises(ConfigError, match="target_lane"):
        ScriptedVehicle(id="x", route="main", lane_change_at_s=3.0)
    with pytest.raises(ConfigError, match="depart_lane"):
        FlowSpec("main", depart_lane="middle")
    with pytest.raises(ConfigError, match=r"spawn.lane must be in \[0, 3\]"):
        SumoBackend(_empty("highway"), (_agent("a", "main", 5, 10.0, 10.0),))
    with pytest.raises(ConfigError, match=r"spawn speed must be in \[0, 25\] for vtype 'truck'"):
        SumoBackend(_empty("highway"), (_agent("a", "main", 0, 10.0, 30.0, vtype="truck"),))
    with pytest.raises(ConfigError, match="not a route"):
        SumoBackend(_empty("highway"), (_agent("a", "ramp", 0, 10.0, 10.0),))
    with pytest.raises(ConfigError, match="position_jitter_m must be in"):
        ScriptedVehicle(id="x", route="main", position_m=3.0, position_jitter_m=5.0)
    with pytest.raises(ConfigError, match="lane_change_gap_jitter_m needs lane_change_near"):
        ScriptedVehicle(id="x", route="main", lane_change_gap_jitter_m=2.0)
    with pytest.raises(ConfigError, match="ignore_target needs lane_change_near"):
        ScriptedVehicle(id="x", route="main", ignore_target=True)
    with pytest.raises(ConfigError, match="lane_change_speed_lat"):
        ScriptedVehicle(id="x", route="main", lane_change_speed_lat=-1.0)
    with pytest.raises(ConfigError, match="beyond route"):
        SumoBackend(
            _empty(
                "occluded_stop",
                scripted=(ScriptedVehicle(id="x", route="main", position_m=1495.0, position_jitter_m=10.0),),
            ),
            (),
        )
    with pytest.raises(ConfigError, match="names no agent"):
        bad = ScriptedVehicle(id="t", route="main", lane_change_near="ghost", lane_change_gap_m=5.0, target_lane=0)
        SumoBackend(_empty("highway", scripted=(bad,)), ())


def _inside(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon for (N, 2) points."""
    x, y = pts[:, 0:1], pts[:, 1:2]
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        cross = ((y0 > y) != (y1 > y)) & (x < (x1 - x0) * (y - y0) / (y1 - y0) + x0)
    return (cross.sum(axis=1) % 2) == 1


@pytest.mark.parametrize("name", ["merge", "intersection"])
def test_occluders_stand_off_the_road(make, name: str) -> None:
    _, cfg, agents = _load(name)
    geo = make(cfg, agents).lane_geometry()
    assert cfg.occluders
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert _inside(np.array([[0.5, 0.5], [2.0, 0.5]]), square).tolist() == [True, False]
    for line, width in zip(geo.centerlines, geo.widths, strict=True):
        seg = np.diff(line, axis=0)
        n = np.stack([-seg[:, 1], seg[:, 0]], axis=1) / np.linalg.norm(seg, axis=1, keepdims=True)
        for t in np.linspace(0.0, 1.0, 50):
            for side in (-0.5, 0.5):  # both lane borders
                pts = line[:-1] + t * seg + side * width * n
                for poly in cfg.occluders:
                    assert not _inside(pts, np.asarray(poly)).any()


# --------------------------------------------------------------------------- registry and imports


def test_importing_backends_and_sumo_config_loads_no_simulator() -> None:
    code = (
        "import sys\n"
        "import refpts_env.backends, refpts_env.backends.sumo, refpts_env.backends.highway\n"
        "from refpts_env.backends.sumo import SumoBackend, SumoConfig\n"
        "from refpts_env.backends.sumo.config import SumoConfig as C\n"
        "C(network='highway')\n"
        "print(sorted(m for m in ('libsumo', 'traci', 'sumolib', 'highway_env') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_one_registry_names_the_backends_and_their_configs() -> None:
    assert BACKEND_NAMES == ("sumo", "highway_env") == tuple(BACKENDS)
    assert BACKENDS["sumo"].config_type is SumoConfig
    assert BACKENDS["highway_env"].config_type is HighwayEnvConfig
    assert all(BACKENDS[n].name == n for n in BACKEND_NAMES)
    with pytest.raises(TypeError):
        BACKENDS["carla"] = BACKENDS["sumo"]  # type: ignore[index]
    spec = SimpleNamespace(kind="carla", sumo=None, highway_env=None)
    with pytest.raises(BackendError, match="unknown backend 'carla'; known: sumo, highway_env"):
        make_backend(spec, (), 0.1)  # type: ignore[arg-type]
    spec = SimpleNamespace(kind="sumo", sumo=None, highway_env=HighwayEnvConfig())
    with pytest.raises(BackendError, match=r"needs a SumoConfig in backend\.sumo, got NoneType"):
        make_backend(spec, (), 0.1)  # type: ignore[arg-type]


def test_make_backend_builds_sumo_with_agents_for_this_backend() -> None:
    spec = SimpleNamespace(kind="sumo", sumo=_empty("highway"), highway_env=None)
    b = make_backend(spec, (_agent("a", "main", 1, 100.0, 10.0),), 0.1)  # type: ignore[arg-type]
    try:
        assert isinstance(b, SumoBackend) and b.agent_names == ("a",)
        assert b.reset(0).agents.present.tolist() == [True]
    finally:
        b.close()


def test_simulation_handle_and_bare_loop() -> None:
    cfg, agents = _empty("highway"), (_agent("a", "main", 1, 100.0, 10.0),)
    b = SumoBackend(cfg, agents)
    with pytest.raises(BackendError, match="call reset"):
        _ = b.simulation
    b.reset(0)
    assert b.simulation.vehicle.getIDList() == ("cav.a",)
    b.close()
    assert bare_sumo_loop(cfg, agents, 5, 0) > 0.0


# ---------------------------------------------------------------------- speed changes (issue 13): same values
# References: the readout and control arithmetic as they were before the speed work, bit for bit.


def _ref_read_boxes(res, table):
    from refpts_env.backends.sumo.connection import ANGLE, POS3D, SPEED
    from refpts_env.geometry import wrap_angle

    vals = list(res.values())
    n = len(vals)
    ids = np.fromiter((table.ids[k] for k in res), np.int64, n)
    order = np.argsort(ids, kind="stable")
    ids = ids[order]
    xyz = np.array([v[POS3D] for v in vals], dtype=np.float64).reshape(n, 3)[order]
    ang = np.fromiter((v[ANGLE] for v in vals), np.float64, n)[order]
    spd = np.fromiter((v[SPEED] for v in vals), np.float64, n)[order]
    length, width, height = table.length[ids], table.width[ids], table.height[ids]
    yaw = wrap_angle(np.radians(90.0 - ang))
    c, s = np.cos(yaw), np.sin(yaw)
    pos = np.empty((n, 3))
    pos[:, 0] = xyz[:, 0] - 0.5 * length * c
    pos[:, 1] = xyz[:, 1] - 0.5 * length * s
    pos[:, 2] = xyz[:, 2] + 0.5 * height
    vel = np.stack([spd * c, spd * s], axis=1)
    size = np.stack([length, width, height], axis=1)
    agent = table.agent[ids]
    agent_rows = np.full(len(table._agent_sids), -1, np.int64)
    rows = np.flatnonzero(agent >= 0)
    agent_rows[agent[rows]] = rows
    return dict(ids=ids, pos=pos, yaw=yaw, vel=vel, size=size, cls=table.cls[ids], agent=agent, agent_rows=agent_rows)


def _ref_lane_heading(info, lane_pos):
    total = float(info.cum[-1])
    if total <= 0.0:
        return 0.0
    s = lane_pos * total / info.length if info.length > 0.0 else 0.0
    k = int(np.clip(np.searchsorted(info.cum, s, side="right") - 1, 0, info.shape.shape[0] - 2))
    d = info.shape[k + 1] - info.shape[k]
    return math.atan2(d[1], d[0])


def _bits(a) -> bytes:
    return np.asarray(a, np.float64).tobytes()


def test_read_boxes_equals_reference_over_changing_vehicle_sets() -> None:
    """The cached row layout (rebuilt on departures/arrivals, vType re-adds, growth) gives the reference's boxes."""
    from conftest import assert_identical

    from refpts_env.backends.sumo.connection import ANGLE, POS3D, SPEED
    from refpts_env.backends.sumo.readout import VehicleTable, VType, read_boxes

    rng = np.random.default_rng(5)
    agents = ("cav.a", "cav.b", "cav.c")
    table = VehicleTable(agents, capacity=4)  # grows several times
    sids = [f"v{rng.integers(1000)}.{k}" for k in range(300)] + list(agents)
    rng.shuffle(sids)
    alive: list[str] = []
    angles = np.array([0.0, 90.0, 180.0, 270.0, 360.0, -90.0, 450.0, 89.99999999, 1e-300, -0.0, 180.0 + 1e-13])
    for frame in range(120):
        if frame % 3 == 0 or not alive:  # departures (new rows) on some frames only: the layout is reused between
            for sid in sids[len(table.ids) : len(table.ids) + int(rng.integers(0, 4))]:
                vt = VType(*rng.uniform(0.5, 20.0, 3), int(rng.integers(0, 5)), 2.6, 9.0, 50.0)
                table.add(sid, vt)
                alive.append(sid)
        if frame % 5 == 0 and alive:  # arrivals
            for j in sorted(rng.choice(len(alive), int(rng.integers(0, 3)), replace=False), reverse=True):
                alive.pop(j)
        if frame == 61 and alive:  # re-added with another vType (same vehicle set): its static row changes
            table.add(alive[0], VType(3.0, 2.0, 1.0, 2, 2.6, 9.0, 50.0))
        keep = alive if frame % 17 else alive[:1] if frame % 34 else []  # one vehicle; none
        res = {}
        for sid in sorted(keep):  # SUMO returns its results ordered by id
            a = angles[rng.integers(angles.size)] if rng.random() < 0.2 else rng.uniform(-720.0, 720.0)
            res[sid] = {POS3D: tuple(rng.uniform(-1e3, 1e3, 3)), ANGLE: float(a), SPEED: float(rng.uniform(0, 40))}
        for _ in range(2):  # the second read hits the cached layout
            got = read_boxes(res, table)
            assert_identical({k: getattr(got, k) for k in _ref_read_boxes(res, table)}, _ref_read_boxes(res, table))
    assert table.length.shape[0] > 4


def test_lane_heading_equals_reference() -> None:
    """bisect over precomputed segment headings = searchsorted + clip + atan2 (boundaries, NaN, degenerate lanes)."""
    from refpts_env.backends.sumo.network import LaneInfo, lane_heading

    rng = np.random.default_rng(8)
    for k in (0, 1, 2, 3, 7, 40):
        for trial in range(20):
            shape = np.cumsum(rng.normal(0.0, 5.0, (k, 2)), axis=0) if k else np.zeros((0, 2))
            if trial == 1 and k >= 3:
                shape[2] = shape[1]  # a zero-length segment
            seg = np.hypot(*np.diff(shape, axis=0).T) if k else np.zeros(0)
            cum = np.concatenate([[0.0], np.cumsum(seg)])
            length = [0.0, float(cum[-1]), float(rng.uniform(1.0, 300.0))][trial % 3]
            info = LaneInfo(3, 3.2, 30.0, length, False, False, shape, cum)
            scale = length / cum[-1] if cum[-1] > 0 and length > 0 else 1.0
            pos = [*(cum * scale), *rng.uniform(-10.0, length + 10.0, 20), -0.0, np.nan, np.inf, -np.inf]
            for p in pos:
                assert _bits(lane_heading(info, float(p))) == _bits(_ref_lane_heading(info, float(p))), (k, trial, p)


def test_agent_states_equal_reference_path() -> None:
    """agent_states (Python lists, arrays once) gives the numpy reference's values on lanes of every kind."""
    from conftest import assert_identical

    from refpts_env.backends.sumo.connection import DISTANCE, LANE_ID, LANE_INDEX, LANEPOS, LANEPOS_LAT
    from refpts_env.backends.sumo.network import LaneInfo
    from refpts_env.backends.sumo.readout import agent_states
    from refpts_env.geometry import wrap_angle

    shape = np.array([[0.0, 0.0], [50.0, 10.0], [100.0, 0.0]])
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(shape, axis=0).T))])
    lanes = {
        "e_0": LaneInfo(2, 3.2, 30.0, 100.0, False, False, shape, cum),
        "e_1": LaneInfo(2, 3.5, 25.0, 100.0, True, False, shape, cum),
        ":j_0": LaneInfo(1, 3.0, 10.0, 8.0, True, True, shape[:2].copy(), cum[:2].copy()),
    }
    rng = np.random.default_rng(3)
    sids = ("cav.a", "cav.b", "cav.c", "cav.d", "cav.e")
    for trial in range(200):
        rows = np.where(rng.random(5) < 0.7, rng.permutation(5), -1).astype(np.int64)
        yaw = rng.uniform(-np.pi, np.pi, 5)
        res = {
            sid: {
                DISTANCE: float(rng.uniform(0, 1e3)),
                LANE_ID: ["e_0", "e_1", ":j_0", "nowhere"][rng.integers(4)],
                LANE_INDEX: int(rng.integers(2)),
                LANEPOS: float(rng.choice([0.0, 100.0, 120.0, rng.uniform(0, 100)])),
                LANEPOS_LAT: float(rng.normal()),
            }
            for sid in sids
        }
        pending = [("cav.b", "x")] if trial % 4 == 0 else []
        odo, odo_ref = np.arange(5.0), np.arange(5.0)
        done = rng.random(5) < 0.2
        got = agent_states(res, sids, rows, yaw, lanes, pending, odo, done)
        # reference: the numpy path as it was
        present = rows >= 0
        ref = dict(
            lane_index=np.full(5, -1, np.int64), num_lanes=np.zeros(5, np.int64), lane_width=np.full(5, np.nan),
            lateral_offset=np.full(5, np.nan), heading_error=np.full(5, np.nan), on_road=np.zeros(5, bool),
            dist_to_junction=np.full(5, np.inf), speed_limit=np.full(5, np.nan),
            collided=np.array([s == "cav.b" for s in sids]) if pending else np.zeros(5, bool),
        )  # fmt: skip
        for a in np.flatnonzero(present):
            r = res[sids[a]]
            odo_ref[a] = r[DISTANCE]
            info = lanes.get(r[LANE_ID])
            if info is None:
                continue
            ref["on_road"][a] = True
            ref["lane_index"][a] = r[LANE_INDEX]
            ref["num_lanes"][a] = info.num_lanes
            ref["lane_width"][a] = info.width
            ref["lateral_offset"][a] = r[LANEPOS_LAT]
            ref["speed_limit"][a] = info.speed
            lp = float(r[LANEPOS])
            if info.junction:
                ref["dist_to_junction"][a] = 0.0 if info.internal else max(info.length - lp, 0.0)
            ref["heading_error"][a] = float(wrap_angle(yaw[rows[a]] - _ref_lane_heading(info, lp)))
        ref.update(present=present, odometer=odo_ref.copy(), route_done=done.copy())
        assert_identical({k: getattr(got, k) for k in ref}, ref)
        assert_identical(odo, odo_ref)


def test_step_clip_equals_np_clip() -> None:
    """The per-agent clip on Python floats is np.clip's value bit for bit (signed zeros at the bounds too)."""
    from refpts_env.backends.sumo.backend import _clip

    rng = np.random.default_rng(1)
    edges = [0.0, -0.0, 2.6, -9.0, 2.6000000000000005, -9.000000000000002, 1e-300, -1e-300, 1e300, -1e300]
    bounds = [(-9.0, 2.6), (-0.0, 0.0), (0.0, 0.0), (-0.0, 2.6), (-9.0, -0.0), (-4.5, 4.5), (0.0, -0.0)]
    for lo, hi in bounds:
        for a in [*edges, lo, hi, *rng.uniform(-20, 20, 50)]:
            got = _clip(float(a), lo, hi)
            assert _bits(got) == _bits(np.clip(np.array([a]), np.array([lo]), np.array([hi]))[0]), (a, lo, hi)


def _compass_edges() -> np.ndarray:
    """Compass angles at and beside the kernel's branch and range thresholds, specials and random ones."""
    rng = np.random.default_rng(11)
    at = np.array([-450.0, 630.0, -90.0, 270.0, 90.0, 0.0, 360.0, 180.0, -270.0, 450.0, -0.0])
    near = np.concatenate([np.nextafter(at, np.inf), np.nextafter(at, -np.inf), at])
    special = np.array([np.nan, np.inf, -np.inf, 1e300, -1e300, 5e-324, 1e4, -1e4])
    return np.concatenate([near, special, rng.uniform(-720.0, 720.0, 2000), rng.uniform(0.0, 360.0, 2000)])


@pytest.mark.skipif(importlib.util.find_spec("numba") is None, reason="numba not installed")
def test_sumo_kernels_equal_numpy_path() -> None:
    """compass_to_yaw = wrap_angle(radians(90 - ang)) where it accepts (and it accepts every angle from SUMO);
    centre_and_velocity = the numpy path's centres and velocities, on random rows, thresholds and empty input."""
    from refpts_env.geometry import wrap_angle
    from refpts_env.kernels import sumo_kernels

    k = sumo_kernels()
    assert k is not None
    edges = _compass_edges()
    with np.errstate(invalid="ignore"):  # (inf)
        ref = wrap_angle(np.radians(90.0 - edges))
    accepted = 0
    for a, r in zip(edges, ref, strict=True):
        out = np.empty(1)
        if k.compass_to_yaw(np.array([a]), out):
            accepted += 1
            assert _bits(out) == _bits([r]), a
        else:
            assert not (-450.0 <= a < 630.0), a  # only NaN, infinities and far angles fall back
    assert accepted >= int(((edges > -450.0) & (edges < 630.0)).sum())
    assert k.compass_to_yaw(np.zeros(0), np.empty(0))
    ok = np.isfinite(edges) & (np.abs(edges) < 450.0)
    out = np.empty(int(ok.sum()))
    assert k.compass_to_yaw(edges[ok], out) and _bits(out) == _bits(ref[ok])
    rng = np.random.default_rng(2)
    for n in (0, 1, 7, 300):
        xyz, size, spd = rng.uniform(-1e3, 1e3, (n, 3)), rng.uniform(0.0, 20.0, (n, 3)), rng.uniform(0.0, 60.0, n)
        yaw = rng.uniform(-np.pi, np.pi, n)
        if n:
            size[0], spd[0], yaw[0] = (-0.0, 0.0, -0.0), -0.0, np.pi
        c, s = np.cos(yaw), np.sin(yaw)
        pos, vel = np.empty((n, 3)), np.empty((n, 2))
        k.centre_and_velocity(xyz, size, c, s, spd, pos, vel)
        ref_pos = np.stack(
            [xyz[:, 0] - 0.5 * size[:, 0] * c, xyz[:, 1] - 0.5 * size[:, 0] * s, xyz[:, 2] + 0.5 * size[:, 2]], 1
        )
        assert pos.tobytes() == ref_pos.reshape(n, 3).tobytes()
        assert vel.tobytes() == np.stack([spd * c, spd * s], 1).reshape(n, 2).tobytes()


@pytest.mark.parametrize("compiled", [True, False])
def test_read_boxes_with_and_without_kernels(monkeypatch: pytest.MonkeyPatch, compiled: bool) -> None:
    """read_boxes gives the reference's boxes on both paths, far compass angles (numpy fallback) included."""
    from conftest import assert_identical

    from refpts_env.backends.sumo import readout
    from refpts_env.backends.sumo.connection import ANGLE, POS3D, SPEED

    if compiled and importlib.util.find_spec("numba") is None:
        pytest.skip("numba not installed")
    if not compiled:
        monkeypatch.setattr(readout, "sumo_kernels", lambda: None)
    table = readout.VehicleTable(("cav.a",))
    edges = _compass_edges()
    rng = np.random.default_rng(4)
    for k in range(edges.size):
        table.add(f"v{k:05d}", readout.VType(*rng.uniform(0.5, 20.0, 3), 1, 2.6, 9.0, 50.0))
    for chunk in (edges[:0], edges[:1], edges[:40], edges[30:], edges[np.isfinite(edges)]):
        res = {
            f"v{k:05d}": {POS3D: tuple(rng.uniform(-1e3, 1e3, 3)), ANGLE: float(a), SPEED: float(rng.uniform(0, 40))}
            for k, a in zip(range(edges.size), chunk, strict=False)
        }
        with np.errstate(invalid="ignore"):  # (inf)
            got, ref = readout.read_boxes(res, table), _ref_read_boxes(res, table)
        assert_identical({k: getattr(got, k) for k in ref}, ref)
