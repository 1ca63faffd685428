"""Speed baseline for benchmarks: plain highway-env (``gym.make``) on the backend's scene."""

from __future__ import annotations

import time

import numpy as np

from refpts_env.backends.highway.config import HighwayEnvConfig, env_config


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
    conf = env_config(cfg, n_agents, 10, 10 // steps_per_frame)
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
