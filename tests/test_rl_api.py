"""The RL-facing API without optional libraries: fixed_agents, state(), bounded spaces, the flat wrapper,
rollout with flat and Gymnasium-API policies, and our multi-step seed test."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from pettingzoo.test import parallel_api_test

from refpts_env import parallel_env, rollout
from refpts_env.checks import assert_same, seed_test
from refpts_env.observation import EGO, OBJ, observation_space
from refpts_env.single_agent import GymPolicy, RefPtsSingleAgentEnv
from refpts_env.wrappers import FlatObservationEnv, flat_size, flatten_obs

FAST = {"metrics.recorders": ("safety",)}


def _keep(env) -> dict:
    """Keep lane and speed for every agent in ``agents`` (continuous occluded_stop)."""
    return {a: np.zeros(2, np.float32) for a in env.agents}


def test_fixed_agents_keeps_every_agent_and_black_deaths_the_crashed_ego(make_env) -> None:
    # Keeping its speed, the ego hits the stopped car at frame 32; the sender drives on until the 8 s limit.
    env = make_env("occluded_stop", fixed_agents=True, duration_s=8.0, **FAST)
    names = env.possible_agents
    obs, infos = env.reset(seed=0)
    assert env.agents == names and set(obs) == set(infos) == set(names)
    assert all(infos[a]["active"] for a in names)
    crash_frame, frames = None, 0
    while env.agents:
        obs, rew, term, trunc, infos = env.step(_keep(env))
        frames += 1
        for d in (obs, rew, term, trunc, infos):
            assert list(d) == names  # every possible agent, every step, in order
        for a in names:
            assert env.observation_space(a).contains(obs[a])
        if crash_frame is None and infos["ego"]["terminated"]:
            crash_frame = frames
            assert infos["ego"]["active"] and infos["ego"]["collision"] and rew["ego"] < -10.0
        elif crash_frame is not None and env.agents:
            assert not infos["ego"]["active"] and rew["ego"] == 0.0
            assert all(not np.any(v) for v in obs["ego"].values()), "a finished agent observes zeros"
            assert infos["sender"]["active"]
        if env.agents:
            assert env.agents == names and not any(term.values()) and not any(trunc.values())
            assert env.live_agents == (names if crash_frame is None else ["sender"])
    assert crash_frame == 32 and frames == env.cfg.max_frames == 40
    # The time limit ended the episode: every agent truncated, none terminated; metrics in every info.
    assert all(trunc.values()) and not any(term.values())
    assert infos["sender"]["truncated"] and not infos["ego"]["terminated"]
    assert infos["ego"]["episode_metrics"]["collisions"] == 1.0


def test_fixed_agents_passes_the_pettingzoo_api_test_and_keeps_the_default_path_apart(make_env) -> None:
    env = make_env("occluded_stop", fixed_agents=True, duration_s=4.0, **FAST)
    parallel_api_test(env, num_cycles=30)
    default = make_env("highway", backend="highway_env", duration_s=1.0)
    _, infos = default.reset(seed=0)
    assert not default.fixed_agents and all("active" not in i for i in infos.values())


def test_state_is_every_agents_ground_truth_view_in_the_state_space(make_env) -> None:
    env = make_env("highway", backend="highway_env", fixed_agents=True, duration_s=2.0)
    n, m = len(env.possible_agents), env.cfg.observation.max_objects
    assert env.state_space is env.state_space and env.state_space.shape == (n * flat_size(m),)
    env.reset(seed=1)
    for _ in range(5):
        s = env.state()
        assert s.dtype == np.float32 and env.state_space.contains(s)
        for i, a in enumerate(env.possible_agents):
            np.testing.assert_array_equal(
                s[i * flat_size(m) : (i + 1) * flat_size(m)], flatten_obs(env.oracle_observation(a))
            )
        env.step(dict.fromkeys(env.agents, 0))


def test_observation_bounds_are_physical_and_finite_where_they_can_be() -> None:
    from refpts_env.control import ControlConfig
    from refpts_env.observation import ObservationConfig

    space = observation_space(ObservationConfig(max_objects=4, range_m=80.0), ControlConfig(accel_min=-6.5), 30.0)
    ego, objects = space["ego"], space["objects"]
    assert (ego.low[EGO["accel"]], ego.high[EGO["accel"]]) == (np.float32(-6.5), np.float32(2.6))
    assert ego.low[EGO["speed"]] == 0 and ego.high[EGO["on_road"]] == 1 and ego.high[EGO["dist_to_junction"]] == 1000
    assert ego.high[EGO["heading_error"]] == np.float32(np.pi)
    assert np.all(objects.low[:, OBJ["x"]] == -80) and np.all(objects.high[:, OBJ["y"]] == 80)
    assert np.all(objects.high[:, OBJ["score"]] == 1) and np.all(objects.high[:, OBJ["cls"]] == 6)
    assert np.all(objects.high[:, OBJ["track_age"]] == 30)
    assert np.all(np.isinf(objects.high[:, OBJ["vx"]])), "track velocities are estimates: no physical bound"
    flat = FlatObservationEnv(parallel_env("occluded_stop")).observation_space("ego")
    assert flat.shape == (flat_size(32),) and np.isfinite(flat.low[flat_size(32) - 32 :]).all()


@pytest.mark.parametrize("fusion", ["refpts_v", "none"])
def test_occluded_stop_observations_stay_in_the_bounded_space_all_episode(make_env, fusion: str) -> None:
    from refpts_env.rollout import act, make_drivers

    env = make_env("occluded_stop", fusion=fusion, fixed_agents=True, **FAST)
    drivers = make_drivers(env, "planner")  # an episode as the runner drives it
    obs, _ = env.reset(seed=4)
    rows = 0
    while env.agents:
        for a, o in obs.items():
            assert env.observation_space(a).contains(o), (a, o["ego"])
            rows += int(o["mask"].sum())
        actions = act(env, obs, drivers, {})
        obs, *_ = env.step({a: actions.get(a, np.zeros(2, np.float32)) for a in env.agents})
    assert rows > 500


def test_flat_wrapper_forwards_cfg_metrics_state_and_unwrapped() -> None:
    base = parallel_env("highway", backend="highway_env", duration_s=1.0, fixed_agents=True)
    env = FlatObservationEnv(base)
    try:
        assert env.unwrapped is base and env.cfg is base.cfg and env.fixed_agents
        obs, _ = env.reset(seed=0)
        assert all(env.observation_space(a).contains(o) for a, o in obs.items())
        assert env.state().shape == env.state_space.shape
        while env.agents:
            env.step(dict.fromkeys(env.agents, 0))
        assert_same(env.episode_metrics(), base.episode_metrics())
        with pytest.raises(AttributeError):
            _ = env._private_thing
    finally:
        env.close()


class _FlatModel:
    """An SB3-like model trained on flat observations: brakes when anything is within 40 m ahead."""

    def __init__(self, size: int) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, (size,), np.float32)
        self.seen: list[tuple[int, ...]] = []

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, None]:
        self.seen.append(obs.shape)
        return np.array([0.0, 0.0], np.float32), None


def test_rollout_flattens_observations_for_flat_models_and_names_them() -> None:
    env = parallel_env("occluded_stop", duration_s=2.0, **FAST)
    model = _FlatModel(flat_size(env.cfg.observation.max_objects))
    try:
        rows = rollout(env, {"ego": model}, episodes=1, seed=0, evaluate_planning=False)
    finally:
        env.close()
    assert rows[0]["policy"] == "_FlatModel" and rows[0]["frames"] == 10
    assert model.seen and set(model.seen) == {(flat_size(32),)}


def test_gym_policy_maps_observations_and_actions_through_the_wrapper_chain() -> None:
    """A policy for gym.make(...) + wrappers drives the ego in rollout exactly as it would in the gym env."""
    inner = gym.make("refpts/OccludedStop-v0", action="accel", observation="flat", duration_s=2.0, **FAST)
    wrapped = gym.wrappers.RescaleAction(
        gym.wrappers.TransformObservation(inner, lambda o: o * 2.0, inner.observation_space), 0.0, 1.0
    )
    seen = []

    def model(x: np.ndarray) -> np.ndarray:
        seen.append(x)
        return np.array([0.0], np.float32)  # 0 in [0, 1] = -1 inside = the braking limit

    pol = GymPolicy(model, wrapped)
    env = parallel_env("occluded_stop", duration_s=2.0, **FAST)
    try:
        obs, _ = env.reset(seed=0)
        out = pol(obs["ego"])
        np.testing.assert_array_equal(seen[0], 2.0 * flatten_obs(obs["ego"]))
        np.testing.assert_array_equal(out, np.array([env.cfg.control.accel_min, 0.0], np.float32))
        rows = rollout(env, {"ego": pol}, episodes=1, seed=0, evaluate_planning=False)
        assert rows[0]["frames"] == 10 and rows[0]["progress_m"] < 40.0  # braked all the way (48 m at 24 m/s)
    finally:
        env.close()
        wrapped.close()
    with pytest.raises(TypeError):
        GymPolicy(model, gym.make("CartPole-v1"))


def test_rollout_on_a_fixed_agents_env_counts_only_live_frames() -> None:
    crash = {"ego": lambda o: np.zeros(2, np.float32)}
    rows = {}
    for fixed in (False, True):
        env = parallel_env("occluded_stop", duration_s=8.0, fixed_agents=fixed, **FAST)
        try:
            rows[fixed] = rollout(env, crash, episodes=1, seed=0, evaluate_planning=False, all_agents=True)
        finally:
            env.close()
    for a, b in zip(rows[False], rows[True], strict=True):
        a.pop("wall_s"), a.pop("frames_per_s"), b.pop("wall_s"), b.pop("frames_per_s")
        assert_same(a, b)
    assert rows[True][0]["frames"] == 32


def test_seed_test_is_multi_step_and_fails_when_runs_differ() -> None:
    def make(fixed: bool = True):
        return lambda: parallel_env("occluded_stop", duration_s=20.0, fixed_agents=fixed, **FAST)

    assert seed_test(make(), frames=200, seed=3) >= 2  # 200 frames span episodes and seedless resets
    assert seed_test(lambda: RefPtsSingleAgentEnv("occluded_stop", duration_s=4.0, **FAST), frames=60) >= 2

    class Drifting:  # the same env, but the second instance reseeds differently: must be caught
        count = 0

        def __call__(self):
            Drifting.count += 1
            env = parallel_env("occluded_stop", duration_s=4.0, **FAST)
            reset = env.reset
            env.reset = lambda seed=None, options=None: reset(seed=None if seed is None else seed + Drifting.count)
            return env

    with pytest.raises(AssertionError):
        seed_test(Drifting(), frames=5)
