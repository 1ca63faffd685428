"""The PettingZoo environment on real SUMO and highway-env: API, lifecycle, observations, actions, errors.

Every env is made through the ``make_env`` fixture (``tests/conftest.py``), which closes it
after the test: libsumo allows one live simulation per process.
"""

from __future__ import annotations

import importlib.resources
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import NO_TRAFFIC, SCENARIO_BACKENDS
from gymnasium import spaces
from pettingzoo.test import parallel_api_test

from refpts_env.backends import BackendError
from refpts_env.config import ConfigError
from refpts_env.control import DISCRETE_ACTIONS
from refpts_env.env import RefPtsParallelEnv
from refpts_env.observation import EGO, EGO_FEATURES, OBJ, OBJECT_FEATURES
from refpts_env.scenario import BUILTIN_SCENARIOS, load_scenario, scenario_path

KEEP, LEFT, RIGHT, FASTER, SLOWER = (DISCRETE_ACTIONS.index(a) for a in ("keep", "left", "right", "faster", "slower"))


def _keep_all(env: RefPtsParallelEnv) -> dict[str, object]:
    """'Keep lane and speed' for every live agent, in the env's action format."""
    if env.cfg.control.action == "discrete":
        return dict.fromkeys(env.agents, KEEP)
    return {a: np.zeros(2, np.float32) for a in env.agents}


def _spawn(name: str, lane: int, pos: float, speed: float, role: str = "sender", det: str = "perfect") -> dict:
    return {
        "name": name,
        "role": role,
        "detector": det,
        "spawn": {"route": "main", "lane": lane, "position_m": pos, "speed": speed},
    }


# ----------------------------------------------------------------------------- PettingZoo API


@pytest.mark.parametrize("pipeline", ["ground_truth", "full"])
@pytest.mark.parametrize(("scenario", "backend"), SCENARIO_BACKENDS)
def test_parallel_api_test_passes(make_env, scenario: str, backend: str, pipeline: str) -> None:
    # duration 4 s = 20 frames < num_cycles: the test runs through an episode end and resets.
    env = make_env(scenario, backend=backend, pipeline=pipeline, duration_s=4.0)
    assert env.cfg.max_frames == 20
    parallel_api_test(env, num_cycles=30)
    assert env.agents == []  # the last cycle ended the episode (truncation or crash), not the cycle limit


def test_spaces_are_cached_objects_and_have_the_documented_layout(make_env) -> None:
    env = make_env("highway", duration_s=2.0)
    for a in env.possible_agents:
        assert env.observation_space(a) is env.observation_space(a)
        assert env.action_space(a) is env.action_space(a)
        obs_space = env.observation_space(a)
        assert isinstance(obs_space, spaces.Dict)
        m = env.cfg.observation.max_objects
        assert obs_space["ego"].shape == (len(EGO_FEATURES),) and obs_space["ego"].dtype == np.float32
        assert obs_space["objects"].shape == (m, len(OBJECT_FEATURES)) and obs_space["objects"].dtype == np.float32
        assert obs_space["mask"].shape == (m,)
        assert env.action_space(a) == spaces.Discrete(len(DISCRETE_ACTIONS))
    env.reset(seed=0)  # resetting does not replace the spaces
    assert env.observation_space("ego") is env.observation_space("ego")
    cont = make_env("highway", backend="highway_env", control__action="continuous", duration_s=2.0)
    box = cont.action_space("ego")
    assert isinstance(box, spaces.Box) and box.shape == (2,) and box.dtype == np.float32
    np.testing.assert_array_equal(box.low, np.array([cont.cfg.control.accel_min, -1.0], np.float32))
    np.testing.assert_array_equal(box.high, np.array([cont.cfg.control.accel_max, 1.0], np.float32))


@pytest.mark.parametrize(("scenario", "backend"), [("highway", "sumo"), ("intersection", "highway_env")])
def test_observations_lie_in_their_space_with_exact_dtype_and_shape(make_env, scenario: str, backend: str) -> None:
    env = make_env(scenario, backend=backend, duration_s=2.0, control__action="discrete")
    m = env.cfg.observation.max_objects
    obs, _ = env.reset(seed=3)
    frames = [obs]
    rng = np.random.default_rng(0)
    while env.agents:
        obs, *_ = env.step({a: int(rng.integers(len(DISCRETE_ACTIONS))) for a in env.agents})
        frames.append(obs)
    assert len(frames) == env.cfg.max_frames + 1 or not env.agents
    n_rows = 0
    for obs in frames:
        for a, o in obs.items():
            assert set(o) == {"ego", "objects", "mask"}
            assert o["ego"].dtype == np.float32 and o["ego"].shape == (len(EGO_FEATURES),)
            assert o["objects"].dtype == np.float32 and o["objects"].shape == (m, len(OBJECT_FEATURES))
            assert o["mask"].dtype == np.int8 and o["mask"].shape == (m,)
            assert env.observation_space(a).contains(o), a
            assert np.all(np.isfinite(o["ego"])) and np.all(np.isfinite(o["objects"]))
            k = int(o["mask"].sum())
            np.testing.assert_array_equal(o["mask"], (np.arange(m) < k).astype(np.int8))  # real rows first
            assert not o["objects"][k:].any()  # padding is zero
            n_rows += k
    assert n_rows > 0  # the agents saw something


def test_infos_report_state_frame_time_and_comm_counters(make_env) -> None:
    env = make_env("highway", duration_s=2.0)
    obs, infos = env.reset(seed=1)
    assert set(infos) == set(env.agents) == set(env.possible_agents)
    sent = 0
    for frame in range(4):
        if frame:
            obs, _, _, _, infos = env.step(_keep_all(env))
        w = env.world
        for a, info in infos.items():
            i = env.possible_agents.index(a)
            row = int(w.agent_rows[i])
            assert info["frame"] == frame
            assert info["time"] == pytest.approx(w.time) and w.time == pytest.approx(frame * env.cfg.frame_dt)
            assert info["speed"] == pytest.approx(float(np.hypot(*w.vel[row])))
            assert info["speed"] == pytest.approx(float(obs[a]["ego"][EGO["speed"]]), rel=1e-6)
            assert info["lane"] == int(w.agents.lane_index[i]) == int(obs[a]["ego"][EGO["lane_index"]])
            assert info["collision"] is False and info["on_road"] is True
            comm = info["comm"]
            for key in (
                "bytes_sent",
                "packets_sent",
                "bytes_received",
                "packets_received",
                "packets_lost",
                "delivery_ratio",
            ):
                assert key in comm, key
            assert comm["packets_sent"] >= 1 and comm["bytes_sent"] > 44 * comm["packets_sent"]  # headers + payload
            assert 0.0 <= comm["delivery_ratio"] <= 1.0
            assert "fusion" in info and info["n_tracks"] >= 0
            sent += comm["bytes_sent"]
    assert sent > 0


def test_ground_truth_pipeline_infos_have_no_comm(make_env) -> None:
    env = make_env("occluded_stop", pipeline="ground_truth", duration_s=1.0)
    _, infos = env.reset(seed=0)
    assert set(infos["ego"]) >= {"time", "frame", "speed", "lane", "collision", "on_road", "odometer"}
    assert not infos["ego"].get("comm") and "n_tracks" not in infos["ego"]  # no V2V, no tracker


# ----------------------------------------------------------------------------- lifecycle


def test_close_is_idempotent_and_the_env_can_be_reset_after_close(make_env) -> None:
    env = make_env("occluded_stop", duration_s=1.0)
    env.close()  # before any reset
    env.close()
    obs0, _ = env.reset(seed=5)
    env.step(_keep_all(env))
    env.close()
    env.close()
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"ego": KEEP})
    obs1, _ = env.reset(seed=5)  # a fresh simulation, the same episode
    np.testing.assert_array_equal(obs0["ego"]["objects"], obs1["ego"]["objects"])
    np.testing.assert_array_equal(obs0["ego"]["ego"], obs1["ego"]["ego"])


@pytest.mark.parametrize("backend", ["sumo", "highway_env"])
def test_reset_after_the_episode_ends_restarts_it(make_env, backend: str) -> None:
    env = make_env("highway", backend=backend, duration_s=2.0, pipeline="ground_truth")
    first, _ = env.reset(seed=2)
    n = 0
    while env.agents:
        _, _, term, trunc, infos = env.step(_keep_all(env))
        n += 1
    assert n == env.cfg.max_frames == 10
    assert all(trunc.values()) and not any(term.values())  # nobody crashed: all truncated at the end
    assert set(trunc) == set(env.possible_agents)
    assert "episode_metrics" in infos["ego"]
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step(_keep_all(env))
    again, infos = env.reset(seed=2)
    assert env.agents == env.possible_agents and infos["ego"]["frame"] == 0
    for a in env.possible_agents:  # same seed, same start, bit for bit
        for key in ("ego", "objects", "mask"):
            np.testing.assert_array_equal(first[a][key], again[a][key])
    env.step(_keep_all(env))
    assert env.agents == env.possible_agents


@pytest.mark.parametrize("backend", ["sumo", "highway_env"])
def test_crashed_agent_is_terminated_penalised_removed_and_back_after_reset(make_env, backend: str) -> None:
    # The ego drives at full throttle into 'lead', which brakes hard 25 m ahead in the same lane;
    # 'far' cruises alone two lanes over. No background traffic: the crash is the only event.
    agents = [
        _spawn("ego", 1, 400.0, 25.0, role="ego", det="lidar_long"),
        _spawn("lead", 1, 425.0, 10.0),
        _spawn("far", 3, 300.0, 25.0),
    ]
    push = {
        "ego": np.array([3.0, 0.0], np.float32),
        "lead": np.array([-8.0, 0.0], np.float32),
        "far": np.zeros(2, np.float32),
    }
    results = {}
    for penalty in (-20.0, -120.0):
        env = make_env(
            "highway",
            backend=backend,
            agents=agents,
            control__action="continuous",
            duration_s=6.0,
            reward__collision=penalty,
            **NO_TRAFFIC,
        )
        env.reset(seed=0)
        for frame in range(20):
            obs, rew, term, trunc, infos = env.step({a: push[a] for a in env.agents})
            if term.get("ego"):
                results[penalty] = (frame, rew, term, trunc, infos, obs, list(env.agents))
                break
        else:
            pytest.fail("the ego never crashed")
        if penalty == -20.0:
            # The crash ended the ego and lead, not the episode: 'far' drives on; actions for the
            # crashed agents are ignored.
            for _ in range(3):
                _, rew2, term2, _, _ = env.step(push)
                assert set(rew2) == {"far"} and term2 == {"far": False}
            assert env.agents == ["far"]
            obs, infos = env.reset(seed=0)
            assert env.agents == env.possible_agents
            assert all(not i["collision"] for i in infos.values())
            assert infos["ego"]["speed"] == pytest.approx(25.0) and infos["lead"]["speed"] == pytest.approx(10.0)
            env.close()
    frame, rew, term, trunc, infos, obs, live = results[-20.0]
    assert frame < 10  # about 1 s: ego closes 25 m at >= 15 m/s relative speed
    assert term["ego"] and term["lead"] and not term["far"]
    assert not trunc["ego"] and not trunc["lead"]
    assert infos["ego"]["collision"] and infos["lead"]["collision"] and not infos["far"]["collision"]
    assert live == ["far"]
    assert rew["ego"] < -20.0 + 2.0 and rew["far"] > -1.0
    # Same episode with a larger penalty: the same frame crashes and the reward moves by exactly the difference.
    frame2, rew2, *_ = results[-120.0]
    assert frame2 == frame
    assert rew2["ego"] - rew["ego"] == pytest.approx(-100.0, abs=1e-9)
    assert rew2["lead"] - rew["lead"] == pytest.approx(-100.0, abs=1e-9)
    assert rew2["far"] == rew["far"]


@pytest.mark.parametrize(("backend", "end_m"), [("sumo", 2500.0), ("highway_env", 10000.0)])
def test_reaching_the_end_of_the_route_terminates_without_a_collision_penalty(
    make_env, backend: str, end_m: float
) -> None:
    # 'ego' starts 60 m before the end of the road at 30 m/s; SUMO removes it when it arrives.
    agents = [_spawn("ego", 1, end_m - 60.0, 30.0, role="ego"), _spawn("other", 2, 300.0, 30.0)]
    env = make_env("highway", backend=backend, agents=agents, pipeline="ground_truth", duration_s=10.0, **NO_TRAFFIC)
    env.reset(seed=0)
    for _ in range(25):
        _, rew, term, trunc, infos = env.step(dict.fromkeys(env.agents, KEEP))
        if term.get("ego"):
            break
    else:
        pytest.fail("the ego never reached the end of its route")
    assert not infos["ego"]["collision"] and not trunc["ego"]
    assert rew["ego"] > -1.0  # progress, not the collision (-20) or off-road (-10) penalty
    assert env.agents == ["other"] and not term["other"]


@pytest.mark.parametrize("mode", ["discrete", "continuous"])
def test_malformed_action_raises_value_error_naming_the_agent_and_the_env_recovers(make_env, mode: str) -> None:
    env = make_env("occluded_stop", control__action=mode, duration_s=2.0)
    env.reset(seed=0)
    env.step(_keep_all(env))
    bad = (
        [7, -1, 1.5, "left", np.array([1, 2])]
        if mode == "discrete"
        else [np.zeros(3, np.float32), np.array([np.nan, 0.0]), "fast", 1.0]
    )
    for b in bad:
        with pytest.raises(ValueError, match="'sender'"):
            env.step({"ego": _keep_all(env)["ego"], "sender": b})
    with pytest.raises(KeyError, match="'ghost'"):
        env.step({"ghost": _keep_all(env)["ego"]})
    # A rejected step changes nothing: the next step is frame 2.
    _, _, _, _, infos = env.step(_keep_all(env))
    assert infos["ego"]["frame"] == 2
    _, infos = env.reset(seed=0)
    assert env.agents == env.possible_agents and infos["ego"]["frame"] == 0
    env.step(_keep_all(env))


def test_reset_rejects_bad_seeds(make_env) -> None:
    env = make_env("occluded_stop", duration_s=1.0)
    for seed in (-1, 1.5, True, "0"):
        with pytest.raises(ValueError, match="seed"):
            env.reset(seed=seed)
    env.reset(seed=0)


def test_second_libsumo_env_raises_backend_error_until_the_first_is_closed(make_env) -> None:
    first = make_env("occluded_stop", duration_s=2.0)
    second = make_env("occluded_stop", duration_s=2.0)
    first.reset(seed=0)
    with pytest.raises(BackendError, match="libsumo"):
        second.reset(seed=0)
    # The failed start did not disturb the live simulation.
    _, _, _, _, infos = first.step(_keep_all(first))
    assert infos["ego"]["frame"] == 1 and infos["ego"]["time"] == pytest.approx(first.cfg.frame_dt)
    first.close()
    _, infos = second.reset(seed=0)
    second.step(_keep_all(second))
    with pytest.raises(BackendError, match="libsumo"):  # and now the first is the one locked out
        first.reset(seed=0)
    second.close()
    first.reset(seed=0)


def test_an_env_dropped_without_close_frees_the_libsumo_slot(make_env) -> None:
    import gc
    import weakref

    from refpts_env.env import parallel_env

    dropped = parallel_env("occluded_stop", duration_s=1.0)
    dropped.reset(seed=0)
    dropped.observation_space("ego"), dropped.action_space("ego")  # no cache may keep the env alive
    ref = weakref.ref(dropped)
    del dropped
    gc.collect()
    assert ref() is None
    env = make_env("occluded_stop", duration_s=1.0)
    env.reset(seed=0)  # the slot is free again


def test_traci_envs_run_side_by_side_with_a_libsumo_env(make_env) -> None:
    lib = make_env("occluded_stop", duration_s=1.0)
    tra = make_env("occluded_stop", duration_s=1.0, **{"backend.sumo.connection": "traci"})
    lib.reset(seed=0)
    tra.reset(seed=0)
    for _ in range(3):
        lib.step(_keep_all(lib))
        tra.step(_keep_all(tra))
    np.testing.assert_allclose(lib.world.pos[lib.world.agent_rows], tra.world.pos[tra.world.agent_rows])


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"chanel": {"capacity_bps": 1e6}}, "chanel"),  # unknown key
        ({"channel": {"nope": 1}}, "comm.channel.nope"),  # unknown nested key
        ({"duration_s": -1.0}, "duration_s"),  # out of range
        ({"channel": {"capacity_bps": -5.0}}, "capacity_bps"),
        ({"observation.max_objects": 0}, "observation.max_objects"),
        ({"control__action": "hybrid"}, "control.action"),
        ({"backend.sumo.connection": "tcp"}, "backend.sumo.connection"),
        ({"agents": [_spawn("ego", 1, 400.0, 20.0, role="ego", det="no_such_sensor")]}, "no_such_sensor"),
    ],
)
def test_bad_config_raises_config_error_naming_the_field(overrides: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        RefPtsParallelEnv("highway", **overrides)


def test_agent_overrides_replace_one_agent_or_every_sender() -> None:
    """``senders.<field>`` changes every sender (a sweep axis over sender quality), ``agents.<name>.<field>`` one."""
    from refpts_env.scenario import load_scenario

    cfg = load_scenario("intersection", senders__detector="gt_fn60")
    assert [(a.role, a.detector) for a in cfg.agents] == [
        ("ego", "lidar_long"),
        ("sender", "gt_fn60"),
        ("sender", "gt_fn60"),
    ]
    cfg = load_scenario("intersection", **{"agents.sender2.detector": "adversarial_shift", "fusion": "late"})
    assert [a.detector for a in cfg.agents] == ["lidar_long", "lidar_short", "adversarial_shift"]
    assert cfg.fusion.method == "late"
    with pytest.raises(ConfigError, match="unknown agent 'bob'; this scenario's agents: ego, sender1, sender2"):
        load_scenario("intersection", **{"agents.bob.detector": "gt"})
    with pytest.raises(ConfigError, match=r"unknown key agents\.sender1\.colour; allowed keys: name, role, detector"):
        load_scenario("intersection", **{"senders.colour": "red"})
    with pytest.raises(ConfigError, match="unknown detector profile 'nope'"):
        load_scenario("intersection", senders__detector="nope")


def test_unknown_scenario_and_render_mode_raise_config_error() -> None:
    with pytest.raises(ConfigError, match="unknown scenario 'atlantis'"):
        RefPtsParallelEnv("atlantis")
    with pytest.raises(ConfigError, match="scenario file"):
        RefPtsParallelEnv("/no/such/file.toml")
    with pytest.raises(ConfigError, match="render_mode"):
        RefPtsParallelEnv("highway", render_mode="human")
    with pytest.raises(ConfigError, match="highway_env"):  # merge has no highway-env table
        RefPtsParallelEnv("merge", backend="highway_env")


# ----------------------------------------------------------------------------- perfect perception


def _expected_table(env: RefPtsParallelEnv, i: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Ground truth around agent ``i`` as the observation table, computed from ``env.world`` directly."""
    w = env.world
    m, rng_m = env.cfg.observation.max_objects, env.cfg.observation.range_m
    row = int(w.agent_rows[i])
    others = np.flatnonzero(np.arange(len(w)) != row)
    c, s = math.cos(w.yaw[row]), math.sin(w.yaw[row])
    dx, dy = w.pos[others, 0] - w.pos[row, 0], w.pos[others, 1] - w.pos[row, 1]
    x, y = c * dx + s * dy, -s * dx + c * dy
    d = np.sqrt(x * x + y * y)
    inside = np.flatnonzero(d <= rng_m)
    order = inside[np.argsort(d[inside], kind="stable")][:m]
    k = order.size
    rows = others[order]
    table = np.zeros((m, len(OBJECT_FEATURES)))
    table[:k, OBJ["x"]], table[:k, OBJ["y"]] = x[order], y[order]
    vx, vy = w.vel[rows, 0], w.vel[rows, 1]
    table[:k, OBJ["vx"]], table[:k, OBJ["vy"]] = c * vx + s * vy, -s * vx + c * vy
    table[:k, OBJ["length"]], table[:k, OBJ["width"]] = w.size[rows, 0], w.size[rows, 1]
    table[:k, OBJ["yaw"]] = np.angle(np.exp(1j * (w.yaw[rows] - w.yaw[row])))
    table[:k, OBJ["score"]] = 1.0
    table[:k, OBJ["cls"]] = w.cls[rows]
    mask = (np.arange(m) < k).astype(np.int8)
    return table, mask, inside.size


@pytest.mark.parametrize("backend", ["sumo", "highway_env"])
@pytest.mark.parametrize(("max_objects", "range_m"), [(32, 60.0), (5, 150.0)])
def test_ground_truth_observation_is_the_objects_in_range_nearest_first(
    make_env, backend: str, max_objects: int, range_m: float
) -> None:
    env = make_env(
        "highway",
        backend=backend,
        pipeline="ground_truth",
        duration_s=2.0,
        observation={"max_objects": max_objects, "range_m": range_m},
    )
    obs, _ = env.reset(seed=4)
    padded = truncated = 0
    for frame in range(6):
        if frame:
            obs, *_ = env.step(dict.fromkeys(env.agents, FASTER))
        for a, o in obs.items():
            i = env.possible_agents.index(a)
            table, mask, n_inside = _expected_table(env, i)
            np.testing.assert_array_equal(o["mask"], mask)
            np.testing.assert_allclose(o["objects"], table, rtol=1e-6, atol=2e-4, err_msg=f"{a} frame {frame}")
            assert np.all(np.diff(np.hypot(o["objects"][: mask.sum(), 0], o["objects"][: mask.sum(), 1])) >= -1e-4)
            assert o["objects"][:, OBJ["track_age"]].max() == 0.0
            padded += int(mask.sum() < max_objects)
            truncated += int(n_inside > max_objects)
            assert env.oracle_observation(a)["objects"].tobytes() == o["objects"].tobytes()
    # The configurations exercise what they are meant to: padding (32 rows, 60 m) or truncation (5 rows).
    assert padded > 0 if max_objects == 32 else truncated > 0


def test_full_pipeline_observation_differs_from_ground_truth_but_stays_close(make_env) -> None:
    env = make_env("highway", duration_s=2.0)
    env.reset(seed=0)
    for _ in range(8):
        obs, *_ = env.step(_keep_all(env))
    o, gt = obs["ego"], env.oracle_observation("ego")
    k = int(o["mask"].sum())
    assert k > 0
    assert o["objects"].tobytes() != gt["objects"].tobytes()  # noisy detectors, fusion and tracking
    assert o["objects"][:k, OBJ["track_age"]].max() > 0.0
    # Every confirmed track lies within a few metres of some true object.
    t_xy, g_xy = o["objects"][:k, :2], gt["objects"][: int(gt["mask"].sum()), :2]
    nearest = np.min(np.linalg.norm(t_xy[:, None] - g_xy[None], axis=2), axis=1)
    assert np.median(nearest) < 2.0


# ----------------------------------------------------------------------------- actions


def _drive(make_env, backend: str, mode: str, action: object, frames: int) -> tuple[np.ndarray, np.ndarray, list]:
    env = make_env(
        "highway",
        backend=backend,
        control__action=mode,
        pipeline="ground_truth",
        duration_s=10.0,
        agents=[_spawn("ego", 1, 400.0, 20.0, role="ego")],
        **NO_TRAFFIC,
    )
    obs, info = env.reset(seed=0)
    assert len(env.world) == 1  # alone on the road
    speed, lane, accel = [info["ego"]["speed"]], [info["ego"]["lane"]], []
    for _ in range(frames):
        obs, _, term, _, info = env.step({"ego": action})
        assert not term["ego"]
        speed.append(info["ego"]["speed"])
        lane.append(info["ego"]["lane"])
        accel.append(float(obs["ego"]["ego"][EGO["accel"]]))
    env.close()
    return np.array(speed), np.array(lane), accel


_ACTIONS = {  # name -> (discrete, continuous)
    "keep": (KEEP, np.array([0.0, 0.0], np.float32)),
    "faster": (FASTER, np.array([1.5, 0.0], np.float32)),
    "slower": (SLOWER, np.array([-3.0, 0.0], np.float32)),
    "left": (LEFT, np.array([0.0, 1.0], np.float32)),
    "right": (RIGHT, np.array([0.0, -0.8], np.float32)),
}


@pytest.mark.parametrize("name", list(_ACTIONS))
def test_actions_behave_alike_in_both_modes_on_both_backends(make_env, name: str) -> None:
    cfg = load_scenario("highway").control
    dt = load_scenario("highway").frame_dt
    want_accel = {"faster": cfg.faster_accel, "slower": cfg.slower_accel}.get(name, 0.0)
    traces = {}
    for backend in ("sumo", "highway_env"):
        for mode, act in zip(("discrete", "continuous"), _ACTIONS[name], strict=True):
            speed, lane, accel = _drive(make_env, backend, mode, act, frames=15)
            traces[backend, mode] = (speed, lane)
            assert accel == pytest.approx([want_accel] * 15)  # the applied command is observed
            if name in ("keep", "faster", "slower"):
                np.testing.assert_allclose(np.diff(speed), want_accel * dt, atol=0.02, err_msg=f"{backend} {mode}")
                assert np.all(lane == 1)
            else:
                step = 1 if name == "left" else -1
                changed = np.flatnonzero(lane == 1 + step)
                assert changed.size and changed[0] <= 10, f"{backend} {mode}: lanes {lane}"  # within 2 s
                assert np.all(lane[: changed[0]] == 1)
                np.testing.assert_allclose(speed, 20.0, atol=0.05)
    # Discrete and continuous are the same command on each backend.
    for backend in ("sumo", "highway_env"):
        np.testing.assert_allclose(traces[backend, "discrete"][0], traces[backend, "continuous"][0], atol=1e-9)
        np.testing.assert_array_equal(traces[backend, "discrete"][1], traces[backend, "continuous"][1])
    np.testing.assert_allclose(traces["sumo", "discrete"][0], traces["highway_env", "discrete"][0], atol=0.02)


@pytest.mark.parametrize("backend", ["sumo", "highway_env"])
def test_continuous_acceleration_is_clipped_to_its_bounds(make_env, backend: str) -> None:
    cfg = load_scenario("highway")
    speed, _, accel = _drive(make_env, backend, "continuous", np.array([-50.0, 0.0], np.float32), frames=5)
    assert accel == pytest.approx([cfg.control.accel_min] * 5)
    np.testing.assert_allclose(np.diff(speed), cfg.control.accel_min * cfg.frame_dt, atol=0.02)
    _, _, accel = _drive(make_env, backend, "continuous", np.array([50.0, 0.0], np.float32), frames=2)
    assert accel == pytest.approx([cfg.control.accel_max] * 2)


def test_full_throttle_is_the_same_on_both_backends(make_env) -> None:
    cfg = load_scenario("highway")
    for backend in ("sumo", "highway_env"):
        speed, _, _ = _drive(make_env, backend, "continuous", np.array([cfg.control.accel_max, 0.0], np.float32), 3)
        np.testing.assert_allclose(np.diff(speed), cfg.control.accel_max * cfg.frame_dt, atol=0.02, err_msg=backend)


# ----------------------------------------------------------------------------- packaging


def test_scenarios_and_networks_are_package_resources() -> None:
    root = importlib.resources.files("refpts_scenarios")
    import refpts_scenarios as pkg

    assert Path(str(root)) == Path(pkg.__file__).parent  # resolved through the package, not the cwd
    for name in BUILTIN_SCENARIOS:
        res = root.joinpath(f"{name}.toml")
        assert res.is_file(), name
        assert scenario_path(name) == Path(str(res))
        assert f'name = "{name}"' in res.read_text()
        cfg = load_scenario(name)
        assert cfg.name == name and cfg.backend.sumo is not None
        net = cfg.backend.sumo.network
        net_dir = root.joinpath("networks").joinpath(net)
        for suffix in (".net.xml", ".rou.xml"):
            f = net_dir.joinpath(net + suffix)
            assert f.is_file(), f
            assert f.read_text()[:200].lstrip().startswith("<")


_INSTALLED_SMOKE = """
import sys
from pathlib import Path
import numpy as np
import refpts_agents, refpts_env, refpts_scenarios
from refpts_env.env import parallel_env
from refpts_env.policies import make_policy
from refpts_env.scenario import BUILTIN_SCENARIOS, load_scenario
target = Path(sys.argv[1]).resolve()
for mod in (refpts_env, refpts_agents, refpts_scenarios):
    assert Path(mod.__file__).resolve().is_relative_to(target), mod.__file__
for name in BUILTIN_SCENARIOS:
    cfg = load_scenario(name)
    assert type(make_policy("planner", cfg, cfg.agents[0].name)).__name__ == "RulePlanner"
for kw in ({}, {"backend": "highway_env"}):
    env = parallel_env("highway" if kw else "occluded_stop", duration_s=1.0, **kw)
    obs, _ = env.reset(seed=0)
    while env.agents:
        # a neutral action of each agent's space (occluded_stop is continuous, highway discrete)
        sp = {a: env.action_space(a) for a in env.agents}
        env.step({a: np.zeros(s.shape, np.float32) if s.shape else 1 for a, s in sp.items()})
    env.close()
print("installed ok")
"""


@pytest.mark.slow
def test_the_env_runs_from_a_non_editable_install(tmp_path) -> None:
    """``pip install .`` (from a copy of the tree) and run the env from the installed package only."""
    import shutil
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[1]
    src, target = tmp_path / "src", tmp_path / "site"
    shutil.copytree(
        repo,
        src,
        ignore=shutil.ignore_patterns(
            ".git", "build", "dist", "*.egg-info", "__pycache__", ".venv*", ".*_cache", "out", "experiments"
        ),
    )
    pip = [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target"]  # builds with setuptools>=77
    subprocess.run([*pip, str(target), str(src)], check=True, cwd=tmp_path, timeout=300)
    assert (target / "refpts_scenarios" / "networks" / "merge" / "merge.net.xml").is_file()
    res = subprocess.run(
        [sys.executable, "-c", _INSTALLED_SMOKE, str(target)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"},
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert "installed ok" in res.stdout


def test_infos_report_each_link_and_they_add_up(make_env) -> None:
    env = make_env("intersection", loss={"model": "bernoulli", "p_loss": 0.3})
    env.reset(seed=2)
    lost = 0
    for _ in range(10):
        _, _, _, _, infos = env.step(_keep_all(env))
        for a, info in infos.items():
            c = info["comm"]
            assert set(c["links"]) == set(env.possible_agents) - {a}
            assert sum(link["bytes_delivered"] for link in c["links"].values()) == c["bytes_delivered"]
            assert sum(link["lost"] for link in c["links"].values()) == c["packets_lost"]
            lost += c["packets_lost"]
    assert lost > 0, "30 % loss over 10 frames must lose packets"


def test_v2v_only_points_are_attributed_to_ground_truth_by_position(make_env) -> None:
    from dataclasses import replace
    from types import SimpleNamespace

    from refpts_env.geometry import world_to_local_xy
    from refpts_env.metrics.recorders import v2v_ground_truth
    from refpts_env.types import ObjectSet

    env = make_env("occluded_stop", duration_s=2.0)
    env.reset(seed=0)
    world = env.world
    pose = world.agent_pose(0)
    target = 3 if world.agent_rows[0] != 3 else 4
    local = world_to_local_xy(world.pos[[target, target], :2] + [[1.0, 0.5], [40.0, 40.0]], pose)
    pts = ObjectSet(
        pos=np.column_stack([local, [0.0, 0.0]]),
        vel=np.zeros((2, 2)),
        size=np.ones((2, 3)),
        yaw=np.zeros(2),
        score=np.ones(2),
        cls=np.zeros(2),
    )

    def with_fused(from_v2v: np.ndarray):
        fused = SimpleNamespace(objects=pts, from_v2v=from_v2v)
        ego = replace(env.record.agents[0], fused=fused, believed_pose=pose)
        return replace(env.record, agents=(ego, *env.record.agents[1:]))

    ids = v2v_ground_truth(with_fused(np.array([True, True])), 0)
    assert ids.tolist() == [int(world.ids[target])], "the near point names its object; the far one names none"
    assert v2v_ground_truth(with_fused(np.array([False, True])), 0).size == 0


_FROM_ROOT = """
import sys
from pathlib import Path
import refpts_agents, refpts_env, refpts_scenarios
from refpts_env import parallel_env, rollout
root = Path.cwd().resolve()
env = parallel_env("occluded_stop", duration_s=0.6)
(row,) = rollout(env, "planner", episodes=1, seed=0)
env.close()
print(row["frames"], refpts_agents.__name__, (Path(refpts_scenarios.__file__).parent / "occluded_stop.toml").is_file())
"""


def test_the_package_and_the_planner_import_from_the_repository_root() -> None:
    """The source folders in the working directory do not shadow the installed packages (one name each)."""
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[1]
    res = subprocess.run(
        [sys.executable, "-c", _FROM_ROOT], cwd=repo, capture_output=True, text=True, timeout=300, check=False
    )
    assert res.returncode == 0, res.stderr[-3000:]
    # libsumo may print a warning first (a pyarrow it was not built against): the result is the last line.
    assert res.stdout.strip().splitlines()[-1].split() == ["3", "refpts_agents", "True"]


def test_the_library_never_imports_the_planner_package() -> None:
    """Agents depend on the env, not the reverse: no module of refpts_env imports refpts_agents."""
    import ast
    import subprocess
    import sys

    lib = Path(__file__).resolve().parents[1] / "refpts_env"
    for f in lib.rglob("*.py"):
        tree = ast.parse(f.read_text())
        names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        names += [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
        assert not any(m.split(".")[0] == "refpts_agents" for m in names), f
    code = "import sys, refpts_env, refpts_env.env, refpts_env.rollout, refpts_env.cli, refpts_env.sweep; "
    code += "print('refpts_agents' in sys.modules)"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert res.stdout.strip() == "False"


def _nan_paths(x, path: str = "") -> list[str]:
    if isinstance(x, dict):
        return [p for k, v in x.items() for p in _nan_paths(v, f"{path}.{k}")]
    if isinstance(x, (list, tuple)):
        return [p for k, v in enumerate(x) for p in _nan_paths(v, f"{path}[{k}]")]
    if isinstance(x, float) and math.isnan(x):
        return [path]
    if isinstance(x, np.ndarray) and x.dtype.kind == "f" and np.isnan(x).any():
        return [path]
    return []


@pytest.mark.parametrize(
    "overrides",
    [
        {"fusion": "refpts", "loss": {"model": "bernoulli", "p_loss": 0.5}},
        {"fusion": "none"},
        {"fusion": "bev_sparse", "channel": {"capacity_bps": 1e5}},
        {"pipeline": "ground_truth"},
    ],
)
def test_infos_hold_no_nan(make_env, overrides) -> None:
    """Determinism checks compare infos exactly; NaN != NaN, so an undefined value is left out instead."""
    env = make_env("intersection", duration_s=2.0, **overrides)
    _, infos = env.reset(seed=1)
    bad = [p for a, i in infos.items() for p in _nan_paths(i, a)]
    while env.agents:
        *_, infos = env.step(_keep_all(env))
        bad += [p for a, i in infos.items() for p in _nan_paths(i, a)]
    assert not bad, sorted(set(bad))[:10]
