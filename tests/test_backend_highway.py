"""highway-env backend: frame conversion, commands, collisions, determinism, lifecycle, intersection."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from highway_env.vehicle.kinematics import Vehicle

from refpts_env.agent_spec import AgentSpec, SpawnSpec
from refpts_env.backends.base import AgentControl, Backend, BackendError
from refpts_env.backends.highway import INTERSECTION_BUILDINGS, HighwayEnvBackend, HighwayEnvConfig, bare_highway_loop
from refpts_env.config import ConfigError, build
from refpts_env.types import ObjectClass


def _agent(name: str, lane: int = 0, pos: float = 100.0, speed: float = 20.0, route: str = "", vtype: str = "car"):
    return AgentSpec(name, vtype=vtype, spawn=SpawnSpec(route=route, lane=lane, position_m=pos, speed=speed))  # type: ignore[arg-type]


def _ctl(accel: list[float], lane: list[int] | None = None) -> AgentControl:
    return AgentControl(np.array(accel, float), np.array(lane or [0] * len(accel), np.int8))


EMPTY = HighwayEnvConfig(vehicles_count=0)


def test_protocol_and_flip_conversion_exact() -> None:
    b = HighwayEnvBackend(EMPTY, (_agent("a", lane=3, pos=50.0),))
    assert isinstance(b, Backend)
    w = b.reset(0)
    # our lane 3 of 4 = highway-env lane 0 (its leftmost, y = 0); heading east
    assert w.pos[w.agent_rows[0]].tolist() == [50.0, 0.0, 0.75]
    assert w.agents.lane_index.tolist() == [3] and w.agents.num_lanes.tolist() == [4]
    # Hand-placed vehicle in highway-env's frame (y down, heading clockwise on screen)
    road = b.road
    v = Vehicle(road, [250.0, 6.0], heading=0.3, speed=10.0)
    road.vehicles.append(v)
    w = b.state()
    r = int(np.flatnonzero(~w.is_agent)[0])
    assert w.pos[r].tolist() == [250.0, -6.0, 0.75]
    assert w.yaw[r] == -0.3
    np.testing.assert_array_equal(w.vel[r], [10.0 * math.cos(-0.3), 10.0 * math.sin(-0.3)])
    assert w.size[r].tolist() == [5.0, 2.0, 1.5]
    assert w.cls[r] == ObjectClass.CAR
    # highway-env's velocity, flipped
    np.testing.assert_allclose(w.vel[r], v.velocity * [1.0, -1.0], rtol=0, atol=1e-12)
    # Lateral offset and heading error: moving the agent up the screen (-y there) is to its left here.
    ag = b._agents_v[0]
    ag.position = ag.position + np.array([0.0, -0.5])
    ag.heading = -0.1  # turning up the screen = counter-clockwise here
    w = b.state()
    assert w.agents.lateral_offset[0] == pytest.approx(0.5, abs=1e-12)
    assert w.agents.heading_error[0] == pytest.approx(0.1, abs=1e-12)
    assert w.yaw[w.agent_rows[0]] == pytest.approx(0.1, abs=1e-15)
    b.close()


def test_lane_geometry_in_our_frame() -> None:
    b = HighwayEnvBackend(HighwayEnvConfig(vehicles_count=0, lanes_count=3, road_length_m=500.0), (_agent("a"),))
    b.reset(0)
    g = b.lane_geometry()
    ys = sorted(float(c[0, 1]) for c in g.centerlines)
    assert ys == [-8.0, -4.0, 0.0]
    assert all(c[-1, 0] == 500.0 for c in g.centerlines)
    assert g.widths.tolist() == [4.0, 4.0, 4.0]
    b.close()


def test_agent_follows_accel_command_and_limits() -> None:
    cfg = HighwayEnvConfig(vehicles_count=0, agent_max_accel=5.0, agent_max_decel=9.0)
    b = HighwayEnvBackend(cfg, (_agent("a", lane=1, pos=100.0, speed=20.0), _agent("b", lane=2, pos=100.0, speed=20.0)))
    w0 = b.reset(1)
    w = b.step(_ctl([2.0, 100.0]), n_steps=10)  # b's command is clipped to 5 m/s^2
    speed = np.hypot(*w.vel[w.agent_rows].T)
    assert speed == pytest.approx([22.0, 25.0], abs=1e-9)
    # distance = sum of speeds before each 0.1 s step: 0.1 * (10*20 + a*0.1*45)
    assert w.agents.odometer == pytest.approx([20.9, 22.25], abs=1e-9)
    assert w.pos[w.agent_rows, 0] - w0.pos[w0.agent_rows, 0] == pytest.approx([20.9, 22.25], abs=1e-9)
    assert w.pos[w.agent_rows, 1] == pytest.approx(w0.pos[w0.agent_rows, 1], abs=1e-12)  # no drift off the lane
    assert w.time == pytest.approx(1.0)
    # Hard braking: clipped to 9 m/s^2 and never below zero speed.
    speeds = []
    for _ in range(8):
        w = b.step(_ctl([-50.0, -50.0]), n_steps=1)
        speeds.append(np.hypot(*w.vel[w.agent_rows].T))
    speeds = np.array(speeds)
    assert speeds[0] == pytest.approx([22.0 - 0.9, 25.0 - 0.9], abs=1e-9)
    assert speeds.min() >= 0.0
    w = b.step(_ctl([-50.0, -50.0]), n_steps=30)
    assert np.hypot(*w.vel[w.agent_rows].T) == pytest.approx([0.0, 0.0], abs=1e-12)
    b.close()


def test_lane_change_left_increases_lane_index_and_y() -> None:
    b = HighwayEnvBackend(EMPTY, (_agent("a", lane=1, speed=25.0), _agent("b", lane=3, pos=200.0, speed=25.0)))
    w0 = b.reset(2)
    y0 = w0.pos[w0.agent_rows, 1].copy()
    w = b.step(_ctl([0.0, 0.0], [1, 1]), n_steps=1)  # b is in the leftmost lane: its request is ignored
    for _ in range(25):
        w = b.step(_ctl([0.0, 0.0]), n_steps=2)
    assert w.agents.lane_index.tolist() == [2, 3]
    dy = w.pos[w.agent_rows, 1] - y0
    assert dy[0] == pytest.approx(4.0, abs=0.05)  # one lane width to the left = north when heading east
    assert dy[1] == pytest.approx(0.0, abs=1e-12)
    assert abs(w.agents.lateral_offset[0]) < 0.05
    # and back to the right
    w = b.step(_ctl([0.0, 0.0], [-1, 0]), n_steps=1)
    for _ in range(25):
        w = b.step(_ctl([0.0, 0.0]), n_steps=2)
    assert w.agents.lane_index.tolist() == [1, 3]
    assert w.pos[w.agent_rows[0], 1] == pytest.approx(y0[0], abs=0.05)
    b.close()


def test_rear_end_collision_pair_and_flags() -> None:
    agents = (
        _agent("a0", lane=0, pos=100.0),
        _agent("a1", lane=2, pos=100.0),
        _agent("a2", lane=1, pos=200.0, speed=30.0),
        _agent("a3", lane=1, pos=230.0, speed=0.0),
    )
    b = HighwayEnvBackend(EMPTY, agents)
    w = b.reset(3)
    agent_ids = w.ids[w.agent_rows]
    hits = []
    for f in range(15):
        w = b.step(_ctl([0.0, 0.0, 0.0, 0.0]), n_steps=2)
        if len(w.collisions) or w.agents.collided.any():
            hits.append((f, w.collisions.tolist(), w.agents.collided.tolist()))
    assert len(hits) == 1, hits  # reported once, in the frame it happened
    _, pairs, collided = hits[0]
    assert pairs == [sorted([int(agent_ids[2]), int(agent_ids[3])])]
    assert collided == [False, False, True, True]
    b.close()


def test_collision_with_background_vehicle_attributed_to_the_right_agent() -> None:
    agents = (_agent("a0", lane=0, pos=100.0), _agent("a1", lane=3, pos=100.0), _agent("a2", lane=1, pos=200.0))
    b = HighwayEnvBackend(EMPTY, agents)
    b.reset(4)
    # A stopped car 20 m ahead of a2 (our lane 1 = highway-env lane 2, y = 8 there).
    wreck = Vehicle(b.road, [220.0, 8.0], heading=0.0, speed=0.0)
    b.road.vehicles.append(wreck)
    w = b.state()
    wreck_id = int(w.ids[~w.is_agent][0])
    a2_id = int(w.ids[w.agent_rows[2]])
    collided = np.zeros(3, bool)
    pairs: list[list[int]] = []
    for _ in range(10):
        w = b.step(_ctl([0.0, 0.0, 0.0]), n_steps=2)
        collided |= w.agents.collided
        pairs += w.collisions.tolist()
    assert collided.tolist() == [False, False, True]
    assert pairs == [sorted([a2_id, wreck_id])]
    b.close()


def _trace(b: HighwayEnvBackend, seed: int, n: int) -> list[tuple[np.ndarray, ...]]:
    w = b.reset(seed)
    out = [(w.ids, w.pos, w.yaw, w.vel, w.cls)]
    for k in range(n):
        accel = [1.0 * math.sin(0.3 * k), -0.5, 0.3]
        lane = [1 if k == 5 else 0, -1 if k == 9 else 0, 0]
        w = b.step(_ctl(accel, lane), n_steps=2)
        a = w.agents
        out.append((w.ids, w.pos, w.yaw, w.vel, w.cls, w.collisions, a.lane_index, a.lateral_offset, a.odometer))
    return out


def test_determinism_over_50_steps() -> None:
    cfg = HighwayEnvConfig(vehicles_count=20, truck_fraction=0.3)
    agents = (_agent("a", lane=0, pos=80.0), _agent("b", lane=2, pos=120.0), _agent("c", lane=1, pos=160.0))
    b1, b2 = HighwayEnvBackend(cfg, agents), HighwayEnvBackend(cfg, agents)
    t1, t2 = _trace(b1, 7, 50), _trace(b2, 7, 50)
    for s1, s2 in zip(t1, t2, strict=True):
        for x, y in zip(s1, s2, strict=True):
            np.testing.assert_array_equal(x, y)
    # the same backend reset again reproduces it too
    t3 = _trace(b1, 7, 10)
    for s1, s3 in zip(t1[:11], t3, strict=True):
        for x, y in zip(s1, s3, strict=True):
            np.testing.assert_array_equal(x, y)
    other = b2.reset(8)
    first = t1[0]
    assert len(other) != len(first[0]) or not np.array_equal(other.pos, first[1])
    b1.close()
    b2.close()


def test_truck_fraction_and_truck_boxes() -> None:
    cfg = HighwayEnvConfig(vehicles_count=200, truck_fraction=0.3, spawn_clearance_m=0.0)
    b = HighwayEnvBackend(cfg, (_agent("t", lane=0, pos=5.0, vtype="truck"),))
    w = b.reset(11)
    bg = ~w.is_agent
    trucks = w.cls[bg] == ObjectClass.TRUCK
    n = int(bg.sum())
    assert n >= 195
    # binomial(n, 0.3): 4 standard deviations
    assert abs(trucks.sum() - 0.3 * n) < 4 * math.sqrt(n * 0.21)
    np.testing.assert_array_equal(w.size[bg][trucks], np.tile([12.0, 2.5, 3.5], (int(trucks.sum()), 1)))
    np.testing.assert_array_equal(w.pos[bg][trucks][:, 2], 1.75)
    np.testing.assert_array_equal(w.size[bg][~trucks], np.tile([5.0, 2.0, 1.5], (n - int(trucks.sum()), 1)))
    r = w.agent_rows[0]
    assert w.cls[r] == ObjectClass.TRUCK and w.size[r].tolist() == [12.0, 2.5, 3.5]
    b.close()


def test_close_idempotent_and_reset_after_close() -> None:
    b = HighwayEnvBackend(HighwayEnvConfig(vehicles_count=10), (_agent("a"),))
    w1 = b.reset(5)
    b.close()
    b.close()
    with pytest.raises(BackendError, match="reset"):
        b.step(AgentControl.idle(1))
    with pytest.raises(BackendError):
        b.lane_geometry()
    w2 = b.reset(5)
    np.testing.assert_array_equal(w1.pos, w2.pos)
    b.close()


def test_bad_inputs_raise_named_errors() -> None:
    b = HighwayEnvBackend(EMPTY, (_agent("a"), _agent("b", lane=1)))
    with pytest.raises(BackendError, match="reset"):
        b.step(AgentControl.idle(2))
    b.reset(0)
    with pytest.raises(BackendError, match="one entry per agent"):
        b.step(AgentControl.idle(3))
    with pytest.raises(BackendError, match="lane_change"):
        b.step(_ctl([0.0, 0.0], [2, 0]))
    with pytest.raises(BackendError, match="finite"):
        b.step(_ctl([math.nan, 0.0]))
    with pytest.raises(BackendError, match="n_steps"):
        b.step(AgentControl.idle(2), n_steps=0)
    assert b.step(AgentControl.idle(2)).time == pytest.approx(0.1)  # still usable after rejected input
    with pytest.raises(BackendError, match="overlapping"):
        HighwayEnvBackend(EMPTY, (_agent("a"), _agent("b"))).reset(0)
    with pytest.raises(BackendError, match=r"spawn\.lane"):
        HighwayEnvBackend(EMPTY, (_agent("a", lane=4),))
    with pytest.raises(BackendError, match="sim_dt"):
        HighwayEnvBackend(EMPTY, (_agent("a"),), sim_dt=0.3)
    with pytest.raises(BackendError, match="route"):
        HighwayEnvBackend(HighwayEnvConfig(scene="intersection"), (_agent("a", pos=50.0, route="south:uturn"),))
    with pytest.raises(BackendError, match="agent index"):
        b.remove_agent(2)
    b.close()


def test_config_from_toml_and_validation() -> None:
    cfg = build(
        HighwayEnvConfig,
        {"scene": "intersection", "vehicles_count": 8, "occluders": [[[0, 0], [5, 0], [5, 5]]], "truck_fraction": 0.1},
    )
    assert cfg.occluders == (((0.0, 0.0), (5.0, 0.0), (5.0, 5.0)),)
    with pytest.raises(ConfigError, match="unknown key"):
        build(HighwayEnvConfig, {"lane_count": 3})
    with pytest.raises(ConfigError, match=r"truck_fraction must be in \[0, 1\]"):
        HighwayEnvConfig(truck_fraction=1.5)
    with pytest.raises(ConfigError, match="scene"):
        build(HighwayEnvConfig, {"scene": "roundabout"})
    with pytest.raises(ConfigError, match=r"occluders\[0\]"):
        HighwayEnvConfig(occluders=(((0.0, 0.0), (1.0, 1.0)),))
    with pytest.raises(ConfigError, match="lanes_count"):
        HighwayEnvConfig(lanes_count=0)


def test_remove_agent() -> None:
    b = HighwayEnvBackend(EMPTY, (_agent("a"), _agent("b", lane=1)))
    w = b.reset(0)
    assert len(w) == 2
    b.remove_agent(0)
    b.remove_agent(0)  # already gone: no-op
    w = b.step(AgentControl.idle(2))
    assert len(w) == 1 and w.agent_rows.tolist() == [-1, 0]
    assert w.agents.present.tolist() == [False, True]
    b.close()


def test_intersection_routes_and_agent_states() -> None:
    cfg = HighwayEnvConfig(scene="intersection", vehicles_count=0, spawn_probability=0.0)
    agents = (
        _agent("s", pos=60.0, speed=8.0, route="south"),
        _agent("w", pos=40.0, speed=8.0, route="west:left"),
        _agent("e", pos=20.0, speed=8.0, route="east:right"),
    )
    b = HighwayEnvBackend(cfg, agents)
    w = b.reset(1)
    r = w.agent_rows
    # south starts below the junction driving north, west drives east, east drives west (right-hand traffic)
    np.testing.assert_allclose(w.pos[r, :2], [[2.0, -51.0], [-71.0, -2.0], [91.0, 2.0]], atol=1e-9)
    np.testing.assert_allclose(w.yaw[r], [math.pi / 2, 0.0, math.pi], atol=1e-9)
    assert w.agents.dist_to_junction == pytest.approx([40.0, 60.0, 80.0])
    assert w.agents.num_lanes.tolist() == [1, 1, 1] and w.agents.lane_index.tolist() == [0, 0, 0]
    assert w.agents.speed_limit.tolist() == [10.0, 10.0, 10.0]
    assert len(w.occluders) == 4
    np.testing.assert_array_equal(w.occluders[0], np.array(INTERSECTION_BUILDINGS[0]) * [1.0, -1.0])
    done_at = [None, None, None]
    for f in range(100):
        w = b.step(AgentControl.idle(3), n_steps=2)
        assert not w.agents.collided.any()
        for i in range(3):
            if done_at[i] is None and w.agents.route_done[i]:
                done_at[i] = (f, w.pos[w.agent_rows[i], :2].copy(), float(w.yaw[w.agent_rows[i]]))
    assert all(d is not None for d in done_at), done_at
    (_, ps, ys), (_, pw, yw), (_, pe, ye) = done_at  # type: ignore[misc]
    assert ps[1] > 30.0 and abs(ys - math.pi / 2) < 0.1  # straight on: exits north
    assert pw[1] > 30.0 and abs(yw - math.pi / 2) < 0.1  # left from the west: north
    assert pe[1] > 30.0 and abs(ye - math.pi / 2) < 0.1  # right from the east: north
    assert w.agents.dist_to_junction.tolist() == [math.inf] * 3
    assert len(b.lane_geometry().centerlines) == 20
    b.close()


def test_intersection_with_traffic_runs_with_per_agent_states() -> None:
    cfg = HighwayEnvConfig(scene="intersection", vehicles_count=10)
    agents = (_agent("s", pos=50.0, speed=8.0, route="south"), _agent("n", pos=50.0, speed=8.0, route="north:left"))
    b = HighwayEnvBackend(cfg, agents)
    w = b.reset(2)
    n0 = len(w)
    seen_ids = set(w.ids.tolist())
    d0 = w.agents.dist_to_junction.copy()
    for _ in range(20):
        w = b.step(_ctl([0.5, 0.5]), n_steps=2)
        assert len(set(w.ids.tolist())) == len(w)  # unique ids
        seen_ids |= set(w.ids.tolist())
    assert w.time == pytest.approx(4.0)
    assert w.agents.odometer.min() > 30.0
    assert (w.agents.dist_to_junction < d0).all()
    assert n0 > 2 and len(seen_ids) >= n0
    b.close()


def test_importing_and_building_the_highway_backend_loads_no_highway_env() -> None:
    code = (
        "import sys\n"
        "from refpts_env.agent_spec import AgentSpec\n"
        "from refpts_env.backends.highway import HighwayEnvBackend, HighwayEnvConfig\n"
        "HighwayEnvBackend(HighwayEnvConfig(vehicles_count=0), (AgentSpec('a'),))\n"
        "print('highway_env' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"  # highway-env is imported on the first reset, not before


def test_bare_highway_loop_runs_plain_highway_env() -> None:
    assert bare_highway_loop(HighwayEnvConfig(vehicles_count=5), 2, 3, 2, 0) > 0.0


def test_reset_after_simulator_error() -> None:
    b = HighwayEnvBackend(HighwayEnvConfig(vehicles_count=5), (_agent("a"),))
    w1 = b.reset(9)

    def boom(dt: float) -> None:
        raise ZeroDivisionError("injected")

    b.road.step = boom  # type: ignore[method-assign]
    with pytest.raises(BackendError, match="injected"):
        b.step(AgentControl.idle(1))
    with pytest.raises(BackendError, match="earlier step"):
        b.step(AgentControl.idle(1))
    w2 = b.reset(9)
    np.testing.assert_array_equal(w1.pos, w2.pos)
    assert b.step(AgentControl.idle(1)).time == pytest.approx(0.1)
    b.close()


def _v2v_scene(make_env, seed: int = 0, frames: int = 12):
    """highway on highway-env, perfect sender detectors, exact localization; the ego changes lanes left.

    Yields ``(env, ego index, aligned received points (ego frame), ground truth in the ego's frame)``
    per frame. With exact poses and detectors the only error left is the codec's quantization, so
    any convention mismatch at the highway-env boundary (a y flip, yaw sign or lane offset applied
    to the agents' poses but not to the traffic, or the reverse) shows up as metres.
    """
    import tomllib

    from refpts_env.geometry import local_to_world_xy, world_to_local_xy
    from refpts_env.scenario import scenario_path

    with scenario_path("highway").open("rb") as f:
        data = tomllib.load(f)
    for a in data["agents"]:
        if a["role"] == "sender":
            a["detector"] = "perfect"
    env = make_env(
        data,
        backend="highway_env",
        fusion="refpts",
        control__action="continuous",
        localization={"pos_std_m": 0.0, "yaw_std_deg": 0.0},
        duration_s=frames * 0.2,
    )
    env.reset(seed=seed)
    ego = env.possible_agents.index("ego")
    for k in range(frames):
        acts = {a: np.zeros(2, np.float32) for a in env.agents}
        if k == 0:
            acts["ego"] = np.array([0.0, 1.0], np.float32)  # change left: the ego's yaw turns non-zero
        env.step(acts)
        if not env.agents:
            break
        w, rec = env.world, env.record.agents[ego]
        bp = rec.believed_pose
        # Sender frame -> world -> ego frame, both through the believed poses (fusion's Eq. 1).
        pts = [world_to_local_xy(local_to_world_xy(r.objects.pos[:, :2], r.sender_pose), bp) for r in rec.received]
        aligned = np.concatenate(pts) if pts else np.zeros((0, 2))
        yield env, ego, aligned, world_to_local_xy(w.pos[:, :2], w.agent_pose(ego))


def test_v2v_points_aligned_to_ego_land_on_ground_truth(make_env) -> None:
    """Received reference points, aligned into the ego frame, lie on real objects (no mirror, no offset)."""
    errs, yaws, n_frames = [], [], 0
    for env, ego, aligned, gt in _v2v_scene(make_env):
        n_frames += 1
        yaws.append(abs(env.world.yaw[env.world.agent_rows[ego]]))
        if len(aligned):
            d = aligned[:, None, :] - gt[None, :, :]
            j = np.argmin(np.hypot(d[..., 0], d[..., 1]), axis=1)
            errs.append(aligned - gt[j])
    assert n_frames >= 10
    assert max(yaws) > 0.05  # the lane change rotated the ego: yaw conventions are exercised
    e = np.concatenate(errs)
    assert len(e) > 100
    dist = np.hypot(e[:, 0], e[:, 1])
    assert dist.max() < 0.3, f"a received point lies {dist.max():.2f} m from every ground-truth object"
    assert abs(e[:, 0].mean()) < 0.05 and abs(e[:, 1].mean()) < 0.05  # no systematic offset


def test_senders_echo_of_the_ego_is_filtered_on_highway_env(make_env) -> None:
    """Senders see the ego (5 m x 2 m highway-env car); fusion's self filter drops that echo, nothing else."""
    echoes, rejected, v2v_near_ego = 0, 0, 0
    for env, ego, aligned, _gt in _v2v_scene(make_env):
        echoes += int(np.sum((np.abs(aligned[:, 0]) < 2.5) & (np.abs(aligned[:, 1]) < 1.0)))
        f = env.record.agents[ego].fused
        rejected += int(f.stats.n_rejected_self)
        near = f.objects.pos[f.from_v2v, :2]
        v2v_near_ego += int(np.sum((np.abs(near[:, 0]) < 5.0) & (np.abs(near[:, 1]) < 2.5)))
    assert echoes > 0  # the senders do report the ego
    assert rejected == echoes
    assert v2v_near_ego == 0


def _phantom_hard_brakes(make_env, fusion: str, seed: int = 0, duration_s: float = 10.0, **overrides) -> int:
    """Frames where the rule planner on the ego's fused tracks would brake harder than -4 m/s^2 while the
    same planner on ground truth (the oracle) brakes no harder than -2 m/s^2. The oracle drives every
    vehicle, so both fusion variants see the identical highway-env scene."""
    from refpts_agents import RulePlanner

    kw = dict(backend="highway_env", fusion=fusion, control__action="continuous", duration_s=duration_s)
    env = make_env("highway", **kw, **overrides)
    obs, _ = env.reset(seed=seed)
    planner = RulePlanner.for_scenario(env.cfg)
    oracles = {a: RulePlanner.for_scenario(env.cfg, ground_truth=True) for a in env.possible_agents}
    phantom = 0
    while env.agents:
        a_tracks = float(planner(obs["ego"]).action[0])
        acts = {a: oracles[a](env.oracle_observation(a)).action for a in env.agents}
        phantom += int(a_tracks < -4.0 and float(acts["ego"][0]) > -2.0)
        obs, *_ = env.step(acts)
    return phantom


def test_own_sensor_only_planner_does_not_brake_for_phantoms_on_highway_env(make_env) -> None:
    assert _phantom_hard_brakes(make_env, "none") == 0


def test_v2v_points_do_not_become_phantom_leads_on_highway_env(make_env) -> None:
    """The radar sender forwards about one false alarm a frame; a track only received points support is
    ranked at 0.3x until its third hit (``[tracker]`` in highway.toml), below the planner's min_score.
    Without that, such points are stopped cars in the ego's lane (29 of 50 frames at commit 4641abb)."""
    assert _phantom_hard_brakes(make_env, "refpts") <= 2
    assert _phantom_hard_brakes(make_env, "refpts", tracker__v2v_tentative_score_scale=1.0) > 5
