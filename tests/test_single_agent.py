"""The Gymnasium single-agent view: registered ids, check_env on every one, action modes, episode ends."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import refpts_env
from refpts_env.config import ConfigError
from refpts_env.single_agent import ENV_IDS, RefPtsSingleAgentEnv
from refpts_env.wrappers import flat_size

FAST = {"metrics.recorders": ("safety",)}
# check_env's advice that does not apply: some observation columns have no physical bound (track
# velocity estimates, lateral offset, speed limit "none" = inf), and the native continuous action
# is the scenario's physical [accel, lane command] interface (action="normalized" gives [-1, 1]).
EXPECTED = ("observation space minimum value is -infinity", "observation space maximum value is infinity")
NATIVE_BOX = "recommend using a symmetric and normalized space"


@pytest.mark.parametrize("env_id", [e[0] for e in ENV_IDS])
def test_check_env_passes_on_every_registered_id(env_id: str) -> None:
    env = gym.make(env_id, duration_s=3.0, **FAST)
    assert env.spec.id == env_id and env.unwrapped.spec.id == env_id
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped)  # includes reset/step determinism, data reuse, every render mode via the spec
    finally:
        env.close()
    allowed = (*EXPECTED, NATIVE_BOX) if env.unwrapped.cfg.control.action == "continuous" else EXPECTED
    unexpected = [str(w.message) for w in caught if not any(a in str(w.message) for a in allowed)]
    assert not unexpected, unexpected


def test_ids_cover_both_backends_and_pass_keyword_arguments_through() -> None:
    backends = {(scenario, backend) for _, scenario, backend in ENV_IDS}
    assert {("highway", "sumo"), ("highway", "highway_env"), ("intersection", "highway_env")} <= backends
    assert {"refpts/OccludedStop-v0", "refpts/Highway-v0", "refpts/Intersection-v0"} <= set(gym.registry)
    env = gym.make("refpts/Highway-HighwayEnv-v0", render_mode="rgb_array", fusion="none", duration_s=1.0)
    try:
        base = env.unwrapped
        assert base.cfg.fusion.method == "none" and base.cfg.backend.kind == "highway_env"
        env.reset(seed=0)
        img = env.render()
        assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3 and img.std() > 0
    finally:
        env.close()
    refpts_env.register_envs()  # idempotent


def test_the_learner_crashing_ends_the_episode_with_its_metrics() -> None:
    env = RefPtsSingleAgentEnv("occluded_stop", duration_s=12.0, action="accel", **FAST)
    try:
        obs, info = env.reset(seed=0)
        assert env.agent == "ego" and env.observation_space.contains(obs) and info["frame"] == 0
        frames, total = 0, 0.0
        while True:
            obs, r, term, trunc, info = env.step(np.array([0.0], np.float32))  # keep speed: hits the stopped car
            frames, total = frames + 1, total + r
            if term or trunc:
                break
        assert term and not trunc and frames == 32 and info["collision"]
        assert info["episode_metrics"]["collisions"] == 1.0 and env.episode_metrics()["collisions"] == 1.0
        # The sender was driven by the planner all along (it is still driving).
        assert "sender" in env.par_env.live_agents
    finally:
        env.close()


def test_action_modes_map_to_the_scenarios_interface() -> None:
    c = RefPtsSingleAgentEnv("occluded_stop", action="accel")
    lo, hi = c.cfg.control.accel_min, c.cfg.control.accel_max
    assert c.action_space == gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    np.testing.assert_array_equal(c.native_action(np.array([-1.0])), [lo, 0.0])
    np.testing.assert_array_equal(c.native_action(np.array([1.0])), np.float32([hi, 0.0]))
    np.testing.assert_array_equal(c.native_action(np.array([0.0])), [0.0, 0.0])  # 0 = keep speed
    n = RefPtsSingleAgentEnv("occluded_stop", action="normalized", observation="flat")
    np.testing.assert_array_equal(n.native_action(np.array([-0.5, 0.8])), np.float32([0.5 * lo, 0.8]))
    assert n.observation_space.shape == (flat_size(32),)
    d = RefPtsSingleAgentEnv("highway", backend="highway_env", action="accel")
    assert d.native_action(np.array([1.0])) == 3 and d.native_action(np.array([0.0])) == 0  # FASTER, KEEP
    with pytest.raises(ConfigError, match="continuous"):
        RefPtsSingleAgentEnv("highway", backend="highway_env", action="normalized")
    with pytest.raises(ConfigError, match="agents"):
        RefPtsSingleAgentEnv("occluded_stop", agent="nobody")
    with pytest.raises(ConfigError, match="learner"):
        RefPtsSingleAgentEnv("occluded_stop", others={"ego": "oracle"})


def test_a_second_sumo_env_in_one_process_falls_back_to_traci() -> None:
    a = RefPtsSingleAgentEnv("occluded_stop", duration_s=1.0, **FAST)
    b = RefPtsSingleAgentEnv("occluded_stop", duration_s=1.0, **FAST)
    try:
        oa, _ = a.reset(seed=5)
        ob, _ = b.reset(seed=5)
        assert a.cfg.backend.sumo.connection == "libsumo" and b.cfg.backend.sumo.connection == "traci"
        for _ in range(3):
            oa, ra, *_ = a.step(np.zeros(2, np.float32))
            ob, rb, *_ = b.step(np.zeros(2, np.float32))
            assert ra == pytest.approx(rb)  # the same run over either connection
            np.testing.assert_allclose(oa["ego"], ob["ego"], atol=1e-5)
    finally:
        a.close()
        b.close()
    strict = RefPtsSingleAgentEnv("occluded_stop", sumo_fallback_traci=False, **FAST)
    assert strict.cfg.backend.sumo.connection == "libsumo"
